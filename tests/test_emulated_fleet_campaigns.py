"""Campaigns and calibrations on an emulated fleet (a fleet file whose adapters are
``relay = "world"``): ``flock campaign --fleet F`` and ``flock calibrate delay|yaw|colours
--fleet F`` run on the emulated rig as ``--sim`` does, with the fleet's robots, palette, arena
and loop, so one file serves either rig; the options of a real fleet's rig are refused, naming
the option."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import os
import tomllib
from pathlib import Path

import pytest

from deploy.campaign.fleet import FleetCampaignRig, fleet_run_config
from deploy.campaign.grid import CampaignSpec, emulated_campaign_config, run_config
from deploy.fleet.plan import load_fleet
from deploy.run.config import emulated_run_config
from shared.errors import ConfigError

from clihelp import flock, flock_child

PALETTE = [[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 0, 255]]

FLEET = f"""name = "emulated"
[administrator]
host = "local"
address = "127.0.0.1"
[[hosts]]
name = "local"
address = "127.0.0.1"
runner = "local"
adapters = [{{ name = "world0", relay = "world" }}]
[[robots]]
name = "SB-E000"
[[robots]]
name = "SB-E001"
[[robots]]
name = "SB-E002"
[palette]
colours = {json.dumps(PALETTE)}
[arena]
half_m = 1.1
[loop]
frame_period_s = 0.05
seed = 4
[loop.model]
k_att = 0.07
k_par = 0.16
"""

REAL = FLEET.replace('relay = "world"', 'relay = ""')


@pytest.fixture()
def fleet_file(tmp_path: Path) -> Path:
    path = tmp_path / "fleet.toml"
    path.write_text(FLEET, encoding="utf-8")
    return path


def _fleet_form(cfg) -> None:
    """``cfg`` is the fleet's rig: its robots, palette, arena and frame period."""
    assert cfg.run.robots == 3 and cfg.world.robots == 3
    assert [list(c) for c in cfg.admin.palette.colours] == PALETTE
    assert cfg.world.arena_half_m == 1.1 and cfg.run.frame_period_s == 0.05


def test_a_campaign_run_on_an_emulated_fleet_is_the_fleets_rig(fleet_file: Path) -> None:
    cfg = emulated_run_config(fleet_file)
    _fleet_form(cfg)
    assert cfg.run.seed == 4 and cfg.run.fleet == ""
    # each run of the campaign: the fleet's rig with the point's gains and the repeat's seed
    again, text = emulated_campaign_config(fleet_file)
    assert again == cfg
    spec = CampaignSpec((0.1, 0.2), (0.3,), 2, 5.0, cfg.run.robots, 7, 2, text)
    run = run_config(spec, 1, 0, 1)
    _fleet_form(run)
    assert (run.run.k_att, run.run.k_par, run.run.seed, run.run.duration_s) == (0.2, 0.3, 8, 5.0)
    assert run.loop.model.k_att == 0.2 and run.run.video_every == 0  # no video unless --video
    assert run_config(CampaignSpec((0.1,), (0.3,), 1, 5.0, 3, 7, 2, text, keep_video=True), 0, 0, 0).run.video_every
    # a real fleet's file is no emulated rig; a file without a fleet neither
    real = fleet_file.with_name("real.toml")
    real.write_text(REAL, encoding="utf-8")
    assert emulated_run_config(real) is None
    plain = fleet_file.with_name("run.toml")
    plain.write_text("[run]\nrobots = 3\n", encoding="utf-8")
    assert emulated_run_config(plain) is None


def test_the_real_rigs_options_are_refused_on_an_emulated_fleet(fleet_file: Path, tmp_path: Path) -> None:
    out = str(tmp_path / "c")
    for args, why in (
        (["--source", "daheng"], "--source: "),
        (["--world-poses", "tcp://127.0.0.1:1"], "--world-poses: "),
    ):
        proc = flock("campaign", "--fleet", str(fleet_file), *args, "--out", out)
        assert proc.returncode == 2 and why in proc.stderr and "emulated world's" in proc.stderr, proc.stderr
    for what in ("delay", "yaw", "colours"):
        extra = ["--out", str(tmp_path / "m.json")] if what == "colours" else []
        proc = flock("calibrate", what, "--fleet", str(fleet_file), "--source", "world", *extra)
        assert proc.returncode == 2 and f"flock calibrate {what} --source" in proc.stderr, proc.stderr
    real = tmp_path / "real.toml"
    real.write_text(REAL + '\n[run]\nclock = "realtime"\n', encoding="utf-8")
    proc = flock("campaign", "--sim", "--config", str(real), "--out", out)
    assert proc.returncode == 2 and "run the campaign on them with --fleet" in proc.stderr, proc.stderr
    # a real fleet still goes to deploy up's path, which wants its frame source
    real_fleet = tmp_path / "real-fleet.toml"
    real_fleet.write_text(REAL, encoding="utf-8")
    proc = flock("campaign", "--fleet", str(real_fleet), "--out", out)
    assert proc.returncode == 2 and "needs --source" in proc.stderr, proc.stderr


CAMPAIGN = ["--k-att", "0.1", "--k-par", "0.2", "--repeats", "1", "--duration", "3", "--sim-repeats", "2"]


