"""``flock run --fleet`` without processes: its configuration (``[run] fleet``/``source``, what
a fleet decides itself, errors naming the key) and a fleet run's folder completed from a log
without true poses (a real camera), as its summary states it."""

from __future__ import annotations

import dataclasses
import json
import math
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from deploy.fleet.plan import load_fleet
from deploy.fleet.run import run_fleet_copy
from deploy.run.config import RunConfig, RunSettings, read_run_config, run_fleet
from deploy.run.log import RunLog, frame_record, ready_record, start_record, stop_record
from deploy.run.report import load_run, write_outputs
from shared.errors import ConfigError
from shared.wire import STATE_DRIVING

from clihelp import flock

FLEET = """
name = "lab"
[administrator]
host = "cam"
address = "127.0.0.1"
[[hosts]]
name = "cam"
address = "127.0.0.1"
runner = "local"
[loop]
frame_period_s = 0.05
[loop.model]
k_att = 0.2
k_par = 0.05
[[robots]]
name = "SB-0001"
[[robots]]
name = "SB-0002"
identity = 4
[[robots]]
name = "SB-0003"
"""


@pytest.fixture
def fleet_file(tmp_path: Path) -> Path:
    p = tmp_path / "lab" / "fleet.toml"
    p.parent.mkdir()
    p.write_text(FLEET, encoding="utf-8")
    return p


def test_the_run_takes_the_fleets_robots_clock_and_gains(tmp_path, fleet_file) -> None:
    """``[run] fleet`` is relative to the configuration's folder; the fleet decides the
    robots, the realtime clock, the frame period and (unless the command line says) the
    gains; vision's palette knows every identity the fleet's robots show."""
    config = fleet_file.parent / "run.toml"
    config.write_text('[run]\nfleet = "fleet.toml"\nsource = "daheng"\nduration_s = 30\n', encoding="utf-8")
    cfg = read_run_config(config)
    r = cfg.run
    assert (r.robots, r.clock, r.frame_period_s, r.k_att, r.k_par) == (3, "realtime", 0.05, 0.2, 0.05)
    assert cfg.loop.frame_period_s == 0.05 and cfg.admin.palette.robots == 5  # identities 0, 4, 2
    again = read_run_config(config, {"k_att": 0.1, "fleet": str(fleet_file)})
    assert again.run.k_att == 0.1 and again.loop.model.k_att == 0.1 and again.loop.model.k_par == 0.05
    # what ran reads back to the same configuration: the run folder's fleet copy (with the
    # run's gains) and config.toml naming it
    folder = tmp_path / "folder"
    folder.mkdir()
    run_fleet_copy(load_fleet(fleet_file), folder / "fleet.toml", again)
    ran = dataclasses.replace(again, run=dataclasses.replace(again.run, fleet="fleet.toml"))
    (folder / "config.toml").write_text(ran.to_toml(), encoding="utf-8")
    assert read_run_config(folder / "config.toml") == ran


def inline(fleet_text: str) -> str:
    """The fleet file's tables as the run TOML's ``[fleet]`` table."""
    return tomli_w.dumps({"fleet": tomllib.loads(fleet_text)})


def test_one_toml_describes_the_run_and_its_fleet(tmp_path, fleet_file) -> None:
    """A ``[fleet]`` table in the run's TOML is the fleet file's tables in the same file: the
    same run as ``[run] fleet = FILE``; both at once, or a bad key in it, are refused naming
    it."""
    run = '[run]\nsource = "daheng"\nduration_s = 30\n'
    one = tmp_path / "one.toml"
    one.write_text(run + inline(FLEET), encoding="utf-8")
    two = fleet_file.parent / "run.toml"
    two.write_text(run + 'fleet = "fleet.toml"\n', encoding="utf-8")
    a, b = read_run_config(one), read_run_config(two)
    assert dataclasses.replace(b, run=dataclasses.replace(b.run, fleet="")) == a
    assert run_fleet(one).robot_ids == run_fleet(two).robot_ids == [0, 1, 2] and run_fleet(None) is None
    both = tmp_path / "both.toml"
    both.write_text(run + 'fleet = "x.toml"\n' + inline(FLEET), encoding="utf-8")
    with pytest.raises(ConfigError, match=r"\[fleet\] and run\.fleet = .*x\.toml.*: a run has one fleet"):
        read_run_config(both)
    bad = tmp_path / "bad.toml"
    bad.write_text(run + inline(FLEET.replace('runner = "local"', 'runner = "local"\nsize = 3')), encoding="utf-8")
    with pytest.raises(ConfigError, match=r"\[fleet\]: unknown key hosts\[0\]\.size"):
        read_run_config(bad)


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"robots": 4}, r"run\.robots = 4: on a fleet it is the fleet file's \[\[robots\]\]"),
        ({"delay_s": 0.3}, r"run\.delay_s = 0\.3: on a fleet it is the rig's own"),
        ({"clock": "lockstep"}, r"run\.clock = 'lockstep': a fleet runs in realtime"),
        ({"source": None}, r"run\.source: a fleet run needs a frame source"),
    ],
)
def test_what_a_fleet_decides_is_refused_naming_the_key(fleet_file, overrides, message) -> None:
    given = {"fleet": str(fleet_file), "source": "daheng", **overrides}
    with pytest.raises(ConfigError, match=message):
        read_run_config(None, given)


