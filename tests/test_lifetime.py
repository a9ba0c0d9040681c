"""A child started with :func:`shared.lifetime.child_environment` ends with its parent, even a
SIGKILLed one, takes the stand-in priority it was given, and passes neither to its own children.

Real processes: a parent (a Python process, SIGKILLed by the test) starts the child through
``subprocess`` exactly as ``flock run``'s supervisor does (no ``preexec_fn``); the child calls
:func:`~shared.lifetime.adopt_lifetime` and reports what it became on stdout.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from shared.errors import ConfigError
from shared.lifetime import PARENT_PID_ENV, STAND_IN_ENV, child_environment

CHILD = textwrap.dedent(
    """
    import json, os, sys, time
    from shared.lifetime import adopt_lifetime
    adopt_lifetime()
    print(json.dumps({
        "pid": os.getpid(),
        "nice": os.getpriority(os.PRIO_PROCESS, 0),
        "policy": os.sched_getscheduler(0),
        "left": [k for k in os.environ if k.startswith("VISFLOCK_PARENT") or k == "VISFLOCK_STAND_IN"],
    }), flush=True)
    time.sleep(60)
    """
)

PARENT = textwrap.dedent(
    """
    import os, subprocess, sys, time
    from shared.lifetime import child_environment
    env = dict(os.environ, **child_environment(os.getpid(), int(sys.argv[1]), sys.argv[2] == "idle"))
    child = subprocess.Popen([sys.executable, "-c", sys.argv[3]], env=env, start_new_session=True)
    print(child.pid, flush=True)
    time.sleep(60)
    """
)


def alive(pid: int) -> bool:
    """``pid`` runs (a zombie waiting for its reaper counts as ended)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def wait_until(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def start_child(nice: int = 0, idle: str = "no"):
    """A parent process and its child's first report; the caller kills the parent."""
    parent = subprocess.Popen(
        [sys.executable, "-c", PARENT, str(nice), idle, CHILD + "\n"],
        stdout=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)),
    )
    child_pid = int(parent.stdout.readline())
    return parent, child_pid


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_child_ends_when_its_parent_is_sigkilled() -> None:
    parent, child_pid = start_child()
    try:
        report = json.loads(parent.stdout.readline())  # the child's: it has adopted its lifetime
        assert report["pid"] == child_pid and alive(child_pid)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(10)
        assert wait_until(lambda: not alive(child_pid), 10), "the child outlived its SIGKILLed parent"
    finally:
        for pid in (parent.pid, child_pid):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        parent.stdout.close()


def run_child(env_extra: dict[str, str]) -> tuple[subprocess.CompletedProcess, dict | None]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path), **env_extra)
    script = CHILD.replace("time.sleep(60)", "")
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=30)
    return done, (json.loads(done.stdout) if done.stdout.strip() else None)


def test_a_child_whose_parent_died_before_it_asked_ends_at_once() -> None:
    """The window before the request: the pid named is not the parent (this test is), so the
    child signals itself instead of living on adopted."""
    gone = subprocess.Popen(["true"])
    gone.wait()
    done, report = run_child(child_environment(gone.pid))
    assert done.returncode == -signal.SIGTERM and report is None, (done.returncode, done.stderr)


def test_the_stand_in_priority_is_taken_and_nothing_is_inherited() -> None:
    done, report = run_child(child_environment(os.getpid(), nice=7))
    assert done.returncode == 0, done.stderr
    assert report["nice"] == os.getpriority(os.PRIO_PROCESS, 0) + 7 or report["nice"] == 19
    assert report["left"] == []
    if hasattr(os, "SCHED_IDLE"):
        done, report = run_child(child_environment(os.getpid(), idle=True))
        assert done.returncode == 0, done.stderr
        assert report["policy"] == os.SCHED_IDLE


def test_a_niceness_out_of_range_is_refused_naming_it() -> None:
    with pytest.raises(ConfigError, match="nice"):
        child_environment(1, nice=20)
    assert set(child_environment(1)) == {PARENT_PID_ENV}
    assert set(child_environment(1, idle=True)) == {PARENT_PID_ENV, STAND_IN_ENV}
