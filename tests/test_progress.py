"""Progress lines (shared/progress.py): one updating line on a terminal, nothing in a pipe,
sparse plain lines on request, never on stdout; the compile's own line."""

from __future__ import annotations

import fcntl
import io
import json
import os
import pty
import select
import struct
import subprocess
import sys
import termios
import textwrap
import time
from pathlib import Path

import pytest

from shared import progress
from shared.compile import COMPILE_TIMES_S, compiled
from tests.clihelp import ROOT, flock


def read_all(fd: int, timeout_s: float = 1.0) -> str:
    """Everything the pty's master side can read until it stays quiet for ``timeout_s``."""
    chunks = []
    while select.select([fd], [], [], timeout_s)[0]:
        try:
            data = os.read(fd, 65536)
        except OSError:  # the slave side closed (Linux reports EIO)
            break
        if not data:
            break
        chunks.append(data)
    return b"".join(chunks).decode("utf-8", "replace")


def open_terminal() -> tuple[int, int]:
    """A pseudo-terminal 24 x 100 (``openpty`` gives 0 x 0, where tqdm draws nothing, as no
    real terminal is): its master and slave fds."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    return master, slave


@pytest.fixture
def terminal():
    """A pseudo-terminal: (master fd to read, slave opened as a text file to write)."""
    master, slave = open_terminal()
    with open(slave, "w", encoding="utf-8", buffering=1) as file:
        yield master, file
    os.close(master)


@pytest.fixture(autouse=True)
def no_forced_mode(monkeypatch):
    monkeypatch.delenv("VISFLOCK_PROGRESS", raising=False)


def test_mode_follows_the_terminal_and_the_environment(terminal, monkeypatch) -> None:
    _, tty = terminal
    assert progress.mode(io.StringIO()) == "off"
    assert progress.mode(tty) == "bar"
    monkeypatch.setenv("VISFLOCK_PROGRESS", "lines")
    assert progress.mode(tty) == "lines"
    monkeypatch.setenv("VISFLOCK_PROGRESS", "loud")
    with pytest.raises(ValueError, match="VISFLOCK_PROGRESS"):
        progress.mode(tty)


def test_a_bar_is_silent_off_a_terminal() -> None:
    sink = io.StringIO()
    with progress.bar(10, "points", unit="point", file=sink) as line:
        for done in range(1, 11):
            progress.set_done(line, done)
    with progress.activity("compiling", file=sink):
        time.sleep(2.5 * progress.ACTIVITY_REFRESH_S)
    assert sink.getvalue() == ""


def test_a_bar_on_a_terminal_shows_done_of_total(terminal) -> None:
    master, tty = terminal
    with progress.bar(10, "points", unit="point", file=tty) as line:
        progress.set_done(line, 3)
        line.refresh()
        shown = read_all(master, 0.5)
    assert "points" in shown and "3/10" in shown


def test_an_activity_redraws_its_elapsed_time_while_the_block_holds_on(terminal) -> None:
    master, tty = terminal
    with progress.activity("compiling thing", file=tty) as line:
        line.set_postfix_str("callee")
        time.sleep(1.2)  # the 0.5 s redraw prints the line at least twice meanwhile
    shown = read_all(master, 0.5)
    assert shown.count("compiling thing") >= 2, shown
    assert "callee" in shown


def test_lines_mode_prints_at_most_a_line_per_tenth(monkeypatch) -> None:
    monkeypatch.setenv("VISFLOCK_PROGRESS", "lines")
    sink = io.StringIO()
    with progress.bar(1000, "runs", unit="run", file=sink) as line:
        for _ in range(1000):
            line.update(1)
    lines = sink.getvalue().splitlines()
    assert 10 <= len(lines) <= 11, lines
    assert lines[-1].startswith("runs: 1000/1000 run (100%")
    assert all("\r" not in x for x in lines)


def test_a_compile_shows_its_line_and_is_timed(tmp_path: Path, terminal, monkeypatch) -> None:
    """A kernel compiled for the first time names itself on the terminal; a cache hit in a
    fresh process compiles nothing."""
    master, tty = terminal
    module = "h9_progress_kernels"
    (tmp_path / f"{module}.py").write_text(
        textwrap.dedent("""
        KERNELS = ("twice",)

        def twice(x):
            return 2.0 * x
    """),
        encoding="utf-8",
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("VISFLOCK_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(sys, "stderr", tty)
    assert compiled(module).twice(1.5) == 3.0
    assert "twice" in COMPILE_TIMES_S
    assert "compiling twice" in read_all(master, 0.5)
    again = subprocess.run(
        [
            sys.executable,
            "-c",
            f"from shared.compile import COMPILE_TIMES_S, compiled; "
            f"compiled({module!r}).twice(1.5); print(sorted(COMPILE_TIMES_S))",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
        env={**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{tmp_path}"},
    )
    assert again.stdout.strip() == "[]", again.stdout  # loaded from the shared disk cache


def test_json_on_stdout_stays_json_with_progress_on_a_terminal(tmp_path: Path) -> None:
    """stderr a terminal (progress shown there), stdout a pipe: stdout is the JSON alone."""
    master, slave = open_terminal()
    try:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "deploy.cli",
                "sim",
                "run",
                "--k-att",
                "0.07",
                "--k-par",
                "0.16",
                "--time",
                "40",
                "--out",
                str(tmp_path / "run"),
                "--json",
            ],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=slave,
            text=True,
        )
        os.close(slave)
        slave = -1
        shown = []
        deadline = time.monotonic() + 300
        while proc.poll() is None and time.monotonic() < deadline:
            shown.append(read_all(master, 0.2))
        out, _ = proc.communicate(timeout=max(1.0, deadline - time.monotonic()))
        shown.append(read_all(master, 0.2))
    finally:
        if slave >= 0:
            os.close(slave)
        os.close(master)
    assert proc.returncode == 0
    summary = json.loads(out)
    assert summary["phase"] in ("schooling", "milling", "swarming", "bistable")
    assert "simulating" in "".join(shown)


def test_commands_print_no_progress_off_a_terminal(tmp_path: Path) -> None:
    result = flock(
        "sim",
        "sweep",
        "--k-att",
        "0.1:0.2:2",
        "--k-par",
        "0.1",
        "--repeats",
        "1",
        "--time",
        "20",
        "--window",
        "10",
        "--workers",
        "1",
        "--out",
        str(tmp_path / "sweep"),
        "--json",
    )
    assert result.returncode == 0
    json.loads(result.stdout)
    # the one line announcing the sweep's size, and no bar's carriage returns
    assert "\r" not in result.stderr and len(result.stderr.splitlines()) == 1, result.stderr


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_flock_sim_warm_leaves_nothing_for_the_first_run_to_compile(tmp_path: Path) -> None:
    """A cold cache: ``flock sim warm`` (what make runs at install) compiles, then a first
    ``flock sim run`` and a two-worker sweep in other processes compile nothing."""
    cache = tmp_path / "cache"
    env = {**os.environ, "VISFLOCK_CACHE": str(cache), "VISFLOCK_PROGRESS": "lines"}

    def compiled_files() -> dict[str, int]:
        return {str(p): p.stat().st_mtime_ns for p in cache.rglob("*.nbc")}

    def flock_sim(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "deploy.cli", "sim", *args],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
            check=True,
        )

    warm = flock_sim("warm")
    assert "compiling step_batch" in warm.stderr and "simulator kernels compiled in" in warm.stderr
    before = compiled_files()
    assert before
    run = flock_sim(
        "run", "--k-att", "0.07", "--k-par", "0.16", "--time", "40", "--out", str(tmp_path / "run"), "--json"
    )
    sweep = flock_sim(
        "sweep",
        "--k-att",
        "0.1:0.2:2",
        "--k-par",
        "0.1",
        "--repeats",
        "1",
        "--time",
        "20",
        "--window",
        "10",
        "--workers",
        "2",
        "--out",
        str(tmp_path / "sweep"),
        "--json",
    )
    for proc in (run, sweep):
        assert "compiling" not in proc.stderr
        json.loads(proc.stdout)
    assert compiled_files() == before  # nothing compiled, in the commands or the sweep's workers
