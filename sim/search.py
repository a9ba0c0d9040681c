"""Search over readings of the model: which options and scale constants come closest to the
paper's diagrams? (``flock sim search``; the method behind docs/explanations/reproduction.md.)

A candidate is a set of interpretation options (distance weightings, flow frame, where
alignment is evaluated, matching rule, averaging, wide objects) and continuous unknowns
(``c_att``, ``c_par``, anchor radius). It is scored on points spread over two of the paper's
panels, not on the three reference points alone: eleven points of the supplemented panel
(swarming, milling and bistable regions as the text describes them) and four of the anchor
panel, each with several seeds. The score is balanced over target phases, so "everything
swarms" scores low. The search is a plain (mu + lambda) evolution: random candidates until a
population exists, then mutants of the best plus fresh random ones. Candidates found here are
then judged on whole diagrams by ``flock sim study``.

Results are appended to a JSON-lines file (one candidate per line); a restart continues.
"""

from __future__ import annotations

import json
import multiprocessing
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from shared.metrics import classify
from shared.model.params import interpretation, with_variant
from sim.batch import simulate
from sim.config import SimConfig

SUPPLEMENTED_TARGETS = (
    ((0.25, 0.04), ("swarming",)),
    ((0.25, 0.15), ("swarming",)),
    ((0.20, 0.25), ("bistable",)),
    ((0.10, 0.03), ("swarming",)),
    ((0.15, 0.05), ("swarming",)),
    ((0.07, 0.16), ("milling",)),
    ((0.12, 0.25), ("milling",)),
    ((0.10, 0.20), ("milling",)),
    ((0.14, 0.13), ("milling",)),
    ((0.02, 0.20), ("bistable",)),
    ((0.28, 0.28), ("swarming", "bistable")),
)
# The anchor removes schooling: where the supplemented panel mills, the anchor panel mills.
ANCHOR_TARGETS = (((0.07, 0.16), ("milling",)), ((0.12, 0.25), ("milling",)))

CATEGORICAL: dict[str, tuple[Any, ...]] = {
    "att_distance_power": (0.0, 1.0, 2.0),
    "par_distance_power": (0.0, 1.0, 2.0),
    "anc_distance_power": (1.0, 2.0),
    "flow_frame": ("self", "compensated"),
    "alignment_at": ("integral", "edges"),
    "matching": ("paper", "gated"),
    "average": ("mean", "sum"),
    "wide_objects": ("contact", "formula"),
}
LOG_UNIFORM = {"c_att": (0.01, 3.0), "c_par": (0.05, 50.0), "anchor_radius_a": (1.0, 40.0)}


def evaluate(candidate: dict[str, Any], duration_tu: float, seeds: int) -> dict[str, list[list[str]]]:
    """Phases of ``seeds`` runs at every target point of both panels."""
    cfg = SimConfig(duration_tu=duration_tu, window_tu=duration_tu / 2)
    w = slice(-cfg.window_samples, None)
    out: dict[str, list[list[str]]] = {}
    for variant, targets in (("supplemented", SUPPLEMENTED_TARGETS), ("anchor", ANCHOR_TARGETS)):
        base = with_variant(interpretation("literal", **candidate), variant)
        phases = []
        for (k_att, k_par), _ in targets:
            r = simulate(base.replace(k_att=k_att, k_par=k_par), cfg, 0, range(seeds), window_only=True)
            phases.append([classify(r.P[b, w], r.M[b, w], cfg.sample_every_tu).phase for b in range(seeds)])
        out[variant] = phases
    return out


def score(phases: dict[str, list[list[str]]]) -> float:
    """Mean over target phases of the share of runs in an accepted phase (a bistable target
    gives half credit to milling or schooling: the two states it alternates between)."""
    per_class: dict[str, list[float]] = {}
    for variant, targets in (("supplemented", SUPPLEMENTED_TARGETS), ("anchor", ANCHOR_TARGETS)):
        for (_, accepted), runs in zip(targets, phases[variant]):
            cls = "bistable" if accepted == ("bistable",) else ("milling" if "milling" in accepted else "swarming")
            for phase in runs:
                if phase in accepted:
                    credit = 1.0
                elif cls == "bistable" and phase in ("milling", "schooling"):
                    credit = 0.5
                else:
                    credit = 0.0
                per_class.setdefault(cls, []).append(credit)
    return float(np.mean([np.mean(v) for v in per_class.values()]))


def random_candidate(rng: np.random.Generator) -> dict[str, Any]:
    c: dict[str, Any] = {k: v[int(rng.integers(len(v)))] for k, v in CATEGORICAL.items()}
    c.update({k: float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) for k, (lo, hi) in LOG_UNIFORM.items()})
    return c


def mutate(rng: np.random.Generator, parent: dict[str, Any]) -> dict[str, Any]:
    child = dict(parent)
    if rng.random() < 0.3:
        key = list(CATEGORICAL)[int(rng.integers(len(CATEGORICAL)))]
        child[key] = CATEGORICAL[key][int(rng.integers(len(CATEGORICAL[key])))]
    for key, (lo, hi) in LOG_UNIFORM.items():
        if rng.random() < 0.6:
            child[key] = float(np.clip(child[key] * np.exp(rng.normal(0.0, 0.35)), lo, hi))
    return child


def _job(args: tuple[dict[str, Any], float, int]) -> dict[str, list[list[str]]]:
    return evaluate(*args)


def run_search(
    out: Path,
    generations: int,
    seed: int,
    duration_tu: float = 2000.0,
    seeds: int = 3,
    workers: int = 2,
    per_generation: int = 40,
    progress: Callable[[int, int, dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Append ``generations`` generations of candidates to ``out``; return every row.

    ``progress(done, total, best)`` is called as each candidate is scored (``done`` of this
    call's ``total`` candidates; ``best``: the best row so far, old rows included)."""
    rng = np.random.default_rng(seed)
    rows = [json.loads(line) for line in out.read_text().splitlines()] if out.exists() else []
    first = len(rows)

    total = generations * per_generation
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx) as pool, out.open("a", encoding="utf-8") as fh:
        for gen in range(generations):
            if len(rows) < 2 * per_generation:
                cands = [random_candidate(rng) for _ in range(per_generation)]
            else:
                elite = sorted(rows, key=lambda r: -r["score"])[:15]
                n_mut = 3 * per_generation // 4
                cands = [mutate(rng, elite[int(rng.integers(len(elite)))]["params"]) for _ in range(n_mut)]
                cands += [random_candidate(rng) for _ in range(per_generation - n_mut)]
            for cand, phases in zip(cands, pool.map(_job, [(c, duration_tu, seeds) for c in cands])):
                row = {
                    "params": cand,
                    "score": score(phases),
                    "phases": phases,
                    "duration_tu": duration_tu,
                    "seeds": seeds,
                    "generation": gen,
                }
                rows.append(row)
                fh.write(json.dumps(row) + "\n")
                fh.flush()
                if progress:
                    progress(len(rows) - first, total, max(rows, key=lambda r: r["score"]))
    return rows
