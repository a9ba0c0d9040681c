"""The paper's claims about its simulated phase diagrams, as checks on measured diagrams.

``flock sim study`` sweeps all four panels for one reading of the model, measures the three
reference points with many seeds, and scores every claim below. The claims are read from the
paper's text (Results, "Simulation of Supplemented Visual Model", and Discussion); each has a
pass rule stated in its ``rule`` string so a reader can disagree with the rule, not only with
the verdict.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from shared.metrics import PHASES
from sim.figures import sweep_figure
from sim.sweep import PHASE_CODES, REFERENCE_POINTS, point_phase_counts

CODE = {name: code for name, code in PHASE_CODES.items()}


def majority(arrays: dict) -> np.ndarray:
    """``(n_att, n_par)`` majority phase codes of a sweep."""
    return np.argmax(point_phase_counts(arrays["phase"]), axis=-1)


def _mesh(arrays: dict) -> tuple[np.ndarray, np.ndarray]:
    return np.meshgrid(arrays["k_att"], arrays["k_par"], indexing="ij")


def share(mask: np.ndarray, phases: np.ndarray, wanted: set[str]) -> float:
    """Share of the points in ``mask`` whose majority phase is one of ``wanted``."""
    if not mask.any():
        return float("nan")
    codes = [CODE[w] for w in wanted]
    return float(np.isin(phases[mask], codes).mean())


@dataclass(frozen=True)
class Claim:
    key: str
    text: str
    rule: str
    measure: Callable[[dict[str, dict], dict[str, Any]], tuple[float, bool]]


def _ref(name: str) -> Callable:
    def measure(panels: dict, refs: dict) -> tuple[float, bool]:
        runs = refs[name]
        frac = runs["counts"].get(name, 0) / runs["runs"]
        return frac, frac >= 0.9

    return measure


def _swarming_region(panels: dict, refs: dict) -> tuple[float, bool]:
    arrays = panels["supplemented"]
    X, Y = _mesh(arrays)
    value = share((X > 0.17) | (Y < 0.08), majority(arrays), {"swarming", "bistable"})
    return value, value >= 0.75


def _milling_box(panels: dict, refs: dict) -> tuple[float, bool]:
    arrays = panels["supplemented"]
    X, Y = _mesh(arrays)
    phases = majority(arrays)
    box = (Y > 0.1) & (X > 0.06) & (X < 0.17)
    recall = share(box, phases, {"milling"})
    mills = phases == CODE["milling"]
    precision = float(box[mills].mean()) if mills.any() else 0.0
    value = min(recall, precision)
    return value, value >= 0.6


def _low_attraction_bistable(panels: dict, refs: dict) -> tuple[float, bool]:
    arrays = panels["supplemented"]
    X, Y = _mesh(arrays)
    value = share((X < 0.03) & (Y > 0.08), majority(arrays), {"bistable"})
    return value, value >= 0.5


def _original_three_phases(panels: dict, refs: dict) -> tuple[float, bool]:
    phases = majority(panels["original"])
    present = sum(int((phases == CODE[p]).any()) for p in ("swarming", "schooling", "milling"))
    return present / 3, present == 3


def _original_bistable_corner(panels: dict, refs: dict) -> tuple[float, bool]:
    arrays = panels["original"]
    X, Y = _mesh(arrays)
    value = share((X > 0.15) & (Y > 0.15), majority(arrays), {"bistable"})
    return value, value >= 0.5


def _avoidance_no_bistable(panels: dict, refs: dict) -> tuple[float, bool]:
    phases = majority(panels["avoidance"])
    value = float((phases == CODE["bistable"]).mean())
    return value, value <= 0.05


def _avoidance_halves_milling(panels: dict, refs: dict) -> tuple[float, bool]:
    original = float((majority(panels["original"]) == CODE["milling"]).mean())
    avoid = float((majority(panels["avoidance"]) == CODE["milling"]).mean())
    if original == 0:
        return float("nan"), False
    ratio = avoid / original
    return ratio, 0.3 <= ratio <= 0.7


def _avoidance_lowers_opacity(panels: dict, refs: dict) -> tuple[float, bool]:
    o_orig = float(panels["original"]["O"].mean())
    o_avoid = float(panels["avoidance"]["O"].mean())
    return o_avoid - o_orig, o_avoid < o_orig


def _anchor_removes_schooling(panels: dict, refs: dict) -> tuple[float, bool]:
    value = float((majority(panels["anchor"]) == CODE["schooling"]).mean())
    return value, value <= 0.05


def _anchor_keeps_swarming(panels: dict, refs: dict) -> tuple[float, bool]:
    avoid = float((majority(panels["avoidance"]) == CODE["swarming"]).mean())
    anchor = float((majority(panels["anchor"]) == CODE["swarming"]).mean())
    if avoid == 0:
        return float("nan"), anchor == 0
    ratio = anchor / avoid
    return ratio, 0.67 <= ratio <= 1.5


def _delay_widens_swarming(panels: dict, refs: dict) -> tuple[float, bool]:
    anchor = float((majority(panels["anchor"]) == CODE["swarming"]).mean())
    supp = float((majority(panels["supplemented"]) == CODE["swarming"]).mean())
    return supp - anchor, supp > anchor


def _collisions_overall(panels: dict, refs: dict) -> tuple[float, bool]:
    value = float(np.mean([refs[name]["collisions"] for name in REFERENCE_POINTS]))
    return value, 0.07 <= value <= 0.28


def _collisions_milling(panels: dict, refs: dict) -> tuple[float, bool]:
    value = float(refs["milling"]["collisions"])
    return value, 0.03 <= value <= 0.12


CLAIMS = (
    Claim("ref_swarming", "supplemented: swarming at (0.25, 0.04)", ">= 90% of seeds swarm", _ref("swarming")),
    Claim("ref_bistable", "supplemented: bistable at (0.20, 0.25)", ">= 90% of seeds bistable", _ref("bistable")),
    Claim("ref_milling", "supplemented: milling at (0.07, 0.16)", ">= 90% of seeds mill", _ref("milling")),
    Claim("swarming_region", "supplemented: swarming above k_att = 0.17 or below k_par = 0.08",
          ">= 75% of those points swarm (or are bistable)", _swarming_region),
    Claim("milling_box", "supplemented: milling only for k_par > 0.1 and 0.06 < k_att < 0.17",
          "recall and precision of milling in that box both >= 60%", _milling_box),
    Claim("low_att_bistable", "supplemented: bistable for k_att < 0.03",
          ">= 50% of points with k_att < 0.03, k_par > 0.08 bistable", _low_attraction_bistable),
    Claim("original_phases", "original: swarming, schooling and milling all appear",
          "each is the majority phase of at least one point", _original_three_phases),
    Claim("original_bistable", "original: bistable above (0.15, 0.15)",
          ">= 50% of points with both gains > 0.15 bistable", _original_bistable_corner),
    Claim("avoidance_no_bistable", "avoidance removes the bistable region", "<= 5% of points bistable",
          _avoidance_no_bistable),
    Claim("avoidance_halves_milling", "avoidance roughly halves the milling area",
          "milling area ratio avoidance / original in [0.3, 0.7]", _avoidance_halves_milling),
    Claim("avoidance_opacity", "avoidance lowers opacity", "mean O lower than the original's",
          _avoidance_lowers_opacity),
    Claim("anchor_no_schooling", "the anchor removes schooling", "<= 5% of points schooling",
          _anchor_removes_schooling),
    Claim("anchor_swarming_area", "the anchor leaves the swarming area unchanged",
          "swarming area ratio anchor / avoidance in [0.67, 1.5]", _anchor_keeps_swarming),
    Claim("delay_widens_swarming", "the delay widens swarming", "more swarming points with tau = 2.4 than without",
          _delay_widens_swarming),
    Claim("collisions_overall", "about 14% of the time in collision (reference points)",
          "mean over the three reference points in [7%, 28%]", _collisions_overall),
    Claim("collisions_milling", "about 6% of the time in collision when milling", "in [3%, 12%]",
          _collisions_milling),
)


def score_claims(panels: dict[str, dict], refs: dict[str, Any]) -> list[dict[str, Any]]:
    """Every claim's measured value and verdict. ``panels``: variant -> sweep arrays;
    ``refs``: reference-point name -> ``{"counts", "runs", "collisions", ...}``."""
    out = []
    for claim in CLAIMS:
        value, passed = claim.measure(panels, refs)
        out.append({"key": claim.key, "claim": claim.text, "rule": claim.rule,
                    "value": None if value != value else round(float(value), 3), "pass": bool(passed)})
    return out


def claims_markdown(rows: list[dict[str, Any]]) -> str:
    lines = ["| claim | pass rule | measured | verdict |", "|---|---|---|---|"]
    for row in rows:
        value = "n/a" if row["value"] is None else f"{row['value']:g}"
        lines.append(f"| {row['claim']} | {row['rule']} | {value} | {'pass' if row['pass'] else 'FAIL'} |")
    passed = sum(r["pass"] for r in rows)
    lines.append(f"\n{passed} of {len(rows)} claims pass.")
    return "\n".join(lines)


def write_study(out: Path, label: str, panels: dict[str, dict], refs: dict[str, Any],
                refs_half_dt: dict[str, Any] | None = None) -> dict[str, Any]:
    """Score, figure (four panels side by side) and ``claims.json`` / ``claims.md``."""
    rows = score_claims(panels, refs)
    dt_harmless = None
    if refs_half_dt is not None:
        def top(counts: dict) -> str:
            return max(counts, key=counts.get)

        dt_harmless = all(top(refs[n]["counts"]) == top(refs_half_dt[n]["counts"]) for n in refs)
    order = ("original", "avoidance", "anchor", "supplemented")
    titles = {"original": "original", "avoidance": "+ avoidance", "anchor": "+ anchor",
              "supplemented": "+ delay tau = 2.4"}
    sweep_figure(out / "phase_diagrams.png", [(titles[v], panels[v]) for v in order if v in panels],
                 markers=list(REFERENCE_POINTS.items()))
    report = {"label": label, "claims": rows, "passed": sum(r["pass"] for r in rows), "total": len(rows),
              "reference_points": refs, "reference_points_half_dt": refs_half_dt, "dt_harmless": dt_harmless,
              "points_by_phase": {v: {p: int((majority(a) == CODE[p]).sum()) for p in PHASES}
                                  for v, a in panels.items()}}
    (out / "claims.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    text = f"# {label}\n\n" + claims_markdown(rows) + "\n"
    if refs_half_dt is not None:
        text += "\n| reference point | phases at dt | phases at dt / 2 |\n|---|---|---|\n"
        for name in refs:
            text += f"| {name} | {refs[name]['counts']} | {refs_half_dt[name]['counts']} |\n"
    (out / "claims.md").write_text(text, encoding="utf-8")
    return report
