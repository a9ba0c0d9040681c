"""The simulated feed of the emulated rig: the world's state as the overhead camera sees it.

A :class:`~sim.world.protocol.WorldSnapshot` gives positions (m, arena frame), headings (rad,
counter-clockwise), speeds (m/s) and what every emulated BOLT was told to show (front and
back LEDs, the 8x8 matrix). :class:`CameraPlacement` is where the camera really hangs over the
arena (the truth, which the administrator's calibration only estimates); :func:`snapshot_poses`
turns a snapshot into image poses with each robot's *recorded* lights, and :class:`WorldCamera`
renders them to raw Bayer frames. So the camera shows what the robots actually show: a robot
whose worker set the wrong pattern, or never connected, looks wrong or dark, as on a rig.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from shared.config import setting, validate
from shared.errors import InputError
from sim.camera.render import Lights, Renderer, RobotPose


@dataclass(frozen=True)
class CameraPlacement:
    """The camera over the arena, looking straight down: ``metres_per_px`` on the floor,
    the arena origin (the anchor's default place) imaged at ``origin_px``, and the arena's
    ``y`` pointing up the image when ``y_up`` (a camera looking down at a right-handed arena
    flips it). Defaults: the paper's 2.7 m over 1200 px, origin at the image centre, which is
    also the administrator's default calibration."""

    metres_per_px: float = setting(2.7 / 1200.0, lo=1e-7, hi=10.0)
    origin_px: tuple[float, float] = (959.5, 599.5)
    y_up: bool = True

    def __post_init__(self) -> None:
        validate(self, "placement.")

    def to_image(self, xy_m: np.ndarray, heading_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arena ``(N, 2)`` m and ``(N,)`` rad (CCW) to image ``(N, 2)`` px and image headings
        (``atan2(dy, dx)`` with y down)."""
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        s = -1.0 if self.y_up else 1.0
        px = np.empty_like(xy)
        px[:, 0] = self.origin_px[0] + xy[:, 0] / self.metres_per_px
        px[:, 1] = self.origin_px[1] + s * xy[:, 1] / self.metres_per_px
        h = np.asarray(heading_rad, dtype=np.float64)
        return px, (s * h + math.pi) % (2 * math.pi) - math.pi


def snapshot_poses(snap, ids: Sequence[int], placement: CameraPlacement) -> list[RobotPose]:
    """The image poses of every robot in ``snap``: ``ids[i]`` is the identity of the world's
    i-th BOLT (what its worker was told to show); velocities from the speeds (motion blur);
    lights from what the BOLT recorded."""
    n = snap.positions.shape[0]
    if len(ids) != n:
        raise InputError(f"ids: {len(ids)} given for {n} robots in the snapshot")
    px, h_img = placement.to_image(snap.positions, snap.headings)
    s = -1.0 if placement.y_up else 1.0
    v = np.asarray(snap.speeds, dtype=np.float64) / placement.metres_per_px
    vx, vy = v * np.cos(snap.headings), s * v * np.sin(snap.headings)
    out = []
    for i in range(n):
        lights = Lights(
            tuple(int(c) for c in snap.front[i]),
            tuple(int(c) for c in snap.back[i]),
            np.asarray(snap.matrix[i], dtype=np.uint8),
        )
        out.append(
            RobotPose(
                int(ids[i]), float(px[i, 0]), float(px[i, 1]), float(h_img[i]), float(vx[i]), float(vy[i]), 0.0, lights
            )
        )
    return out


class WorldCamera:
    """Raw frames of world snapshots: :func:`snapshot_poses` then the renderer.

    ``renderer``: the simulated camera (its palette matters only for robots drawn without
    recorded lights: none here); ``rng``: the sensor noise, drawn frame by frame, so a seed
    gives the same frames for the same world. A context manager, as every frame source is."""

    def __init__(
        self, renderer: Renderer, placement: CameraPlacement, ids: Sequence[int], rng: np.random.Generator
    ) -> None:
        if not isinstance(rng, np.random.Generator):
            raise InputError("rng: expected a numpy.random.Generator")
        self.renderer, self.placement, self.ids, self.rng = renderer, placement, list(ids), rng

    def render(self, snap) -> np.ndarray:
        """``(H, W)`` uint16 raw RGGB mosaic of ``snap`` (see :meth:`Renderer.render_raw`)."""
        return self.renderer.render_raw(snapshot_poses(snap, self.ids, self.placement), self.rng)

    def close(self) -> None:
        pass

    def __enter__(self) -> WorldCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
