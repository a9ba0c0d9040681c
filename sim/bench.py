"""``flock sim bench``: throughput of the vectorised simulator against the one-run loop.

Measured in one run, so the ratios hold on a noisy machine: agent-steps per second for
N = 10, 40, 200 with the full model (occlusion, optic flow, anchor, delay), for the
vectorised simulator in one process and in one process per core (N = 10 and 200), and for the one-run loop
over the model core's public API; peak memory; the projected wall time of ``--preset paper``.
"""

from __future__ import annotations

import multiprocessing
import os
import resource
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from shared.compile import compiled
from shared.model.params import interpretation, with_variant
from shared.panorama import compute_panoramas
from sim.batch import kernels, run_rng, simulate, simulator_params
from sim.config import InitialConditions, SimConfig
from sim.reference import run_reference
from sim.virtual import VirtualFlock

PAPER_AGENT_STEPS = 31 * 31 * 10 * 50000 * 10  # 4.8e9 at dt = 0.1


def _params():
    # The delayed panorama in its own frame ("past"): it perceives from the first step, while
    # the default's "current" frame sees nothing for the first tau, which would flatter the
    # short runs at N = 40 and 200 (the one-run loop at N = 200 runs 5 steps). The paper-preset
    # sweep in BENCHMARKS.md measures the default itself.
    return with_variant(interpretation(delay_frame="past"), "supplemented")


def _config(n: int, duration: float) -> SimConfig:
    # Same density as the default start for every N.
    return SimConfig(
        n_agents=n,
        duration_tu=duration,
        window_tu=duration,
        init=InitialConditions(disc_radius_a=6.0 * np.sqrt(n / 10)),
    )


def vectorised_rate(n: int, runs: int, duration: float, seed: int = 0) -> float:
    """Agent-steps per second of :func:`sim.batch.simulate` (compile time excluded)."""
    params = _params()
    simulate(params, _config(n, 1.0), seed, [0])  # compile or load the cache first
    cfg = _config(n, duration)
    start = time.perf_counter()
    simulate(params, cfg, seed, range(runs))
    return runs * n * cfg.steps / (time.perf_counter() - start)


def loop_rate(n: int, duration: float, seed: int = 0) -> float:
    """Agent-steps per second of :func:`sim.reference.run_reference` in plain Python."""
    cfg = _config(n, duration)
    rng = run_rng(seed, 0)
    pos, th = cfg.init.sample(n, rng)
    noise = rng.standard_normal((cfg.steps, n))
    start = time.perf_counter()
    run_reference(pos, th, _params(), cfg.dt_tu, cfg.steps, noise, sample_every=cfg.sample_every)
    return n * cfg.steps / (time.perf_counter() - start)


def _worker_rate(args: tuple[int, int, float, int]) -> float:
    return vectorised_rate(*args)


def parallel_rate(n: int, runs: int, duration: float, workers: int) -> float:
    """Summed agent-steps per second of ``workers`` processes running at once."""
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        rates = list(pool.map(_worker_rate, [(n, runs, duration, s) for s in range(workers)]))
    return float(sum(rates))


def peak_rss_mb() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, children) / 1024.0


def mixed_reality_ms(virtual: int = 200, robots: int = 10, frames: int = 200, seed: int = 0) -> dict[str, float]:
    """Per frame, one core: stepping ``virtual`` agents among ``robots`` seen robots
    (:class:`sim.virtual.VirtualFlock`) and the robots' panoramas among them (what the
    administrator adds per frame for mixed reality), ms."""
    rng = np.random.default_rng(seed)
    params = with_variant(interpretation(), "anchor").replace(k_noise=0.0)
    flock = VirtualFlock(virtual, params, 0.1, rng)
    rxy = rng.uniform(-5.0, 5.0, (robots, 2))
    rh = rng.uniform(-np.pi, np.pi, robots)
    flock.step(rxy, rh)  # compile
    compute_panoramas(rxy, rh, anchor=(0.0, 0.0), anchor_radius=8.0, extra_positions=flock.positions, compiled=True)
    start = time.perf_counter()
    for _ in range(frames):
        flock.step(rxy, rh)
    step_ms = (time.perf_counter() - start) / frames * 1e3
    start = time.perf_counter()
    for _ in range(frames):
        compute_panoramas(rxy, rh, anchor=(0.0, 0.0), anchor_radius=8.0, extra_positions=flock.positions, compiled=True)
    pano_ms = (time.perf_counter() - start) / frames * 1e3
    return {
        "virtual": virtual,
        "robots": robots,
        "virtual_step_ms": step_ms,
        "robot_panoramas_ms": pano_ms,
        "total_ms": step_ms + pano_ms,
        "camera_period_ms": 1000.0 / 168.0,
    }


