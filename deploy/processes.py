"""Child processes on this host for the loop's parts (world, workers), started and stopped
with deadlines.

A child that must report readiness prints one JSON line on stdout (the world does: its
endpoints, since it binds free ports); :func:`spawn` waits for it with a deadline instead of
sleeping and hoping.
"""

from __future__ import annotations

import json
import os
import random
import selectors
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from shared.errors import DeadlineError, HardwareError

ROOT = Path(__file__).resolve().parents[1]
# Where free_port looks: below the kernel's ephemeral range (Linux's default 32768-60999), which
# no connect() or bind to port 0 anywhere on the host is handed.
PORTS_BELOW_EPHEMERAL = (10000, 32768)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that was free a moment ago, for a process that must be told its
    port before it binds (a lab's fleet file). Chosen at random below the kernel's ephemeral
    range: a port taken from that range (``bind(0)``) can be handed to any other socket's
    ``connect()`` or ``bind(0)`` between this choice and the bind, which the whole test suite
    (loopback, random ports) made happen; below it only another explicit choice can."""
    lo, hi = PORTS_BELOW_EPHEMERAL
    try:
        hi = min(hi, int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0]))
    except (OSError, ValueError, IndexError):
        pass
    chooser = random.SystemRandom()  # not the science's randomness: no seed wanted
    # an ephemeral range that leaves no room below it: the kernel's choice (port 0) after all
    candidates = [chooser.randrange(lo, hi) for _ in range(64)] if hi - lo >= 1000 else []
    for port in [*candidates, 0]:
        with socket.socket() as s:
            try:
                s.bind((host, port))
            except OSError:
                continue  # in use
            return s.getsockname()[1]
    raise OSError(f"no free TCP port on {host}")


@dataclass
class Child:
    popen: subprocess.Popen
    info: dict | None

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None


def flock_argv(*args: str) -> list[str]:
    """The command line running ``flock ARGS`` with this interpreter and this checkout."""
    return [sys.executable, "-m", "deploy.cli", *args]


def spawn(argv: list[str], ready: bool = False, timeout_s: float = 30.0, env: dict | None = None, stderr=None) -> Child:
    """Start ``argv``; with ``ready``, wait (deadline ``timeout_s``) for its JSON ready line."""
    full_env = dict(os.environ if env is None else env)
    full_env["PYTHONPATH"] = os.pathsep.join([str(ROOT), full_env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    popen = subprocess.Popen(
        argv, cwd=ROOT, env=full_env, stdout=subprocess.PIPE if ready else subprocess.DEVNULL, stderr=stderr, text=True
    )
    if not ready:
        return Child(popen, None)
    sel = selectors.DefaultSelector()
    sel.register(popen.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    try:
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DeadlineError(f"{argv[3] if len(argv) > 3 else argv[0]}: not ready within {timeout_s:g} s")
            if sel.select(remaining):
                line = popen.stdout.readline()
                if not line:
                    raise HardwareError(f"{' '.join(argv[3:5])}: exited before it was ready (status {popen.wait(5)})")
                try:
                    info = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if isinstance(info, dict) and info.get("event") == "ready":
                    return Child(popen, info)
    except BaseException:
        stop(Child(popen, None), 2.0)
        raise
    finally:
        sel.close()


def stop(child: Child, timeout_s: float = 5.0, sig: int = signal.SIGTERM) -> int:
    """Signal the child (SIGTERM by default), wait ``timeout_s``, then SIGKILL; its status."""
    if child.alive():
        try:
            child.popen.send_signal(sig)
        except ProcessLookupError:
            pass
    try:
        return child.popen.wait(timeout_s)
    except subprocess.TimeoutExpired:
        child.popen.kill()
        return child.popen.wait(5.0)
    finally:
        if child.popen.stdout is not None:
            child.popen.stdout.close()
