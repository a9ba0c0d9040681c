"""The paper's claims about its simulated phase diagrams, as checks on measured diagrams.

``flock sim study`` sweeps all four panels for one reading of the model, measures the three
reference points with many seeds, and scores every claim below. The claims are read from the
paper's text (Results, "Simulation of Supplemented Visual Model", and Discussion); each has a
pass rule stated in its ``rule`` string so a reader can disagree with the rule, not only with
the verdict.

Every claim is scored under two rule sets over the same runs:

- ``strict``: a reference point needs >= 90 % of its seeds in the phase, a grid point is named
  by the most common phase of its runs, collisions are the last window of every seed pooled over
  the three reference points.
- ``paper-text``: the rules as the paper words them. A point is named as its diagrams colour it,
  from the mean P and M over its runs, and is bistable when its runs end some milling and some
  schooling; a reference point also needs the most common phase of its runs (the paper shows
  one run per phase); collisions are whole runs, one value per phase at its reference point.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from shared.errors import InputError
from shared.metrics import PHASES, PhaseRule, majority_phase
from sim.figures import sweep_figure
from sim.sweep import PHASE_CODES, REFERENCE_POINTS, point_phase_counts, write_table

CODE = {name: code for name, code in PHASE_CODES.items()}
RULE_SETS = ("strict", "paper-text")
# The within-run rule's share (PhaseRule.bistable_min_fraction) read across runs: a point is
# bistable across runs when at least this share of its runs mill and at least this share school.
ACROSS_RUNS_MIN_SHARE = PhaseRule().bistable_min_fraction

PhaseMap = Callable[[dict], np.ndarray]
Measure = Callable[[dict[str, dict], dict[str, Any]], tuple[float, bool]]


def majority(arrays: dict) -> np.ndarray:
    """``(n_att, n_par)`` majority phase codes of a sweep (the strict rule's point phase)."""
    return np.argmax(point_phase_counts(arrays["phase"]), axis=-1)


def phase_of_means(P: float, M: float, threshold: float = PhaseRule().threshold) -> str:
    """The phase a diagram coloured by mean values shows: from a point's mean polarization ``P``
    and milling ``M`` (both in [0, 1]), schooling (P > t, M < t), milling (M > t, P < t),
    swarming (both < t), the larger naming it when both exceed ``t``.

    The paper: "For each parameter set, we ran 10 simulations [...]. The mean values of P, M,
    and O were determined by averaging over the final 1000 time units [...]. The simulation
    results are summarized in phase diagrams". A mean cannot show an oscillation, so this never
    says bistable (see :func:`bistable_across_runs`).
    """
    if not (np.isfinite(P) and np.isfinite(M)):
        raise InputError(f"P, M: expected finite means, got {P!r}, {M!r}")
    if P > threshold and M > threshold:
        return "schooling" if P >= M else "milling"
    if P > threshold:
        return "schooling"
    if M > threshold:
        return "milling"
    return "swarming"


def bistable_across_runs(phases: Sequence[str], min_share: float = ACROSS_RUNS_MIN_SHARE) -> bool:
    """Whether a point's runs end some in milling and some in schooling: at least ``min_share``
    of the runs' phases (one name per run) are ``"milling"`` and at least that share
    ``"schooling"``.

    The paper: "A bistable state is when the flock oscillates between milling and schooling",
    on diagrams of "the mean values" over "10 simulations" per point: a point whose runs settle
    some into milling and some into schooling is coloured between the two, as an oscillating
    flock's point is.
    """
    phases = list(phases)
    if not phases:
        raise InputError("phases: no runs")
    n = len(phases)
    return phases.count("milling") / n >= min_share and phases.count("schooling") / n >= min_share


def paper_point_phase(phases: Sequence[str], P: Sequence[float], M: Sequence[float]) -> str:
    """One point's phase under the paper-text rules, from its runs' phases and their
    window-mean ``P`` and ``M`` (``(R,)`` each): bistable when the runs are bistable across runs
    (:func:`bistable_across_runs`) or most of them oscillate within the run (the strict rule,
    which stays); otherwise :func:`phase_of_means` of the mean P and M over the runs.

    The paper: "A bistable state is when the flock oscillates between milling and schooling";
    "The mean values of P, M, and O [...] The simulation results are summarized in phase
    diagrams".
    """
    phases = list(phases)
    P, M = np.asarray(P, dtype=np.float64), np.asarray(M, dtype=np.float64)
    if not phases or P.shape != (len(phases),) or M.shape != (len(phases),):
        raise InputError(f"phases, P, M: expected R >= 1 runs each, got {len(phases)}, {P.shape}, {M.shape}")
    if bistable_across_runs(phases) or majority_phase(phases) == "bistable":
        return "bistable"
    return phase_of_means(float(P.mean()), float(M.mean()))


def paper_phases(arrays: dict) -> np.ndarray:
    """``(n_att, n_par)`` paper-text phase codes of a sweep (:func:`paper_point_phase` of each
    point's runs; ``arrays["phase"]``, ``["P"]``, ``["M"]`` are ``(n_att, n_par, R)``)."""
    codes = np.asarray(arrays["phase"])
    out = np.zeros(codes.shape[:2], dtype=np.int64)
    for i in range(codes.shape[0]):
        for j in range(codes.shape[1]):
            names = [PHASES[c] for c in codes[i, j]]
            out[i, j] = CODE[paper_point_phase(names, arrays["P"][i, j], arrays["M"][i, j])]
    return out


def reference_point_paper(
    target: str, phases: Sequence[str], P: Sequence[float], M: Sequence[float]
) -> tuple[float, bool]:
    """Whether a reference point shows ``target`` under the paper-text rules, from its runs'
    phases and window-mean ``P``, ``M`` (``(R,)``): ``(value, passed)``.

    Swarming and milling: the phase of the runs' mean P and M (the diagram's colour) and the
    most common phase of the runs (the run a reader would be shown) both name ``target``;
    ``value`` is the share of runs in ``target``. Bistable: the point is bistable under
    :func:`paper_point_phase`; ``value`` is the larger of the share of runs bistable within the
    run and the smaller of the milling and schooling shares (the across-runs evidence).

    The paper shows "one video for each phase" and "Illustration of the phases observed in
    simulation [...]: a) Swarming (k⊙ = 0.25, k∥ = 0.04); b) Bistable (k⊙ = 0.2, k∥ = 0.25);
    c) Milling (k⊙ = 0.07, k∥ = 0.16)", on diagrams of "the mean values of P, M, and O" over 10
    simulations.
    """
    if target not in PHASES:
        raise InputError(f"target {target!r}: not one of {PHASES}")
    phases = list(phases)
    point = paper_point_phase(phases, P, M)
    n = len(phases)
    if target == "bistable":
        value = max(phases.count("bistable") / n, min(phases.count("milling"), phases.count("schooling")) / n)
        return value, point == "bistable"
    value = phases.count(target) / n
    return value, point == target and majority_phase(phases) == target


def collisions_per_phase(whole_run_fractions: dict[str, Sequence[float]]) -> dict[str, float]:
    """The paper's collision figure for each phase: reference-point name -> the mean over that
    point's runs of the share of the WHOLE run (every sample from t = 0) with any two agents
    closer than 2a; ``whole_run_fractions`` maps each name to its runs' ``(R,)`` fractions.

    The paper: "These collisions are calculated throughout the simulation"; "on average, in one
    video for each phase, the flock in simulation spent 14% of their time experiencing
    collisions"; "during the milling phase. The simulation only showed a 6% collision rate".
    The mean over runs estimates what one video at the point shows.
    """
    out = {}
    for name, fractions in whole_run_fractions.items():
        f = np.asarray(fractions, dtype=np.float64)
        if f.ndim != 1 or f.size == 0 or not np.all((f >= 0) & (f <= 1)):
            raise InputError(f"{name}: expected (R,) fractions in [0, 1], got {f!r}")
        out[name] = float(f.mean())
    return out


def summarise_reference_runs(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One reference point's runs (each ``{"phase", "P", "M", "O", "collisions",
    "collisions_whole"}``, the collisions as time fractions) as the study stores them: phase
    counts, means (strict rules) and the per-run series the paper-text rules read."""
    if not runs:
        raise InputError("runs: none")
    phases = [r["phase"] for r in runs]
    return {
        "counts": {p: phases.count(p) for p in sorted(set(phases))},
        "runs": len(runs),
        "P": float(np.mean([r["P"] for r in runs])),
        "M": float(np.mean([r["M"] for r in runs])),
        "O": float(np.mean([r["O"] for r in runs])),
        "collisions": float(np.mean([r["collisions"] for r in runs])),
        "collisions_whole_run": float(np.mean([r["collisions_whole"] for r in runs])),
        "run_phases": phases,
        "run_P": [float(r["P"]) for r in runs],
        "run_M": [float(r["M"]) for r in runs],
        "run_collisions_whole": [float(r["collisions_whole"]) for r in runs],
        "run_O": [float(r["O"]) for r in runs],
        "run_collisions": [float(r["collisions"]) for r in runs],
    }


# The reference-point runs as a long-form table (``reference_runs.parquet`` / ``.csv``):
# (name, pyarrow type, meaning). Run ``run`` of a point is driven by the generator (seed, run).
REFERENCE_RUN_COLUMNS = (
    ("point", pa.string(), "the paper's reference point (sim.sweep.REFERENCE_POINTS)"),
    ("k_att", pa.float64(), "attraction gain"),
    ("k_par", pa.float64(), "alignment gain"),
    ("dt", pa.float64(), "time step, a/U (the study also runs every point at half its dt)"),
    ("seed", pa.int64(), "the study's seed"),
    ("run", pa.int64(), "repeat index r: the run's generator is (seed, r)"),
    ("P", pa.float64(), "polarisation, window mean"),
    ("M", pa.float64(), "milling, window mean"),
    ("O", pa.float64(), "opacity, window mean"),
    ("collisions", pa.float64(), "fraction of the window's samples with a collision"),
    ("collisions_whole_run", pa.float64(), "fraction of every sample from t = 0 with a collision"),
    ("phase", pa.string(), "phase by the window's rule (shared.metrics.PHASES)"),
)


def reference_runs_table(refs_by_dt: dict[float, dict[str, Any]], seed: int, labels: dict[str, str]) -> pa.Table:
    """Every reference-point run of a study, one row per run (:data:`REFERENCE_RUN_COLUMNS`):
    ``refs_by_dt`` maps the time step (a/U) to the points' :func:`summarise_reference_runs`;
    ``labels`` (variant, interpretation) go into the table's metadata."""
    rows: dict[str, list] = {name: [] for name, _, _ in REFERENCE_RUN_COLUMNS}
    for dt, refs in refs_by_dt.items():
        for point, ref in refs.items():
            k_att, k_par = REFERENCE_POINTS[point]
            for r, phase in enumerate(ref["run_phases"]):
                values = {
                    "point": point,
                    "k_att": k_att,
                    "k_par": k_par,
                    "dt": dt,
                    "seed": seed,
                    "run": r,
                    "P": ref["run_P"][r],
                    "M": ref["run_M"][r],
                    "O": ref["run_O"][r],
                    "collisions": ref["run_collisions"][r],
                    "collisions_whole_run": ref["run_collisions_whole"][r],
                    "phase": phase,
                }
                for name, value in values.items():
                    rows[name].append(value)
    schema = pa.schema(
        [pa.field(name, kind, metadata={"description": meaning}) for name, kind, meaning in REFERENCE_RUN_COLUMNS],
        metadata={"labels_json": json.dumps(labels)},
    )
    return pa.table({name: pa.array(rows[name], type=kind) for name, kind, _ in REFERENCE_RUN_COLUMNS}, schema=schema)


