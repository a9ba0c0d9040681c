"""The vectorised simulator: ``B`` runs of ``N`` agents stepped together by a compiled kernel.

Same semantics as :func:`sim.reference.run_reference` (the test suite checks agreement to
1e-9). Each run draws its initial state and its noise from its own
``numpy.random.Generator``, seeded by ``(seed, run_id)``, so a run's result does not depend
on which batch, process or cluster worker computed it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from shared.compile import compiled
from shared.errors import InputError
from shared.model.core import kernel_params
from shared.model.kernels import KernelParams
from shared.model.params import ModelParams
from sim.config import SimConfig

CHUNK_STEPS = 2000  # noise is drawn per run in chunks of this many steps


def run_rng(seed: int, run_id: int) -> np.random.Generator:
    """The generator of run ``run_id`` of an experiment seeded with ``seed``."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(run_id)]))


def kernels():
    """The model's and the simulator's kernels, compiled (on the first call; cached on disk)."""
    allow_overlap_checks()
    return compiled("shared.model.kernels", "sim.kernels")


@functools.cache
def allow_overlap_checks() -> None:
    """Let LLVM's loop vectoriser check up to 1000 pairs of arrays for overlap at run time
    (default 8): numba cannot tell it that a kernel's arrays never overlap, and the pair loop
    (:func:`sim.kernels.pair_stage`) reads 8 rows and writes 12, so with the default it stays
    scalar (2.6 times slower, measured alone). A process-wide LLVM setting; it only ever lets
    more loops vectorise, and only matters while compiling (every compile of the simulator's
    kernels goes through :func:`kernels`)."""
    from numba.core import codegen

    codegen.ll.set_option("", "-runtime-memory-check-threshold=1000")
    codegen.ll.set_option("", "-vectorize-memory-check-threshold=1000")


def simulator_params(params: ModelParams) -> KernelParams:
    """The kernels' parameters as the simulator runs them: the model core's with ``sim_arith``,
    the distance ratio's log by its series and the alignment's rates as products by ``1 / dt``
    (:func:`shared.model.kernels.log_ratio`, :func:`~shared.model.kernels.per_time`: each
    within 2 ulp of the core's, which the worker and the one-run loop keep)."""
    return kernel_params(params)._replace(sim_arith=1.0)


@dataclass
class BatchResult:
    """Samples every ``sample_every_tu``: ``t`` ``(S,)``; ``P, M, O, collision_agents``
    ``(B, S)``; with ``record_state``, ``positions`` ``(B, S, N, 2)`` and ``headings``
    ``(B, S, N)`` and the anchor's position ``anchor`` ``(B, S, 2)`` (a guard dog differs per
    run); ``final_positions`` ``(B, N, 2)``, ``final_headings`` ``(B, N)``."""

    t: np.ndarray
    P: np.ndarray
    M: np.ndarray
    O: np.ndarray
    collision_agents: np.ndarray
    positions: np.ndarray | None
    headings: np.ndarray | None
    final_positions: np.ndarray
    final_headings: np.ndarray
    anchor: np.ndarray | None = None


