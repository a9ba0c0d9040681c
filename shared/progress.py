"""Progress a person can see: one updating line on a terminal, nothing in a pipe or a log.

Every command that makes a person wait more than a couple of seconds shows it through
:func:`bar` (work that counts: points, runs, steps) or :func:`activity` (work that does not:
compiling, setting up). Both write to stderr only, so a command printing JSON on stdout is
never polluted.

Where the line goes is decided once per call by :func:`mode`:

- ``"bar"``: stderr is a terminal; tqdm's single updating line, cleared at the end.
- ``"off"``: stderr is not a terminal (a pipe, a file, a test's capture); nothing at all.
- ``"lines"``: ``VISFLOCK_PROGRESS=lines``; for batch jobs whose stderr is a log file, at most
  one plain line per tenth of the work or per 30 s, whichever comes first.

``VISFLOCK_PROGRESS=bar`` or ``off`` force the other two.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
from collections.abc import Iterator
from typing import IO

from tqdm import tqdm

MODES = ("bar", "lines", "off")
LINE_PERIOD_S = 30.0  # "lines" mode: at most one line per this long ...
LINE_FRACTION = 0.1  # ... or per this fraction of the total, whichever comes first
ACTIVITY_REFRESH_S = 0.5  # how often an activity's elapsed time is redrawn


def mode(file: IO[str] | None = None) -> str:
    """``"bar"``, ``"lines"`` or ``"off"`` for progress written to ``file`` (default stderr)."""
    forced = os.environ.get("VISFLOCK_PROGRESS", "").strip().lower()
    if forced:
        if forced not in MODES:
            raise ValueError(f"VISFLOCK_PROGRESS={forced!r}: expected one of {', '.join(MODES)}")
        return forced
    file = sys.stderr if file is None else file
    try:
        return "bar" if file.isatty() else "off"
    except (AttributeError, ValueError):  # a closed or file-like object without isatty
        return "off"


class _Lines:
    """The ``"lines"`` mode's stand-in for tqdm: the same ``update``/``n``/``refresh`` calls,
    a plain line now and then."""

    def __init__(self, total: int | None, desc: str, unit: str, file: IO[str]) -> None:
        self.total, self.desc, self.unit, self.file = total, desc, unit, file
        self.n = 0
        self.postfix = ""
        self._start = self._last_time = time.monotonic()
        self._last_n = 0

    def update(self, k: int = 1) -> None:
        self.n += k
        self.refresh()

    def set_postfix_str(self, text: str, refresh: bool = True) -> None:
        self.postfix = text

    def set_description_str(self, text: str, refresh: bool = True) -> None:
        self.desc = text

    def refresh(self) -> None:
        now = time.monotonic()
        step = (self.total or 0) * LINE_FRACTION
        due = now - self._last_time >= LINE_PERIOD_S or (step > 0 and self.n - self._last_n >= step)
        if due or (self.total is not None and self.n >= self.total > self._last_n):
            self._write(now)

    def _write(self, now: float) -> None:
        elapsed = now - self._start
        text = f"{self.desc}: {self.n}" + (f"/{self.total}" if self.total else "") + f" {self.unit}"
        if self.total and self.n:
            rate = self.n / elapsed if elapsed > 0 else 0.0
            eta = (self.total - self.n) / rate if rate > 0 else float("nan")
            text += f" ({self.n / self.total:.0%}, {elapsed:.0f} s, ETA {eta:.0f} s)"
        else:
            text += f" ({elapsed:.0f} s)"
        if self.postfix:
            text += f" {self.postfix}"
        print(text, file=self.file, flush=True)
        self._last_time, self._last_n = now, self.n

    def clear(self) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self) -> _Lines:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def bar(
    total: int | None, desc: str, unit: str = "it", file: IO[str] | None = None, initial: int = 0, enabled: bool = True
):
    """A progress bar over ``total`` units of work (a context manager with tqdm's ``update``,
    ``n``, ``refresh``, ``set_postfix_str``, ``close``). Shows done/total, rate and ETA on a
    terminal; ``enabled=False`` shows nothing anywhere."""
    file = sys.stderr if file is None else file
    chosen = mode(file) if enabled else "off"
    if chosen == "lines":
        lines = _Lines(total, desc, unit, file)
        lines.n = initial
        return lines
    return tqdm(
        total=total,
        desc=desc,
        unit=unit,
        file=file,
        initial=initial,
        leave=False,
        dynamic_ncols=True,
        disable=chosen == "off",
        mininterval=0.2,
    )


def set_done(progress, done: int) -> None:
    """Move ``progress`` (from :func:`bar`) to ``done`` units, for callers that report a count
    rather than an increment."""
    if done != progress.n:
        progress.update(done - progress.n)
    else:
        progress.refresh()


@contextlib.contextmanager
def activity(desc: str, file: IO[str] | None = None) -> Iterator[object]:
    """One line ``desc  12 s`` kept up to date while the block runs (compiling, setting up),
    cleared when it ends; yields an object whose ``set_postfix_str`` names the current step.

    A thread redraws the elapsed time, so the line moves even while the block holds the
    interpreter in long calls (numba compiles mostly in Python and lets the thread in).
    """
    file = sys.stderr if file is None else file
    chosen = mode(file)
    if chosen == "off":
        yield _Null()
        return
    if chosen == "lines":
        start = time.monotonic()
        print(f"{desc} ...", file=file, flush=True)
        yield _Null()
        print(f"{desc}: {time.monotonic() - start:.0f} s", file=file, flush=True)
        return
    line = tqdm(
        total=None,
        desc=desc,
        file=file,
        leave=False,
        dynamic_ncols=True,
        bar_format="{desc} {elapsed}{postfix}",
        mininterval=0,
    )
    stop = threading.Event()

    def redraw() -> None:
        while not stop.wait(ACTIVITY_REFRESH_S):
            line.refresh()

    thread = threading.Thread(target=redraw, name="progress-activity", daemon=True)
    thread.start()
    try:
        yield line
    finally:
        stop.set()
        thread.join(timeout=2 * ACTIVITY_REFRESH_S)
        line.close()


class _Null:
    """What :func:`activity` yields when nothing is shown."""

    def set_postfix_str(self, text: str, refresh: bool = True) -> None:
        pass