def write_study_tables(
    out: Path, variants: Sequence[str], refs_by_dt: dict[float, dict[str, Any]], seed: int, labels: dict[str, str]
) -> None:
    """The study's long-form tables in ``out``: ``runs.parquet`` / ``.csv``, every panel's runs
    (each panel's own ``VARIANT/runs.parquet``, the ``variant`` column telling them apart), and
    ``reference_runs.parquet`` / ``.csv`` (:func:`reference_runs_table`)."""
    write_table(out, pa.concat_tables([pq.read_table(out / v / "runs.parquet") for v in variants]))
    write_table(out, reference_runs_table(refs_by_dt, seed, labels), stem="reference_runs")


def _mesh(arrays: dict) -> tuple[np.ndarray, np.ndarray]:
    return np.meshgrid(arrays["k_att"], arrays["k_par"], indexing="ij")


def share(mask: np.ndarray, phases: np.ndarray, wanted: set[str]) -> float:
    """Share of the points in ``mask`` whose phase code in ``phases`` is one of ``wanted``."""
    if not mask.any():
        return float("nan")
    codes = [CODE[w] for w in wanted]
    return float(np.isin(phases[mask], codes).mean())


@dataclass(frozen=True)
class Rule:
    text: str
    measure: Measure


@dataclass(frozen=True)
class Claim:
    key: str
    text: str
    words: str  # the paper's words the claim is read from
    strict: Rule
    paper: Rule


