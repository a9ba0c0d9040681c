"""Text logs: one line per record, in the same format in every process of a run.

A line is ``2026-12-18T00:23:59.123Z worker-03 INFO pyrobot.worker: message``: UTC time to
the millisecond, the process's name, the level, the logger, the message. A record of several
lines (a traceback) repeats the head on each, so every line of a log is a whole record and
the lines of several processes can be merged without mixing.

A process started by ``flock run`` learns its name and level from the environment
(:data:`PROCESS_ENV`, :data:`LEVEL_ENV`) and logs to stderr, which the supervisor reads into
the run folder's ``run.log``; a record with ``console=False`` in its ``extra`` goes to files
only (:func:`configure`'s stderr handler drops it: the caller shows it its own way).
"""

from __future__ import annotations

import logging
import os
import re
import sys
import time

PROCESS_ENV = "VISFLOCK_LOG_PROCESS"
LEVEL_ENV = "VISFLOCK_LOG_LEVEL"
# a line a process wrote to stderr outside logging (a traceback, a library's warning)
STDERR_LEVEL = "STDERR"
LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL", STDERR_LEVEL)
LINE_RE = re.compile(r"^(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z) (\S+) (" + "|".join(LEVELS) + r") (\S+): (.*)$")
NO_CONSOLE = {"console": False}
# the project's own loggers go down to debug; other libraries' stay at info at most (numba's
# and matplotlib's debug records are thousands of lines)
PACKAGES = ("shared", "sim", "administrator", "pyrobot", "deploy")


def stamp(t_s: float) -> str:
    """``t_s`` (seconds since the epoch) as ``YYYY-MM-DDTHH:MM:SS.mmmZ``."""
    ms = int(round(t_s * 1000.0))
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(ms // 1000)) + f".{ms % 1000:03d}Z"


def format_line(process: str, level: str, logger: str, message: str, t_s: float | None = None) -> str:
    """One record as log lines (one per line of ``message``, each with the head), no final newline."""
    head = f"{stamp(time.time() if t_s is None else t_s)} {process} {level} {logger or 'root'}: "
    return "\n".join(head + line for line in (message.splitlines() or [""]))


def parse_line(line: str) -> dict | None:
    """A log line's fields (``time``, ``process``, ``level``, ``logger``, ``message``), or
    ``None`` if it is not one."""
    m = LINE_RE.match(line.rstrip("\n"))
    if m is None:
        return None
    return dict(zip(("time", "process", "level", "logger", "message"), m.groups()))


class LineFormatter(logging.Formatter):
    """Records as :func:`format_line` lines of process ``process``."""

    def __init__(self, process: str) -> None:
        super().__init__()
        self.process = process

    def format(self, record: logging.LogRecord) -> str:
        text = record.getMessage()
        if record.exc_info:
            text += "\n" + self.formatException(record.exc_info)
        if record.stack_info:
            text += "\n" + self.formatStack(record.stack_info)
        return format_line(self.process, record.levelname, record.name, text, record.created)


def console_record(record: logging.LogRecord) -> bool:
    """Whether a record is for the console too (``extra=NO_CONSOLE`` says no)."""
    return getattr(record, "console", True) is not False


class _Stderr(logging.StreamHandler):
    """A handler on whatever ``sys.stderr`` is when it writes (tests replace it)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)
        self.addFilter(console_record)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


def level_of(verbosity: int, default: int = logging.WARNING) -> int:
    """The level ``verbosity`` steps (``-v`` counts up, ``-q`` down) from ``default``."""
    return max(logging.DEBUG, min(logging.CRITICAL, default - 10 * verbosity))


def env_level() -> int | None:
    """The level a parent set in :data:`LEVEL_ENV` (a name or a number), if any."""
    text = os.environ.get(LEVEL_ENV, "").strip().upper()
    if not text:
        return None
    if text.isdigit():
        return int(text)
    value = logging.getLevelName(text)
    return value if isinstance(value, int) else None


def levels() -> dict[str, int]:
    """The levels :func:`set_levels` sets (the root's under ``""``), to restore them later."""
    return {name: logging.getLogger(name).level for name in ("", *PACKAGES)}


def set_levels(level: int | dict[str, int]) -> None:
    """Records from ``level`` on: the project's loggers at ``level``, the root (every other
    library) at ``level`` but never below INFO; a dict from :func:`levels` restores."""
    if isinstance(level, dict):
        for name, value in level.items():
            logging.getLogger(name).setLevel(value)
        return
    logging.getLogger().setLevel(max(level, logging.INFO))
    for name in PACKAGES:
        logging.getLogger(name).setLevel(level)


def configure(process: str, level: int) -> logging.Handler:
    """The root logger at ``level``, with one handler writing :func:`format_line` lines of
    ``process`` to stderr (a handler this function installed before is replaced: calling it
    again, as every in-process ``flock`` call does, does not duplicate lines)."""
    root = logging.getLogger()
    for h in list(root.handlers):
        if isinstance(h, _Stderr):
            root.removeHandler(h)
    handler = _Stderr()
    handler.setFormatter(LineFormatter(process))
    handler.setLevel(level)
    root.addHandler(handler)
    set_levels(level)
    return handler
