"""``flock relay`` in front of the emulated world, all real processes (issue 17, defect 8).

The world holds a dead client's link up, as BlueZ does; the relay is the world's client here
(bleak's front end on :class:`sim.world.bleak_backend.WorldRadio`), so a worker killed with
SIGKILL behind the relay must still get its robot stopped and disconnected: by the relay,
which notices its TCP client gone. The other robot on the same relay keeps driving.

While the world is down (killed, restarting) its BOLTs are out of range, as robots that lost
power are to BlueZ: a scan goes on and finds them when they advertise again (kill-world of
``flock faults``: a find started during the outage used to wait out its whole timeout, and the
robot behind the relay drove again ~6 s after the world was back).
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from deploy.processes import free_port
from pyrobot.link import LinkConfig, SpheroLink
from sim.world.bleak_backend import WorldRadio

from loophelp import wait_for, world_process

pytestmark = pytest.mark.filterwarnings(
    "ignore::pytest.PytestUnhandledThreadExceptionWarning"
)  # spherov2's sender thread dies with its link

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = dict(os.environ, PYTHONPATH=ROOT)

CLIENT = os.path.join(ROOT, "tests", "link_client.py")  # a robot link in a process of its own


def test_a_killed_client_behind_the_relay_gets_its_world_robot_stopped(tmp_path) -> None:
    with world_process(2, "realtime") as (_, info, world):
        relay = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "deploy.cli",
                "relay",
                "--adapter",
                "hci0",
                "--port",
                "0",
                "--world",
                f"{info['tcp_host']}:{info['tcp_port']}",
                "--world-control",
                info["control"],
            ],
            stdout=subprocess.PIPE,
            env=dict(ENV, VISFLOCK_LOCK_DIR=str(tmp_path)),
            cwd=ROOT,
            text=True,
        )
        client = None
        try:
            ready = json.loads(relay.stdout.readline())
            assert ready["event"] == "ready", ready
            port = ready["port"]
            client = subprocess.Popen(
                [sys.executable, CLIENT, "127.0.0.1", str(port), info["names"][0], "270", "60", "relay-world-client"],
                stdout=subprocess.PIPE,
                env=ENV,
                cwd=ROOT,
                text=True,
            )
            assert client.stdout.readline().strip() == "driving"
            with SpheroLink(
                LinkConfig(
                    transport="tcp",
                    name=info["names"][1],
                    tcp_host="127.0.0.1",
                    tcp_port=port,
                    bt_adapter="relay-world-other",
                )
            ) as other:
                other.connect(timeout_s=20)
                assert other.wait_delivered(other.drive(90, 40), 10)
                wait_for(lambda: world.state()["robots"][0]["drive"]["speed"] == 60, 5, "robot 0 driving")
                os.kill(client.pid, signal.SIGKILL)
                # the relay saw its client go: stop, then disconnect (END to the world, so the
                # world does not hold the link)
                wait_for(lambda: not world.state()["robots"][0]["connected"], 10, "robot 0 disconnected")
                st = world.state()
                assert st["held"] == [] and st["robots"][0]["last_received"]["speed"] == 0
                assert st["robots"][0]["drive"]["speed"] == 0
                # the other robot on the same relay was not touched
                assert st["robots"][1]["connected"]
                assert other.wait_delivered(other.drive(91, 40), 10)
            relay.send_signal(signal.SIGTERM)
            assert relay.wait(20) == 0
            stopped = json.loads(relay.stdout.readline())
            assert stopped["event"] == "stopped" and stopped["counts"]["stops"] >= 1
            assert not any(r["connected"] for r in world.state()["robots"])
        finally:
            for p in (client, relay):
                if p is not None:
                    p.kill()
                    p.wait(5)
                    p.stdout.close()


def test_a_scan_started_while_the_world_is_down_finds_the_robot_once_the_world_is_back() -> None:
    import bleak

    port = free_port()
    radio = WorldRadio("127.0.0.1", port)
    found: list = []

    def find() -> None:
        # bleak's real scanner front end: the relay's FIND of a worker that reconnects
        found.append(
            asyncio.run(bleak.BleakScanner.find_device_by_name("SB-E001", 30.0, backend=radio.scanner_backend))
        )

    t = threading.Thread(target=find, daemon=True)
    t.start()
    wait_for(lambda: radio.scans >= 1, 10, "the scan started")
    with world_process(2, "realtime", "--tcp-port", str(port)):
        back = time.monotonic()
        t.join(40)
        took_s = time.monotonic() - back
    assert not t.is_alive() and found and found[0] is not None, found
    assert found[0].name == "SB-E001" and radio.unreachable >= 1
    assert took_s < 15.0, took_s  # found when it advertised, not when the scan's 30 s ran out