def _ref_strict(name: str) -> Measure:
    def measure(panels: dict, refs: dict) -> tuple[float, bool]:
        runs = refs[name]
        frac = runs["counts"].get(name, 0) / runs["runs"]
        return frac, frac >= 0.9

    return measure


def _ref_paper(name: str) -> Measure:
    def measure(panels: dict, refs: dict) -> tuple[float, bool]:
        r = refs[name]
        return reference_point_paper(name, r["run_phases"], r["run_P"], r["run_M"])

    return measure


def _swarming_region(phases_of: PhaseMap) -> Measure:
    def measure(panels: dict, refs: dict) -> tuple[float, bool]:
        arrays = panels["supplemented"]
        X, Y = _mesh(arrays)
        value = share((X > 0.17) | (Y < 0.08), phases_of(arrays), {"swarming", "bistable"})
        return value, value >= 0.75

    return measure


def _milling_box(phases_of: PhaseMap) -> Measure:
    def measure(panels: dict, refs: dict) -> tuple[float, bool]:
        arrays = panels["supplemented"]
        X, Y = _mesh(arrays)
        phases = phases_of(arrays)
        box = (Y > 0.1) & (X > 0.06) & (X < 0.17)
        recall = share(box, phases, {"milling"})
        mills = phases == CODE["milling"]
        precision = float(box[mills].mean()) if mills.any() else 0.0
        value = min(recall, precision)
        return value, value >= 0.6

    return measure


