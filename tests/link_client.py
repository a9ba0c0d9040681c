"""A worker's robot link alone, as a process a test can kill: ``python tests/link_client.py
HOST PORT NAME HEADING SPEED LOCK`` connects through spherov2's TCP protocol (a relay, or the
emulated world) at HOST:PORT to robot NAME, drives it (HEADING degrees, SPEED byte), prints
``driving`` once the robot acknowledged, and waits to be killed."""

import sys
import time

from pyrobot.link import LinkConfig, SpheroLink

host, port, name = sys.argv[1], int(sys.argv[2]), sys.argv[3]
heading, speed, lock = int(sys.argv[4]), int(sys.argv[5]), sys.argv[6]
link = SpheroLink(LinkConfig(transport="tcp", name=name, tcp_host=host, tcp_port=port, bt_adapter=lock))
link.connect(timeout_s=20)
assert link.wait_delivered(link.drive(heading, speed), 10)
print("driving", flush=True)
time.sleep(600)  # until killed
