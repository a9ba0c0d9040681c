"""Helpers for the end-to-end tests: ``flock run`` as a real process tree on loopback.

``FlockRun`` starts ``flock run`` in its own process group (as a shell would, so a "Ctrl-C"
is SIGINT to that group), reads its output lines on a thread and waits for conditions on them
with deadlines. Nothing sleeps to wait for a connection.
"""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from shared.config import dump_toml

ROOT = Path(__file__).resolve().parents[1]
PROGRESS = re.compile(r"^frame\s+(\d+)\s")


def write_config(path: Path, **run) -> Path:
    """A run configuration with a ``[run]`` table (and optional other tables given as
    ``table_name={...}``)."""
    tables = {k: v for k, v in run.items() if isinstance(v, dict)}
    settings = {k: v for k, v in run.items() if not isinstance(v, dict)}
    path.write_text(dump_toml({"run": settings, **tables}), encoding="utf-8")
    return path


class FlockRun:
    def __init__(self, out: Path, config: Path, lock_dir: Path, *extra: str) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        env["VISFLOCK_LOCK_DIR"] = str(lock_dir)
        self.out = out
        self.popen = subprocess.Popen(
            [sys.executable, "-m", "deploy.cli", "run", "--config", str(config), "--out", str(out), *extra],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        self.lines: list[str] = []
        self._q: queue.Queue = queue.Queue()
        self.frame = 0
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.popen.stdout:
            self._q.put(line.rstrip("\n"))
        self._q.put(None)

    def wait_line(self, pred, timeout_s: float, what: str) -> str:
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError(
                    f"timed out after {timeout_s:g} s waiting for {what}; output:\n" + "\n".join(self.lines[-30:])
                )
            try:
                line = self._q.get(timeout=min(0.2, remaining))
            except queue.Empty:
                continue
            if line is None:
                raise AssertionError(
                    f"flock run ended while waiting for {what}; output:\n" + "\n".join(self.lines[-30:])
                )
            self.lines.append(line)
            m = PROGRESS.match(line)
            if m:
                self.frame = int(m.group(1))
            if pred(line):
                return line

    def wait_frame(self, frame: int, timeout_s: float) -> None:
        self.wait_line(lambda _l: self.frame >= frame, timeout_s, f"frame {frame}")

    def processes(self) -> list[dict]:
        return json.loads((self.out / "processes.json").read_text())

    def ctrl_c(self) -> None:
        os.killpg(self.popen.pid, signal.SIGINT)

    def wait(self, timeout_s: float) -> int:
        """The exit status; the deadline is generous (the machine is shared): it exists so a
        hung run fails the test instead of hanging it."""
        try:
            code = self.popen.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            self._drain(0.5)
            raise AssertionError("flock run did not exit in time; output:\n" + "\n".join(self.lines[-30:])) from None
        self._drain(2.0)
        return code

    def _drain(self, timeout_s: float) -> None:
        while True:  # the rest of its output
            try:
                line = self._q.get(timeout=timeout_s)
            except queue.Empty:
                break
            if line is None:
                break
            self.lines.append(line)

    def kill(self, grace_s: float = 30.0) -> None:
        """End it if it still runs: Ctrl-C (the run stops its robots and processes), then
        SIGKILL after ``grace_s`` (its children get SIGTERM from the kernel then)."""
        if self.popen.poll() is None:
            os.killpg(self.popen.pid, signal.SIGINT)
            try:
                self.popen.wait(grace_s)
            except subprocess.TimeoutExpired:
                os.killpg(self.popen.pid, signal.SIGKILL)
                self.popen.wait(5)


def alive(pid: int) -> bool:
    """Whether ``pid`` is a live (not zombie) process."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            state = fh.read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state not in ("Z", "X")