def test_flock_run_refuses_what_only_the_other_rig_has(tmp_path, fleet_file) -> None:
    out = str(tmp_path / "out")
    r = flock("run", "--source", "daheng", "--out", out)
    assert r.returncode == 2 and "run.source = 'daheng': a frame source needs a fleet" in r.stderr
    r = flock("run", "--world-poses", "tcp://127.0.0.1:1", "--out", out)
    assert r.returncode == 2 and "only with --fleet" in r.stderr
    r = flock("run", "--fleet", str(fleet_file), "--source", "world", "--out", out)
    assert r.returncode == 2 and "--source world: needs --world-poses" in r.stderr
    assert not (tmp_path / "out").exists()


def _camera_only_log(
    folder: Path, n: int = 3, frames: int = 60, period_s: float = 0.05, emulated: bool = False
) -> None:
    """A fleet run's log as a real camera gives it: vision's poses of ``n`` robots milling on
    a circle, no true poses (NaN), no true yaw offsets, every robot acknowledging STOP.
    ``emulated``: the same as the emulated rig's log, the world's poses equal to vision's."""
    nan = np.full(n, np.nan)
    world = {"rig": "fleet", "fleet": "lab", "source": "daheng", "robot_ids": list(range(n)), "identities": [0, 4, 2]}
    yaw = [math.nan] * n
    if emulated:
        world, yaw = {"robots": n, "clock": "realtime"}, [0.0] * n
    with RunLog(folder / "log.bin") as log:
        log.write(start_record(1, n, "realtime", period_s, world, yaw, math.nan, 0.075, {}))
        log.write(ready_record(list(range(n))))
        t0 = time.monotonic_ns()
        for k in range(frames):
            a = 2 * np.pi * np.arange(n) / n + 0.05 * k
            xy = 0.4 * np.stack([np.cos(a), np.sin(a)], axis=1)

            class Truth:  # a real camera's: nothing known (the emulated world's: vision's poses)
                frame, scene_ns, wall_ns = k, int(k * period_s * 1e9), t0
                positions, headings, speeds = np.full((n, 2), np.nan), nan, nan
                if emulated:
                    positions, headings, speeds = xy, a + np.pi / 2, np.zeros(n)
                contacts = wall_contacts = 0

            class Track:
                xy_px, heading_rad = xy * 500 + 960, a + np.pi / 2
                status, confidence = np.ones(n, np.int64), np.ones(n)

            class Seen:
                state, xy_m, heading_m, timings_s, dropped = Track, xy, a + np.pi / 2, {}, None

            times = {x: t0 + k * 50_000_000 for x in ("snap", "render", "capture", "vision0", "vision", "publish")}
            rec = frame_record(k, k, Truth, times, Seen, [], [], None, None, n)
            rec["acks"] = [
                [i, k, times["capture"], 0, times["capture"] + 3_000_000, 0, 90, 40, STATE_DRIVING, "ok"]
                for i in range(n)
            ]
            log.write(rec)
        log.write(stop_record(time.monotonic_ns(), "done", list(range(n)), []))


def test_a_camera_only_fleet_run_says_what_it_lacks(tmp_path) -> None:
    """Without true poses the order metrics and contacts are vision's, there is no
    effective delay and no vision accuracy, every robot is stopped by its acknowledgement,
    and ``rig`` says so sentence by sentence."""
    _camera_only_log(tmp_path)
    cfg = RunConfig(run=RunSettings(robots=3, clock="realtime", frame_period_s=0.05))
    summary = write_outputs(tmp_path, cfg, {"stop_reason": "done"})
    rig = summary["rig"]
    assert rig["kind"] == "fleet" and rig["metrics_from"] == "vision's poses"
    assert not (rig["true_poses"] or rig["true_yaw_offsets"] or rig["bolts_final_state"])
    assert len(rig["only_on_the_emulated_rig"]) == 3 and "true poses" in rig["only_on_the_emulated_rig"][0]
    assert summary["M"] > 0.9 and summary["phase"] == "milling"  # the circle vision saw
    assert math.isnan(summary["effective_delay"]["measured_s"]) and summary["vision_accuracy"]["truth"] is False
    assert summary["all_stopped"] and summary["latency_ms"]["p50"] == pytest.approx(3.0)
    assert (tmp_path / "trajectories.png").exists() and (tmp_path / "trajectories.parquet").exists()
    assert json.loads((tmp_path / "summary.json").read_text())["rig"] == rig
    run = load_run(tmp_path)
    assert np.isnan(run.true_xy).all() and run.n == 3


def test_the_emulated_rigs_summary_says_what_a_fleet_lacks(tmp_path) -> None:
    """The same log from the emulated rig: true poses and yaw offsets known, ``rig`` names
    what only a fleet has; acknowledged STOPs alone do not count as stopped there (its BOLTs'
    final state does)."""
    _camera_only_log(tmp_path, emulated=True)
    cfg = RunConfig(run=RunSettings(robots=3, clock="realtime", frame_period_s=0.05))
    summary = write_outputs(tmp_path, cfg, {"stop_reason": "done"})
    rig = summary["rig"]
    assert rig["kind"] == "emulated" and rig["true_poses"] and rig["true_yaw_offsets"]
    assert "host agents" in rig["not_on_this_rig"][0] and "only_on_the_emulated_rig" not in rig
    assert summary["vision_accuracy"]["position_error_mm"]["max"] == pytest.approx(0.0, abs=1e-9)
    assert summary["phase"] == "milling" and not summary["all_stopped"]