def _low_attraction_bistable(phases_of: PhaseMap) -> Measure:
    def measure(panels: dict, refs: dict) -> tuple[float, bool]:
        arrays = panels["supplemented"]
        X, Y = _mesh(arrays)
        value = share((X < 0.03) & (Y > 0.08), phases_of(arrays), {"bistable"})
        return value, value >= 0.5

    return measure


def _original_three_phases(phases_of: PhaseMap) -> Measure:
    def measure(panels: dict, refs: dict) -> tuple[float, bool]:
        phases = phases_of(panels["original"])
        present = sum(int((phases == CODE[p]).any()) for p in ("swarming", "schooling", "milling"))
        return present / 3, present == 3

    return measure


def _original_bistable_corner(phases_of: PhaseMap) -> Measure:
    def measure(panels: dict, refs: dict) -> tuple[float, bool]:
        arrays = panels["original"]
        X, Y = _mesh(arrays)
        value = share((X > 0.15) & (Y > 0.15), phases_of(arrays), {"bistable"})
        return value, value >= 0.5

    return measure


def _avoidance_no_bistable(phases_of: PhaseMap) -> Measure:
    def measure(panels: dict, refs: dict) -> tuple[float, bool]:
        value = float((phases_of(panels["avoidance"]) == CODE["bistable"]).mean())
        return value, value <= 0.05

    return measure


def _avoidance_halves_milling(phases_of: PhaseMap) -> Measure:
    def measure(panels: dict, refs: dict) -> tuple[float, bool]:
        original = float((phases_of(panels["original"]) == CODE["milling"]).mean())
        avoid = float((phases_of(panels["avoidance"]) == CODE["milling"]).mean())
        if original == 0:
            return float("nan"), False
        ratio = avoid / original
        return ratio, 0.3 <= ratio <= 0.7

    return measure


