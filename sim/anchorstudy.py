"""``flock sim anchor``: the anchor on its own, and what the delay does to it.

Three measurements behind docs/explanations/reproduction.md, "The anchor and the delay":

- **A lone agent** under the anchor alone (``k_att = k_par = 0``), started within 2 a of it:
  how far from the anchor it gets in one robot run (960 time units, the paper's 240 s), for
  several anchor radii and delays, against the paper's arena (radius 38 a). The paper chose
  ``k_c = 0.005`` as "the minimum value required to prevent the robots from reaching the arena's
  border when no other law is in effect": this says which anchor size fits that sentence.
- **The anchor's orbit**: a lone agent started 5 % outside its circular orbit. Without delay
  the radial oscillation keeps its amplitude (the orbit is neutrally stable: ``rho sin(phi)
  exp(-k rho^2 / 2U)`` is conserved when the turning rate is ``k rho sin(phi)``); with the
  delay it grows until the agent swings through the anchor.
- **The flock**: the supplemented model at the paper's three reference points over a list of
  delays, and a perfect mill round the anchor started at the milling point, for each anchor
  radius: which phases survive the delay.

``anchor.json`` has every number; ``anchor.png`` draws the lone agent's paths and its reach.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from shared.errors import InputError
from shared.metrics import classify
from shared.model.params import interpretation, with_variant
from sim.batch import run_rng, simulate, simulate_from
from sim.config import InitialConditions, SimConfig
from sim.figures import pyplot

ARENA_RADIUS_A = 1.35 / 0.035  # the paper's 2.7 m arena in BOLT radii (3.5 cm)
ROBOT_RUN_TU = 960.0  # 240 s at U = 4 a/s
REFERENCE_POINTS = {"swarming": (0.25, 0.04), "bistable": (0.20, 0.25), "milling": (0.07, 0.16)}


def _anchor_gain_per_a(params) -> float:
    """``k`` of the far-field turning rate ``k rho sin(phi)`` of the anchor term (per a per
    time unit): a disc of radius ``r`` at distance ``rho`` has ``R / a = rho / r`` and spans
    about ``2 r / rho``, so ``k_c c_anc R^2 (cos rise - cos fall) ~ 2 k_c c_anc rho / r``
    (for the ``R^2`` weight)."""
    return 2.0 * params.k_anc * params.c_anc / params.anchor_radius_a


def lone_reach(
    base, radii: list[float], taus: list[float], noises: list[float], seeds: int, time_tu: float, seed: int = 3
) -> list[dict[str, Any]]:
    """Farthest distance from the anchor of a lone agent, per (radius, tau, noise), over
    ``seeds`` runs of ``time_tu``; with run 0's path ``(S, 2)`` for the figure."""
    rows = []
    cfg = SimConfig(
        n_agents=1, duration_tu=time_tu, window_tu=min(100.0, time_tu), init=InitialConditions(disc_radius_a=2.0)
    )
    for r in radii:
        for tau in taus:
            for noise in noises:
                p = base.replace(anchor_radius_a=r, delay_tu=tau, k_noise=noise, k_att=0.0, k_par=0.0)
                res = simulate(p, cfg, seed, list(range(seeds)), record_state=True)
                far = np.hypot(res.positions[:, :, 0, 0], res.positions[:, :, 0, 1]).max(axis=1)
                rows.append(
                    {
                        "anchor_radius_a": r,
                        "tau": tau,
                        "k_noise": noise,
                        "reach_median_a": float(np.median(far)),
                        "reach_p90_a": float(np.percentile(far, 90)),
                        "reach_max_a": float(far.max()),
                        "beyond_arena": float(np.mean(far > ARENA_RADIUS_A)),
                        "path": res.positions[0, :, 0, :],
                    }
                )
    return rows


def orbit_growth(base, radii: list[float], taus: list[float], time_tu: float = 300.0) -> list[dict[str, Any]]:
    """A noiseless lone agent started 5 % outside its circular orbit ``rho* = sqrt(U / k)``:
    the radial oscillation's half range over the first and second halves of ``time_tu``."""
    rows = []
    for r in radii:
        for tau in taus:
            p = base.replace(anchor_radius_a=r, delay_tu=tau, k_noise=0.0, k_att=0.0, k_par=0.0)
            k = _anchor_gain_per_a(p)
            rho = 1.0 / np.sqrt(k)  # U = 1
            cfg = SimConfig(n_agents=1, duration_tu=time_tu, window_tu=time_tu / 2)
            res = simulate_from(
                np.array([[[1.05 * rho, 0.0]]]),
                np.array([[np.pi / 2]]),
                p,
                cfg,
                lambda b, n: np.zeros((n, 1)),
                record_state=True,
            )
            d = np.hypot(res.positions[0, :, 0, 0], res.positions[0, :, 0, 1])
            half = res.t < time_tu / 2
            first, second = np.ptp(d[half]) / 2, np.ptp(d[~half]) / 2
            rows.append(
                {
                    "anchor_radius_a": r,
                    "tau": tau,
                    "orbit_radius_a": float(rho),
                    "amplitude_first_a": float(first),
                    "amplitude_second_a": float(second),
                    "growth_per_tu": float(np.log(second / first) / (time_tu / 2)),
                    "closest_a": float(d.min()),
                }
            )
    return rows


