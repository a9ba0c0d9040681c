"""The ``flock`` command line from the tests, one way each.

- :func:`flock`: ``deploy.cli.main`` in this process, what it printed to ``sys.stdout`` and
  ``sys.stderr`` captured. For every command that needs no process of its own: no
  interpreter start-up and imports per call.
- :func:`flock_child`: ``python -m deploy.cli`` as a child of this process, where the test is
  about the process (its exit code as a parent sees it, signals, children it leaves behind,
  an environment of its own).
"""

from __future__ import annotations

import contextlib
import io
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

from deploy.cli import main

ROOT = Path(__file__).resolve().parents[1]


class CliResult(NamedTuple):
    """What a command returned (``returncode``) and printed (``stdout``, ``stderr``), by the
    names :class:`subprocess.CompletedProcess` has (or unpacked in that order)."""

    returncode: int
    stdout: str
    stderr: str


def flock(*args: str) -> CliResult:
    """``flock ARGS`` through ``deploy.cli.main``. A ``SystemExit`` (argparse's usage errors,
    ``--version``) gives its code, as the process would exit with it; any other exception
    propagates (where a process would print a traceback, the test fails with it)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(args))
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    return CliResult(code, out.getvalue(), err.getvalue())


def flock_child(*args: str, timeout_s: float = 300, env: dict | None = None) -> subprocess.CompletedProcess:
    """``flock ARGS`` as a child process of this checkout, its output captured as text."""
    return subprocess.run(
        [sys.executable, "-m", "deploy.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        env=env,
        check=False,
    )