def kernel_split_us(n: int = 10, reps: int = 100_000, seed: int = 0) -> dict[str, float]:
    """Where a step's time goes, one core: microseconds per step of ``n`` agents for the
    model core's panoramas (:func:`shared.model.kernels.panoramas`, what the administrator
    runs), the simulator's (:func:`sim.kernels.pair_stage` then :func:`~sim.kernels.merge_pairs`,
    key ``sim_panoramas_us``) and every agent's terms (:func:`~shared.model.kernels.perceive`
    against a previous panorama), each in a compiled loop of ``reps`` calls, next to the whole
    vectorised step (:func:`vectorised_rate`); ``rest_us`` is what the step spends besides the
    simulator's panoramas and the terms."""
    import numba

    k = compiled("shared.model.kernels")
    pan, perc = k.panoramas, k.perceive
    ks = kernels()
    stage, merge = ks.pair_stage, ks.merge_pairs

    @numba.njit(cache=False, _nrt=False, error_model="numpy")
    def loop_sim_panoramas(
        scene, head, gathered, pairs, reps, rise, fall, count, slot_trig, edge_trig, work, order, unsorted, discs
    ):  # pragma: no cover
        n_obs = head.shape[1]
        for _ in range(reps):
            stage(scene, head, n_obs, n_obs, 1.0, gathered, pairs)
            merge(
                pairs, 0, 1, n_obs, n_obs, rise, fall, count, slot_trig, edge_trig, work, order, unsorted, False, discs
            )
        return count[0]

    @numba.njit(cache=False, _nrt=False)
    def loop_panoramas(px, py, h, ch, sh, reps, rise, fall, count, slot_trig, edge_trig, work):  # pragma: no cover
        for _ in range(reps):
            pan(px, py, h, ch, sh, px.shape[0], 1.0, rise, fall, count, True, slot_trig, edge_trig, work)
        return count[0]

    @numba.njit(cache=False, _nrt=False)
    def loop_terms(rise, fall, count, prise, pfall, phalf, pcount, reps, p, match, edge_trig, eb):  # pragma: no cover
        acc = 0.0
        for _ in range(reps):
            for i in range(count.shape[0]):
                w = perc(
                    rise[i],
                    fall[i],
                    count[i],
                    prise[i],
                    pfall[i],
                    phalf[i],
                    pcount[i],
                    True,
                    0.05,
                    0.01,
                    0.001,
                    0.1,
                    p,
                    match,
                    edge_trig[i],
                    True,
                    eb,
                    edge_trig[i],  # the exact flow's rates, unread: the benched reading matches
                )
                acc += w[0]
        return acc

    rng = np.random.default_rng(seed)

    pos, h = InitialConditions().sample(n, rng)
    rise, fall, count = np.zeros((n, n)), np.zeros((n, n)), np.zeros(n, np.int64)
    prise, pfall, pcount = np.zeros((n, n)), np.zeros((n, n)), np.zeros(n, np.int64)
    px, py = pos[:, 0].copy(), pos[:, 1].copy()
    slot_trig, edge_trig, work = np.zeros((n, n, 4)), np.zeros((n, n + 1, 5)), np.zeros((3, n), np.int64)
    h0 = h + 0.01
    # the previous panorama, a step before
    loop_panoramas(px + 0.01, py, h0, np.cos(h0), np.sin(h0), 1, prise, pfall, pcount, slot_trig, edge_trig, work)
    ch, sh = np.cos(h), np.sin(h)
    loop_panoramas(px, py, h, ch, sh, 1, rise, fall, count, slot_trig, edge_trig, work)
    t = time.perf_counter()
    loop_panoramas(px, py, h, ch, sh, reps, rise, fall, count, slot_trig, edge_trig, work)
    panoramas = (time.perf_counter() - t) / reps * 1e6
    scene, head = np.zeros((2, n + 1, 1)), np.zeros((3, n, 1))
    scene[0, :n, 0], scene[1, :n, 0] = px, py
    head[0, :, 0], head[1, :, 0], head[2, :, 0] = np.array([k.wrap_angle(a) for a in h]), ch, sh
    n_pairs = max(n * (n - 1) // 2, 1)
    gathered, pairs = np.zeros((8, n_pairs)), np.zeros((12, n_pairs))
    order, unsorted = np.ascontiguousarray(np.broadcast_to(np.arange(n), (n, n))), np.zeros((2, n))
    s_rise, s_fall, s_count = np.zeros((n, n)), np.zeros((n, n)), np.zeros(n, np.int64)
    sim_args = (scene, head, gathered, pairs)
    discs = np.zeros((n, n + 1, 2), np.int64)  # untouched: the bench runs matched flow
    sim_bufs = (s_rise, s_fall, s_count, slot_trig, np.zeros((n, n + 1, 5)), work, order, unsorted, discs)
    loop_sim_panoramas(*sim_args, 1, *sim_bufs)
    t = time.perf_counter()
    loop_sim_panoramas(*sim_args, reps, *sim_bufs)
    sim_panoramas = (time.perf_counter() - t) / reps * 1e6
    p = simulator_params(_params())
    match, eb = np.zeros(n + 1, np.int64), np.zeros((5, n + 1))
    phalf = np.zeros((n, n))
    for i in range(n):
        k.half_sines(prise[i], pfall[i], pcount[i], phalf[i])
    loop_terms(rise, fall, count, prise, pfall, phalf, pcount, 1, p, match, edge_trig, eb)
    t = time.perf_counter()
    loop_terms(rise, fall, count, prise, pfall, phalf, pcount, reps, p, match, edge_trig, eb)
    terms = (time.perf_counter() - t) / reps * 1e6
    whole = n / vectorised_rate(n, 6, 100.0) * 1e6
    return {
        "agents": n,
        "objects_per_panorama": float(count.mean()),
        "panoramas_us": panoramas,
        "sim_panoramas_us": sim_panoramas,
        "terms_us": terms,
        "whole_step_us": whole,
        "rest_us": whole - sim_panoramas - terms,
    }


def run_bench(quick: bool = False, progress: Callable[[int, int, str], None] | None = None) -> dict[str, Any]:
    """Every figure of ``flock sim bench``; ``progress(done, total, next_step)`` is called as
    each of its measurements starts (and with ``next_step`` empty at the end)."""
    workers = os.cpu_count() or 1
    sizes = {10: (10, 100.0, 20.0), 40: (4, 50.0, 4.0), 200: (2, 10.0, 0.5)}
    if quick:
        sizes = {10: (4, 20.0, 5.0), 40: (2, 10.0, 1.0), 200: (1, 2.0, 0.2)}
    total = 2 * len(sizes) + 4
    done = 0

    def step(name: str) -> None:
        nonlocal done
        if progress:
            progress(done, total, name)
        done += 1

    vec, loop = {}, {}
    for n, (runs, duration, loop_duration) in sizes.items():
        step(f"vectorised, N = {n}")
        vec[str(n)] = vectorised_rate(n, runs, duration)
        step(f"one-run loop, N = {n}")
        loop[str(n)] = loop_rate(n, loop_duration)
    runs10, duration10, _ = sizes[10]
    step(f"N = 10 on {workers} cores")
    all_cores = parallel_rate(10, runs10, duration10, workers) if workers > 1 else vec["10"]
    runs200, duration200, _ = sizes[200]
    step(f"N = 200 on {workers} cores")
    all_cores_200 = parallel_rate(200, runs200, duration200, workers) if workers > 1 else vec["200"]
    step("mixed reality")
    mixed = mixed_reality_ms(frames=50 if quick else 200)
    step("kernel split")
    split = kernel_split_us(reps=10_000 if quick else 100_000)
    if progress:
        progress(total, total, "")
    return {
        "agent_steps_per_s": vec,
        "loop_agent_steps_per_s": loop,
        "speedup_over_loop": {k: vec[k] / loop[k] for k in vec},
        "agent_steps_per_s_all_cores": {"10": all_cores, "200": all_cores_200},
        "cores": workers,
        "paper_preset_agent_steps": PAPER_AGENT_STEPS,
        "paper_preset_projected_s": PAPER_AGENT_STEPS / all_cores,
        "mixed_reality_per_frame": mixed,
        "kernel_split_us": split,
        "peak_rss_mb": peak_rss_mb(),
    }