def flock_phases(
    base,
    radii: list[float],
    taus: list[float],
    seeds: int,
    time_tu: float,
    progress: Callable[[str], None] | None = None,
    seed: int = 1,
) -> dict[str, Any]:
    """Phase counts at the reference points (seeded starts) and from a perfect mill round the
    anchor (radius 6 a, tangent headings, at the milling point), per anchor radius and delay."""
    cfg = SimConfig(duration_tu=time_tu, window_tu=min(1000.0, time_tu / 2))
    w = slice(-cfg.window_samples, None)

    def counts(res) -> dict[str, int]:
        phases = [classify(res.P[b, w], res.M[b, w], cfg.sample_every_tu).phase for b in range(res.P.shape[0])]
        return {ph: phases.count(ph) for ph in sorted(set(phases))}

    out: dict[str, Any] = {"reference_points": [], "perfect_mill": []}
    n = cfg.n_agents
    ang = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    for r in radii:
        for tau in taus:
            p = base.replace(anchor_radius_a=r, delay_tu=tau)
            for name, (ka, kp) in REFERENCE_POINTS.items():
                res = simulate(p.replace(k_att=ka, k_par=kp), cfg, seed, list(range(seeds)))
                out["reference_points"].append(
                    {"anchor_radius_a": r, "tau": tau, "point": name, "k_att": ka, "k_par": kp, "phases": counts(res)}
                )
            pos = np.repeat(np.stack([6.0 * np.cos(ang), 6.0 * np.sin(ang)], -1)[None], seeds, 0)
            th = np.repeat((ang + np.pi / 2)[None], seeds, 0)
            rngs = [run_rng(seed, b) for b in range(seeds)]
            ka, kp = REFERENCE_POINTS["milling"]
            res = simulate_from(
                pos,
                th,
                p.replace(k_att=ka, k_par=kp),
                cfg,
                lambda b, steps: rngs[b].standard_normal((steps, n)),  # noqa: B023 (used in this iteration)
            )
            out["perfect_mill"].append({"anchor_radius_a": r, "tau": tau, "phases": counts(res)})
            if progress:
                progress(f"anchor {r:g} a, tau {tau:g}")
    return out


def efference_phases(
    base, radii: list[float], seeds: int, time_tu: float, seed: int = 1, progress: Callable[[str], None] | None = None
) -> list[dict[str, Any]]:
    """Phase counts at the reference points with the delay in the agents' current body frame
    (``delay_frame = "current"``: the scene of ``t - tau`` seen from the heading of now, an
    efference copy of the agent's own turning), per anchor radius; same starts and noise as
    :func:`flock_phases`."""
    cfg = SimConfig(duration_tu=time_tu, window_tu=min(1000.0, time_tu / 2))
    w = slice(-cfg.window_samples, None)
    rows = []
    for r in radii:
        p = base.replace(anchor_radius_a=r, delay_frame="current")
        for name, (ka, kp) in REFERENCE_POINTS.items():
            res = simulate(p.replace(k_att=ka, k_par=kp), cfg, seed, list(range(seeds)), window_only=True)
            phases = [classify(res.P[b, w], res.M[b, w], cfg.sample_every_tu).phase for b in range(seeds)]
            rows.append(
                {
                    "anchor_radius_a": r,
                    "point": name,
                    "tau": base.delay_tu,
                    "phases": {ph: phases.count(ph) for ph in sorted(set(phases))},
                }
            )
            if progress:
                progress(f"efference: anchor {r:g} a, {name} point")
    return rows


