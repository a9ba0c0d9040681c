"""The sweep's long-form table (runs.csv, runs.parquet): one row per run, the NPZ's numbers."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from shared.metrics import PHASES
from shared.model.params import interpretation, with_variant
from sim.config import SimConfig
from sim.sweep import RUN_COLUMNS, SweepSpec, load_results, parse_axis, run_sweep
from tests.clihelp import flock

GRID_OF = {"collisions": "collision_fraction"}
NUMBERS = ("P", "M", "O", "collisions", "collision_agents", "schooling_fraction", "milling_fraction")


def spec() -> SweepSpec:
    params = with_variant(interpretation(), "supplemented")
    cfg = SimConfig(duration_tu=30.0, window_tu=15.0)
    return SweepSpec(
        parse_axis("--k-att", "0.05:0.25:3"),
        parse_axis("--k-par", "0.05:0.2:2"),
        3,
        7,
        params,
        cfg,
        {"variant": "supplemented", "interpretation": "efference"},
    )


def test_the_tables_rows_are_the_npz_grids(tmp_path: Path) -> None:
    s = spec()
    run_sweep(s, tmp_path, workers=1)
    _, grids = load_results(tmp_path)
    table = pq.read_table(tmp_path / "runs.parquet")
    assert table.column_names == [name for name, _, _ in RUN_COLUMNS]
    assert table.num_rows == 3 * 2 * 3
    assert json.loads(table.schema.metadata[b"sweep_json"]) == s.to_json()
    assert table.schema.field("tau").metadata[b"description"] == b"delay, a/U"
    rows = table.to_pylist()
    with (tmp_path / "runs.csv").open(encoding="utf-8", newline="") as fh:
        csv_rows = list(csv.DictReader(fh))
    assert len(csv_rows) == len(rows)
    seen = set()
    for row, text in zip(rows, csv_rows):
        i, j, r = row["i_att"], row["j_par"], row["run"]
        seen.add((i, j, r))
        assert row["k_att"] == grids["k_att"][i] and row["k_par"] == grids["k_par"][j]
        assert row["seed"] == 7 and row["variant"] == "supplemented" and row["tau"] == s.params.delay_tu
        assert row["phase"] == PHASES[int(grids["phase"][i, j, r])]
        for name in NUMBERS:
            assert row[name] == grids[GRID_OF.get(name, name)][i, j, r], name
            assert float(text[name]) == row[name], name  # the CSV's text round-trips exactly
        assert text["phase"] == row["phase"] and int(text["run"]) == r
    assert seen == {(i, j, r) for i in range(3) for j in range(2) for r in range(3)}
    # not every run the same, or the check above would not tell rows apart
    assert len({row["P"] for row in rows}) > 1


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600)])
def test_the_tables_follow_the_users_umask(tmp_path: Path, umask: int, mode: int) -> None:
    old = os.umask(umask)
    try:
        run_sweep(
            SweepSpec(
                (0.1,),
                (0.1,),
                1,
                0,
                with_variant(interpretation(), "supplemented"),
                SimConfig(duration_tu=10.0, window_tu=5.0),
            ),
            tmp_path,
            workers=1,
        )
    finally:
        os.umask(old)
    for name in ("runs.csv", "runs.parquet"):
        assert (tmp_path / name).stat().st_mode & 0o777 == mode
    assert not list(tmp_path.glob("*.tmp"))


def test_flock_sim_sweep_writes_the_table_beside_the_npz(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    result = flock(
        "sim",
        "sweep",
        "--k-att",
        "0.1:0.2:2",
        "--k-par",
        "0.1",
        "--repeats",
        "2",
        "--time",
        "20",
        "--window",
        "10",
        "--workers",
        "1",
        "--out",
        str(out),
    )
    assert result.returncode == 0, result.stderr
    table = pq.read_table(out / "runs.parquet")
    _, grids = load_results(out)
    assert table.num_rows == grids["P"].size == 4
    np.testing.assert_array_equal(np.asarray(table.column("P")), grids["P"].ravel())


def test_every_panels_runs_in_one_table(tmp_path: Path) -> None:
    out = tmp_path / "all"
    result = flock(
        "sim",
        "sweep",
        "--variant",
        "all",
        "--k-att",
        "0.1",
        "--k-par",
        "0.1:0.2:2",
        "--repeats",
        "1",
        "--time",
        "20",
        "--window",
        "10",
        "--workers",
        "1",
        "--out",
        str(out),
    )
    assert result.returncode == 0, result.stderr
    table = pq.read_table(out / "runs.parquet")
    variants = table.column("variant").to_pylist()
    assert sorted(set(variants)) == sorted(p.name for p in out.iterdir() if p.is_dir())
    assert len(variants) == 4 * 2
    assert len(json.loads(table.schema.metadata[b"sweeps_json"])) == 4
    for variant in set(variants):
        own = pq.read_table(out / variant / "runs.parquet")
        rows = [r for r in table.to_pylist() if r["variant"] == variant]
        assert rows == own.to_pylist()
