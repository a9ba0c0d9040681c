"""A worker's robot link alone, as a process a test can kill: ``python tests/relay_client.py
PORT NAME HEADING SPEED LOCK`` connects through the relay at 127.0.0.1:PORT to robot NAME,
drives it (HEADING degrees, SPEED byte), prints ``driving`` once the robot acknowledged, and
waits to be killed."""

import sys
import time

from pyrobot.link import LinkConfig, SpheroLink

port, name, heading, speed, lock = int(sys.argv[1]), sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
link = SpheroLink(LinkConfig(transport="tcp", name=name, tcp_host="127.0.0.1", tcp_port=port, bt_adapter=lock))
link.connect(timeout_s=20)
assert link.wait_delivered(link.drive(heading, speed), 10)
print("driving", flush=True)
time.sleep(600)  # until killed
