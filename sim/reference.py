"""The one-run loop: the model core's public API stepped in plain Python.

This is the oracle the vectorised simulator is tested against, and the exact sequence a
robot's worker performs (panorama, previous panorama, own heading change, delay, rate).

Step ``n`` (state ``x_n, theta_n`` at ``t_n = n dt``):

1. every agent's panorama of the current state (and the anchor channel);
2. terms from this panorama and the previous one (no optic flow at ``n = 0``);
3. the terms pass through a delay line of ``tau / dt`` steps (zeros until it fills); with
   ``delay_frame = "current"`` the scene does instead: step ``n`` perceives every position of
   step ``n - tau / dt`` in the current body frame (no terms before that step);
   with ``matching = "exact"`` the optic flow is the true kinematics' instead of matching's
   (:func:`sim.exactflow.edge_rates`: each agent moves at ``U e(theta_n)``, the velocity that
   brought it to ``x_n``; the anchor at its last step's displacement over ``dt``);
4. ``theta_{n+1} = theta_n + dt * rate + noise_per_step(dt) * xi_n`` (``k_noise sqrt(dt)`` by default);
5. ``x_{n+1} = x_n + U dt e(theta_{n+1})`` (the heading just chosen is the one driven).

Samples (metrics, and optionally the state) are taken of state ``n`` before the update when
``n`` is a multiple of ``sample_every``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.errors import InputError
from shared.metrics import collision_agents, milling, polarization
from shared.model.core import DelayLine, Terms, perceive
from shared.model.kernels import wrap_angle
from shared.model.params import ModelParams
from shared.panorama import compute_panoramas
from sim.exactflow import edge_rates
from sim.kernels import guard_dog_step


@dataclass
class Trajectory:
    """Samples of one run: ``t`` ``(T,)``; ``positions`` ``(T, N, 2)``; ``headings`` ``(T, N)``;
    ``P, M, O`` ``(T,)``; ``collision_agents`` ``(T,)`` agents in a pair closer than 2a."""

    t: np.ndarray
    positions: np.ndarray
    headings: np.ndarray
    P: np.ndarray
    M: np.ndarray
    O: np.ndarray
    collision_agents: np.ndarray
    final_positions: np.ndarray
    final_headings: np.ndarray


def run_reference(
    positions: np.ndarray,
    headings: np.ndarray,
    params: ModelParams,
    dt_tu: float,
    steps: int,
    noise: np.ndarray,
    sample_every: int = 1,
    speed: float = 1.0,
    radius: float = 1.0,
    anchor_xy: tuple[float, float] = (0.0, 0.0),
    compiled: bool = False,
    anchor_path: np.ndarray | None = None,
    anchor_seen_as: str = "channel",
    guard: np.ndarray | None = None,
) -> Trajectory:
    """Run one simulation for ``steps`` steps; ``noise``: ``(steps, N)`` standard normals.

    ``anchor_path``: ``(steps, 2)`` anchor positions per step (a moving anchor), else the anchor
    stays at ``anchor_xy``. ``anchor_seen_as``: ``channel`` (the paper), ``individual`` (a disc
    of ``radius`` among the neighbours, no channel) or ``both``. ``guard``: ``(4,)`` guard-dog
    parameters (``AnchorScene.guard``); when on, the anchor is a guard dog moved at the start
    of every step (:func:`sim.kernels.guard_dog_step`, here uncompiled) instead.
    """
    x = np.array(positions, dtype=np.float64)
    theta = np.array(headings, dtype=np.float64)
    n = x.shape[0]
    if noise.shape != (steps, n):
        raise InputError(f"noise: expected shape {(steps, n)}, got {noise.shape}")
    delay = [DelayLine(params.delay_steps(dt_tu)) for _ in range(n)]
    previous = None
    previous_theta = theta.copy()
    if anchor_seen_as == "individual":
        params = params.replace(anchor=False)
    disc = anchor_seen_as in ("individual", "both")
    path = np.tile(np.asarray(anchor_xy, dtype=np.float64), (steps, 1)) if anchor_path is None else anchor_path
    samples: dict[str, list] = {k: [] for k in ("t", "pos", "th", "P", "M", "O", "C")}
    noise_scale = params.noise_per_step(dt_tu)
    dog = np.zeros(2)
    # delay_frame = "current": the delay holds the scene (positions, anchor), not the terms;
    # each agent perceives the scene of lag steps ago in its current body frame.
    lag = params.delay_steps(dt_tu)
    scene_delay = params.delay_frame == "current" and lag > 0
    scenes: list[tuple[np.ndarray, ...]] = []
    exact = params.matching == "exact"
    last_where = None

    def rates_of(i: int, pan, xy: np.ndarray, where: np.ndarray, v: np.ndarray, v_anchor: np.ndarray) -> np.ndarray:
        # observer i's edges' body-frame rates among every other disc of the perceived scene
        others = np.arange(n) != i
        discs_xy, discs_v = xy[others], v[others]
        if disc:
            discs_xy = np.vstack([discs_xy, where[None, :]])
            discs_v = np.vstack([discs_v, v_anchor[None, :]])
        turn = wrap_angle(float(theta[i] - previous_theta[i])) / dt_tu
        return edge_rates(pan.edges, xy[i], v[i], float(theta[i]), turn, discs_xy, discs_v, radius)

    def view(xy: np.ndarray, where: np.ndarray) -> list:
        return compute_panoramas(
            xy,
            theta,
            radius=radius,
            anchor=tuple(where) if params.anchor else None,
            anchor_radius=params.anchor_radius_a * radius,
            compiled=compiled,
            extra_positions=where[None, :] if disc else None,
        )

    for step in range(steps):
        where = path[step]
        if guard is not None and guard[0] != 0.0:
            guard_dog_step(dog, x[:, 0], x[:, 1], n, step * dt_tu, step == 0, guard)
            where = dog.copy()
        where = np.array(where, dtype=np.float64)
        # the velocities of now: U e(theta_n) brought each agent to x_n
        v_now = speed * np.stack([np.cos(theta), np.sin(theta)], axis=1)
        v_anchor_now = np.zeros(2) if last_where is None else (where - last_where) / dt_tu
        last_where = where
        if scene_delay:
            scenes.append((x.copy(), where, v_now, v_anchor_now))
            seen_scene = scenes.pop(0) if len(scenes) > lag else None
        else:
            seen_scene = (x, where, v_now, v_anchor_now)
        pans = view(seen_scene[0], seen_scene[1]) if seen_scene is not None else None
        if step % sample_every == 0:
            samples["t"].append(step * dt_tu)
            samples["pos"].append(x.copy())
            samples["th"].append(theta.copy())
            samples["P"].append(float(polarization(theta)))
            samples["M"].append(float(milling(x, theta)))
            seen = view(x, where) if scene_delay else pans
            samples["O"].append(float(np.mean([p.coverage for p in seen])))
            samples["C"].append(int(collision_agents(x, radius)))
        rates = np.zeros(n)
        if pans is not None:
            for i in range(n):
                if previous is None:
                    terms = perceive(pans[i], None, params, dt_tu, compiled=compiled)
                else:
                    terms = perceive(
                        pans[i],
                        previous[i],
                        params,
                        dt_tu,
                        heading_change_rad=theta[i] - previous_theta[i],
                        compiled=compiled,
                        edge_rates=rates_of(i, pans[i], *seen_scene) if exact else None,
                    )
                # With the scene delayed, the terms act at once; otherwise they are delayed.
                delayed: Terms = terms if scene_delay else delay[i].push(terms)
                rates[i] = delayed.heading_rate(params)
            previous, previous_theta = pans, theta.copy()
        theta = theta + dt_tu * rates + noise_scale * noise[step]
        x = x + speed * dt_tu * np.stack([np.cos(theta), np.sin(theta)], axis=1)
    return Trajectory(
        t=np.array(samples["t"]),
        positions=np.array(samples["pos"]).reshape(-1, n, 2),
        headings=np.array(samples["th"]).reshape(-1, n),
        P=np.array(samples["P"]),
        M=np.array(samples["M"]),
        O=np.array(samples["O"]),
        collision_agents=np.array(samples["C"]),
        final_positions=x,
        final_headings=theta,
    )