def _avoidance_lowers_opacity(panels: dict, refs: dict) -> tuple[float, bool]:
    o_orig = float(panels["original"]["O"].mean())
    o_avoid = float(panels["avoidance"]["O"].mean())
    return o_avoid - o_orig, o_avoid < o_orig


def _anchor_removes_schooling(phases_of: PhaseMap) -> Measure:
    def measure(panels: dict, refs: dict) -> tuple[float, bool]:
        value = float((phases_of(panels["anchor"]) == CODE["schooling"]).mean())
        return value, value <= 0.05

    return measure


def _anchor_keeps_swarming(phases_of: PhaseMap) -> Measure:
    def measure(panels: dict, refs: dict) -> tuple[float, bool]:
        avoid = float((phases_of(panels["avoidance"]) == CODE["swarming"]).mean())
        anchor = float((phases_of(panels["anchor"]) == CODE["swarming"]).mean())
        if avoid == 0:
            return float("nan"), anchor == 0
        ratio = anchor / avoid
        return ratio, 0.67 <= ratio <= 1.5

    return measure


def _delay_widens_swarming(phases_of: PhaseMap) -> Measure:
    def measure(panels: dict, refs: dict) -> tuple[float, bool]:
        anchor = float((phases_of(panels["anchor"]) == CODE["swarming"]).mean())
        supp = float((phases_of(panels["supplemented"]) == CODE["swarming"]).mean())
        return supp - anchor, supp > anchor

    return measure


def _collisions_overall_strict(panels: dict, refs: dict) -> tuple[float, bool]:
    value = float(np.mean([refs[name]["collisions"] for name in REFERENCE_POINTS]))
    return value, 0.07 <= value <= 0.28


def _collisions_milling_strict(panels: dict, refs: dict) -> tuple[float, bool]:
    value = float(refs["milling"]["collisions"])
    return value, 0.03 <= value <= 0.12


def _whole_run_collisions(refs: dict) -> dict[str, float]:
    return collisions_per_phase({name: refs[name]["run_collisions_whole"] for name in REFERENCE_POINTS})


def _collisions_overall_paper(panels: dict, refs: dict) -> tuple[float, bool]:
    value = float(np.mean(list(_whole_run_collisions(refs).values())))
    return value, 0.07 <= value <= 0.28


def _collisions_milling_paper(panels: dict, refs: dict) -> tuple[float, bool]:
    value = _whole_run_collisions(refs)["milling"]
    return value, 0.03 <= value <= 0.12


def _grid(key: str, text: str, words: str, rule: str, factory: Callable[[PhaseMap], Measure]) -> Claim:
    """A claim about a diagram's regions, the same rule over the strict and the paper-text phases."""
    return Claim(
        key,
        text,
        words,
        Rule(rule + " (a point: its runs' most common phase)", factory(majority)),
        Rule(rule + " (a point: its runs' mean P, M; bistable across runs)", factory(paper_phases)),
    )


def _reference(name: str, xy: str, words: str) -> Claim:
    strict = {
        "swarming": ">= 90% of seeds swarm",
        "bistable": ">= 90% of seeds bistable",
        "milling": ">= 90% of seeds mill",
    }[name]
    if name == "bistable":
        paper = (
            "most seeds bistable within the run, or >= 20% of seeds mill and >= 20% school (value: the larger share)"
        )
    else:
        paper = "the seeds' mean P, M and their most common phase both name it (value: share of seeds)"
    return Claim(
        f"ref_{name}",
        f"supplemented: {name} at {xy}",
        words,
        Rule(strict, _ref_strict(name)),
        Rule(paper, _ref_paper(name)),
    )


