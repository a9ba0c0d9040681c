"""The emulated world keeps a dead client's link up, as BlueZ does (issue 17, defect 7).

A separate process connects to an emulated BOLT through spherov2's own TCP adapter (the
project's robot link), drives it, and is killed with SIGKILL. BlueZ does not disconnect a
crashed process's devices: the BOLT stays connected with its last command and, being
connected, does not advertise, so a connect by name fails until BlueZ's
``Device1.Disconnect`` (the world's ``disconnect`` request) drops the link, which stops it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

from pyrobot.link import LinkConfig, SpheroLink
from shared.errors import DeadlineError
from sim.world.client import WorldError

from loophelp import wait_for, world_process

pytestmark = [
    pytest.mark.rig,
    pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning"),
]  # spherov2's sender thread dies with its link

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# The client: the project's robot link (spherov2's TCPAdapter and BOLT toy), in its own process.
CLIENT = os.path.join(ROOT, "tests", "link_client.py")


def driving_client(info: dict, robot: int) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=ROOT)
    p = subprocess.Popen(
        [
            sys.executable,
            CLIENT,
            info["tcp_host"],
            str(info["tcp_port"]),
            info["names"][robot],
            "90",
            "80",
            f"held-{info['tcp_port']}",
        ],
        stdout=subprocess.PIPE,
        env=env,
        cwd=ROOT,
        text=True,
    )
    try:
        line = p.stdout.readline()  # the pipe closes if the client dies: no wait without end
        assert line.strip() == "driving", line
    except BaseException:
        p.kill()
        p.wait(5)
        raise
    return p


def kill_driving_client(info: dict, world, robot: int) -> None:
    """A client drives ``robot``, is killed with SIGKILL, and the world holds its link."""
    client = driving_client(info, robot)
    os.kill(client.pid, signal.SIGKILL)
    client.wait(5)
    client.stdout.close()
    wait_for(lambda: robot in world.state()["held"], 5, "the dead client's link to be held")


def link_to(info: dict, robot: int, **kw) -> SpheroLink:
    return SpheroLink(
        LinkConfig(
            transport="tcp",
            name=info["names"][robot],
            tcp_host=info["tcp_host"],
            tcp_port=info["tcp_port"],
            bt_adapter=f"held-{info['tcp_port']}",
            **kw,
        )
    )


def test_a_killed_clients_link_stays_up_until_a_bluez_disconnect() -> None:
    with world_process(2, "realtime") as (_, info, world):
        kill_driving_client(info, world, 0)
        # BlueZ kept the link: the BOLT is connected and rolls on its last command (once the
        # actuation latency has passed)
        wait_for(lambda: world.state()["robots"][0]["drive"]["speed"] == 80, 5, "the last command in effect")
        robot = world.state()["robots"][0]
        assert robot["connected"] and robot["counts"]["disconnects"] == 0
        # connected, so it does not advertise: a connect by name finds nothing
        with link_to(info, 0, scan_timeout_s=0.2, backoff_initial_s=0.05) as again:
            with pytest.raises(DeadlineError, match="not found"):
                again.connect(timeout_s=1.5)
        assert world.state()["robots"][0]["drive"]["speed"] == 80
        # the other robot was never touched and is free
        assert 1 not in world.state()["held"] and not world.state()["robots"][1]["connected"]

        # BlueZ's Device1.Disconnect, by address as BlueZ knows the device: the BOLT stops
        out = world.disconnect(address=info["addresses"][0])
        assert out == {"robot": 0, "address": info["addresses"][0], "was": "held", "connected": False}
        state = world.state()
        assert state["held"] == [] and not state["robots"][0]["connected"]
        assert state["robots"][0]["drive"]["speed"] == 0
        assert state["robots"][0]["counts"]["disconnects"] == 1
        # and it can be connected by name and driven again
        with link_to(info, 0) as link:
            link.connect(timeout_s=20)
            assert link.wait_delivered(link.drive(45, 30), 10)
            assert world.state()["robots"][0]["last_received"]["speed"] == 30
            # Device1.Disconnect on a live link drops it too (the client sees its link go)
            assert world.disconnect(robot=0)["was"] == "connected"
            assert not world.state()["robots"][0]["connected"]
        assert world.disconnect(robot=1)["was"] == "idle"  # harmless on a free robot


def test_a_client_that_ends_its_link_drops_it_and_the_drop_fault_still_works() -> None:
    with world_process(1, "realtime") as (_, info, world):
        with link_to(info, 0, backoff_initial_s=0.05) as link:
            link.connect(timeout_s=20)
            assert link.wait_delivered(link.drive(10, 40), 10)
            world.fault(0, "drop")  # radio loss: down at once, the BOLT stops, the link reconnects
            r = world.state()["robots"][0]
            assert r["drive"]["speed"] == 0 and r["counts"]["disconnects"] == 1
            wait_for(lambda: link.wait_delivered(link.drive(20, 40), 0.1), 10, "a command after the drop")
        # close: spherov2 sends END (bleak's disconnect), so the link is not held
        state = world.state()
        assert state["held"] == [] and not state["robots"][0]["connected"]
        assert state["robots"][0]["drive"]["speed"] == 0


def test_the_drop_fault_releases_a_held_link() -> None:
    with world_process(1, "realtime") as (_, info, world):
        kill_driving_client(info, world, 0)
        assert world.state()["held"] == [0]
        world.fault(0, "drop")  # radio loss ends a held link too: the BOLT stops
        r = world.state()
        assert r["held"] == [] and not r["robots"][0]["connected"] and r["robots"][0]["drive"]["speed"] == 0


def test_disconnect_names_one_known_robot() -> None:
    with world_process(1, "lockstep") as (_, info, world):
        for args in ({"robot": 5}, {"robot": True}, {"address": "AA:BB"}, {"address": 3}, {}):
            with pytest.raises(WorldError):
                world.request("disconnect", args)
        with pytest.raises(ValueError):
            world.disconnect()
