"""A child process's life tied to its parent's, and the lower priority of a stand-in for
hardware: set by the child itself, at its start, from what its parent put in its environment.

Why the child and not the parent's ``preexec_fn``: code run between fork and exec is unsafe in a
parent with threads (CPython's subprocess documentation), and a supervisor has them (log
readers, the live view, the camera's recorder). The child asks Linux for SIGTERM on its parent's death and then checks that the parent it was
started by is still its parent, which closes the window in which the parent could have died
before the request. A supervisor or sweep killed, even by SIGKILL, leaves no robot driving and
no process computing for nobody.
"""

from __future__ import annotations

import ctypes
import os
import signal
from collections.abc import MutableMapping

from shared.errors import ConfigError, HardwareError

PARENT_PID_ENV = "VISFLOCK_PARENT_PID"  # the pid whose death ends this process
STAND_IN_ENV = "VISFLOCK_STAND_IN"  # "idle" (SCHED_IDLE) or a niceness 1-19
PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int, sig: int = signal.SIGTERM) -> None:
    """Receive ``sig`` when the parent dies (Linux; elsewhere only the parent's own shutdown
    ends this process), and at once if ``parent_pid`` is no longer the parent: it died before
    the request, and this process was adopted. Linux sends the signal when the parent's
    *thread* that started this process ends: start long-lived children from a thread that
    lives as long as they must."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, int(sig))
    except OSError:
        pass
    if os.getppid() != parent_pid:
        os.kill(os.getpid(), sig)


def stand_in_priority(nice: int, idle: bool) -> None:
    """Lower this process's CPU priority: it stands in for hardware (the camera, the BOLTs)
    that takes no CPU from the loop on a rig.

    ``idle``: the SCHED_IDLE policy, under which any ordinary process that wakes takes the
    CPU at once; a niced process keeps it until its slice runs out (milliseconds under
    Linux's EEVDF scheduler), which lands in the loop's latency. Else ``nice`` (0-19).
    Threads started afterwards inherit it."""
    if idle:
        if not hasattr(os, "sched_setscheduler"):
            raise HardwareError("SCHED_IDLE: this platform has no sched_setscheduler (Linux only)")
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    elif nice:
        os.nice(nice)


def child_environment(parent_pid: int, nice: int = 0, idle: bool = False) -> dict[str, str]:
    """The variables that make a child started with them call :func:`die_with_parent` and
    :func:`stand_in_priority` at its start (:func:`adopt_lifetime`)."""
    if not 0 <= nice <= 19:
        raise ConfigError(f"nice: {nice} is not a niceness from 0 to 19")
    env = {PARENT_PID_ENV: str(parent_pid)}
    if idle or nice:
        env[STAND_IN_ENV] = "idle" if idle else str(nice)
    return env


def adopt_lifetime(environ: MutableMapping[str, str] = os.environ) -> None:
    """In a child, first thing: what :func:`child_environment` asked for. The variables are
    taken out of ``environ``, so that this process's own children do not inherit them."""
    parent = environ.pop(PARENT_PID_ENV, None)
    stand_in = environ.pop(STAND_IN_ENV, None)
    if parent is not None:
        die_with_parent(int(parent))
    if stand_in is not None:
        stand_in_priority(0 if stand_in == "idle" else int(stand_in), stand_in == "idle")