CLAIMS = (
    _reference("swarming", "(0.25, 0.04)", "a) Swarming (k⊙ = 0.25, k∥ = 0.04)"),
    _reference("bistable", "(0.20, 0.25)", "b) Bistable (k⊙ = 0.2, k∥ = 0.25)"),
    _reference("milling", "(0.07, 0.16)", "c) Milling (k⊙ = 0.07, k∥ = 0.16)"),
    _grid(
        "swarming_region",
        "supplemented: swarming above k_att = 0.17 or below k_par = 0.08",
        "causes the swarming phase to expand to values above k⊙ = 0.17 or when k∥ < 0.08",
        ">= 75% of those points swarm (or are bistable)",
        _swarming_region,
    ),
    _grid(
        "milling_box",
        "supplemented: milling only for k_par > 0.1 and 0.06 < k_att < 0.17",
        "the milling phase is reduced to an area for alignment above k∥ = 0.1 and medium attraction (0.06 < k⊙ < 0.17)",
        "recall and precision of milling in that box both >= 60%",
        _milling_box,
    ),
    _grid(
        "low_att_bistable",
        "supplemented: bistable for k_att < 0.03",
        "For low attraction (k⊙ < 0.03), there is bistability",
        ">= 50% of points with k_att < 0.03, k_par > 0.08 bistable",
        _low_attraction_bistable,
    ),
    _grid(
        "original_phases",
        "original: swarming, schooling and milling all appear",
        "showcases the reproduction of the main three phases (swarming, schooling, and milling)",
        "each is the phase of at least one point",
        _original_three_phases,
    ),
    _grid(
        "original_bistable",
        "original: bistable above (0.15, 0.15)",
        "with the area above k⊙ > 0.15 and k∥ > 0.15 being bistable",
        ">= 50% of points with both gains > 0.15 bistable",
        _original_bistable_corner,
    ),
    _grid(
        "avoidance_no_bistable",
        "avoidance removes the bistable region",
        "By adding repulsion to the model, this bistable phase is removed",
        "<= 5% of points bistable",
        _avoidance_no_bistable,
    ),
    _grid(
        "avoidance_halves_milling",
        "avoidance roughly halves the milling area",
        "the area where milling appears shrinks to roughly half of the original",
        "milling area ratio avoidance / original in [0.3, 0.7]",
        _avoidance_halves_milling,
    ),
    Claim(
        "avoidance_opacity",
        "avoidance lowers opacity",
        "while the final opacity of the flocks is reduced",
        Rule("mean O lower than the original's", _avoidance_lowers_opacity),
        Rule("mean O lower than the original's (the same rule)", _avoidance_lowers_opacity),
    ),
    _grid(
        "anchor_no_schooling",
        "the anchor removes schooling",
        "the introduction of the anchor, which eliminates the schooling phase",
        "<= 5% of points schooling",
        _anchor_removes_schooling,
    ),
    _grid(
        "anchor_swarming_area",
        "the anchor leaves the swarming area unchanged",
        "while the swarming phase area remains unchanged",
        "swarming area ratio anchor / avoidance in [0.67, 1.5]",
        _anchor_keeps_swarming,
    ),
    _grid(
        "delay_widens_swarming",
        "the delay widens swarming",
        "Adding a time delay (τ = 2.4[a/U]) [...] causes the swarming phase to expand",
        "more swarming points with tau = 2.4 than without",
        _delay_widens_swarming,
    ),
    Claim(
        "collisions_overall",
        "about 14% of the time in collision (reference points)",
        "on average, in one video for each phase, the flock in simulation spent 14% of their time "
        "experiencing collisions",
        Rule(
            "last 1000 a/U of every seed, mean over the three reference points in [7%, 28%]", _collisions_overall_strict
        ),
        Rule(
            "whole runs, one value per phase at its reference point, mean of the three in [7%, 28%]",
            _collisions_overall_paper,
        ),
    ),
    Claim(
        "collisions_milling",
        "about 6% of the time in collision when milling",
        "the fewest collisions occurred during the milling phase. The simulation only showed a 6% collision rate",
        Rule("last 1000 a/U of every seed at the milling point, in [3%, 12%]", _collisions_milling_strict),
        Rule("whole runs at the milling point, in [3%, 12%]", _collisions_milling_paper),
    ),
)


