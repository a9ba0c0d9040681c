"""``make test``'s runner (``tests/passes.py``): the computing pass under SCHED_IDLE in a session
of its own, its output kept, and stopped as a group when the suite is interrupted."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time

import pytest

from tests import passes
from tests.conftest import wait_until_ended

needs_idle = pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="Linux's SCHED_IDLE policy")


@needs_idle
def test_the_computing_pass_runs_idle_in_a_session_of_its_own_and_its_output_is_kept() -> None:
    probe = (
        "import os, subprocess, sys\n"
        "child = subprocess.run([sys.executable, '-c', 'import os; print(os.sched_getscheduler(0))'],"
        " capture_output=True, text=True).stdout.strip()\n"
        "print(os.sched_getscheduler(0), child, os.getsid(0) == os.getpid())\n"
        "print('to stderr', file=sys.stderr)\n"
    )
    with tempfile.TemporaryFile() as log:
        pid = passes.spawn_idle([sys.executable, "-c", probe], log.fileno())
        assert passes.wait_exit_code(pid, 30) == 0
        log.seek(0)
        lines = log.read().decode().split("\n")
    # the policy is inherited by what the pass starts (xdist's workers, the tests' processes)
    assert lines[0].split() == [str(os.SCHED_IDLE), str(os.SCHED_IDLE), "True"]
    assert "to stderr" in lines


def printed_pid(log) -> int:
    """The pid a spawned process printed as its first line into ``log``."""
    deadline = time.monotonic() + 30
    while not os.pread(log.fileno(), 100, 0).endswith(b"\n"):
        assert time.monotonic() < deadline, "the process never printed its pid"
        time.sleep(0.05)
    return int(os.pread(log.fileno(), 100, 0))


@needs_idle
def test_an_interrupted_suite_stops_the_computing_pass_and_all_it_started() -> None:
    leader = (
        "import subprocess, sys, time\n"
        "child = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])\n"
        "print(child.pid, flush=True)\n"
        "time.sleep(60)\n"
    )
    with tempfile.TemporaryFile() as log:
        pid = passes.spawn_idle([sys.executable, "-c", leader], log.fileno())
        grandchild = printed_pid(log)
        code = passes.stop_group(pid)
    assert code == -signal.SIGINT
    # the grandchild was in the group too: nothing of the pass is left
    assert wait_until_ended(grandchild, 10), "the pass's grandchild outlived the interrupt"


def test_serial_is_chosen_when_asked(monkeypatch) -> None:
    monkeypatch.setenv("VISFLOCK_TEST_PASSES", "serial")
    assert not passes.side_by_side_possible()
    monkeypatch.delenv("VISFLOCK_TEST_PASSES")
    assert passes.side_by_side_possible() == hasattr(os, "SCHED_IDLE")


def test_a_test_marked_alone_waits_for_the_computing_pass_to_end() -> None:
    beside = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        assert not wait_until_ended(beside.pid, 0.3)
        beside.kill()
        # not reaped yet (the runner reaps it only after the rig pass): a zombie has ended
        assert wait_until_ended(beside.pid, 10)
    finally:
        beside.kill()
        beside.wait()
    assert wait_until_ended(beside.pid, 10)  # reaped: gone


def test_the_rig_pass_runs_its_alone_modules_last() -> None:
    listed = subprocess.run(
        [sys.executable, "-m", "pytest", "--collect-only", "-q", "-m", "rig", "-p", "no:cacheprovider"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    modules = [line.split("::")[0] for line in listed.stdout.splitlines() if "::" in line]
    alone = ["tests/test_adversary.py", "tests/test_admin_stall.py", "tests/test_calibrate_fleet_runs.py"]
    alone += ["tests/test_delay.py", "tests/test_deploy_remote.py"]
    first_alone = min(modules.index(m) for m in alone)
    assert set(modules[first_alone:]) == set(alone), listed.stdout[-2000:]


@needs_idle
def test_the_computing_pass_is_interrupted_if_its_runner_dies() -> None:
    runner = (
        "import sys, time\n"
        f"sys.path.insert(0, {passes.CHECKOUT!r})\n"
        "from tests import passes\n"
        "log = open(sys.argv[1], 'wb')\n"
        "passes.spawn_idle([sys.executable, '-c', 'import os, time; print(os.getpid(), flush=True); time.sleep(60)'],"
        " log.fileno())\n"
        "time.sleep(60)\n"
    )
    with tempfile.NamedTemporaryFile() as log:
        parent = subprocess.Popen([sys.executable, "-c", runner, log.name])
        try:
            child = printed_pid(log)
            parent.kill()
            parent.wait()
            assert wait_until_ended(child, 10), "the pass outlived its runner"
        finally:
            parent.kill()
            parent.wait()
