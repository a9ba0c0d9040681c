"""``flock sim scenes``: the paper's future-work scenes in the simulator, measured and drawn.

Each scene is the project's default reading (supplemented: avoidance, anchor, delay) at one
gain point, changed in one way:

- ``static``: the paper's anchor, still at the origin (the baseline);
- ``circle``: the anchor moves on a circle round the origin;
- ``path``: the anchor travels a path (out, across, back) and waits at its end;
- ``guard``: the anchor is a guard dog patrolling around the flock (``AnchorScene`` ``guard``);
- ``individual``: the anchor is a still individual among the agents (a disc that occludes
  and is seen like a neighbour; no anchor channel);
- ``divergence``: collision avoidance from optic-flow divergence (``k_div``);
- ``blind``: a true blind sector of 90 degrees behind every agent (``blind_sector_rad``).

Per scene, ``seeds`` runs from the simulator's seeded initial conditions: the phase of each
(the simulator's rule), window means of P, M, O, the collision time fraction, and for the
anchor scenes the mean distance from the flock's centre to the anchor (does the flock go
where the anchor goes?). The figure of a scene: run 0's paths over the last ``tail_tu``
with the anchor's path, and P, M, O against time; ``scenes.png`` shows every scene's paths
side by side. ``scenes.json`` has every number and the command's settings.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shared.errors import InputError
from shared.metrics import classify, collision_stats
from shared.model.params import interpretation, with_variant
from sim.batch import simulate
from sim.config import AnchorScene, SimConfig
from sim.figures import pyplot


@dataclass(frozen=True)
class Scene:
    name: str
    title: str
    anchor: dict = field(default_factory=dict)  # AnchorScene fields
    model: dict = field(default_factory=dict)  # ModelParams changes


def scenes(time_tu: float) -> list[Scene]:
    """The scenes (the path's timing scales with the run's length)."""
    third = time_tu / 3
    return [
        Scene("static", "the paper: a still anchor at the origin"),
        Scene(
            "circle",
            "moving anchor: a circle of 20 a, one turn per 400 a/U",
            {"motion": "circle", "circle_radius_a": 20.0, "circle_period_tu": 400.0},
        ),
        Scene(
            "path",
            "moving anchor: a path out, across and back",
            {
                "motion": "path",
                "path": ((0.0, 0.0, 0.0), (third, 40.0, 0.0), (2 * third, 40.0, 40.0), (time_tu, 0.0, 40.0)),
            },
        ),
        Scene(
            "guard",
            "guard dog: patrols 15 a round the flock, one turn per 150 a/U, at 2 U",
            {"motion": "guard", "circle_radius_a": 15.0, "circle_period_tu": 150.0, "guard_speed_u": 2.0},
        ),
        Scene("individual", "the anchor as a still individual (no anchor channel)", {"seen_as": "individual"}),
        Scene("divergence", "collision avoidance from optic-flow divergence (k_div = 0.5)", {}, {"k_div": 0.5}),
        Scene("blind", "a true blind sector of 90 degrees behind", {}, {"blind_sector_rad": math.pi / 2}),
    ]


def run_scenes(
    k_att: float,
    k_par: float,
    seeds: int,
    time_tu: float,
    robots: int,
    out: Path,
    only: list[str] | None = None,
    seed: int = 0,
    tail_tu: float = 150.0,
    progress: Callable[[str], None] | None = None,
    overrides: dict | None = None,
) -> dict[str, Any]:
    """Run every scene (or those in ``only``), write the figures and ``scenes.json`` to
    ``out``; returns the report. ``overrides``: model parameters changed in every scene
    (before the scene's own change)."""
    if seeds < 1 or robots < 1:
        raise InputError(f"--seeds {seeds} / --robots {robots}: both must be >= 1")
    if not 50 <= time_tu <= 1e6:
        raise InputError(f"--time {time_tu!r}: must be in [50, 1e6] a/U")
    chosen = scenes(time_tu)
    if only:
        names = {s.name for s in chosen}
        unknown = sorted(set(only) - names)
        if unknown:
            raise InputError(f"--only {unknown[0]!r}: unknown scene (known: {', '.join(sorted(names))})")
        chosen = [s for s in chosen if s.name in only]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    base = with_variant(interpretation("self-referred"), "supplemented").replace(
        k_att=k_att, k_par=k_par, **(overrides or {})
    )
    report: dict[str, Any] = {
        "k_att": k_att,
        "k_par": k_par,
        "seeds": seeds,
        "time_tu": time_tu,
        "robots": robots,
        "seed": seed,
        "reading": "self-referred, supplemented",
        "overrides": overrides or {},
        "scenes": {},
    }
    drawn = []
    for sc in chosen:
        cfg = SimConfig(
            n_agents=robots,
            duration_tu=time_tu,
            window_tu=time_tu / 2,
            sample_every_tu=1.0,
            anchor=AnchorScene(**sc.anchor),
        )
        params = base.replace(**sc.model)
        res = simulate(params, cfg, seed, list(range(seeds)), record_state=True)
        w = slice(-cfg.window_samples, None)
        rows = []
        for b in range(seeds):
            ph = classify(res.P[b, w], res.M[b, w], cfg.sample_every_tu)
            centre = res.positions[b, w].mean(axis=1)
            rows.append(
                {
                    "phase": ph.phase,
                    "P": ph.P,
                    "M": ph.M,
                    "O": float(res.O[b, w].mean()),
                    "collisions": collision_stats(res.collision_agents[b, w]).time_fraction,
                    "anchor_distance_a": float(np.hypot(*(centre - res.anchor[b, w]).T).mean()),
                }
            )
        phases = {p: sum(r["phase"] == p for r in rows) for p in sorted({r["phase"] for r in rows})}
        report["scenes"][sc.name] = {
            "title": sc.title,
            "anchor": _jsonable(sc.anchor),
            "model": sc.model,
            "phases": phases,
            **{k: float(np.mean([r[k] for r in rows])) for k in ("P", "M", "O", "collisions", "anchor_distance_a")},
            "runs": rows,
        }
        _scene_figure(out / f"scene-{sc.name}.png", sc, res, cfg, tail_tu, report["scenes"][sc.name])
        drawn.append((sc, res))
        if progress:
            progress(sc.name)
    _overview(out / "scenes.png", drawn, tail_tu, report)
    (out / "scenes.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return report


def _jsonable(d: dict) -> dict:
    return {k: [list(w) for w in v] if isinstance(v, tuple) else v for k, v in d.items()}


def _paths(ax, plt, res, tail_tu: float, show_anchor: bool) -> None:
    t = res.t
    tail = t >= t[-1] - tail_tu
    pos = res.positions[0]
    n = pos.shape[1]
    colours = plt.cm.tab10(np.arange(n) % 10)
    for i in range(n):
        ax.plot(pos[tail, i, 0], pos[tail, i, 1], lw=0.7, color=colours[i], alpha=0.8)
        ax.add_patch(plt.Circle(tuple(pos[-1, i]), 1.0, color=colours[i], alpha=0.7))
        h = res.headings[0, -1, i]
        ax.arrow(
            *pos[-1, i], 1.8 * math.cos(h), 1.8 * math.sin(h), head_width=0.6, color="k", length_includes_head=True
        )
    if show_anchor:
        anc = res.anchor[0]
        ax.plot(anc[tail, 0], anc[tail, 1], color="red", lw=1.2, ls="--", label="anchor path")
        ax.plot(*anc[-1], marker="x", color="red", ms=10, mew=2, label="anchor now")
    ax.set_aspect("equal")
    ax.set_xlabel("x (a)")
    ax.set_ylabel("y (a)")


def _scene_figure(path: Path, sc: Scene, res, cfg, tail_tu: float, row: dict) -> None:
    plt = pyplot()
    fig, (ax, axs) = plt.subplots(1, 2, figsize=(12, 5.2), gridspec_kw={"width_ratios": [1, 1.4]})
    _paths(ax, plt, res, tail_tu, True)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"run 0, last {tail_tu:g} a/U")
    t = res.t
    axs.plot(t, res.P[0], label="P", lw=0.8)
    axs.plot(t, res.M[0], label="M", lw=0.8)
    axs.plot(t, res.O[0], label="O", lw=0.8)
    axs.axvspan(t[-cfg.window_samples], t[-1], color="grey", alpha=0.15, label="window")
    axs.set_ylim(0, 1)
    axs.set_xlabel("time (a/U)")
    axs.legend(loc="upper left", fontsize=8, ncol=4)
    phases = ", ".join(f"{k} {v}" for k, v in row["phases"].items())
    axs.set_title(
        f"{len(row['runs'])} runs: {phases}; P {row['P']:.2f} M {row['M']:.2f} O {row['O']:.2f}, "
        f"collisions {row['collisions']:.0%}",
        fontsize=9,
    )
    fig.suptitle(f"{sc.name}: {sc.title}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _overview(path: Path, drawn: list, tail_tu: float, report: dict) -> None:
    if not drawn:
        return
    plt = pyplot()
    cols = min(4, len(drawn))
    rows = -(-len(drawn) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.3 * rows), squeeze=False)
    for ax in axes.ravel()[len(drawn) :]:
        ax.axis("off")
    for ax, (sc, res) in zip(axes.ravel(), drawn):
        _paths(ax, plt, res, tail_tu, True)
        r = report["scenes"][sc.name]
        top = max(r["phases"], key=r["phases"].get)
        ax.set_title(
            f"{sc.name}: {top} {r['phases'][top]}/{len(r['runs'])}\nP {r['P']:.2f} M {r['M']:.2f} "
            f"O {r['O']:.2f}, coll. {r['collisions']:.0%}",
            fontsize=9,
        )
    fig.suptitle(
        f"scenes at k_att = {report['k_att']:g}, k_par = {report['k_par']:g} (N = {report['robots']}, "
        f"run 0's last {tail_tu:g} a/U; red: the anchor)"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
