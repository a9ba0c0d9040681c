"""The study's two rule sets (``sim.reproduction``: ``strict`` and ``paper-text``) on constructed
runs whose verdicts are known by hand, and one reduced real study that scores both from the
same runs."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from shared.errors import InputError
from sim.reproduction import (
    CLAIMS,
    RULE_SETS,
    bistable_across_runs,
    claims_markdown,
    collisions_per_phase,
    paper_phases,
    paper_point_phase,
    phase_of_means,
    reference_point_paper,
    score_all,
    score_claims,
    summarise_reference_runs,
)
from sim.sweep import PHASE_CODES

from clihelp import flock

# Window means a run of each phase typically has (P, M).
TYPICAL = {"swarming": (0.1, 0.1), "schooling": (0.9, 0.1), "milling": (0.1, 0.8), "bistable": (0.5, 0.4)}


def runs_of(
    phases: list[str], collisions: float = 0.3, whole: float = 0.1, means: dict[str, tuple[float, float]] | None = None
) -> list[dict]:
    means = {**TYPICAL, **(means or {})}
    return [
        {"phase": p, "P": means[p][0], "M": means[p][1], "O": 0.2, "collisions": collisions, "collisions_whole": whole}
        for p in phases
    ]


def grid(phases: list[list[list[str]]], opacity: float = 0.2) -> dict:
    """Sweep arrays ``(n_att, n_par, R)`` over [0, 0.3]^2 from each run's phase (P, M typical)."""
    codes = np.array([[[PHASE_CODES[p] for p in point] for point in row] for row in phases])
    P = np.vectorize(lambda p: TYPICAL[p][0])(np.array(phases))
    M = np.vectorize(lambda p: TYPICAL[p][1])(np.array(phases))
    n_att, n_par = codes.shape[:2]
    return {
        "phase": codes,
        "P": P,
        "M": M,
        "O": np.full(codes.shape, opacity),
        "k_att": np.linspace(0.0, 0.3, n_att),
        "k_par": np.linspace(0.0, 0.3, n_par),
    }


def uniform_panels(phase: str = "swarming") -> dict:
    return {v: grid([[[phase] * 3] * 2] * 2) for v in ("original", "avoidance", "anchor", "supplemented")}


def refs_of(**runs: list[dict]) -> dict:
    base = {name: runs_of(["swarming"] * 10) for name in ("swarming", "bistable", "milling")}
    return {name: summarise_reference_runs(r) for name, r in {**base, **runs}.items()}


def verdict(rows: list[dict], key: str) -> tuple[float | None, bool]:
    row = next(r for r in rows if r["key"] == key)
    return row["value"], row["pass"]


def test_six_milling_runs_of_ten_fail_the_90_percent_rule_and_pass_the_majority() -> None:
    refs = refs_of(milling=runs_of(["milling"] * 6 + ["swarming"] * 4))
    # mean M = 0.6 * 0.8 + 0.4 * 0.1 = 0.52 > 0.5: the diagram's colour is milling too
    assert verdict(score_claims(uniform_panels(), refs, "strict"), "ref_milling") == (0.6, False)
    assert verdict(score_claims(uniform_panels(), refs, "paper-text"), "ref_milling") == (0.6, True)


def test_the_mean_and_the_majority_must_both_name_the_phase() -> None:
    # most runs mill, but weakly: the mean M over runs (0.6 * 0.55 = 0.33) is in the swarming region
    weak = ["milling"] * 6 + ["swarming"] * 4
    weak_means = {"milling": (0.1, 0.55), "swarming": (0.1, 0.0)}
    P = [weak_means[p][0] for p in weak]
    M = [weak_means[p][1] for p in weak]
    assert phase_of_means(float(np.mean(P)), float(np.mean(M))) == "swarming"
    assert reference_point_paper("milling", weak, P, M) == (0.6, False)
    # the converse: four strong mills lift the mean M (0.4 * 0.95 + 0.6 * 0.3 = 0.56) over 0.5
    # while most runs swarm
    strong = ["milling"] * 4 + ["swarming"] * 6
    strong_means = {"milling": (0.1, 0.95), "swarming": (0.1, 0.3)}
    P = [strong_means[p][0] for p in strong]
    M = [strong_means[p][1] for p in strong]
    assert paper_point_phase(strong, P, M) == "milling"
    assert reference_point_paper("milling", strong, P, M) == (0.4, False)
    refs = refs_of(milling=runs_of(strong, means=strong_means))
    assert verdict(score_claims(uniform_panels(), refs, "paper-text"), "ref_milling") == (0.4, False)


