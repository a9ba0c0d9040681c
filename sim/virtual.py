"""Virtual agents for mixed reality: simulated individuals among real (or emulated) robots.

The paper's future work asks for flocks of hundreds by adding virtual individuals that the
robots see and that see the robots. :class:`VirtualFlock` steps ``n`` virtual agents with the
very model the robots' workers run (``sim.kernels.step_virtual``, compiled from the model
core's kernels), treating the robots' poses of the frame as discs among them; the caller
hands the virtual agents' positions to the administrator
(:meth:`administrator.pipeline.Administrator.process`, ``virtual_agents_m``), so every
robot's panorama shows them too. Units: robot radii ``a`` and time units ``a/U``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from shared.config import setting, validate
from shared.errors import InputError
from shared.model.core import kernel_params
from shared.model.params import ModelParams
from sim.batch import kernels


@dataclass(frozen=True)
class VirtualAgents:
    """``agents`` virtual individuals (0: none), started uniformly in a disc of
    ``disc_radius_a`` around the anchor, at least ``min_separation_a`` apart, headings
    uniform; ``seed`` of their start and noise (with the run's seed)."""

    agents: int = setting(0, lo=0, hi=2000)
    disc_radius_a: float = setting(25.0, lo=1.0, hi=1e4)
    min_separation_a: float = setting(2.5, lo=0.0, hi=100.0)
    seed: int = setting(0, lo=0, hi=2**63 - 1)

    def __post_init__(self) -> None:
        validate(self, "virtual.")


def start_positions(
    n: int,
    disc_radius: float,
    min_separation: float,
    rng: np.random.Generator,
    centre: tuple[float, float] = (0.0, 0.0),
    max_tries: int = 200_000,
) -> np.ndarray:
    """``(n, 2)`` uniform in the disc, every pair at least ``min_separation`` apart."""
    out = np.zeros((n, 2))
    placed = tries = 0
    while placed < n:
        tries += 1
        if tries > max_tries:
            raise InputError(
                f"virtual agents: cannot place {n} agents {min_separation:g} a apart in a disc of "
                f"{disc_radius:g} a; enlarge virtual.disc_radius_a"
            )
        r = disc_radius * math.sqrt(rng.random())
        t = 2 * math.pi * rng.random()
        p = np.array([centre[0] + r * math.cos(t), centre[1] + r * math.sin(t)])
        if placed and np.min(np.hypot(*(out[:placed] - p).T)) < min_separation:
            continue
        out[placed] = p
        placed += 1
    return out


class VirtualFlock:
    """``n`` virtual agents stepping with the robots (see the module docstring).

    ``params``: the model (the loop's); ``dt_tu``: one frame; ``anchor_xy_a``: the anchor;
    ``rng``: start positions (unless ``start_xy_a``, ``start_h`` are given) and noise, ``n``
    standard normals per step. :meth:`step` advances one frame given the robots'
    poses; :attr:`positions` ``(n, 2)`` and :attr:`headings` ``(n,)`` are the state.
    """

    def __init__(
        self,
        n: int,
        params: ModelParams,
        dt_tu: float,
        rng: np.random.Generator,
        anchor_xy_a: tuple[float, float] = (0.0, 0.0),
        disc_radius_a: float = 25.0,
        min_separation_a: float = 2.5,
        speed: float = 1.0,
        radius: float = 1.0,
        start_xy_a: np.ndarray | None = None,
        start_h: np.ndarray | None = None,
    ) -> None:
        if not isinstance(rng, np.random.Generator):
            raise InputError("rng: expected a numpy.random.Generator")
        if n < 1:
            raise InputError(f"virtual agents: n = {n}: must be >= 1")
        if params.matching == "exact":
            # the robots' true velocities and turning are not known, only what the camera saw
            raise InputError(
                "virtual agents: matching = 'exact' needs every disc's true kinematics: use 'paper' or 'gated'"
            )
        self.n, self.params, self.dt, self.rng = n, params, float(dt_tu), rng
        self.anchor = tuple(map(float, anchor_xy_a))
        self.speed, self.radius = speed, radius
        self._k = kernels()
        self._kp = kernel_params(params)
        self.delay = params.delay_steps(self.dt)
        if start_xy_a is None:
            pos = start_positions(n, disc_radius_a, min_separation_a, rng, self.anchor)
            head = rng.uniform(-math.pi, math.pi, n)
        else:
            pos = np.asarray(start_xy_a, dtype=np.float64).reshape(n, 2)
            head = np.asarray(start_h, dtype=np.float64).reshape(n)
        self._x, self._y = pos[:, 0].copy(), pos[:, 1].copy()
        self._h = head.copy()
        self._noise_scale = params.noise_per_step(self.dt)
        self._prev = None  # per-agent previous panoramas, kept across robot counts
        self._prev_th = self._h.copy()
        self._ring = np.zeros((max(self.delay, 1), n, 4))
        self._ring_pos = np.zeros(1, dtype=np.int64)
        self._has_prev = np.zeros(1, dtype=np.int64)
        self._anc = (np.zeros(n), np.zeros(n))
        # delay_frame = "current": the scenes (every disc's position, virtual agents first, and
        # the anchor) of the last delay frames; the agents see the oldest in their current frame.
        self._scene_delay = params.delay_frame == "current" and self.delay > 0
        self._scenes: deque = deque()

    @property
    def positions(self) -> np.ndarray:
        return np.stack([self._x, self._y], axis=1)

    @property
    def headings(self) -> np.ndarray:
        return self._h.copy()

    def step(self, robots_xy_a: np.ndarray, robots_h: np.ndarray) -> None:
        """Advance one frame. ``robots_xy_a`` ``(R, 2)``, ``robots_h`` ``(R,)``: the robots
        seen this frame (rows with NaN are left out: an unseen robot is not a disc)."""
        rxy = np.asarray(robots_xy_a, dtype=np.float64).reshape(-1, 2)
        rh = np.asarray(robots_h, dtype=np.float64).reshape(-1)
        if rxy.shape[0] != rh.shape[0]:
            raise InputError(f"robots: {rxy.shape[0]} positions and {rh.shape[0]} headings")
        ok = np.all(np.isfinite(rxy), axis=1) & np.isfinite(rh)
        rxy, rh = rxy[ok], rh[ok]
        n = self.n
        x = np.concatenate([self._x, rxy[:, 0]])
        y = np.concatenate([self._y, rxy[:, 1]])
        h = np.concatenate([self._h, rh])
        sx, sy, (sax, say), perceives = x, y, self.anchor, True
        if self._scene_delay:
            self._scenes.append((x.copy(), y.copy(), self.anchor))
            perceives = len(self._scenes) > self.delay
            if perceives:
                sx, sy, (sax, say) = self._scenes.popleft()
        size = max(sx.shape[0] - 1, 1)
        if self._prev is None or self._prev[0].shape[1] < size:
            # previous rise, fall, half-width sines (n, size) and object counts (n,)
            grown = (np.zeros((n, size)), np.zeros((n, size)), np.zeros((n, size)), np.zeros(n, dtype=np.int64))
            if self._prev is not None:
                old = self._prev[0].shape[1]
                grown[0][:, :old], grown[1][:, :old], grown[2][:, :old], grown[3][:] = self._prev
            self._prev = grown
        k = self._prev[0].shape[1]
        rise, fall = np.zeros((sx.shape[0], k)), np.zeros((sx.shape[0], k))
        count = np.zeros(sx.shape[0], dtype=np.int64)
        self._k.step_virtual(
            x,
            y,
            h,
            n,
            self._kp,
            self.dt,
            0 if self._scene_delay else self.delay,
            self.speed,
            self.radius,
            self.params.anchor_radius_a * self.radius,
            self._noise_scale,
            self.rng.standard_normal(n),
            sx,
            sy,
            float(sax),
            float(say),
            perceives,
            rise,
            fall,
            count,
            *self._prev,
            self._has_prev,
            self._prev_th,
            self._ring,
            self._ring_pos,
            self._anc[0],
            self._anc[1],
            np.zeros(k + 1, dtype=np.int64),
            np.zeros((k + 1, 5)),
            np.zeros((5, k + 1)),
            np.zeros((3, k), dtype=np.int64),
        )
        self._x, self._y, self._h = x[:n].copy(), y[:n].copy(), h[:n].copy()
