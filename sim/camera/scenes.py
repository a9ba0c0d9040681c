"""Test scenes for the simulated camera: robots placed at random, some of them touching, and
short motion sequences in which robots meet, roll in contact and part.

Poses are in image pixels (see :mod:`sim.camera.render`). Everything random comes from the
generator passed in.
"""

from __future__ import annotations

import math

import numpy as np

from shared.errors import InputError
from sim.camera.render import RobotPose


def random_scene(
    n: int,
    rng: np.random.Generator,
    width_px: int = 1920,
    height_px: int = 1200,
    radius_px: float = 15.56,
    contact_fraction: float = 0.3,
    speed_px_s: float = 0.0,
    gap_px: float = 6.0,
    border_px: float = 40.0,
    ids: list[int] | None = None,
) -> list[RobotPose]:
    """``n`` robots with random headings, about ``contact_fraction`` of them in touching pairs
    (centres ``2 R`` to ``2 R + 1.5`` px apart), the rest at least ``gap_px`` clear of anyone.

    ``speed_px_s``: each robot rolls forward at a speed drawn up to this (motion blur).
    ``ids``: identities to use (default ``0 .. n-1``), shuffled over the positions.
    """
    if n < 1:
        raise InputError(f"n = {n}: need at least one robot")
    ids = list(range(n)) if ids is None else list(ids)
    if len(ids) != n:
        raise InputError(f"ids: {len(ids)} given for {n} robots")
    ids = [ids[i] for i in rng.permutation(n)]
    r = radius_px
    centres: list[tuple[float, float]] = []
    n_pairs = int(round(contact_fraction * n / 2))
    lo, hi = (border_px + r, width_px - border_px - r), (border_px + r, height_px - border_px - r)

    def clear(p: tuple[float, float], need: float, others: list[tuple[float, float]]) -> bool:
        return all(math.hypot(p[0] - q[0], p[1] - q[1]) >= need for q in others)

    attempts = 0
    while len(centres) < 2 * n_pairs:
        attempts += 1
        if attempts > 100000:
            raise InputError(f"cannot place {n_pairs} touching pairs in {width_px}x{height_px}")
        a = (rng.uniform(*lo), rng.uniform(*hi))
        phi = rng.uniform(-math.pi, math.pi)
        d = 2 * r + rng.uniform(0.0, 1.5)
        b = (a[0] + d * math.cos(phi), a[1] + d * math.sin(phi))
        if not (lo[0] <= b[0] <= lo[1] and hi[0] <= b[1] <= hi[1]):
            continue
        if clear(a, 4 * r + gap_px, centres) and clear(b, 2 * r + gap_px, centres):
            centres += [a, b]
    while len(centres) < n:
        attempts += 1
        if attempts > 200000:
            raise InputError(f"cannot place {n} robots {gap_px} px apart in {width_px}x{height_px}")
        a = (rng.uniform(*lo), rng.uniform(*hi))
        if clear(a, 2 * r + gap_px, centres):
            centres.append(a)
    poses = []
    for ident, (x, y) in zip(ids, centres):
        h = rng.uniform(-math.pi, math.pi)
        s = rng.uniform(0.0, speed_px_s) if speed_px_s > 0 else 0.0
        poses.append(RobotPose(ident, x, y, h, s * math.cos(h), s * math.sin(h)))
    return poses


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def contact_sequence(
    rng: np.random.Generator,
    n_frames: int,
    frame_rate_hz: float = 168.0,
    n_free: int = 6,
    width_px: int = 1920,
    height_px: int = 1200,
    radius_px: float = 15.56,
    speed_px_s: float = 62.0,
) -> list[list[RobotPose]]:
    """Frames of a scene built to test identity keeping through contact:

    - two robots that orbit each other while touching (their centres ``2 R`` apart, headings
      tangent), a full turn over the sequence: their lights swap sides of the pair;
    - two robots that roll towards each other on parallel lines ``2 R`` apart, brush side by
      side and continue (a crossing in contact);
    - ``n_free`` robots rolling on circles elsewhere.

    ``speed_px_s``: the robots' speed (the paper's 0.14 m/s is about 62 px/s).
    """
    r = radius_px
    frames = []
    cx, cy = width_px * 0.3, height_px * 0.5
    x_mid, y_lane = width_px * 0.6, height_px * 0.5
    # keep the free robots' circles away from the contact scenes
    free = []
    for _robot in range(n_free):
        for _ in range(1000):
            c = (rng.uniform(0.1, 0.9) * width_px, rng.uniform(0.15, 0.85) * height_px)
            if (
                math.hypot(c[0] - cx, c[1] - cy) > 8 * r
                and math.hypot(c[0] - x_mid, c[1] - y_lane) > 12 * r
                and all(math.hypot(c[0] - f[0], c[1] - f[1]) > 7 * r for f, _, _ in free)
            ):
                break
        free.append((c, 2.0 * r, rng.uniform(-math.pi, math.pi)))
    duration = n_frames / frame_rate_hz
    omega_pair = 2 * math.pi / duration
    lane_len = speed_px_s * duration
    for k in range(n_frames):
        t = k / frame_rate_hz
        poses = []
        a = omega_pair * t
        for ident, sign in ((0, 1.0), (1, -1.0)):
            px = cx + sign * r * math.cos(a)
            py = cy + sign * r * math.sin(a)
            h = a + sign * math.pi / 2
            v = omega_pair * r
            poses.append(RobotPose(ident, px, py, wrap(h), v * math.cos(h), v * math.sin(h)))
        for ident, sign in ((2, 1.0), (3, -1.0)):
            x = x_mid + sign * (-0.5 * lane_len + speed_px_s * t)
            y = y_lane + sign * (r + 0.3)
            h = 0.0 if sign > 0 else math.pi
            poses.append(RobotPose(ident, x, y, h, sign * speed_px_s, 0.0))
        for j, (c, rad, phase) in enumerate(free):
            w = speed_px_s / rad
            ang = phase + w * t
            h = ang + math.pi / 2
            poses.append(
                RobotPose(
                    4 + j,
                    c[0] + rad * math.cos(ang),
                    c[1] + rad * math.sin(ang),
                    wrap(h),
                    speed_px_s * math.cos(h),
                    speed_px_s * math.sin(h),
                )
            )
        frames.append(poses)
    return frames
