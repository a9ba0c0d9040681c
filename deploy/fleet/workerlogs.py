"""A fleet run's workers' log lines into the run folder's ``run.log``, from every host.

A host agent writes each worker's stderr (its log records, one line each) to
``STATE_DIR/logs/robot-<id>.log`` on its host, appending across runs. :class:`WorkerLogs`
copies the lines this run added into ``run.log``, as they are written:

1. :meth:`WorkerLogs.mark`, before the host agents start the run's workers: every log file's
   size on every host (one command per host through its runner), so lines of earlier runs
   stay out and no line of this run is missed, however late the copying starts;
2. :meth:`WorkerLogs.start`: one command per host (``bash -c`` here, ``ssh`` there) follows
   every file from its mark (``tail -F``: a file made later is followed from its start) and
   prefixes each line with the robot's place in the fleet; a thread per host reads them into
   ``run.log`` as process ``worker-NN@HOST`` (``NN``: the robot's row in the run's log, as
   ``processes.json`` says), a record's own process name replaced, any other line a
   ``stderr`` record of it (:func:`deploy.run.log.child_line`: its warnings to the terminal);
3. :meth:`WorkerLogs.stop`, after the workers stopped: the copying ends once the hosts said
   nothing more for ``quiet_s`` (their last lines), ``timeout_s`` at most; the command's stdin
   closes, which ends it on the host (``cat`` sees EOF, ``kill 0``) even over SSH.

Bounded: a worker writes to its file, never to this process, so a chatty worker cannot stall
it or the run; at most ``max_bytes`` of each worker's lines are copied, the rest counted and
said in one line at the end (the host's file has them all).
"""

from __future__ import annotations

import logging
import os
import shlex
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from deploy.fleet.plan import Fleet, plan
from deploy.fleet.remote import runner_for
from shared.errors import DeadlineError, HardwareError
from shared.logs import format_line, parse_line

log = logging.getLogger(__name__)

MAX_BYTES = 4 * 1024 * 1024  # a worker's lines copied into run.log at most (a normal run: a few kB)


@dataclass
class _Worker:
    index: int  # the robot's place in the fleet (its row in the run's log)
    robot: int  # its fleet id
    host: str
    path: str  # its log file on the host
    offset: int = 0  # the file's size at the mark
    copied_bytes: int = 0
    copied_lines: int = 0
    dropped_bytes: int = 0
    dropped_lines: int = 0

    @property
    def name(self) -> str:
        return f"worker-{self.index:02d}@{self.host}"


def worker_log_path(state_dir: str, robot: int) -> str:
    """Where robot ``robot``'s worker logs on its host (:class:`deploy.fleet.host.HostAgent`)."""
    return f"{state_dir.rstrip('/')}/logs/robot-{robot}.log"


def relabel(line: str, name: str) -> str:
    """``line`` as a record of process ``name``: a log record keeps its time, level, logger and
    message; any other line is a ``stderr`` record (:func:`deploy.run.log.child_line`'s rule)."""
    rec = parse_line(line)
    if rec is None:
        return line
    return f"{rec['time']} {name} {rec['level']} {rec['logger']}: {rec['message']}"


def follow_command(workers: list[_Worker]) -> str:
    """The shell command that follows ``workers``' files on their host from their marks, each
    line prefixed ``<index> ``, and ends when its stdin does."""
    parts = [
        f"(tail -s 0.2 -c +{w.offset + 1} -F {shlex.quote(w.path)} 2>/dev/null | sed -u 's/^/{w.index} /') &"
        for w in workers
    ]
    return "trap 'kill 0' EXIT; " + " ".join(parts) + " cat >/dev/null"


