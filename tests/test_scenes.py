"""``flock sim scenes``: every future-work scene runs, is measured and drawn; bad input is
refused naming the option."""

from __future__ import annotations

import json

import numpy as np
import pytest

from shared.errors import InputError
from sim.scenes import run_scenes, scenes

from clihelp import flock


def test_every_scene_runs_and_is_drawn(tmp_path):
    report = run_scenes(0.07, 0.16, seeds=2, time_tu=60.0, robots=6, out=tmp_path)
    names = [s.name for s in scenes(60.0)]
    assert list(report["scenes"]) == names
    for name in names:
        r = report["scenes"][name]
        assert sum(r["phases"].values()) == 2 and len(r["runs"]) == 2
        assert all(np.isfinite(r[k]) for k in ("P", "M", "O", "collisions", "anchor_distance_a"))
        assert (tmp_path / f"scene-{name}.png").stat().st_size > 10_000
    assert (tmp_path / "scenes.png").stat().st_size > 10_000
    saved = json.loads((tmp_path / "scenes.json").read_text())
    assert saved["scenes"]["guard"]["anchor"]["motion"] == "guard"
    # a guard dog stays near the flock it patrols (15 a, catching up at 2 U)
    assert saved["scenes"]["guard"]["anchor_distance_a"] < 25.0


def test_the_same_seed_gives_the_same_numbers(tmp_path):
    a = run_scenes(0.25, 0.04, 1, 60.0, 5, tmp_path / "a", only=["guard", "blind"], seed=3)
    b = run_scenes(0.25, 0.04, 1, 60.0, 5, tmp_path / "b", only=["guard", "blind"], seed=3)
    assert a["scenes"] == b["scenes"] and list(a["scenes"]) == ["guard", "blind"]


def test_bad_input_names_the_option(tmp_path):
    with pytest.raises(InputError, match="--only 'nope'"):
        run_scenes(0.07, 0.16, 1, 60.0, 5, tmp_path, only=["nope"])
    with pytest.raises(InputError, match="--seeds 0"):
        run_scenes(0.07, 0.16, 0, 60.0, 5, tmp_path)
    with pytest.raises(InputError, match="--time"):
        run_scenes(0.07, 0.16, 1, 10.0, 5, tmp_path)
    r = flock("sim", "scenes", "--only", "nope", "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "--only 'nope'" in r.stderr
