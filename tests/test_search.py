"""The reading search: scoring is balanced over target phases, and a short search runs end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from sim.search import ANCHOR_TARGETS, SUPPLEMENTED_TARGETS, mutate, random_candidate, run_search, score


def phases_where(fill) -> dict:
    return {
        "supplemented": [[fill(acc)] for _, acc in SUPPLEMENTED_TARGETS],
        "anchor": [[fill(acc)] for _, acc in ANCHOR_TARGETS],
    }


def test_score_is_balanced_over_target_phases() -> None:
    assert score(phases_where(lambda acc: acc[0])) == 1.0
    everything_swarms = score(phases_where(lambda acc: "swarming"))
    assert everything_swarms < 0.5  # a reading that only swarms is not "half right"
    mills_where_bistable = score(phases_where(lambda acc: "milling" if acc == ("bistable",) else acc[0]))
    assert 0.8 < mills_where_bistable < 1.0


def test_mutation_stays_in_the_search_space() -> None:
    rng = np.random.default_rng(0)
    parent = random_candidate(rng)
    for _ in range(50):
        child = mutate(rng, parent)
        assert set(child) == set(parent)
        assert 0.01 <= child["c_att"] <= 3.0 and 1.0 <= child["anchor_radius_a"] <= 40.0


def test_a_short_search_appends_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "search.jsonl"
    rows = run_search(out, generations=1, seed=3, duration_tu=10.0, seeds=1, workers=1, per_generation=2)
    assert len(rows) == 2 and len(out.read_text().splitlines()) == 2
    rows = run_search(out, generations=1, seed=4, duration_tu=10.0, seeds=1, workers=1, per_generation=2)
    assert len(rows) == 4
    first = json.loads(out.read_text().splitlines()[0])
    assert 0.0 <= first["score"] <= 1.0 and len(first["phases"]["supplemented"]) == len(SUPPLEMENTED_TARGETS)
