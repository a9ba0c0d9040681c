"""Motion of the emulated BOLTs: heading slew, speed lag, disc collisions and arena walls.

Pure numpy on ``(N,)`` and ``(N, 2)`` arrays in metres, seconds and radians (world frame,
CCW). One call advances one physics step ``dt_s``:

1. heading turns toward its target at most ``slew_rate_rad_s * dt`` (shortest way round);
2. speed relaxes toward its target with time constant ``speed_tau_s`` (exact exponential);
3. position moves along the new heading (negative speed: backwards);
4. overlapping discs (centres closer than ``2 r``) are pushed apart along their centre line,
   half each, a few passes; discs are kept inside the square arena ``|x|, |y| <= half - r``.

Contacts are counted before they are resolved: ``pairs`` in contact and ``walls`` touched.
A contact costs no speed (the BOLT's wheels keep pushing): the displacement is simply undone,
which is what a stalled sphere pressing on another looks like from above.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * math.pi


@dataclass
class Bodies:
    """``pos`` ``(N, 2)`` m; ``heading`` ``(N,)`` rad; ``speed`` ``(N,)`` m/s."""

    pos: np.ndarray
    heading: np.ndarray
    speed: np.ndarray


def wrap(a: np.ndarray) -> np.ndarray:
    return a - TWO_PI * np.floor((a + math.pi) / TWO_PI)


def advance(
    b: Bodies,
    target_heading: np.ndarray,
    target_speed: np.ndarray,
    dt_s: float,
    slew_rate_rad_s: float,
    speed_tau_s: float,
    radius_m: float,
    arena_half_m: float,
    passes: int = 3,
) -> tuple[int, int]:
    """Advance ``b`` in place by ``dt_s``; returns ``(pairs in contact, wall contacts)``."""
    turn = np.clip(wrap(target_heading - b.heading), -slew_rate_rad_s * dt_s, slew_rate_rad_s * dt_s)
    b.heading = wrap(b.heading + turn)
    alpha = 1.0 - math.exp(-dt_s / speed_tau_s) if speed_tau_s > 0 else 1.0
    b.speed = b.speed + alpha * (target_speed - b.speed)
    b.pos = b.pos + (b.speed * dt_s)[:, None] * np.stack([np.cos(b.heading), np.sin(b.heading)], axis=1)
    pairs = resolve_contacts(b.pos, radius_m, passes)
    lim = arena_half_m - radius_m
    walls = int(np.count_nonzero(np.abs(b.pos) > lim))
    np.clip(b.pos, -lim, lim, out=b.pos)
    return pairs, walls


def resolve_contacts(pos: np.ndarray, radius_m: float, passes: int = 3) -> int:
    """Push overlapping discs apart in place; returns the pairs overlapping at the first pass."""
    n = pos.shape[0]
    if n < 2:
        return 0
    iu, ju = np.triu_indices(n, 1)
    first = 0
    for p in range(passes):
        d = pos[ju] - pos[iu]
        dist = np.hypot(d[:, 0], d[:, 1])
        overlap = 2 * radius_m - dist
        hit = overlap > 1e-12
        if p == 0:
            first = int(np.count_nonzero(hit))
        if not hit.any():
            break
        # Coincident centres have no direction: separate them along +x (deterministic).
        safe = np.where(dist > 1e-12, dist, 1.0)
        nx = np.where(dist > 1e-12, d[:, 0] / safe, 1.0)
        ny = np.where(dist > 1e-12, d[:, 1] / safe, 0.0)
        push = np.where(hit, overlap / 2, 0.0)
        delta = np.zeros_like(pos)
        np.add.at(delta, iu, -np.stack([nx * push, ny * push], axis=1))
        np.add.at(delta, ju, np.stack([nx * push, ny * push], axis=1))
        pos += delta
    return first
