"""A worker killed with SIGKILL leaves its robot's link up (BlueZ, and the emulated world, keep
a dead client's link); its host agent disconnects the robot at the Bluetooth stack before it
restarts the worker (issue 17, defect 7).

Real processes throughout: the world, the administrator, a host agent (``flock host`` with
``--world-control``: the world's ``disconnect`` is its Device1.Disconnect) and its workers with
spherov2's client, on loopback (:class:`deploy.fleet.lab.Lab`).
"""

from __future__ import annotations

import signal
import time

import pytest

from deploy.fleet.lab import Lab

pytestmark = pytest.mark.rig

STOP_S = 3.0  # kill -> robot stopped by the agent's disconnect (generous: a loaded 2-core machine)


class ReleasingLab(Lab):
    """The lab with its host agents told that the robots are the world's."""

    def _launch(self, name: str, argv: list[str], restart: bool, timeout_s: float) -> None:
        if name.startswith("agent-") and "--world-control" not in argv:
            argv = [*argv, "--world-control", self.world_control]
        super()._launch(name, argv, restart, timeout_s)


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    with ReleasingLab(tmp_path_factory.mktemp("release"), hosts=1, robots_per_host=2, netns=False, curve=False) as lab:
        lab.wait_driving(timeout_s=90)
        yield lab


def test_the_agent_disconnects_a_killed_workers_robot_and_the_new_worker_drives(lab) -> None:
    victim = 1
    pid = lab.worker_pid(victim)
    assert pid
    t0 = time.monotonic_ns()
    import os

    os.kill(pid, signal.SIGKILL)
    # the robot's link was held for the dead worker; the agent's disconnect dropped it: the
    # BOLT stopped (its disconnect counted) before any new worker connected
    released = lab.wait(
        lambda: next(iter(lab.events_of("agent-cam", "released", since_ns=t0)), None),
        15,
        "the agent to release the killed worker's robot",
    )
    assert released["robot"] == victim and released["was"] == "held", released
    assert (released["at_ns"] - t0) / 1e9 <= STOP_S, released
    st = lab.world_state()
    down = [e for e in st["robots"][victim]["events"] if e[0] == "down" and e[1] >= t0]
    assert down and (down[0][1] - t0) / 1e9 <= STOP_S, st["robots"][victim]["events"]
    started = [e for e in lab.events_of("agent-cam", "started", since_ns=t0) if e["robot"] == victim]
    assert all(e["at_ns"] >= released["at_ns"] for e in started), (started, released)
    # the restarted worker found its robot by name and drives it again; the other never stopped
    lab.wait_driving([0, victim], timeout_s=30)
    assert lab.worker_pid(victim) != pid
    assert st["robots"][0]["connected"] and 0 not in st["held"]
