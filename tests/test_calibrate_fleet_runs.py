"""Calibrations write run folders (deploy/calibrate/record.py): ``flock calibrate delay --out
DIR`` on the emulated rig and on a fleet's robots (here: a world of emulated BOLTs behind its
relay, one local host, the world drawn by the simulated camera as the fleet's camera) write
the same files, the run's writers' (log, recorded frames, video, summary, ...) plus
``calibration.json``; the log holds every frame vision saw and every target handed to a
robot, and ``flock replay`` runs on either folder."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from administrator.frames import Frame
from administrator.pipeline import Administrator
from deploy.calibrate.delay import measure_delay_fleet, measure_delay_sim
from deploy.calibrate.record import emulated_recorder
from deploy.fleet.plan import load_fleet
from deploy.processes import free_port
from deploy.run.config import read_run_config
from deploy.run.log import LogReader
from deploy.run.replay import replay
from deploy.run.report import load_run

from clihelp import flock
from loophelp import world_process

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.rig, pytest.mark.alone]  # realtime calibrations against the wall clock

# what both folders hold (the fleet's also its copy of the fleet file)
FOLDER = {
    "README.md",
    "calibration.json",
    "camera",
    "config.toml",
    "log.bin",
    "metrics.png",
    "processes.json",
    "run.log",
    "summary.json",
    "timeseries.csv",
    "timeseries.parquet",
    "trajectories.parquet",
    "trajectories.png",
    "video.avi",
}
STEPS, PERIOD_S = 1, 1.5


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """One delay calibration on the emulated rig and one on a fleet of a world's two BOLTs,
    at once, each into its run folder; their reports."""
    tmp = tmp_path_factory.mktemp("calfolders")
    with pytest.MonkeyPatch.context() as mp:  # adapter locks of our own (the autouse one is per test)
        mp.setenv("VISFLOCK_LOCK_DIR", str(tmp_path_factory.mktemp("locks")))
        return _calibrate_both(tmp)


def _calibrate_both(tmp: Path) -> dict:
    # the emulated rig's calibration in a process of its own (``flock calibrate delay --sim``,
    # which prints the report) while this one drives the fleet's: both wait on the wall clock
    # far more than they compute
    sim_proc = subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", "calibrate", "delay", "--sim", "--robots", "2", "--steps", str(STEPS),
         "--period", str(PERIOD_S), "--seed", "3", "--out", str(tmp / "sim"), "--json"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        real = _calibrate_fleet(tmp)
        stdout, stderr = sim_proc.communicate(timeout=300)
    finally:
        if sim_proc.poll() is None:
            sim_proc.kill()
            sim_proc.wait(5)
    assert sim_proc.returncode == 0, stderr[-3000:]
    sim = json.loads(stdout.strip().splitlines()[-1])
    return {"sim": (tmp / "sim", sim), "fleet": (tmp / "fleet", real)}


def _calibrate_fleet(tmp: Path) -> dict:
    wctl, wposes = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    with world_process(2, "realtime", "--control", wctl, "--poses", wposes) as (_, info, _world):
        doc = {
            "name": "lab",
            "administrator": {
                "host": "a",
                "address": "127.0.0.1",
                "control_port": free_port(),
                "data_port": free_port(),
            },
            "hosts": [
                {
                    "name": "a",
                    "address": "127.0.0.1",
                    "runner": "local",
                    "state_dir": str(tmp / "st-a"),
                    "adapters": [{"name": "emu0", "relay": f"tcp://{info['tcp_host']}:{info['tcp_port']}"}],
                    "python": f"env PYTHONPATH={ROOT} {sys.executable}",
                }
            ],
        }
        path = tmp / "fleet.toml"
        path.write_text(
            tomli_w.dumps(doc) + "".join(f'\n[[robots]]\nname = "{n}"\n' for n in info["names"]), encoding="utf-8"
        )
        fleet = load_fleet(path)
        return measure_delay_fleet(fleet, "world", None, wposes, "", STEPS, PERIOD_S, seed=3, out=tmp / "fleet")


def test_emulated_and_fleet_calibrations_write_the_same_files(folders) -> None:
    sim, fleet = folders["sim"][0], folders["fleet"][0]
    assert {p.name for p in sim.iterdir()} == FOLDER
    assert {p.name for p in fleet.iterdir()} == FOLDER | {"fleet.toml"}
    for folder, report in (folders["sim"], folders["fleet"]):
        assert json.loads((folder / "calibration.json").read_text()) == json.loads(json.dumps(report))
        assert report["run_folder"] == str(folder), report["run_folder"]
        # every step accounted for, and measured where the frames allow: a small step (seed 3
        # gives robot 0 one of 62 degrees) slews through its middle 70 % in 0.12 s at 360 deg/s,
        # five frames at 40/s; a loaded machine can hand the calibration fewer than the two it
        # needs, and the report then counts the step unmeasured (accuracy: tests/test_delay.py)
        assert report["steps"] == 2 and report["overall"]["n"] + report["unmeasured"] == 2, report
        assert report["overall"]["n"] >= 1, report["trials"]
        summary = json.loads((folder / "summary.json").read_text())
        assert summary["calibration"] == "delay" and summary["complete"] and summary["frames"] >= 20
        assert "calibration.json` | the calibration's report" in (folder / "README.md").read_text()
        roles = [p["role"] for p in json.loads((folder / "processes.json").read_text())]
        assert roles[0] == "calibration" and "links" in roles
    assert json.loads((sim / "summary.json").read_text())["rig"]["kind"] != "fleet"
    assert json.loads((fleet / "summary.json").read_text())["rig"]["kind"] == "fleet"


@pytest.mark.parametrize("rig", ["sim", "fleet"])
def test_the_log_holds_every_frame_and_command_and_replays(folders, rig) -> None:
    folder, report = folders[rig]
    records = list(LogReader(folder / "log.bin"))
    assert records[0]["k"] == "start" and records[-1]["k"] == "end" and records[-1]["reason"] == "done"
    assert records[0]["world"]["calibration"] == "delay"
    commands = [x for x in records if x["k"] == "event" and x["kind"] == "command"]
    # each robot: its first target when the links come up is not logged (before the start
    # record), each step is
    assert sorted({c["robot"] for c in commands}) == [0, 1] and len(commands) == 2 * STEPS
    assert all(0 <= c["heading_deg"] < 360 for c in commands)
    run = load_run(folder)
    assert [x["frame"] for x in run.frames] == list(range(len(run.frames)))
    assert np.isfinite(run.seen_xy).all(axis=2).mean() > 0.9  # vision saw both robots
    # the emulated world's truth on both rigs (the fleet's camera is the world, drawn)
    assert np.isfinite(run.true_xy).all()
    result = replay(folder)
    assert result["frames"] >= 1 and result["frames_not_in_log"] == 0
    assert flock("replay", str(folder)).returncode == 0


def test_an_occupied_folder_is_refused(tmp_path) -> None:
    (tmp_path / "x").write_text("")
    with pytest.raises(Exception, match="not empty"):
        measure_delay_sim(robots=1, steps=1, period_s=1.0, out=tmp_path)


def test_a_calibration_that_fails_still_leaves_a_folder_read_to_its_end(tmp_path) -> None:
    """An error mid-calibration (here raised after three frames of an empty arena): the log
    ends with why, the folder is completed from it, and there is no report."""
    cfg = read_run_config(None, {"robots": 2, "clock": "realtime", "video_every": 1, "record_every": 1})
    vision = Administrator(cfg.admin)
    out = tmp_path / "failed"
    with pytest.raises(RuntimeError, match="link lost"):
        with emulated_recorder(out, cfg, "yaw") as rec:
            rec.start(0, [0.1, 0.2], 0.075, [])
            for k in range(3):
                frame = Frame(np.zeros((1200, 1920), np.uint16), 0.05 * k, k)
                rec.frame(frame, vision.process(frame), None, {"capture": k, "vision0": k, "vision": k})
            rec.command(1, 90, 40)
            raise RuntimeError("link lost")
    records = list(LogReader(out / "log.bin"))
    assert [x["k"] for x in records] == ["start", "frame", "frame", "frame", "event", "end"]
    assert records[-1]["reason"] == "error: link lost" and records[-1]["outputs"]["recorder"]["done"] == 3
    assert not (out / "calibration.json").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 3 and summary["stop_reason"] == "error: link lost"
