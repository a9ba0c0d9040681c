"""flock run's health, exit status, run.log, README.md and -v/-q, on two short real runs
started at once: a healthy one (lockstep, 3 robots, 2 s, ``flock -v``) and one made to degrade
(lockstep, 2 robots, 0.25 s, ``flock -q``, ``[health] min_lockstep_wall_fraction = 1``: the
frame period is 5 ms, so the run would have to go at 200 frames per wall second while the
camera alone renders a 1920x1200 frame in tens of milliseconds)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from deploy.run.supervisor import EXIT_DEGRADED, EXIT_OK
from shared.logs import parse_line

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.rig, pytest.mark.timeout(600)]


def _start(*args: str) -> subprocess.Popen:
    env = dict(os.environ)
    env.pop("VISFLOCK_LOG_LEVEL", None)
    env.pop("VISFLOCK_LOG_PROCESS", None)
    return subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", *args],
        cwd=ROOT,
        env=env,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("health")
    cfg = base / "degrade.toml"
    cfg.write_text("[run]\nframe_period_s = 0.005\n\n[health]\nmin_lockstep_wall_fraction = 1.0\n", encoding="utf-8")
    procs = {
        "healthy": (
            _start("-v", "run", "--robots", "3", "--duration", "2", "--out", str(base / "healthy")),
            base / "healthy",
        ),
        "degraded": (
            _start(
                "-q",
                "run",
                "--robots",
                "2",
                "--duration",
                "0.25",
                "--config",
                str(cfg),
                "--out",
                str(base / "degraded"),
            ),
            base / "degraded",
        ),
    }
    out = {}
    for name, (proc, folder) in procs.items():
        stdout, stderr = proc.communicate(timeout=540)
        summary = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
        out[name] = {"code": proc.returncode, "stdout": stdout, "stderr": stderr, "folder": folder, "summary": summary}
    return out


def test_a_healthy_run_says_so_and_exits_0(runs):
    r = runs["healthy"]
    assert r["code"] == EXIT_OK, r["stdout"][-2000:] + r["stderr"][-2000:]
    h = r["summary"]["health"]
    assert h["clock"] == "lockstep" and h["designed_fps"] == pytest.approx(40.0)
    assert h["achieved_per"] == "scene second" and h["achieved_fps"] == pytest.approx(40.0)
    assert h["rate_fraction"] == pytest.approx(1.0)
    assert h["frames"] == r["summary"]["frames"] == 80
    assert 0 < h["wall_fps"] < 1000
    assert h["skipped_frames"] == 0 and h["skipped_fraction"] == 0.0
    # vision finds every robot from the first frame on in lockstep: a few frames of start-up
    # at most may miss one
    assert 0.9 <= h["tracked_fraction"] <= 1.0
    assert h["robots_lost"] == h["robots_returned"] == h["robots_lost_for_good"] == []
    assert h["thresholds"]["min_rate_fraction"] == 0.8 and h["thresholds"]["max_robots_lost"] == 0
    assert h["degraded"] == []
    assert "health: ok (40.0 of 40 frames per scene second" in r["stdout"]
    # the tracker's front/back flips reach the summary (clean frames: none left unsettled)
    flips = r["summary"]["heading_flips"]
    assert set(flips) == {"corrected", "unsettled"} and flips["unsettled"] == 0 and flips["corrected"] >= 0


def test_a_degraded_run_exits_3_and_says_why(runs):
    r = runs["degraded"]
    assert r["code"] == EXIT_DEGRADED, r["stdout"][-2000:] + r["stderr"][-2000:]
    s = r["summary"]
    assert s["complete"] and s["all_stopped"]
    h = s["health"]
    assert h["designed_fps"] == pytest.approx(200.0) and h["wall_fps"] < 200.0
    assert len(h["degraded"]) >= 1
    assert any("health.min_lockstep_wall_fraction 1" in reason for reason in h["degraded"]), h["degraded"]
    assert "health: DEGRADED: lockstep ran at" in r["stdout"]
    records = [parse_line(x) for x in (r["folder"] / "run.log").read_text(encoding="utf-8").splitlines()]
    assert any(x["level"] == "WARNING" and "degraded: lockstep ran at" in x["message"] for x in records)


def test_run_log_holds_every_process(runs):
    r = runs["healthy"]
    lines = (r["folder"] / "run.log").read_text(encoding="utf-8").splitlines()
    records = [parse_line(x) for x in lines]
    assert all(records), [x for x, rec in zip(lines, records) if rec is None][:5]
    processes = {x["process"] for x in records}
    assert processes >= {"supervisor", "world", "camera", "administrator", "worker-00", "worker-01", "worker-02"}
    by = {p: [x for x in records if x["process"] == p] for p in processes}
    assert any(x["logger"] == "pyrobot.worker" and "link up" in x["message"] for x in by["worker-01"])
    assert any(x["logger"] == "sim.world.server" and "serving 3 robots" in x["message"] for x in by["world"])
    assert any(
        x["logger"] == "deploy.run.admin" and "3 of 3 robots acknowledged STOP" in x["message"]
        for x in by["administrator"]
    )
    assert any(x["logger"] == "deploy.run.camera" for x in by["camera"])
    # the supervisor's console is in it too: progress lines and the health
    assert any(x["message"].startswith("frame     80") for x in by["supervisor"])
    assert any(x["message"].startswith("health: ok") for x in by["supervisor"])
    assert not (r["folder"] / "logs").exists()


def test_verbose_and_quiet(runs):
    healthy, degraded = runs["healthy"], runs["degraded"]
    # -v: debug records in run.log (this process's and the children's level) and the
    # supervisor's debug notes on the terminal
    levels = {parse_line(x)["level"] for x in (healthy["folder"] / "run.log").read_text(encoding="utf-8").splitlines()}
    assert "DEBUG" in levels
    assert "started world: pid" in healthy["stdout"] and "administrator: compiling" in healthy["stdout"]
    # -q: no info notes on the terminal, nor debug in run.log; the progress lines and the end stay
    assert "administrator: compiling" not in degraded["stdout"] and "live view:" not in degraded["stdout"]
    assert "frame " in degraded["stdout"] and "health: DEGRADED" in degraded["stdout"]
    log = degraded["folder"] / "run.log"
    assert {parse_line(x)["level"] for x in log.read_text(encoding="utf-8").splitlines()} <= {
        "INFO",
        "WARNING",
        "ERROR",
        "CRITICAL",
        "STDERR",
    }
    # the notes -q kept off the terminal are still in the log
    assert "administrator: compiling" in log.read_text(encoding="utf-8")


def test_readme_lists_exactly_the_files_present(runs):
    for r in runs.values():
        folder = r["folder"]
        text = (folder / "README.md").read_text(encoding="utf-8")
        listed = [row.split("`")[1].rstrip("/") for row in text.splitlines() if row.startswith("| `")]
        assert sorted(listed) == sorted(p.name for p in folder.iterdir())
        assert "not written by flock run" not in text  # every file of a run is described
        last = r["stdout"].strip().splitlines()[-1]
        assert last.startswith(f"run folder: {folder}") and "summary.json" in last and "run.log" in last
        assert "README.md says what each file is" in last
