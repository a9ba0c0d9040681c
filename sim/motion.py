"""A moving anchor frame by frame, for a loop that sees the flock (the scene logic of ``flock run``).

The simulator moves its anchor inside its own step (:class:`sim.config.AnchorScene`); a loop
that runs on a camera's frames (``flock run``'s administrator) asks :class:`AnchorMotion`
where the anchor is at each frame's scene time, and tells it where the flock was seen, which
a guard dog follows. The rules are the simulator's: :meth:`sim.config.AnchorScene.positions`
for ``circle`` and ``path``, :func:`sim.kernels.guard_dog_step` (one step per frame) for
``guard``.

Positions are in metres on the arena around ``base_m``, the configured anchor; scene
parameters are in robot radii ``a`` (``radius_m``) and time units, as in ``[anchor]``.
"""

from __future__ import annotations

import numpy as np

from sim.config import AnchorScene
from sim.kernels import guard_dog_step


class AnchorMotion:
    """Where a moving anchor is, frame by frame.

    ``scene``: the ``[anchor]`` settings; ``base_m``: the configured anchor (m), ``None`` when
    the run has none; ``radius_m``: the robots' radius ``a`` (m), the unit of the scene's
    lengths; ``frame_period_tu``: one frame in time units (a guard dog takes one step of at
    most ``guard_speed_u * frame_period_tu`` robot radii per frame)."""

    def __init__(
        self, scene: AnchorScene, base_m: tuple[float, float] | None, radius_m: float, frame_period_tu: float
    ) -> None:
        self.scene = scene
        self.base_m = base_m
        self.radius_m = float(radius_m)
        self.frame_period_tu = float(frame_period_tu)
        self._flock_a: np.ndarray | None = None  # the flock seen last frame, (F, 2) robot radii
        self._dog_a: np.ndarray | None = None  # the guard dog, (2,) robot radii

    @property
    def moving(self) -> bool:
        """Whether :meth:`at` gives positions (a static or absent anchor gives ``None``)."""
        return self.scene.motion != "static" and self.base_m is not None

    @property
    def follows_flock(self) -> bool:
        """Whether the anchor depends on where the flock is (a guard dog): then
        :meth:`saw` must be told every frame."""
        return self.scene.motion == "guard"

    def at(self, t_tu: float) -> tuple[float, float] | None:
        """The anchor's arena position (m) at scene time ``t_tu`` (time units), ``None`` for
        a static anchor or none. A guard dog takes one step here (call once per frame)."""
        if not self.moving:
            return None
        base, a = self.base_m, self.radius_m
        if self.scene.motion == "guard":
            return self._guard_dog(t_tu, base, a)
        offset = self.scene.positions(np.array([t_tu]), (0.0, 0.0))[0] * a
        return (float(base[0] + offset[0]), float(base[1] + offset[1]))

    def saw(self, flock_a: np.ndarray) -> None:
        """The flock as seen this frame, ``(F, 2)`` robot radii (the robots vision found and
        any virtual agents): the guard dog's next step goes around it."""
        self._flock_a = np.asarray(flock_a, dtype=np.float64).reshape(-1, 2)

    def _guard_dog(self, t_tu: float, base: tuple[float, float], a: float) -> tuple[float, float]:
        """The guard dog's place this frame (m), around the flock of the previous frame; at
        the configured anchor until a flock has been seen, then held where it was while
        none is."""
        flock = self._flock_a
        if flock is None or len(flock) == 0:
            return base if self._dog_a is None else (float(self._dog_a[0] * a), float(self._dog_a[1] * a))
        first = self._dog_a is None
        if first:
            self._dog_a = np.zeros(2)
        guard = self.scene.guard(self.frame_period_tu, 1.0)
        guard_dog_step(self._dog_a, flock[:, 0], flock[:, 1], len(flock), t_tu, first, guard)
        return (float(self._dog_a[0] * a), float(self._dog_a[1] * a))