def score_claims(panels: dict[str, dict], refs: dict[str, Any], rules: str = "strict") -> list[dict[str, Any]]:
    """Every claim's measured value and verdict under one rule set (``"strict"`` or
    ``"paper-text"``). ``panels``: variant -> sweep arrays; ``refs``: reference-point name ->
    :func:`summarise_reference_runs` of its runs."""
    if rules not in RULE_SETS:
        raise InputError(f"rules {rules!r}: not one of {RULE_SETS}")
    out = []
    for claim in CLAIMS:
        rule = claim.strict if rules == "strict" else claim.paper
        value, passed = rule.measure(panels, refs)
        out.append(
            {
                "key": claim.key,
                "claim": claim.text,
                "words": claim.words,
                "rule": rule.text,
                "value": None if value != value else round(float(value), 3),
                "pass": bool(passed),
            }
        )
    return out


def score_all(panels: dict[str, dict], refs: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """:func:`score_claims` under every rule set, from the same panels and runs."""
    return {rules: score_claims(panels, refs, rules) for rules in RULE_SETS}


def claims_markdown(claims: dict[str, list[dict[str, Any]]]) -> str:
    """Both rule sets' verdicts side by side (``claims``: rule set -> :func:`score_claims` rows)."""

    def cell(row: dict) -> str:
        value = "n/a" if row["value"] is None else f"{row['value']:g}"
        return f"{value}: {'pass' if row['pass'] else 'FAIL'}"

    strict, paper = claims["strict"], claims["paper-text"]
    lines = [
        "| claim | the paper's words | strict rule | strict | paper-text rule | paper-text |",
        "|---|---|---|---|---|---|",
    ]
    for s, p in zip(strict, paper):
        lines.append(f'| {s["claim"]} | "{s["words"]}" | {s["rule"]} | {cell(s)} | {p["rule"]} | {cell(p)} |')
    lines.append(
        f"\nstrict: {sum(r['pass'] for r in strict)} of {len(strict)} claims pass; "
        f"paper-text: {sum(r['pass'] for r in paper)} of {len(paper)}."
    )
    return "\n".join(lines)


def write_study(
    out: Path, label: str, panels: dict[str, dict], refs: dict[str, Any], refs_half_dt: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Score, figure (four panels side by side) and ``claims.json`` / ``claims.md``."""
    claims = score_all(panels, refs)
    dt_harmless = None
    if refs_half_dt is not None:

        def top(counts: dict) -> str:
            return max(counts, key=counts.get)

        dt_harmless = all(top(refs[n]["counts"]) == top(refs_half_dt[n]["counts"]) for n in refs)
    order = ("original", "avoidance", "anchor", "supplemented")
    titles = {
        "original": "original",
        "avoidance": "+ avoidance",
        "anchor": "+ anchor",
        "supplemented": "+ delay tau = 2.4",
    }
    sweep_figure(
        out / "phase_diagrams.png",
        [(titles[v], panels[v]) for v in order if v in panels],
        markers=list(REFERENCE_POINTS.items()),
    )
    report = {
        "label": label,
        "claims": claims,
        "passed": {k: sum(r["pass"] for r in rows) for k, rows in claims.items()},
        "total": len(CLAIMS),
        "reference_points": refs,
        "reference_points_half_dt": refs_half_dt,
        "dt_harmless": dt_harmless,
        "collisions_per_phase_whole_run": _whole_run_collisions(refs),
        "points_by_phase": {v: {p: int((majority(a) == CODE[p]).sum()) for p in PHASES} for v, a in panels.items()},
        "points_by_phase_paper_text": {
            v: {p: int((paper_phases(a) == CODE[p]).sum()) for p in PHASES} for v, a in panels.items()
        },
    }
    (out / "claims.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    text = f"# {label}\n\n" + claims_markdown(claims) + "\n"
    if refs_half_dt is not None:
        text += "\n| reference point | phases at dt | phases at dt / 2 |\n|---|---|---|\n"
        for name in refs:
            text += f"| {name} | {refs[name]['counts']} | {refs_half_dt[name]['counts']} |\n"
    (out / "claims.md").write_text(text, encoding="utf-8")
    return report
