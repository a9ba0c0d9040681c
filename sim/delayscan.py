"""``flock sim delay-scan``: how one point's switching between milling and schooling depends
on the delay tau.

The paper's discussion: "the delay causes the flock to oscillate between milling and schooling
phases more often". At one gain point, for each tau, ``repeats`` seeded runs of the whole
length; each run's P(t), M(t) are smoothed and labelled sample by sample as the phase rule
does (:class:`shared.metrics.PhaseRule`: schooling, milling or neither), and counted:

- the fraction of the averaging window spent schooling, milling, and in neither;
- the **switches**: changes from milling to schooling or back in the labelled series (the
  samples labelled neither in between are skipped, so a passage through swarming between a
  mill and a school is one switch), over the whole run and per 1000 a/U;
- the run's phase by the within-run rule, and whether the point's runs are bistable across
  runs (:func:`sim.reproduction.bistable_across_runs`);
- the share of the time in collision, over the window and over the whole run.

Run ``r`` at every tau is driven by the same generator ``(seed, r)``: the taus differ only by
the delay. One row per run in ``delay_scan.parquet`` / ``.csv`` (:data:`COLUMNS`), the
per-tau summary in ``delay_scan.json``, the picture in ``delay_scan.png``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from shared.errors import InputError
from shared.metrics import PHASES, PhaseRule, classify, collision_stats, moving_average
from shared.model.params import ModelParams
from sim.batch import simulate
from sim.config import SimConfig
from sim.reproduction import bistable_across_runs
from sim.sweep import write_table

COLUMNS = (
    ("tau", pa.float64(), "delay, a/U"),
    ("k_att", pa.float64(), "attraction gain"),
    ("k_par", pa.float64(), "alignment gain"),
    ("seed", pa.int64(), "the scan's seed"),
    ("run", pa.int64(), "repeat index r: the run's generator is (seed, r), the same at every tau"),
    ("phase", pa.string(), "phase by the window's rule (shared.metrics.PHASES)"),
    ("P", pa.float64(), "polarisation, window mean"),
    ("M", pa.float64(), "milling, window mean"),
    ("schooling_fraction", pa.float64(), "fraction of the window labelled schooling"),
    ("milling_fraction", pa.float64(), "fraction of the window labelled milling"),
    ("neither_fraction", pa.float64(), "fraction of the window labelled neither"),
    ("switches", pa.int64(), "milling <-> schooling changes over the whole run"),
    ("switches_per_1000_tu", pa.float64(), "switches per 1000 a/U of the whole run"),
    ("collisions", pa.float64(), "fraction of the window's samples with a collision"),
    ("collisions_whole_run", pa.float64(), "fraction of every sample from t = 0 with a collision"),
)


def labels(P: np.ndarray, M: np.ndarray, sample_dt_tu: float, rule: PhaseRule = PhaseRule()) -> np.ndarray:
    """The phase rule's label of every sample of a ``(T,)`` P, M series: 1 schooling, 2
    milling, 0 neither (after the rule's moving average)."""
    width = max(1, int(round(rule.smooth_tu / sample_dt_tu)))
    ps, ms = moving_average(P, width), moving_average(M, width)
    t = rule.threshold
    out = np.zeros(ps.shape, dtype=np.int8)
    out[(ps > t) & (ms < t)] = 1
    out[(ms > t) & (ps < t)] = 2
    return out


def count_switches(labelled: np.ndarray) -> int:
    """Changes between schooling (1) and milling (2) in a label series, the samples labelled
    neither (0) skipped."""
    kept = labelled[labelled != 0]
    return int(np.count_nonzero(kept[1:] != kept[:-1]))


def scan_tau(params: ModelParams, cfg: SimConfig, seed: int, repeats: int, tau: float) -> list[dict[str, Any]]:
    """The rows (:data:`COLUMNS`) of ``repeats`` runs at delay ``tau`` (a/U)."""
    p = params.replace(delay_tu=tau)
    result = simulate(p, cfg, seed, range(repeats))
    w = slice(-cfg.window_samples, None)
    rule = PhaseRule()
    rows = []
    for r in range(repeats):
        phase = classify(result.P[r, w], result.M[r, w], cfg.sample_every_tu, rule)
        switches = count_switches(labels(result.P[r], result.M[r], cfg.sample_every_tu, rule))
        rows.append(
            {
                "tau": float(tau),
                "k_att": float(p.k_att),
                "k_par": float(p.k_par),
                "seed": seed,
                "run": r,
                "phase": phase.phase,
                "P": phase.P,
                "M": phase.M,
                "schooling_fraction": phase.schooling_fraction,
                "milling_fraction": phase.milling_fraction,
                "neither_fraction": 1.0 - phase.schooling_fraction - phase.milling_fraction,
                "switches": switches,
                "switches_per_1000_tu": 1000.0 * switches / cfg.duration_tu,
                "collisions": collision_stats(result.collision_agents[r, w]).time_fraction,
                "collisions_whole_run": collision_stats(result.collision_agents[r]).time_fraction,
            }
        )
    return rows


def _scan_one(job: tuple) -> list[dict[str, Any]]:
    return scan_tau(*job)


def delay_scan(
    params: ModelParams,
    cfg: SimConfig,
    seed: int,
    repeats: int,
    taus: Sequence[float],
    workers: int = 1,
    progress: Callable[[int], None] | None = None,
) -> pa.Table:
    """Every run at every tau of ``taus`` (a/U, each a multiple of ``cfg.dt_tu``), ``workers``
    processes (one tau each at a time); ``progress(taus_done)`` after each tau."""
    if repeats < 1:
        raise InputError(f"repeats: must be >= 1, got {repeats}")
    if not taus:
        raise InputError("taus: at least one delay is needed")
    for tau in taus:
        if not (math.isfinite(tau) and tau >= 0):
            raise InputError(f"tau {tau!r}: must be finite and >= 0")
        params.replace(delay_tu=tau).delay_steps(cfg.dt_tu)  # a delay that is not whole steps raises here
    jobs = [(params, cfg, seed, repeats, float(tau)) for tau in taus]
    rows: list[dict[str, Any]] = []
    if workers <= 1:
        for k, job in enumerate(jobs):
            rows.extend(_scan_one(job))
            if progress:
                progress(k + 1)
    else:
        with ProcessPoolExecutor(workers) as pool:
            for k, done in enumerate(pool.map(_scan_one, jobs)):
                rows.extend(done)
                if progress:
                    progress(k + 1)
    schema = pa.schema([pa.field(name, kind, metadata={"description": meaning}) for name, kind, meaning in COLUMNS])
    return pa.table(
        {name: pa.array([row[name] for row in rows], type=kind) for name, kind, _ in COLUMNS}, schema=schema
    )


def summarise(table: pa.Table) -> dict[str, dict[str, Any]]:
    """Per tau (key: the tau as text): phase counts, within-run and across-runs bistability,
    the mean fractions of the window per label, and the switches per 1000 a/U (mean, and the
    share of runs that switched at least once)."""
    rows = table.to_pylist()
    out: dict[str, dict[str, Any]] = {}
    for tau in sorted({row["tau"] for row in rows}):
        runs = [row for row in rows if row["tau"] == tau]
        phases = [row["phase"] for row in runs]
        out[f"{tau:g}"] = {
            "tau": tau,
            "runs": len(runs),
            "counts": {p: phases.count(p) for p in PHASES if p in phases},
            "bistable_within_runs": phases.count("bistable"),
            "bistable_across_runs": bistable_across_runs(phases),
            "schooling_fraction": float(np.mean([row["schooling_fraction"] for row in runs])),
            "milling_fraction": float(np.mean([row["milling_fraction"] for row in runs])),
            "neither_fraction": float(np.mean([row["neither_fraction"] for row in runs])),
            "switches_per_1000_tu": float(np.mean([row["switches_per_1000_tu"] for row in runs])),
            "runs_that_switched": sum(row["switches"] > 0 for row in runs),
            "collisions": float(np.mean([row["collisions"] for row in runs])),
            "collisions_whole_run": float(np.mean([row["collisions_whole_run"] for row in runs])),
        }
    return out


def write_outputs(out: Path, table: pa.Table, summary: dict[str, dict[str, Any]], title: str) -> None:
    """``delay_scan.parquet`` / ``.csv``, ``delay_scan.json`` and ``delay_scan.png`` in ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    write_table(out, table, stem="delay_scan")
    (out / "delay_scan.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    taus = [s["tau"] for s in summary.values()]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 6.5), sharex=True, constrained_layout=True)
    for key, colour, name in (
        ("schooling_fraction", "tab:red", "schooling"),
        ("milling_fraction", "tab:blue", "milling"),
        ("neither_fraction", "tab:gray", "neither"),
    ):
        top.plot(taus, [s[key] for s in summary.values()], "o-", color=colour, label=name)
    top.set_ylabel("fraction of the window")
    top.set_ylim(0, 1)
    top.legend(loc="upper right", frameon=False)
    top.set_title(title, fontsize=10)
    rows = table.to_pylist()
    for tau in taus:
        per_run = [row["switches_per_1000_tu"] for row in rows if row["tau"] == tau]
        bottom.plot([tau] * len(per_run), per_run, ".", color="0.6")
    bottom.plot(taus, [s["switches_per_1000_tu"] for s in summary.values()], "o-", color="k", label="mean of the runs")
    bottom.set_ylabel("milling <-> schooling switches\nper 1000 a/U")
    bottom.set_xlabel("delay tau (a/U)")
    bottom.legend(loc="upper left", frameon=False)
    fig.savefig(out / "delay_scan.png", dpi=120)
    plt.close(fig)
