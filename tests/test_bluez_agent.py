"""The host agent's default release is BlueZ over D-Bus (issue 17, defect 7).

A real ``flock host`` process whose robot is on a local adapter (bleak, no relay), with the
system bus pointed (``DBUS_SYSTEM_BUS_ADDRESS``, which dbus-fast honours) at a private
``dbus-daemon`` carrying the stand-in BlueZ objects of :mod:`bluezhelp`. The robot is
connected and rolling, as a previous agent's killed worker would leave it: the agent releases
it (a stop through its characteristic, then ``Device1.Disconnect``) before starting its worker.
"""

import json
import os
import subprocess
import sys
import threading
import time

from deploy.processes import free_port

from bluezhelp import ADDRESS, StandInBluez, connected_bolt, needs_dbus

pytestmark = needs_dbus

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

FLEET = """
name = "bluez"
[administrator]
host = "b"
address = "127.0.0.1"
control_port = {control}
data_port = {data}
[security]
mode = "plain"
[[hosts]]
name = "b"
address = "127.0.0.1"
runner = "local"
state_dir = "{state}"
adapters = [{{ name = "hci0" }}]
[[robots]]
name = "SB-E007"
address = "{address}"
host = "b"
"""


def test_the_agent_releases_a_held_robot_through_bluez_before_starting_its_worker(bus_address, tmp_path) -> None:
    fleet = tmp_path / "fleet.toml"
    fleet.write_text(
        FLEET.format(control=free_port(), data=free_port(), state=tmp_path / "state", address=ADDRESS), encoding="utf-8"
    )
    bolt = connected_bolt()
    with StandInBluez(bus_address, bolt) as bluez:
        env = dict(os.environ, PYTHONPATH=ROOT, DBUS_SYSTEM_BUS_ADDRESS=bus_address, VISFLOCK_LOCK_DIR=str(tmp_path))
        agent = subprocess.Popen(
            [sys.executable, "-m", "deploy.cli", "host", str(fleet), "--name", "b"],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            env=env,
            cwd=ROOT,
            text=True,
        )
        events: list[dict] = []
        reader = threading.Thread(target=lambda: events.extend(json.loads(line) for line in agent.stdout), daemon=True)
        reader.start()
        try:
            deadline = time.monotonic() + 30
            while not any(e["event"] == "released" for e in events) and time.monotonic() < deadline:
                time.sleep(0.02)
            released = next(e for e in events if e["event"] == "released")
            assert released["robot"] == 0 and released["was"] == "connected", events
            assert not bolt.connected and bluez.disconnect_calls == 1
            assert bolt.last_received.speed == 0 and len(bluez.writes) == 1  # stopped first
            # the worker was started only once its robot had been released
            while not any(e["event"] == "started" for e in events) and time.monotonic() < deadline:
                time.sleep(0.02)
            started = next(e for e in events if e["event"] == "started")
            assert started["at_ns"] >= released["at_ns"], events
        finally:
            agent.terminate()
            try:
                agent.wait(30)
            finally:
                agent.kill()
                agent.wait(5)
                reader.join(5)
                agent.stdout.close()
