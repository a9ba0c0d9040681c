"""``flock campaign --sim``: the closed loop over a grid on the emulated rig, resumable, with the
experimental diagram compared with the simulated one.

CI: two gain points, one run each of 2 scene seconds with 3 robots (real processes: world,
simulated camera, vision, workers, spherov2, emulated BOLTs), 3 simulated runs per point.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from deploy.campaign.grid import CampaignSpec, majority_grid, run_config
from shared.errors import InputError

from clihelp import flock, flock_child

pytestmark = pytest.mark.rig

ARGS = [
    "--k-att",
    "0.07:0.25:2",
    "--k-par",
    "0.1",
    "--repeats",
    "1",
    "--duration",
    "2",
    "--robots",
    "3",
    "--sim-repeats",
    "3",
    "--sim",
]


def campaign(out: Path, *args: str):
    """As a shell runs it: a process whose runs are its children, not the test's."""
    return flock_child("campaign", *ARGS, "--out", str(out), *args, timeout_s=900)


def test_campaign_runs_the_loop_and_compares_with_the_simulator(tmp_path: Path) -> None:
    out = tmp_path / "campaign"
    proc = campaign(out, "--json")
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert 0.0 <= report["mse"] <= 100.0 and 0.0 <= report["phase_agreement"] <= 1.0
    assert report["runs"] == 2 and len(report["points"]) == 2
    # tau of the simulation comes from the delay the runs measured on the emulated rig (0.6 s)
    assert abs(report["effective_delay_s"]["median"] - 0.6) < 0.1, report["effective_delay_s"]
    assert report["tau_tu"] == pytest.approx(round(report["effective_delay_s"]["median"] / 0.25 / 0.1) * 0.1)
    # the experimental diagram holds exactly what the run folders measured
    exp = np.load(out / "experiment.npz")
    for i, k_att in enumerate((0.07, 0.25)):
        summary = json.loads((out / "runs" / f"{i:02d}_00_r0" / "summary.json").read_text())
        assert summary["k_att"] == pytest.approx(k_att) and summary["robots"] == 3
        assert exp["P"][i, 0, 0] == pytest.approx(summary["P"]) and exp["O"][i, 0, 0] == pytest.approx(summary["O"])
    assert (out / "comparison.png").stat().st_size > 10_000
    assert (out / "simulated" / "results.npz").exists()

    # resumable: a second call runs nothing again and gives the same comparison (in this
    # process: it starts no run, so it needs no process of its own)
    before = {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir() if p.is_dir()}
    again = flock("campaign", *ARGS, "--out", str(out), "--json")
    assert again.returncode == 0, again.stderr[-3000:]
    assert json.loads(again.stdout.strip().splitlines()[-1])["mse"] == pytest.approx(report["mse"])
    assert {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir() if p.is_dir()} == before

    # a different campaign in the same folder is refused, naming what differs
    other = flock("campaign", *ARGS[:-1], "--robots", "4", "--sim", "--out", str(out))
    assert other.returncode != 0 and "differs in robots" in other.stderr


def test_campaign_bad_input_is_named(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="--repeats 0"):
        CampaignSpec((0.1,), (0.1,), 0, 10.0, 4, 0, 3)
    with pytest.raises(InputError, match="--duration"):
        CampaignSpec((0.1,), (0.1,), 1, float("nan"), 4, 0, 3)
    proc = flock("campaign", "--out", str(tmp_path / "x"))
    assert proc.returncode == 2 and "exactly one of --sim" in proc.stderr
    for args, why in (
        (["--fleet", str(tmp_path / "f.toml")], "needs --source"),
        (["--fleet", str(tmp_path / "f.toml"), "--source", "world"], "needs --world-poses"),
        (["--fleet", str(tmp_path / "f.toml"), "--source", "daheng"], "no such fleet file"),
        (["--sim", "--fleet", str(tmp_path / "f.toml")], "exactly one of"),
    ):
        proc = flock("campaign", *args, "--out", str(tmp_path / "y"))
        assert proc.returncode == 2 and why in proc.stderr, (args, proc.stderr)
    spec = CampaignSpec((0.1, 0.2), (0.3,), 2, 10.0, 4, 5, 3)
    cfg = run_config(spec, 1, 0, 1)
    assert (cfg.run.k_att, cfg.run.k_par, cfg.run.seed, cfg.run.robots) == (0.2, 0.3, 6, 4)
    assert cfg.run.video_every == 0  # no video per run unless --video
    assert majority_grid(np.array([[[0, 2, 2]]])).tolist() == [[2]]
