"""``flock sim delay-scan``: milling <-> schooling switches counted on constructed series, and
the scan's table, summary and figure from a short real scan."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from shared.metrics import PhaseRule
from sim.delayscan import count_switches, labels

from clihelp import flock


def test_switches_skip_the_samples_labelled_neither():
    # school, a passage through neither, mill, school again: two switches
    assert count_switches(np.array([1, 1, 0, 0, 2, 2, 2, 0, 1], dtype=np.int8)) == 2
    assert count_switches(np.array([2, 2, 0, 2, 0, 2], dtype=np.int8)) == 0  # a mill that wobbles
    assert count_switches(np.array([0, 0, 0], dtype=np.int8)) == 0
    assert count_switches(np.array([], dtype=np.int8)) == 0


def test_labels_follow_the_phase_rule_on_a_constructed_run():
    # 100 a/U schooling (P 0.9, M 0.1), 100 a/U swarming, 100 a/U milling, sampled every 1 a/U;
    # the rule's 10 a/U moving average blurs only the samples near each change
    P = np.r_[np.full(100, 0.9), np.full(100, 0.2), np.full(100, 0.1)]
    M = np.r_[np.full(100, 0.1), np.full(100, 0.2), np.full(100, 0.9)]
    got = labels(P, M, 1.0, PhaseRule())
    assert (got[:90] == 1).all() and (got[110:190] == 0).all() and (got[210:] == 2).all()
    assert count_switches(got) == 1


def test_a_short_scan_writes_its_table_summary_and_figure(tmp_path: Path):
    out = tmp_path / "scan"
    res = flock(
        "sim", "delay-scan", "--taus", "0,1.2", "--repeats", "3", "--time", "300", "--window", "200",
        "--workers", "1", "--out", str(out), "--json",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads(res.stdout)
    assert summary == json.loads((out / "delay_scan.json").read_text())
    rows = pq.read_table(out / "delay_scan.parquet").to_pylist()
    assert len(rows) == 2 * 3 and sorted({r["tau"] for r in rows}) == [0.0, 1.2]
    for key, s in summary.items():
        runs = [r for r in rows if r["tau"] == s["tau"]]
        assert key == f"{s['tau']:g}" and s["runs"] == 3
        assert s["counts"] == {p: n for p in s["counts"] if (n := [r["phase"] for r in runs].count(p))}
        assert s["bistable_within_runs"] == sum(r["phase"] == "bistable" for r in runs)
        assert s["switches_per_1000_tu"] == pytest.approx(np.mean([1000 * r["switches"] / 300 for r in runs]))
        assert s["collisions_whole_run"] == pytest.approx(np.mean([r["collisions_whole_run"] for r in runs]))
        for r in runs:
            assert r["schooling_fraction"] + r["milling_fraction"] + r["neither_fraction"] == pytest.approx(1.0)
            assert 0.0 <= r["collisions"] <= 1.0 and 0.0 <= r["collisions_whole_run"] <= 1.0
    # run r is the same generator at every delay: at tau 0 and 1.2 the runs differ only by the delay
    assert [r["run"] for r in rows] == [0, 1, 2, 0, 1, 2]
    assert (out / "delay_scan.png").stat().st_size > 10_000
    assert (out / "delay_scan.csv").read_text().splitlines()[0].startswith("tau,k_att,k_par,seed,run,phase")


def test_a_delay_that_is_not_whole_steps_is_refused_naming_the_option(tmp_path: Path):
    res = flock("sim", "delay-scan", "--taus", "0,0.05", "--repeats", "1", "--time", "50", "--window", "20",
                "--out", str(tmp_path / "x"))  # fmt: skip
    assert res.returncode == 2 and "--taus" in res.stderr
    res = flock("sim", "delay-scan", "--taus", "0,a", "--out", str(tmp_path / "y"))
    assert res.returncode == 2 and "--taus" in res.stderr
