"""What a sweep leaves behind besides its data: figures and a summary a person can read."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from shared.metrics import PHASES, PhaseRule, classify, collision_stats, majority_phase
from sim.batch import simulate
from sim.figures import collision_figure, reference_series_figure, sweep_figure
from sim.sweep import REFERENCE_POINTS, SweepSpec, point_phase_counts


def reference_runs(spec: SweepSpec, name: str, record: bool) -> tuple[list[dict[str, Any]], Any]:
    """Every repeat at one of the paper's reference points (exactly there, not the nearest
    grid point); with ``record``, the batch with states for figures. Each run's
    ``collisions`` is the share of its averaging window in collision, ``collisions_whole`` the
    share of the whole run (every sample from t = 0)."""
    k_att, k_par = REFERENCE_POINTS[name]
    params = spec.params.replace(k_att=k_att, k_par=k_par)
    result = simulate(params, spec.sim, spec.seed, range(spec.repeats), record_state=record)
    w = slice(-spec.sim.window_samples, None)
    runs = []
    for r in range(spec.repeats):
        phase = classify(result.P[r, w], result.M[r, w], spec.sim.sample_every_tu, PhaseRule())
        runs.append(
            {
                "phase": phase.phase,
                "P": phase.P,
                "M": phase.M,
                "O": float(result.O[r, w].mean()),
                "collisions": collision_stats(result.collision_agents[r, w]).time_fraction,
                "collisions_whole": collision_stats(result.collision_agents[r]).time_fraction,
            }
        )
    return runs, result


def write_sweep_outputs(out: Path, spec: SweepSpec, arrays: dict, workers: int | None = None) -> dict[str, Any]:
    """Figures (phase diagram, collisions, reference-point series) and ``summary.json``."""
    variant = spec.labels.get("variant", "")
    title = f"{variant} ({spec.labels.get('interpretation', '')}), N={spec.sim.n_agents}, {spec.repeats} runs/point"
    markers = [(name, xy) for name, xy in REFERENCE_POINTS.items()]
    sweep_figure(out / "phase_diagram.png", [(title, arrays)], markers=markers)
    collision_figure(out / "collisions.png", arrays, f"collisions: {title}")
    counts = point_phase_counts(arrays["phase"])
    majority = np.array(PHASES)[np.argmax(counts, axis=-1)]
    refs: dict[str, Any] = {}
    series = []
    for name, (k_att, k_par) in REFERENCE_POINTS.items():
        runs, result = reference_runs(spec, name, record=True)
        phases = [r["phase"] for r in runs]
        refs[name] = {
            "k_att": k_att,
            "k_par": k_par,
            "phase": majority_phase(phases),
            "counts": {p: phases.count(p) for p in PHASES},
            "agreement": phases.count(name),
            "runs": len(runs),
            "P": float(np.mean([r["P"] for r in runs])),
            "M": float(np.mean([r["M"] for r in runs])),
            "O": float(np.mean([r["O"] for r in runs])),
            "collisions": float(np.mean([r["collisions"] for r in runs])),
        }
        series.append(
            (
                f"{name} target at ({k_att}, {k_par}): run 0 is {phases[0]}",
                result.t,
                result.positions[0],
                result.headings[0],
                result.P[0],
                result.M[0],
                result.O[0],
            )
        )
    reference_series_figure(out / "reference_series.png", series, title)
    summary = {
        "folder": str(out),
        "variant": variant,
        "labels": spec.labels,
        "grid": {"k_att": list(spec.k_att), "k_par": list(spec.k_par), "repeats": spec.repeats},
        "points_by_majority_phase": {p: int((majority == p).sum()) for p in PHASES},
        "reference_points": refs,
        "mean_P": float(arrays["P"].mean()),
        "mean_M": float(arrays["M"].mean()),
        "mean_O": float(arrays["O"].mean()),
        "collision_time_fraction": float(arrays["collision_fraction"].mean()),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return summary


def write_variants_figure(path: Path, panels: list[tuple[str, dict]]) -> None:
    sweep_figure(path, panels, markers=list(REFERENCE_POINTS.items()))