def simulate_from(
    positions: np.ndarray,
    headings: np.ndarray,
    params: ModelParams,
    cfg: SimConfig,
    noise: Callable[[int, int], np.ndarray] | np.ndarray,
    record_state: bool = False,
    progress: Callable[[int], None] | None = None,
    window_only: bool = False,
) -> BatchResult:
    """Run ``B`` simulations from given states.

    ``positions``: ``(B, N, 2)``; ``headings``: ``(B, N)``; ``noise``: either a ``(B, steps,
    N)`` array of standard normals, or a function ``(b, n_steps) -> (n_steps, N)`` drawing the
    next chunk of run ``b``. ``progress(steps_done)`` is called after each chunk.
    ``window_only``: sample only the last ``cfg.window_samples`` sample times (what a sweep
    averages; the result's ``t`` says which), the trajectory being the same either way.
    """
    pos = np.asarray(positions, dtype=np.float64)
    th0 = np.asarray(headings, dtype=np.float64)
    if pos.ndim != 3 or pos.shape[2] != 2 or th0.shape != pos.shape[:2]:
        raise InputError(f"positions, headings: expected (B, N, 2) and (B, N), got {pos.shape} and {th0.shape}")
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(th0))):
        raise InputError("positions, headings: must be finite")
    n_runs, n = th0.shape
    steps = cfg.steps
    if isinstance(noise, np.ndarray) and noise.shape != (n_runs, steps, n):
        raise InputError(f"noise: expected shape {(n_runs, steps, n)}, got {noise.shape}")
    k = kernels()
    delay = params.delay_steps(cfg.dt_tu)
    anchor_disc = cfg.anchor.seen_as in ("individual", "both")
    if cfg.anchor.seen_as == "individual":
        params = params.replace(anchor=False)
    kp = simulator_params(params)
    size = max(n - 1 + int(anchor_disc), 1)
    px = np.ascontiguousarray(pos[:, :, 0])
    py = np.ascontiguousarray(pos[:, :, 1])
    th = th0.copy()
    rise = np.zeros((n_runs, n, size))
    fall = np.zeros((n_runs, n, size))
    count = np.zeros((n_runs, n), dtype=np.int64)
    prev_rise = np.zeros_like(rise)
    prev_fall = np.zeros_like(fall)
    prev_half = np.zeros_like(fall)
    prev_count = np.zeros_like(count)
    has_prev = np.zeros(n_runs, dtype=np.int64)
    prev_th = th.copy()
    ring = np.zeros((n_runs, max(delay, 1), n, 4))
    ring_pos = np.zeros(n_runs, dtype=np.int64)
    scene_delay = params.delay_frame == "current" and delay > 0
    ring_xy = np.zeros((n_runs, max(delay, 1) if scene_delay else 1, n + 1, 2))
    now_rise, now_fall = np.zeros((n, size)), np.zeros((n, size))
    now_count = np.zeros(n, dtype=np.int64)
    anc_half, anc_diff = np.zeros(n), np.zeros(n)
    head_cos, head_sin = np.zeros((n_runs, n)), np.zeros((n_runs, n))
    head_wrap = np.zeros((n_runs, n))
    match = np.zeros(size + 1, dtype=np.int64)
    slot_trig = np.zeros((n, size, 4))
    edge_trig = np.zeros((n, size + 1, 5))
    work = np.zeros((3, size), dtype=np.int64)
    edges_buf = np.zeros((5, size + 1))
    every = cfg.sample_every
    n_samples = (steps + every - 1) // every
    first_sample = max(0, n_samples - cfg.window_samples) if window_only else 0
    sample_from = first_sample * every
    n_samples -= first_sample
    metrics = np.zeros((n_runs, n_samples, 4))
    shape_state = (n_runs, n_samples, n) if record_state else (n_runs, 1, n)
    spx, spy, sth = np.zeros(shape_state), np.zeros(shape_state), np.zeros(shape_state)
    anchor_out = np.zeros((n_runs, n_samples, 2) if record_state else (n_runs, 1, 2))
    scene_x, scene_y = np.zeros(n), np.zeros(n)
    # The pair stage's scratch (sim.kernels.pair_stage), and each observer's sorted order.
    discs = n + int(anchor_disc)
    n_pairs = max(n * (discs - 1) - n * (n - 1) // 2, 1)
    scene, head = np.zeros((2, n + 1, 1)), np.zeros((3, n, 1))
    gathered, pairs = np.zeros((8, n_pairs)), np.zeros((12, n_pairs))
    unsorted = np.zeros((2, size))
    # a fresh writable array: ascontiguousarray of a broadcast view with every repeated axis of
    # length 1 (one run of one agent) would return the read-only view itself
    order = np.empty((n_runs, n, size), dtype=np.int64)
    order[...] = np.arange(size, dtype=np.int64)
    # The exact optic flow's buffers (matching = "exact"), a token size otherwise: untouched then.
    exact = params.matching == "exact"
    edge_disc = np.zeros((n, size + 1, 2) if exact else (1, 1, 2), dtype=np.int64)
    rates = np.zeros((n, size + 1, 2) if exact else (n, 1, 2))
    scene_v = np.zeros((2, n + 1))
    ring_v = np.zeros((n_runs, max(delay, 1), n + 1, 2) if exact and scene_delay else (n_runs, 1, 1, 2))
    anchor_prev = np.zeros((n_runs, 2))
    noise_scale = params.noise_per_step(cfg.dt_tu)
    guard = cfg.anchor.guard(cfg.dt_tu, cfg.speed)
    dog = np.zeros((n_runs, 2))  # each run's guard dog (placed on its first step)
    done = 0
    sample0 = 0
    while done < steps:
        chunk = min(CHUNK_STEPS, steps - done)
        if isinstance(noise, np.ndarray):
            xi = np.ascontiguousarray(noise[:, done : done + chunk, :])
        else:
            xi = np.stack([noise(b, chunk) for b in range(n_runs)])
        n_chunk_samples = max(0, -(-(done + chunk) // every) - (-(-max(done, sample_from) // every)))
        out = np.zeros((n_runs, max(n_chunk_samples, 1), 4))
        o_px = np.zeros((n_runs, max(n_chunk_samples, 1), n)) if record_state else spx
        o_py = np.zeros_like(o_px) if record_state else spy
        o_th = np.zeros_like(o_px) if record_state else sth
        o_anchor = np.zeros((n_runs, o_px.shape[1], 2)) if record_state else anchor_out
        written = k.step_batch(
            px,
            py,
            th,
            kp,
            cfg.dt_tu,
            chunk,
            done,
            delay,
            cfg.speed,
            cfg.radius,
            cfg.anchor.positions((done + np.arange(chunk)) * cfg.dt_tu, cfg.anchor_xy_a),
            guard,
            dog,
            params.anchor_radius_a * cfg.radius,
            anchor_disc,
            noise_scale,
            xi,
            every,
            sample_from,
            rise,
            fall,
            count,
            prev_rise,
            prev_fall,
            prev_half,
            prev_count,
            has_prev,
            prev_th,
            head_cos,
            head_sin,
            head_wrap,
            ring,
            ring_pos,
            ring_xy,
            now_rise,
            now_fall,
            now_count,
            anc_half,
            anc_diff,
            match,
            slot_trig,
            edge_trig,
            work,
            edges_buf,
            scene_x,
            scene_y,
            scene,
            head,
            gathered,
            pairs,
            order,
            unsorted,
            out,
            o_px,
            o_py,
            o_th,
            o_anchor,
            record_state,
            edge_disc,
            rates,
            scene_v,
            ring_v,
            anchor_prev,
        )
        metrics[:, sample0 : sample0 + written] = out[:, :written]
        if record_state:
            spx[:, sample0 : sample0 + written] = o_px[:, :written]
            spy[:, sample0 : sample0 + written] = o_py[:, :written]
            sth[:, sample0 : sample0 + written] = o_th[:, :written]
            anchor_out[:, sample0 : sample0 + written] = o_anchor[:, :written]
        sample0 += written
        done += chunk
        if progress is not None:
            progress(done)
    t = (first_sample + np.arange(n_samples)) * every * cfg.dt_tu
    return BatchResult(
        t=t,
        P=metrics[:, :, 0],
        M=metrics[:, :, 1],
        O=metrics[:, :, 2],
        collision_agents=metrics[:, :, 3].astype(np.int64),
        positions=np.stack([spx, spy], axis=-1) if record_state else None,
        headings=sth if record_state else None,
        final_positions=np.stack([px, py], axis=-1),
        final_headings=th,
        anchor=anchor_out if record_state else None,
    )


def simulate(
    params: ModelParams,
    cfg: SimConfig,
    seed: int,
    run_ids: Sequence[int],
    record_state: bool = False,
    progress: Callable[[int], None] | None = None,
    window_only: bool = False,
) -> BatchResult:
    """Run ``len(run_ids)`` seeded simulations: run ``r`` starts from and is driven by
    :func:`run_rng` ``(seed, r)`` (initial state first, then the noise, chunk by chunk).
    ``window_only``: see :func:`simulate_from`."""
    rngs = [run_rng(seed, r) for r in run_ids]
    if not rngs:
        raise InputError("run_ids: at least one run is needed")
    starts = [cfg.init.sample(cfg.n_agents, rng, cfg.anchor_xy_a) for rng in rngs]
    pos = np.stack([s[0] for s in starts])
    th = np.stack([s[1] for s in starts])

    def draw(b: int, n_steps: int) -> np.ndarray:
        return rngs[b].standard_normal((n_steps, cfg.n_agents))

    return simulate_from(
        pos, th, params, cfg, draw, record_state=record_state, progress=progress, window_only=window_only
    )