def test_phase_of_means_follows_the_threshold() -> None:
    assert phase_of_means(0.9, 0.1) == "schooling"
    assert phase_of_means(0.1, 0.9) == "milling"
    assert phase_of_means(0.4, 0.4) == "swarming"
    assert phase_of_means(0.8, 0.6) == "schooling" and phase_of_means(0.6, 0.8) == "milling"
    with pytest.raises(InputError):
        phase_of_means(float("nan"), 0.1)


def test_four_milling_and_five_schooling_runs_are_bistable_across_runs() -> None:
    phases = ["milling"] * 4 + ["schooling"] * 5 + ["swarming"]
    assert bistable_across_runs(phases)
    assert not bistable_across_runs(["milling"] + ["schooling"] * 9)  # one mill in ten: 10 % < 20 %
    assert not bistable_across_runs(["milling"] * 5 + ["swarming"] * 5)
    P = [TYPICAL[p][0] for p in phases]
    M = [TYPICAL[p][1] for p in phases]
    assert paper_point_phase(phases, P, M) == "bistable"
    assert reference_point_paper("bistable", phases, P, M) == (0.4, True)
    refs = refs_of(bistable=runs_of(phases))
    assert verdict(score_claims(uniform_panels(), refs, "strict"), "ref_bistable") == (0.0, False)
    assert verdict(score_claims(uniform_panels(), refs, "paper-text"), "ref_bistable") == (0.4, True)
    # the within-run rule stays in the paper-text set: most runs oscillating is bistable
    within = ["bistable"] * 6 + ["schooling"] * 4
    assert reference_point_paper("bistable", within, [0.5] * 10, [0.4] * 10) == (0.6, True)
    with pytest.raises(InputError):
        bistable_across_runs([])


def test_a_grid_point_is_bistable_across_its_runs_only_under_the_paper_text() -> None:
    # supplemented panel 2 x 2 over [0, 0.3]^2: the k_att = 0 column (k_par = 0.3 > 0.08) is the
    # low-attraction strip; its point has one milling and two schooling runs
    supp = grid([[["swarming"] * 3, ["milling", "schooling", "schooling"]], [["swarming"] * 3] * 2])
    assert paper_phases(supp)[0, 1] == PHASE_CODES["bistable"]
    panels = {**uniform_panels(), "supplemented": supp}
    refs = refs_of()
    assert verdict(score_claims(panels, refs, "strict"), "low_att_bistable") == (0.0, False)
    assert verdict(score_claims(panels, refs, "paper-text"), "low_att_bistable") == (1.0, True)


def test_collisions_per_phase_are_whole_runs_one_value_per_phase() -> None:
    whole = {"swarming": [0.1, 0.2], "bistable": [0.3, 0.1], "milling": [0.05, 0.07]}
    got = collisions_per_phase(whole)
    assert got == pytest.approx({"swarming": 0.15, "bistable": 0.2, "milling": 0.06})
    with pytest.raises(InputError):
        collisions_per_phase({"milling": [1.5]})
    with pytest.raises(InputError):
        collisions_per_phase({"milling": []})
    # windows pooled (strict) collide 30 % of the time; whole runs as above (paper-text)
    refs = refs_of(
        **{
            name: [
                *runs_of(["swarming"], collisions=0.3, whole=w[0]),
                *runs_of(["swarming"], collisions=0.3, whole=w[1]),
            ]
            for name, w in whole.items()
        }
    )
    strict = score_claims(uniform_panels(), refs, "strict")
    paper = score_claims(uniform_panels(), refs, "paper-text")
    assert verdict(strict, "collisions_overall") == (0.3, False)
    assert verdict(strict, "collisions_milling") == (0.3, False)
    assert verdict(paper, "collisions_overall") == (pytest.approx(0.137, abs=1e-3), True)  # (0.15 + 0.2 + 0.06) / 3
    assert verdict(paper, "collisions_milling") == (0.06, True)


