"""The exact optic flow of a simulated scene (``matching = "exact"``), for the one-run loop.

Each visible edge of a panorama is the tangent of one disc seen from the observer: at bearing
``beta`` and half-width ``alpha = arcsin(a / d)`` (``pi / 2`` once ``d <= a``), its rising edge
is ``beta - theta - alpha`` and its falling edge ``beta - theta + alpha``. With the relative
position ``r`` and velocity ``v`` of the disc, ``beta' = (r x v) / d^2`` and
``alpha' = -a (r . v) / (d^2 sqrt(d^2 - a^2))``; the body frame adds ``-theta'``, the
observer's own turning. These are the rates the model core's ``alignment_exact`` turns into
each object's flow and divergence; the simulator computes the same in its compiled loop
(:func:`sim.kernels.exact_edge_rates`), finding each edge's disc from its merge, where this
module finds it from the angles (an independent route, for the agreement test).
"""

from __future__ import annotations

import numpy as np

TWO_PI = 2.0 * np.pi


def _wrap(x: np.ndarray) -> np.ndarray:
    return (x + np.pi) % TWO_PI - np.pi


def disc_edge_rates(rel_pos: np.ndarray, rel_vel: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """World-frame angular rates (rad per time unit) of the rising and falling edges of discs
    of ``radius`` at ``rel_pos`` ``(M, 2)`` from the observer, moving at ``rel_vel`` ``(M, 2)``
    relative to it: two ``(M,)`` arrays. A disc whose centre is within ``radius`` keeps its
    half-width (``pi / 2``) and a coincident one its bearing (straight ahead): 0 there."""
    dx, dy = rel_pos[:, 0], rel_pos[:, 1]
    vx, vy = rel_vel[:, 0], rel_vel[:, 1]
    d2 = dx * dx + dy * dy
    apart = d2 > 0.0
    far = d2 > radius * radius
    safe = np.where(apart, d2, 1.0)
    beta = np.where(apart, (dx * vy - dy * vx) / safe, 0.0)
    root = np.sqrt(np.where(far, d2 - radius * radius, 1.0))
    alpha = np.where(far, -radius * (dx * vx + dy * vy) / (safe * root), 0.0)
    return beta - alpha, beta + alpha


def edge_rates(
    edges: np.ndarray,
    observer_xy: np.ndarray,
    observer_v: np.ndarray,
    heading_rad: float,
    turn_rate: float,
    discs_xy: np.ndarray,
    discs_v: np.ndarray,
    radius: float,
) -> np.ndarray:
    """The body-frame rates ``(K, 2)`` of the rising and falling edges of the ``K`` objects
    ``edges`` ``(K, 2)`` of a panorama seen from ``observer_xy`` ``(2,)`` at ``heading_rad``,
    the observer moving at ``observer_v`` ``(2,)`` and turning at ``turn_rate`` (rad per time
    unit), among discs at ``discs_xy`` ``(M, 2)`` moving at ``discs_v`` ``(M, 2)`` (every other
    disc it sees). Each edge is assigned to the disc whose own edge lies nearest to it in angle;
    a full panorama has no edges and rates 0 (its picture does not move)."""
    edges = np.asarray(edges, dtype=np.float64).reshape(-1, 2)
    out = np.zeros((edges.shape[0], 2))
    if edges.shape[0] == 0 or edges[0, 1] - edges[0, 0] >= TWO_PI:
        return out
    rel = np.asarray(discs_xy, dtype=np.float64) - observer_xy
    vel = np.asarray(discs_v, dtype=np.float64) - observer_v
    d = np.hypot(rel[:, 0], rel[:, 1])
    alpha = np.arcsin(np.minimum(1.0, radius / np.where(d > 0.0, d, 1.0)))
    alpha = np.where(d > 0.0, alpha, 0.5 * np.pi)
    centre = np.where(d > 0.0, np.arctan2(rel[:, 1], rel[:, 0]) - heading_rad, 0.0)
    start = centre - alpha
    end = centre + alpha
    rise_rate, fall_rate = disc_edge_rates(rel, vel, radius)
    coincident = d == 0.0
    for q, (lo, hi) in enumerate(edges):
        j = int(np.argmin(np.abs(_wrap(start - lo))))
        f = int(np.argmin(np.abs(_wrap(end - hi))))
        out[q, 0] = 0.0 if coincident[j] else rise_rate[j] - turn_rate
        out[q, 1] = 0.0 if coincident[f] else fall_rate[f] - turn_rate
    return out
