"""``flock relay`` in front of the emulated world, all real processes (issue 17, defect 8).

The world holds a dead client's link up, as BlueZ does; the relay is the world's client here
(bleak's front end on :class:`sim.world.bleak_backend.WorldRadio`), so a worker killed with
SIGKILL behind the relay must still get its robot stopped and disconnected: by the relay,
which notices its TCP client gone. The other robot on the same relay keeps driving.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap

import pytest

from loophelp import lock_dir, wait_for, world_process  # noqa: F401 (lock_dir: autouse fixture)
from pyrobot.link import LinkConfig, SpheroLink

pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # spherov2's sender thread dies with its link

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = dict(os.environ, PYTHONPATH=ROOT)

CLIENT = textwrap.dedent("""
    import sys, time
    from pyrobot.link import LinkConfig, SpheroLink
    port, name = int(sys.argv[1]), sys.argv[2]
    link = SpheroLink(LinkConfig(transport="tcp", name=name, tcp_host="127.0.0.1", tcp_port=port,
                                 bt_adapter="relay-world-client"))
    link.connect(timeout_s=20)
    assert link.wait_delivered(link.drive(270, 60), 10)
    print("driving", flush=True)
    time.sleep(600)  # until killed
""")


def test_a_killed_client_behind_the_relay_gets_its_world_robot_stopped(tmp_path) -> None:
    with world_process(2, "realtime") as (_, info, world):
        relay = subprocess.Popen([sys.executable, "-m", "deploy.cli", "relay", "--adapter", "hci0", "--port", "0",
                                  "--world", f"{info['tcp_host']}:{info['tcp_port']}", "--world-control",
                                  info["control"]], stdout=subprocess.PIPE, env=dict(ENV, VISFLOCK_LOCK_DIR=str(tmp_path)),
                                 cwd=ROOT, text=True)
        client = None
        try:
            ready = json.loads(relay.stdout.readline())
            assert ready["event"] == "ready", ready
            port = ready["port"]
            client = subprocess.Popen([sys.executable, "-c", CLIENT, str(port), info["names"][0]],
                                      stdout=subprocess.PIPE, env=ENV, cwd=ROOT, text=True)
            assert client.stdout.readline().strip() == "driving"
            with SpheroLink(LinkConfig(transport="tcp", name=info["names"][1], tcp_host="127.0.0.1",
                                       tcp_port=port, bt_adapter="relay-world-other")) as other:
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
