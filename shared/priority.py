"""Real-time CPU scheduling for the loop's processes (Linux SCHED_FIFO), and the way out of it
for their background threads.

Why: on a host where more loop processes than CPUs wake within the same millisecond (the
administrator's panoramas wake N workers at once), the default scheduler interleaves them:
a woken worker preempts one half-way through its step, both run on cold caches, and every
answer of the frame comes late. Under SCHED_FIFO a process runs until it waits again, so
the workers answer one after the other and nobody's step is cut; nothing at an ordinary
priority (a compiler, a browser, the stand-in camera) takes their CPU. Measured in
BENCHMARKS.md ("Closed loop latency").

A thread that does bulk work in such a process (the video encoder, the PNG recorder, the live
view's HTTP server) calls :func:`background_thread` first: a FIFO thread that computes for 20 ms
would hold a CPU against every worker for those 20 ms.

Safety: the loop's processes only compute between waits that have deadlines; if one ever
spins, Linux's real-time throttling (``/proc/sys/kernel/sched_rt_runtime_us``, 95 % by
default) still leaves the rest of the machine a share of every second, so SIGINT and SIGKILL
get through.
"""

from __future__ import annotations

import os
import threading

from shared.errors import ConfigError, HardwareError

MAX_FIFO_PRIORITY = 99


def _policies() -> tuple[int, int]:
    if not hasattr(os, "sched_setscheduler"):
        raise HardwareError("SCHED_FIFO: this platform has no sched_setscheduler (Linux only)")
    return os.SCHED_FIFO, os.SCHED_OTHER


def _usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def _one_cpu_problem(priority: int) -> str | None:
    # Measured: each worker's threads pinned to one CPU under FIFO livelocked at start (its
    # loop thread at 92 % of the CPU, its ZeroMQ I/O and link threads runnable but never run;
    # why the loop thread did not block was not found). A FIFO thread keeps its CPU from
    # threads of its own priority until it blocks, and real-time throttling lends the leftover
    # 5 % only to ordinary threads: on one CPU, nothing would break such a spin.
    n = _usable_cpus()
    if n < 2:
        return (
            f"SCHED_FIFO priority {priority} needs at least 2 CPUs for this process, it may use {n} "
            f"(its threads share one priority and would starve each other)"
        )
    return None


def check_fifo(priority: int, key: str) -> None:
    """Raise a :class:`HardwareError` naming ``key`` unless this process may run threads
    under SCHED_FIFO at ``priority`` (root, CAP_SYS_NICE, or an RLIMIT_RTPRIO at least that
    high). Tries it on a short-lived thread, so the caller's own scheduling never changes."""
    if not 1 <= priority <= MAX_FIFO_PRIORITY:
        raise ConfigError(f"{key} = {priority!r}: a SCHED_FIFO priority is 1..{MAX_FIFO_PRIORITY}")
    fifo, other = _policies()
    problem = _one_cpu_problem(priority)
    if problem is not None:
        raise HardwareError(f"{key} = {priority}: {problem}; set {key} = 0")
    failure: list[OSError] = []

    def attempt() -> None:
        try:
            os.sched_setscheduler(0, fifo, os.sched_param(priority))  # 0: this thread only
            os.sched_setscheduler(0, other, os.sched_param(0))
        except OSError as exc:
            failure.append(exc)

    probe = threading.Thread(target=attempt, name="fifo-probe", daemon=True)
    probe.start()
    probe.join(5.0)
    if failure:
        raise HardwareError(
            f"{key} = {priority}: SCHED_FIFO is not permitted here ({failure[0].strerror}); "
            f"it needs root, CAP_SYS_NICE or `ulimit -r {priority}`, or set {key} = 0"
        )


# native ids of this process's bulk threads: enter_fifo leaves them under the ordinary policy
_background: set[int] = set()


def enter_fifo(priority: int) -> int:
    """Every thread of this process (but the ones that called :func:`background_thread`)
    under SCHED_FIFO at ``priority``; threads started afterwards inherit it from their
    creator. Call once set-up is over (imports, compilation, connecting the robot: seconds of
    CPU that must not hold a CPU against the stand-ins it waits for) and before the loop.
    Returns how many threads moved. Raises :class:`HardwareError` when not permitted, or when
    the process may use only one CPU."""
    fifo, _ = _policies()
    problem = _one_cpu_problem(priority)
    if problem is not None:
        raise HardwareError(problem)
    moved = 0
    for name in os.listdir("/proc/self/task"):
        tid = int(name)
        if tid in _background:
            continue
        try:
            os.sched_setscheduler(tid, fifo, os.sched_param(priority))
            moved += 1
        except ProcessLookupError:
            continue  # the thread ended meanwhile
        except OSError as exc:
            raise HardwareError(
                f"SCHED_FIFO priority {priority}: {exc.strerror} (needs root, CAP_SYS_NICE or `ulimit -r {priority}`)"
            ) from None
    return moved


class FrameUrgency:
    """Two SCHED_FIFO levels for the calling thread of a process that :func:`enter_fifo` put
    at ``priority``: :meth:`urgent` (``priority``) for the part of a frame that others wait
    on, :meth:`yielding` (one below) for the rest. The administrator is urgent from a frame's
    capture until its panoramas are out, then yields (log record, floor estimate, reading the
    answers); a worker waits and computes urgently until its command is in the link, then
    yields (its answer, stop rules, heartbeat, watchdog).

    Why: the panoramas wake N workers at ``priority``; a thread at the same level that keeps
    computing holds its CPU against them (FIFO does not preempt equals) for what is not
    urgent, and every one of its wake-ups does it again. One level below, they preempt it.
    Before the panoramas are out the administrator must not be preempted (a worker woken by
    the first one would delay the other N - 1). ``priority`` 1 has no level below: both are
    1. Each switch is one ``sched_setparam``; asking for the level already held costs none.
    """

    def __init__(self, priority: int) -> None:
        if not 1 <= priority <= MAX_FIFO_PRIORITY:
            raise ConfigError(f"a SCHED_FIFO priority is 1..{MAX_FIFO_PRIORITY}, not {priority!r}")
        self.high = priority
        self.low = max(1, priority - 1)
        self._level = priority

    def urgent(self) -> None:
        self._set(self.high)

    def yielding(self) -> None:
        self._set(self.low)

    def _set(self, level: int) -> None:
        if level != self._level:
            os.sched_setparam(0, os.sched_param(level))  # 0: the calling thread (Linux)
            self._level = level


def background_thread() -> None:
    """Call first in a bulk thread (video, recorder, live view): it stays under the ordinary
    policy, now and when its process enters SCHED_FIFO later; threads it starts inherit that."""
    tid = threading.get_native_id()
    _background.add(tid)
    if hasattr(os, "sched_getscheduler") and os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