@pytest.fixture(scope="module")
def on_the_fleet(tmp_path_factory) -> dict:
    """``flock campaign --fleet F`` and ``flock calibrate colours --fleet F`` on one emulated
    fleet, at once (the campaign runs in lockstep, the colours wait on still robots; each as a
    shell runs it, its rig its children): ``"fleet"``, ``"base"`` (the folder both write in),
    and each command's completed process."""
    base = tmp_path_factory.mktemp("on-the-fleet")
    fleet = base / "fleet.toml"
    fleet.write_text(FLEET, encoding="utf-8")
    env = dict(os.environ, VISFLOCK_LOCK_DIR=str(tmp_path_factory.mktemp("locks")))
    commands = {
        "campaign": ["campaign", "--fleet", str(fleet), *CAMPAIGN, "--out", str(base / "campaign"), "--json"],
        "colours": ["calibrate", "colours", "--fleet", str(fleet), "--frames", "2", "--out", str(base / "model.json"),
                    "--run-folder", str(base / "colours"), "--json"],
    }  # fmt: skip
    with concurrent.futures.ThreadPoolExecutor(len(commands)) as pool:
        done = {name: pool.submit(flock_child, *argv, timeout_s=600, env=env) for name, argv in commands.items()}
        return {"fleet": fleet, "base": base, **{name: future.result() for name, future in done.items()}}


@pytest.mark.rig
def test_flock_campaign_fleet_on_an_emulated_fleet_writes_its_run_folders(on_the_fleet: dict) -> None:
    fleet_file, out, args = on_the_fleet["fleet"], on_the_fleet["base"] / "campaign", CAMPAIGN
    proc = on_the_fleet["campaign"]
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["runs"] == 1
    folder = out / "runs" / "00_00_r0"
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["complete"] and summary["robots"] == 3 and summary["k_att"] == pytest.approx(0.1)
    written = tomllib.loads((folder / "config.toml").read_text())
    assert written["world"]["arena_half_m"] == 1.1 and written["admin"]["palette"]["colours"] == PALETTE
    assert written["run"]["frame_period_s"] == 0.05 and written["run"]["seed"] == 0
    # the same campaign given as --sim --config of the same file is the same campaign (resumes:
    # it starts no run, so in this process)
    again = flock("campaign", "--sim", "--config", str(fleet_file), *args, "--out", str(out), "--json")
    assert again.returncode == 0, again.stderr[-3000:]


@pytest.mark.rig
def test_flock_calibrate_delay_fleet_on_an_emulated_fleet(fleet_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "delay"
    proc = flock_child(
        "calibrate", "delay", "--fleet", str(fleet_file), "--steps", "1", "--period", "1.5", "--out", str(out), "--json"
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["configured_delay_s"] == 0.6 and report["overall"]["n"] >= 2
    assert sorted(report["per_robot"]) == ["0", "1", "2"]
    written = tomllib.loads((out / "config.toml").read_text())
    assert written["run"]["robots"] == 3 and written["admin"]["palette"]["colours"] == PALETTE
    assert json.loads((out / "summary.json").read_text())["rig"]["kind"] != "fleet"


def test_a_fleet_campaigns_live_view_is_its_configurations(tmp_path: Path) -> None:
    """A campaign on a real fleet follows its configuration's ``[live]`` (as ``flock run
    --config C --fleet F``), the fleet file's without one."""
    real = tmp_path / "real.toml"
    real.write_text(REAL + "[live]\nport = 8123\n", encoding="utf-8")
    fleet = load_fleet(real)
    spec = CampaignSpec((0.1,), (0.3,), 1, 5.0, 3, 0, 2)
    rig = FleetCampaignRig(real, "daheng")
    assert fleet_run_config(spec, rig, fleet, 0, 0).live.port == 8123  # the fleet's
    config = tmp_path / "campaign.toml"
    config.write_text("[live]\nport = 8124\nupdate_hz = 2.0\n[run]\nvideo_every = 3\n", encoding="utf-8")
    cfg = fleet_run_config(spec, dataclasses.replace(rig, config=config), fleet, 0, 0)
    assert (cfg.live.port, cfg.live.update_hz, cfg.run.video_every) == (8124, 2.0, 3)
    assert (cfg.run.k_att, cfg.run.source, cfg.run.robots) == (0.1, "daheng", 3)
    config.write_text(f'[run]\nfleet = "{real}"\n', encoding="utf-8")
    with pytest.raises(ConfigError, match="run.fleet: a fleet campaign's fleet is --fleet's"):
        fleet_run_config(spec, dataclasses.replace(rig, config=config), fleet, 0, 0)


@pytest.mark.rig
def test_flock_calibrate_colours_on_an_emulated_fleet_writes_its_run_folder(on_the_fleet: dict) -> None:
    """``--run-folder DIR``: the files delay's and yaw's ``--out`` write, ``calibration.json``
    named in the folder's README by the run's own list; ``flock replay`` runs on it."""
    folder, model = on_the_fleet["base"] / "colours", on_the_fleet["base"] / "model.json"
    proc = on_the_fleet["colours"]
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["located"] == [0, 1, 2] and report["colours"] == PALETTE and model.is_file()
    assert {"calibration.json", "camera", "config.toml", "log.bin", "run.log", "summary.json", "video.avi"} <= {
        p.name for p in folder.iterdir()
    }
    written = json.loads((folder / "calibration.json").read_text())
    assert written["pooled"] == report["pooled"] and written["run_folder"] == str(folder)
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["calibration"] == "colours" and summary["complete"]
    assert "| `calibration.json` | the calibration's report" in (folder / "README.md").read_text()
    assert flock("replay", str(folder)).returncode == 0