def run_anchor_study(
    out: Path,
    radii: list[float],
    taus: list[float],
    seeds: int,
    ref_time_tu: float,
    lone_time_tu: float = ROBOT_RUN_TU,
    overrides: dict | None = None,
    progress: Callable[[str], None] | None = None,
    efference: bool = False,
) -> dict[str, Any]:
    """All three measurements, written to ``out`` (``anchor.json``, ``anchor.png``); with
    ``efference``, also the reference points with the delayed scene in the current body
    frame (:func:`efference_phases`)."""
    if not radii or any(r <= 0 for r in radii):
        raise InputError(f"--radii {radii}: needs at least one radius, all > 0")
    if not taus or any(t < 0 for t in taus):
        raise InputError(f"--taus {taus}: needs at least one delay, all >= 0")
    if seeds < 1:
        raise InputError(f"--seeds {seeds}: must be >= 1")
    if not 50 <= ref_time_tu <= 1e6 or not 50 <= lone_time_tu <= 1e6:
        raise InputError(f"--ref-time {ref_time_tu!r} / --lone-time {lone_time_tu!r}: must be in [50, 1e6] a/U")
    base = with_variant(interpretation("self-referred"), "supplemented").replace(**(overrides or {}))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    lone = lone_reach(base, radii, sorted(set(taus) | {0.0}), [0.0, base.k_noise], max(seeds, 20), lone_time_tu)
    if progress:
        progress("lone agent")
    orbit = orbit_growth(base, radii, taus)
    flock = flock_phases(base, radii, taus, seeds, ref_time_tu, progress)
    if efference:
        flock["efference"] = efference_phases(base, radii, seeds, ref_time_tu, progress=progress)
    report = {
        "radii_a": radii,
        "taus": taus,
        "seeds": seeds,
        "ref_time_tu": ref_time_tu,
        "lone_time_tu": lone_time_tu,
        "arena_radius_a": ARENA_RADIUS_A,
        "overrides": overrides or {},
        "lone_agent": [{k: v for k, v in row.items() if k != "path"} for row in lone],
        "orbit": orbit,
        **flock,
    }
    _figure(out / "anchor.png", lone, report)
    (out / "anchor.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return report


def _figure(path: Path, lone: list[dict], report: dict) -> None:
    plt = pyplot()
    radii = report["radii_a"]
    shown = [r for r in (min(radii), max(radii))]
    taus = sorted({row["tau"] for row in lone})
    show_taus = [taus[0], taus[-1]]
    noise = max(row["k_noise"] for row in lone)
    fig, axes = plt.subplots(1, 3, figsize=(15, 5))
    arena = report["arena_radius_a"]
    for ax, r in zip(axes[:2], shown):
        for tau, colour in zip(show_taus, ("tab:blue", "tab:red")):
            row = next(x for x in lone if x["anchor_radius_a"] == r and x["tau"] == tau and x["k_noise"] == noise)
            ax.plot(
                row["path"][:, 0],
                row["path"][:, 1],
                lw=0.6,
                color=colour,
                label=f"tau = {tau:g}: reach {row['reach_median_a']:.0f} a (median)",
            )
        ax.add_patch(plt.Circle((0, 0), arena, fill=False, ls="--", color="k", label="the paper's arena"))
        ax.add_patch(plt.Circle((0, 0), r, color="red", alpha=0.5))
        drawn = [x for x in lone if x["anchor_radius_a"] == r and x["tau"] in show_taus and x["k_noise"] == noise]
        lim = max(arena * 1.1, max(np.abs(x["path"]).max() for x in drawn) * 1.05)
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_aspect("equal")
        ax.set_title(f"a lone agent, anchor disc {r:g} a, {report['lone_time_tu']:g} a/U")
        ax.set_xlabel("x (a)")
        ax.set_ylabel("y (a)")
        ax.legend(loc="upper right", fontsize=8)
    ax = axes[2]
    for tau, colour in zip(taus, plt.cm.coolwarm(np.linspace(0, 1, len(taus)))):
        rows = [x for x in lone if x["tau"] == tau and x["k_noise"] == noise]
        ax.plot(
            [x["anchor_radius_a"] for x in rows],
            [x["reach_median_a"] for x in rows],
            "o-",
            color=colour,
            label=f"tau = {tau:g} (median)",
        )
        ax.fill_between(
            [x["anchor_radius_a"] for x in rows],
            [x["reach_median_a"] for x in rows],
            [x["reach_p90_a"] for x in rows],
            color=colour,
            alpha=0.2,
        )
    ax.axhline(arena, ls="--", color="k", label="the paper's arena (38 a)")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("anchor disc radius (a)")
    ax.set_ylabel("farthest distance from the anchor (a)")
    ax.set_title(f"reach of a lone agent (noise {noise:g}; band to p90)", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
