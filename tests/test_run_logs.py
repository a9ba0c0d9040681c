"""The pieces of flock run's logs and health without a run: the line format, run.log's
writer, the supervisor's handling of its children's stderr and of -q, the README of a folder,
the health figures and thresholds, the exit status (tests/test_run_health.py has the real runs)."""

from __future__ import annotations

import io
import logging
import threading
from contextlib import redirect_stderr

import numpy as np
import pytest

from deploy.run.config import HealthSettings, RunConfig, RunSettings, read_run_config
from deploy.run.log import TEXT_LOG_NAME, TextLog
from deploy.run.report import RunData, health, health_line, robots_lost, write_readme
from deploy.run.supervisor import EXIT_DEGRADED, EXIT_FAILED, EXIT_OK, EXIT_STOPPED, Supervisor, exit_status
from shared.errors import ConfigError
from shared.logs import NO_CONSOLE, configure, format_line, parse_line


def test_a_record_of_several_lines_is_a_record_on_each():
    text = format_line(
        "worker-03",
        "ERROR",
        "pyrobot.worker",
        "it broke\nTraceback (most recent call last):\n  x",
        t_s=1_797_000_000.25,
    )
    lines = text.splitlines()
    assert len(lines) == 3
    recs = [parse_line(x) for x in lines]
    assert [r["message"] for r in recs] == ["it broke", "Traceback (most recent call last):", "  x"]
    assert {(r["time"], r["process"], r["level"], r["logger"]) for r in recs} == {
        ("2026-12-11T14:40:00.250Z", "worker-03", "ERROR", "pyrobot.worker")
    }
    assert parse_line("Traceback (most recent call last):") is None
    assert parse_line("2026-12-12T04:00:00.250Z worker-03 NOTICE x: y") is None


def test_configure_replaces_its_handler_and_keeps_file_only_records_off_the_console():
    log = logging.getLogger("deploy.test_run_logs")
    err = io.StringIO()
    try:
        with redirect_stderr(err):
            configure("flock-x", logging.INFO)
            configure("flock-x", logging.INFO)  # a second in-process flock call
            log.info("shown")
            log.info("file only", extra=NO_CONSOLE)
            log.debug("below the level")
            logging.getLogger("numba.core").debug("a library's debug")
    finally:
        configure("flock-x", logging.WARNING)
    lines = err.getvalue().splitlines()
    assert [parse_line(x)["message"] for x in lines] == ["shown"], lines
    assert parse_line(lines[0])["process"] == "flock-x"