class WorkerLogs:
    """See the module docstring. ``write(name, line)``: one line of worker ``name`` into the
    run's log (the supervisor's :func:`deploy.run.log.child_line`)."""

    def __init__(
        self, fleet: Fleet, write: Callable[[str, str], None], max_bytes: int = MAX_BYTES, timeout_s: float = 10.0
    ) -> None:
        self.fleet, self.write, self.max_bytes, self.timeout_s = fleet, write, max_bytes, timeout_s
        self.workers: dict[int, _Worker] = {}
        for p in plan(fleet).placements:
            st = fleet.host(p.host).state_dir
            self.workers[p.index] = _Worker(p.index, p.robot, p.host, worker_log_path(st, p.robot))
        self._procs: dict[str, subprocess.Popen] = {}
        self._threads: list[threading.Thread] = []
        self._last_line = time.monotonic()
        self._lock = threading.Lock()
        self.errors: dict[str, str] = {}  # host -> why its workers' lines were not copied

    def _on(self, host: str) -> list[_Worker]:
        return [w for w in self.workers.values() if w.host == host]

    def mark(self) -> None:
        """Every worker log file's size now (0: none yet), one command per host; a host that
        does not answer is noted (its lines are not copied), the run goes on."""
        for host in sorted({w.host for w in self.workers.values()}):
            workers = self._on(host)
            cmd = "; ".join(f"stat -c %s {shlex.quote(w.path)} 2>/dev/null || echo 0" for w in workers)
            try:
                r = runner_for(self.fleet.host(host)).run(cmd, timeout_s=self.timeout_s)
                sizes = [int(x) for x in r.out.split()]
                if len(sizes) != len(workers):
                    raise HardwareError(f"unexpected answer {r.out[:100]!r}")
            except (DeadlineError, HardwareError, ValueError) as exc:
                self.errors[host] = f"sizing its worker logs: {exc}"
                log.warning("host %s: its workers' logs will not be in run.log (%s)", host, exc)
                continue
            for w, size in zip(workers, sizes):
                w.offset = size

    def start(self) -> None:
        """Follow every host's worker logs (see the module docstring)."""
        for host in sorted({w.host for w in self.workers.values()} - set(self.errors)):
            workers = self._on(host)
            argv = runner_for(self.fleet.host(host)).argv(follow_command(workers))
            try:
                proc = subprocess.Popen(
                    argv,
                    stdin=subprocess.PIPE,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.DEVNULL,
                    start_new_session=True,
                )
            except OSError as exc:
                self.errors[host] = f"following its worker logs: {exc}"
                continue
            self._procs[host] = proc
            t = threading.Thread(target=self._read, args=(host, proc), name=f"worker-logs-{host}", daemon=True)
            t.start()
            self._threads.append(t)

    def _read(self, host: str, proc: subprocess.Popen) -> None:
        for raw in proc.stdout:
            self._last_line = time.monotonic()
            text = raw.decode("utf-8", errors="replace").rstrip("\n")
            head, _, line = text.partition(" ")
            w = self.workers.get(int(head)) if head.isdigit() else None
            if w is None or w.host != host:
                continue
            size = len(raw)
            if w.copied_bytes + size > self.max_bytes:
                w.dropped_bytes += size
                w.dropped_lines += 1
                continue
            w.copied_bytes += size
            w.copied_lines += 1
            try:
                self.write(w.name, relabel(line, w.name))
            except Exception:  # noqa: BLE001 -- a line that cannot be written must not end the copying
                log.exception("worker log line of %s", w.name)

    def stop(self, quiet_s: float = 0.5) -> dict:
        """End the copying once no line came for ``quiet_s`` (``timeout_s`` at most); what was
        copied and dropped per worker (``worker-NN@HOST``), and each host's error."""
        deadline = time.monotonic() + self.timeout_s
        asked = time.monotonic()
        while self._procs and time.monotonic() < deadline and time.monotonic() - max(self._last_line, asked) < quiet_s:
            time.sleep(0.05)
        for proc in self._procs.values():
            try:
                proc.stdin.close()  # the host's `cat` ends, and with it every tail
            except OSError:
                pass
        for proc in self._procs.values():
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait(5.0)
        for t in self._threads:
            t.join(max(0.1, deadline - time.monotonic()))
        report = {}
        for w in self.workers.values():
            report[w.name] = {
                "robot": w.robot,
                "copied_lines": w.copied_lines,
                "copied_bytes": w.copied_bytes,
                "dropped_lines": w.dropped_lines,
                "dropped_bytes": w.dropped_bytes,
            }
            if w.dropped_lines:
                self.write(
                    w.name,
                    format_line(
                        w.name,
                        "WARNING",
                        __name__,
                        f"{w.dropped_lines} more lines ({w.dropped_bytes} bytes) not copied: over the "
                        f"{self.max_bytes}-byte cap; {w.path} on host {w.host} has them",
                    ),
                )
        self._procs.clear()
        return {"workers": report, "errors": dict(self.errors)}
