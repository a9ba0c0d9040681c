"""The reproduction study (``flock sim study``) on the project's default reading.

CI runs a reduced but real study: a 3 x 3 grid of every panel, one run per point, short runs,
four seeds of T = 2000 at each reference point and the same seeds at dt / 2. It checks the study's
outputs and the two reference results the default reading (``efference``) reproduces (swarming
at (0.25, 0.04) and milling at (0.07, 0.16): 10 of 10 seeds each at T = 5000 in
docs/explanations/reproduction.md; at T = 2000 a mill has not always formed, so three of four seeds are
asked for), and that halving dt does not change them.

``--runslow`` runs the study of docs/explanations/reproduction.md at reduced resolution (6 x 6, two runs per
point, T = 2000; ten seeds of T = 5000 at the reference points) and asserts the claims that
study found reproduced. The claims it did not reproduce are not asserted either way: they are
reported in docs/explanations/reproduction.md with their measured values.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from clihelp import flock


def study(out: Path, *args: str) -> dict:
    """``flock sim study`` in this process: no interpreter start-up, and no pool's (the study's
    numbers are the same on any number of workers: test_sweep's one or two workers and Dask)
    unless ``args`` asks for one."""
    code, stdout, stderr = flock("sim", "study", "--out", str(out), "--json", *args)
    assert code == 0, stderr[-3000:]
    return json.loads(stdout)


def test_reduced_study_of_the_default_reading(tmp_path: Path) -> None:
    report = study(
        tmp_path / "study",
        "--k-att",
        "0.05:0.25:3",
        "--k-par",
        "0.05:0.25:3",
        "--repeats",
        "1",
        "--time",
        "600",
        "--window",
        "300",
        "--ref-repeats",
        "4",
        "--ref-time",
        "2000",
        "--workers",
        "1",
    )
    assert report["label"] == "efference"
    assert report["total"] == 16 and set(report["claims"]) == {"strict", "paper-text"}
    for rules, rows in report["claims"].items():
        assert len(rows) == 16 and report["passed"][rules] == sum(row["pass"] for row in rows)
        for row in rows:
            assert isinstance(row["pass"], bool) and row["claim"] and row["rule"]
    assert (tmp_path / "study" / "phase_diagrams.png").stat().st_size > 10_000
    assert (tmp_path / "study" / "claims.md").read_text().count(": pass |") == sum(report["passed"].values())
    refs, half = report["reference_points"], report["reference_points_half_dt"]
    assert refs["swarming"]["counts"] == {"swarming": 4}, refs
    assert half["swarming"]["counts"] == {"swarming": 4}, half
    assert refs["milling"]["counts"].get("milling", 0) >= 3, refs
    assert half["milling"]["counts"].get("milling", 0) >= 3, half
    assert set(refs) == {"swarming", "bistable", "milling"} and all(r["runs"] == 4 for r in refs.values())


def test_the_default_reading_mills_where_the_paper_does_and_self_referred_does_not() -> None:
    """The supplemented model (delay 2.4) under the default reading (``efference``): the
    paper's milling point mills and its swarming point swarms (4 seeds over the paper's
    5000 a/U, the last 1000 averaged, where the study's 10 seeds are 10 of 10 each; at 2000
    a/U some seeds are still forming their mill). Under ``self-referred`` (8 a anchor, the
    delayed panorama in its own body frame) the milling point does not mill: the delay breaks
    the mill."""
    from collections import Counter

    from shared.model.params import interpretation, with_variant
    from sim.batch import simulate
    from sim.config import SimConfig
    from sim.run import summarise

    cfg = SimConfig(duration_tu=5000.0, window_tu=1000.0)
    phases = {}
    for reading in ("efference", "self-referred"):
        params = with_variant(interpretation(reading), "supplemented")
        for name, (ka, kp) in {"milling": (0.07, 0.16), "swarming": (0.25, 0.04)}.items():
            res = simulate(params.replace(k_att=ka, k_par=kp), cfg, 0, list(range(4)))
            phases[reading, name] = Counter(summarise(res, b, cfg)["phase"] for b in range(4))
    assert phases["efference", "milling"]["milling"] >= 3, phases
    assert phases["efference", "swarming"]["swarming"] == 4, phases
    assert phases["self-referred", "milling"]["milling"] <= 1, phases


REPRODUCED = (
    "supplemented: swarming at (0.25, 0.04)",
    "supplemented: milling at (0.07, 0.16)",
    "avoidance removes the bistable region",
    "avoidance lowers opacity",
    "the delay widens swarming",
)


@pytest.mark.slow
@pytest.mark.timeout(3 * 3600)
def test_study_of_the_default_reading(tmp_path: Path) -> None:
    report = study(
        tmp_path / "study",
        "--k-att",
        "0.02:0.3:6",
        "--k-par",
        "0.02:0.3:6",
        "--repeats",
        "2",
        "--time",
        "2000",
        "--ref-repeats",
        "10",
    )
    by_claim = {row["claim"]: row for row in report["claims"]["strict"]}
    for claim in REPRODUCED:
        assert by_claim[claim]["pass"], by_claim[claim]
    assert report["dt_harmless"] is True  # measured: every reference point keeps its majority at dt / 2
    assert report["reference_points"]["swarming"]["counts"].get("swarming", 0) >= 9