def test_text_log_lines_never_mix(tmp_path):
    path = tmp_path / TEXT_LOG_NAME
    with TextLog(path) as tl:

        def write(i: int) -> None:
            for k in range(400):
                tl.write(format_line(f"p{i}", "INFO", "t", f"{i}:{k}:" + "x" * (50 + 37 * i)))

        threads = [threading.Thread(target=write, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
    tl.write("after close: dropped")
    lines = path.read_text(encoding="utf-8").splitlines()
    assert len(lines) == 1600
    for line in lines:
        rec = parse_line(line)
        i, _k, xs = rec["message"].split(":")
        assert rec["process"] == f"p{i}" and xs == "x" * (50 + 37 * int(i))


def test_the_supervisor_files_its_childrens_lines_and_shows_their_warnings(tmp_path):
    said: list[str] = []
    sup = Supervisor(RunConfig(run=RunSettings(robots=2)), tmp_path / "run", said.append, console_level=logging.WARNING)
    (tmp_path / "run").mkdir()
    sup._open_log()
    try:
        sup._child_line("worker-01", format_line("worker-01", "INFO", "pyrobot.worker", "link up"))
        sup._child_line("worker-01", format_line("worker-01", "WARNING", "pyrobot.worker", "link lost"))
        sup._child_line("camera", "Traceback (most recent call last):")
        sup._child_line("camera", "")
        sup._note(logging.INFO, "live view: http://x")  # -q: not on the terminal
        sup._note(logging.WARNING, "worker of robot 1: lost")
        sup._progress_line("frame 1")  # progress: always
    finally:
        sup._close_log()
    assert said == ["worker-01: warning: link lost", "worker of robot 1: lost", "frame 1"]
    recs = [parse_line(x) for x in (tmp_path / "run" / TEXT_LOG_NAME).read_text(encoding="utf-8").splitlines()]
    got = [(r["process"], r["level"], r["message"]) for r in recs]
    assert got[1:] == [
        ("worker-01", "INFO", "link up"),
        ("worker-01", "WARNING", "link lost"),
        ("camera", "STDERR", "Traceback (most recent call last):"),
        ("supervisor", "INFO", "live view: http://x"),
        ("supervisor", "WARNING", "worker of robot 1: lost"),
        ("supervisor", "INFO", "frame 1"),
    ]
    assert got[0][0] == "supervisor" and "2 robots" in got[0][2]
    assert logging.getLogger().handlers == [h for h in logging.getLogger().handlers if h is not sup._log_handler]


def test_readme_lists_what_is_there(tmp_path):
    for name in ("summary.json", "run.log", "log.bin", "notes.txt"):
        (tmp_path / name).write_text("x", encoding="utf-8")
    (tmp_path / "camera").mkdir()
    (tmp_path / "summary.json.tmp").write_text("x", encoding="utf-8")  # being written: not a file of the folder
    text = write_readme(tmp_path).read_text(encoding="utf-8")
    rows = {row.split("`")[1]: row.split("|")[2].strip() for row in text.splitlines() if row.startswith("| `")}
    assert sorted(rows) == ["README.md", "camera/", "log.bin", "notes.txt", "run.log", "summary.json"]
    assert rows["notes.txt"] == "not written by flock run (added later)"
    assert "every process's log records" in rows["run.log"]
    assert "video.avi" not in text


def _run_data(
    status: np.ndarray, events: list[dict], capture_s: np.ndarray, skipped: int = 0, period_s: float = 0.025
) -> RunData:
    f, n = status.shape
    frames = [{"seq": i, "t": {"capture": int(c * 1e9)}} for i, c in enumerate(capture_s)]
    z2, z1 = np.zeros((f, n, 2)), np.zeros((f, n))
    return RunData(
        {"robots": n},
        frames,
        (np.arange(f) * period_s * 1e9).astype(np.int64),
        np.arange(f),
        z2,
        z1,
        z2,
        z1,
        z2,
        status,
        z1,
        {},
        events,
        {"k": "stop", "at_ns": 10_000},
        {"reason": "done", "counts": {"skipped": skipped}},
    )


def test_health_figures_and_reasons():
    cfg = RunConfig(run=RunSettings(robots=3, clock="realtime"))
    status = np.ones((100, 3), np.uint8)
    status[:20, 0] = 0  # 20 of 300 robot-frames not seen
    events = [
        {"kind": "lost", "robot": 1, "at_ns": 100},
        {"kind": "returned", "robot": 1, "at_ns": 200},
        {"kind": "lost", "robot": 2, "at_ns": 300},
        {"kind": "killed", "robot": 2, "at_ns": 400},
        {"kind": "lost", "robot": 0, "at_ns": 20_000},  # after the stop: the end of the run, not a loss
        {"kind": "bye", "robot": 0, "at_ns": 20_001},
    ]
    run = _run_data(status, events, np.arange(100) / 20.0, skipped=100)  # 20 frames per wall second
    assert robots_lost(run) == {"lost": [1, 2], "returned": [1], "lost_for_good": [2]}
    left = _run_data(
        status,
        [{"kind": "joined", "robot": 0, "at_ns": 50}, {"kind": "bye", "robot": 0, "at_ns": 60}],
        np.arange(100) / 20.0,
    )
    assert robots_lost(left) == {"lost": [0], "returned": [], "lost_for_good": [0]}  # left before the end
    h = health(run, cfg)
    assert h["achieved_fps"] == pytest.approx(20.0) and h["achieved_per"] == "wall second"
    assert h["rate_fraction"] == pytest.approx(0.5)
    assert h["skipped_frames"] == 100 and h["skipped_fraction"] == pytest.approx(0.5)
    assert h["tracked_fraction"] == pytest.approx(280 / 300)
    assert h["degraded"] == [
        "achieved 20.0 frames per wall second, 50 % of the designed 40 (health.min_rate_fraction 0.8)",
        "100 frames skipped, 50.0 % of the world's (health.max_skipped_fraction 0.05)",
        "robot 2 lost for good (health.max_robots_lost 0)",
    ]
    assert health_line(h).startswith("health: DEGRADED: achieved 20.0 frames per wall second")
    lenient = RunConfig(
        run=cfg.run,
        health=HealthSettings(
            min_rate_fraction=0.5, max_skipped_fraction=0.5, min_tracked_fraction=0.95, max_robots_lost=1
        ),
    )
    assert health(run, lenient)["degraded"] == [
        "vision tracked 93.3 % of the robot-frames (health.min_tracked_fraction 0.95)"
    ]


def test_health_in_lockstep_counts_scene_time():
    cfg = RunConfig(run=RunSettings(robots=2))
    run = _run_data(np.ones((50, 2), np.uint8), [], np.arange(50) / 5.0)  # 5 frames per wall second
    h = health(run, cfg)
    assert h["achieved_fps"] == pytest.approx(40.0) and h["wall_fps"] == pytest.approx(5.0)
    assert h["degraded"] == []
    assert health_line(h) == (
        "health: ok (40.0 of 40 frames per scene second (5.0 per wall second), 0 skipped, "
        "tracked 100.0 %, no robot lost)"
    )
    strict = RunConfig(run=cfg.run, health=HealthSettings(min_lockstep_wall_fraction=0.5))
    assert health(run, strict)["degraded"] == [
        "lockstep ran at 5.0 frames per wall second, 12 % of the designed 40 (health.min_lockstep_wall_fraction 0.5)"
    ]
    assert health(_run_data(np.ones((1, 2), np.uint8), [], np.zeros(1)), cfg)["degraded"] == [
        "1 frame logged: no frame rate, no run to judge"
    ]


def test_health_settings_are_checked_by_name(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[health]\nmin_tracked_fraction = 1.5\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"health\.min_tracked_fraction = 1\.5: must be <= 1"):
        read_run_config(path)
    path.write_text("[health]\nmin_fps = 10\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="min_fps"):
        read_run_config(path)
    path.write_text("[health]\nmax_robots_lost = 2\n", encoding="utf-8")
    cfg = read_run_config(path)
    assert cfg.health.max_robots_lost == 2
    assert "[health]" in cfg.to_toml() and "max_robots_lost = 2" in cfg.to_toml()


def test_exit_status():
    ok = {"all_stopped": True, "complete": True, "health": {"degraded": []}}
    assert exit_status(ok, "done") == EXIT_OK == 0
    assert exit_status({**ok, "health": {"degraded": ["slow"]}}, "done") == EXIT_DEGRADED == 3
    assert exit_status({**ok, "all_stopped": False, "health": {"degraded": ["slow"]}}, "done") == EXIT_FAILED
    early = {"all_stopped": True, "complete": False, "health": {"degraded": ["slow"]}}
    assert exit_status(early, "SIGINT") == EXIT_STOPPED == 130
    assert exit_status(early, "stop-all from the live page") == EXIT_STOPPED
    assert exit_status(early, "error: x") == EXIT_FAILED == 1
    assert len({EXIT_OK, EXIT_FAILED, EXIT_DEGRADED, EXIT_STOPPED, 2}) == 5  # 2: configuration errors