def test_every_claim_is_scored_under_both_rule_sets_with_the_papers_words() -> None:
    claims = score_all(uniform_panels(), refs_of())
    assert tuple(claims) == RULE_SETS == ("strict", "paper-text")
    for rows in claims.values():
        assert [r["key"] for r in rows] == [c.key for c in CLAIMS] and len(rows) == 16
        assert all(r["words"] and r["rule"] and isinstance(r["pass"], bool) for r in rows)
    text = claims_markdown(claims)
    assert sum(line.startswith("| ") for line in text.splitlines()) == 1 + 16  # the header, a row per claim
    strict_n = sum(r["pass"] for r in claims["strict"])
    paper_n = sum(r["pass"] for r in claims["paper-text"])
    assert f"strict: {strict_n} of 16 claims pass; paper-text: {paper_n} of 16." in text
    with pytest.raises(InputError):
        score_claims(uniform_panels(), refs_of(), "lenient")


@pytest.mark.timeout(300)
def test_a_reduced_study_scores_both_rule_sets_from_the_same_runs(tmp_path: Path) -> None:
    out = tmp_path / "study"
    result = flock(
        "sim",
        "study",
        "--out",
        str(out),
        "--json",
        "--k-att",
        "0.05:0.25:2",
        "--k-par",
        "0.05:0.25:2",
        "--repeats",
        "1",
        "--time",
        "300",
        "--window",
        "300",
        "--ref-repeats",
        "3",
        "--ref-time",
        "600",
        "--workers",
        "1",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(result.stdout)
    assert set(report["claims"]) == {"strict", "paper-text"}
    assert set(report["passed"]) == {"strict", "paper-text"} and report["total"] == 16
    for rules, rows in report["claims"].items():
        assert len(rows) == 16 and report["passed"][rules] == sum(r["pass"] for r in rows)
    assert report == json.loads((out / "claims.json").read_text())
    for name, ref in report["reference_points"].items():
        # the strict counts and the paper-text per-run series are the same three runs
        assert ref["runs"] == 3 and len(ref["run_phases"]) == len(ref["run_P"]) == 3
        assert ref["counts"] == {p: ref["run_phases"].count(p) for p in set(ref["run_phases"])}
        assert ref["M"] == pytest.approx(np.mean(ref["run_M"]))
        assert report["collisions_per_phase_whole_run"][name] == pytest.approx(np.mean(ref["run_collisions_whole"]))
        strict_value = next(r["value"] for r in report["claims"]["strict"] if r["key"] == f"ref_{name}")
        assert strict_value == round(ref["counts"].get(name, 0) / 3, 3)
    md = (out / "claims.md").read_text()
    assert (
        f"strict: {report['passed']['strict']} of 16 claims pass; paper-text: {report['passed']['paper-text']} of 16."
        in md
    )
    # the study's runs in long form: every panel's runs, and every reference-point run at both dt
    panels = pq.read_table(out / "runs.parquet")
    assert panels.num_rows == 4 * 2 * 2 and set(panels.column("variant").to_pylist()) == {
        "original",
        "avoidance",
        "anchor",
        "supplemented",
    }
    refs = pq.read_table(out / "reference_runs.parquet").to_pylist()
    dts = sorted({row["dt"] for row in refs})
    assert len(refs) == 3 * 3 * 2 and len(dts) == 2 and dts[0] == pytest.approx(dts[1] / 2)
    for name, ref in report["reference_points"].items():
        rows = sorted((row for row in refs if row["point"] == name and row["dt"] == dts[1]), key=lambda r: r["run"])
        assert [row["phase"] for row in rows] == ref["run_phases"]
        assert [row["P"] for row in rows] == ref["run_P"] and [row["M"] for row in rows] == ref["run_M"]
        assert np.mean([row["collisions"] for row in rows]) == pytest.approx(ref["collisions"])
        half = [row for row in refs if row["point"] == name and row["dt"] == dts[0]]
        assert sorted(Counter(row["phase"] for row in half).items()) == sorted(
            report["reference_points_half_dt"][name]["counts"].items()
        )
    assert (out / "reference_runs.csv").read_text().splitlines()[0].startswith("point,k_att,k_par,dt,seed,run,P,M,O")
