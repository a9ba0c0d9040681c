"""``make test``: the suite's two passes side by side, so that neither waits for the other.

- **The rig pass** (tests marked ``rig``: emulated rigs, fleets and timed links against the wall
  clock) runs one test at a time at the ordinary priority, its output on the terminal as it
  goes. Two rigs side by side would starve each other's deadlines on a 2-core machine. Its
  tests marked ``alone`` (those whose deadlines sit at the edge of a loaded machine) run
  last, once the computing pass has ended (``tests/conftest.py``).
- **The computing pass** (everything else: the model, the simulator, vision, lockstep runs)
  runs under pytest-xdist on every core, under Linux's SCHED_IDLE policy, which every process
  it starts inherits. An idle-policy process gets a CPU only when no ordinary process wants it,
  and yields it the moment one wakes: the computing pass lives on the CPU time a rig leaves
  while it waits on its clock (about a core, on average), and the rig pass takes about 10 %
  longer beside it than alone. Its output is printed when both have ended.

Without SCHED_IDLE (not Linux), or with ``VISFLOCK_TEST_PASSES=serial``, the computing pass runs
first and the rig pass after it, as two ordinary runs. Arguments are handed to both passes
(``make test-full`` passes ``--runslow``). Exits with the first failing pass's status.

Ctrl-C or SIGTERM interrupts both passes (the computing pass by SIGINT to its process group,
so that its fixtures stop what they started) and waits for them.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time

# the rig pass's tests marked ``alone`` wait for this pid to end (tests/conftest.py)
BESIDE_ENV = "VISFLOCK_COMPUTING_PASS_PID"
COMPUTING = ["-q", "-m", "not rig", "-n", "auto", "--dist", "loadfile", "--no-loadscope-reorder"]
COMPUTING += ["-p", "tests.xdist_order"]
RIG = ["-q", "-m", "rig"]
INTERRUPT_GRACE_S = 30.0


def pytest_command(pass_args: list[str], extra: list[str]) -> list[str]:
    return [sys.executable, "-m", "pytest", *pass_args, *extra]


def side_by_side_possible() -> bool:
    return (
        hasattr(os, "SCHED_IDLE") and hasattr(os, "posix_spawn") and os.environ.get("VISFLOCK_TEST_PASSES") != "serial"
    )


def serial(extra: list[str]) -> int:
    first = subprocess.call(pytest_command(COMPUTING, extra))
    second = subprocess.call(pytest_command(RIG, extra))
    return first or second


# glibc's posix_spawn takes only the realtime policies, so the child takes SCHED_IDLE itself
# before it execs the pass, and SIGINT (pytest's graceful end) should this runner die
IDLE_EXEC = (
    "import os, signal, sys; sys.path.insert(0, sys.argv[1]); from shared.lifetime import die_with_parent; "
    "die_with_parent(int(sys.argv[2]), signal.SIGINT); "
    "os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0)); os.execv(sys.argv[3], sys.argv[3:])"
)
CHECKOUT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def spawn_idle(argv: list[str], log_fd: int) -> int:
    """``argv`` under SCHED_IDLE in a session of its own, stdout and stderr to ``log_fd``,
    interrupted (SIGINT) if this process dies before it."""
    actions = [(os.POSIX_SPAWN_DUP2, log_fd, 1), (os.POSIX_SPAWN_DUP2, log_fd, 2)]
    wrapper = [sys.executable, "-c", IDLE_EXEC, CHECKOUT, str(os.getpid()), *argv]
    return os.posix_spawn(sys.executable, wrapper, dict(os.environ), file_actions=actions, setsid=True)


def wait_exit_code(pid: int, timeout_s: float | None = None) -> int | None:
    """The exit code of child ``pid`` (negative: the signal), or ``None`` past ``timeout_s``."""
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    while True:
        done, status = os.waitpid(pid, 0 if deadline is None else os.WNOHANG)
        if done:
            return os.waitstatus_to_exitcode(status)
        if time.monotonic() > deadline:
            return None
        time.sleep(0.1)


def stop_group(pid: int) -> int:
    """Interrupt the process group ``pid`` leads (pytest and its xdist workers), kill it if it is
    still there after the grace, and return its exit code."""
    try:
        os.killpg(pid, signal.SIGINT)
    except ProcessLookupError:
        pass
    code = wait_exit_code(pid, INTERRUPT_GRACE_S)
    if code is None:
        try:
            os.killpg(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        code = wait_exit_code(pid)
    return code


def side_by_side(extra: list[str]) -> int:
    # Ctrl-C reaches the rig pass by itself (the terminal's process group); SIGTERM reaches only us
    terminated = []

    def interrupted(signum, frame):
        terminated.append(signum)
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupted)
    with tempfile.TemporaryFile(prefix="visflock-computing-pass-") as log:
        computing = spawn_idle(pytest_command(COMPUTING, extra), log.fileno())
        rig = subprocess.Popen(pytest_command(RIG, extra), env=dict(os.environ, **{BESIDE_ENV: str(computing)}))
        try:
            rig_code = rig.wait()
            computing_code = wait_exit_code(computing)
        except KeyboardInterrupt:
            if terminated:
                rig.send_signal(signal.SIGINT)
            computing_code = stop_group(computing)
            try:
                rig_code = rig.wait(INTERRUPT_GRACE_S)
            except subprocess.TimeoutExpired:
                rig.kill()
                rig_code = rig.wait()
            print(f"\ninterrupted: the rig pass ended with {rig_code}, the computing pass with {computing_code}")
            return 130
        log.seek(0)
        sys.stdout.write("\n===== the computing pass (beside the rig pass, under SCHED_IDLE) =====\n")
        sys.stdout.flush()
        sys.stdout.buffer.write(log.read())
        sys.stdout.flush()
    return computing_code or rig_code


def main(argv: list[str]) -> int:
    return side_by_side(argv) if side_by_side_possible() else serial(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
