"""One simulated run written to a run folder: configuration, time series, summary, figure."""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from shared.config import dump_toml, to_mapping
from shared.metrics import PhaseRule, classify, collision_stats
from shared.model.params import ModelParams, interpretation, with_variant
from shared.progress import bar, set_done
from sim.batch import BatchResult, simulate
from sim.config import SimConfig
from sim.figures import trajectory_figure


def summarise(result: BatchResult, run: int, cfg: SimConfig, rule: PhaseRule = PhaseRule()) -> dict[str, Any]:
    """Window averages, collision statistics and the phase of run ``run`` of a batch."""
    w = slice(-cfg.window_samples, None)
    phase = classify(result.P[run, w], result.M[run, w], cfg.sample_every_tu, rule)
    coll = collision_stats(result.collision_agents[run, w])
    return {
        "phase": phase.phase,
        "P": phase.P,
        "M": phase.M,
        "O": float(result.O[run, w].mean()),
        "collisions": coll.time_fraction,
        "collision_stats": coll.to_json(),
        "schooling_fraction": phase.schooling_fraction,
        "milling_fraction": phase.milling_fraction,
        "window_tu": cfg.window_tu,
    }


def run_to_folder(
    params: ModelParams, cfg: SimConfig, seed: int, out: Path, labels: dict[str, Any], show_progress: bool = True
) -> dict[str, Any]:
    """Simulate one run (seed ``seed``, run id 0) and write ``out``; returns the summary.

    ``show_progress``: a progress line on stderr where :mod:`shared.progress` shows one (a
    terminal); the compile before the first step shows its own."""
    out.mkdir(parents=True, exist_ok=True)
    config = {"labels": labels, "seed": seed, "model": to_mapping(params), "sim": to_mapping(cfg)}
    (out / "config.toml").write_text(dump_toml(config), encoding="utf-8")
    # The bar opens at the first chunk, after the compile's own line has gone: one line at a time.
    line = None

    def progress(done: int) -> None:
        nonlocal line
        if line is None:
            line = bar(cfg.steps, "simulating", unit="step")
        set_done(line, done)

    try:
        result = simulate(params, cfg, seed, [0], record_state=True, progress=progress if show_progress else None)
    finally:
        if line is not None:
            line.close()
    summary = summarise(result, 0, cfg)
    summary.update({"seed": seed, **labels})
    with (out / "timeseries.csv").open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(["t_tu", "P", "M", "O", "collision_agents"])
        for row in zip(result.t, result.P[0], result.M[0], result.O[0], result.collision_agents[0]):
            writer.writerow([f"{row[0]:.6g}", f"{row[1]:.6f}", f"{row[2]:.6f}", f"{row[3]:.6f}", int(row[4])])
    np.savez_compressed(out / "trajectory.npz", t=result.t, positions=result.positions[0], headings=result.headings[0])
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")

    title = (
        f"{labels.get('variant', '')} k_att={params.k_att:g} k_par={params.k_par:g} "
        f"tau={params.delay_tu:g}: {summary['phase']} (P={summary['P']:.2f}, M={summary['M']:.2f})"
    )
    trajectory_figure(
        out / "trajectory.png",
        result.t,
        result.positions[0],
        result.headings[0],
        result.P[0],
        result.M[0],
        result.O[0],
        cfg.duration_tu - cfg.window_tu,
        cfg.anchor_xy_a if params.anchor else None,
        title,
    )
    return summary


def warm_kernels() -> float:
    """Compile (or load from the disk cache) every kernel a simulated run or sweep calls, by
    simulating a few steps; returns the wall time, s. ``make`` calls it at install
    (``flock sim warm``) so that the first real command does not wait for the compiler."""
    start = time.perf_counter()
    cfg = SimConfig(n_agents=3, dt_tu=0.1, duration_tu=1.0, window_tu=0.5, sample_every_tu=0.1)
    # the commands' default model: the types numba compiles for depend on it (delay, anchor)
    params = with_variant(interpretation(), "supplemented")
    simulate(params, cfg, 0, [0], record_state=True)
    simulate(params, cfg, 0, [0, 1], window_only=True)
    return time.perf_counter() - start
