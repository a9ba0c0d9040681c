"""Settings of a simulated run: size, step, horizon, window, seed and initial conditions.

Lengths in agent radii (``_a``), times in time units ``a/U`` (``_tu``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shared.config import setting, validate
from shared.errors import ConfigError


@dataclass(frozen=True)
class InitialConditions:
    """Where runs start (the paper does not say; see docs/explanations/model.md, "Initial conditions").

    Positions uniform in a disc of ``disc_radius_a`` around the anchor, rejected until every
    pair is at least ``min_separation_a`` apart; headings uniform on the circle. A compact,
    disordered, collision-free start lets the dynamics choose the phase instead of the start.
    """

    disc_radius_a: float = setting(6.0, lo=0.0, lo_open=True, hi=1e4)
    min_separation_a: float = setting(2.5, lo=0.0, hi=1e3)

    def __post_init__(self) -> None:
        validate(self, "init.")

    def sample(
        self, n_agents: int, rng: np.random.Generator, centre: tuple[float, float] = (0.0, 0.0)
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(positions (N, 2), headings (N,))`` drawn from ``rng``."""
        pos = np.zeros((n_agents, 2))
        placed = 0
        attempts = 0
        while placed < n_agents:
            attempts += 1
            if attempts > 10000 * n_agents:
                raise ConfigError(
                    f"init: cannot place {n_agents} agents {self.min_separation_a} a apart "
                    f"in a disc of radius {self.disc_radius_a} a"
                )
            r = self.disc_radius_a * np.sqrt(rng.random())
            phi = rng.uniform(-np.pi, np.pi)
            p = np.array([centre[0] + r * np.cos(phi), centre[1] + r * np.sin(phi)])
            if placed and np.min(np.hypot(*(pos[:placed] - p).T)) < self.min_separation_a:
                continue
            pos[placed] = p
            placed += 1
        headings = rng.uniform(-np.pi, np.pi, n_agents)
        return pos, headings


@dataclass(frozen=True)
class AnchorScene:
    """Where the anchor is and how agents see it (the paper's future work, in the simulator).

    ``motion``: ``static`` (at ``SimConfig.anchor_xy_a``, the paper), ``circle`` (the anchor
    moves around that point on a circle of ``circle_radius_a``, one turn per
    ``circle_period_tu``, counter-clockwise, starting on the +x side), ``path`` (piecewise
    linear through ``path`` waypoints ``(t_tu, x_a, y_a)``, held at the ends) or ``guard``
    (a "guard dog": an agent that patrols around the flock. Its goal at time ``t`` is the
    flock's centre of mass plus ``circle_radius_a`` in the direction ``2 pi t /
    circle_period_tu``; it runs toward the goal at ``guard_speed_u`` times the agents' speed
    at most, so it lags behind a flock that moves off and catches up; it starts on its goal).
    A guard dog depends on the agents, so :meth:`positions` cannot give it in advance: the
    simulator and the loop move it step by step (:func:`sim.kernels.guard_dog_step`).
    ``seen_as``: ``channel`` (the paper's separate, always-visible channel), ``individual`` (a
    disc of the agents' radius among the neighbours: it occludes and is occluded, attracts and
    repels like any agent; no channel) or ``both``.
    """

    motion: str = setting("static", choices=("static", "circle", "path", "guard"))
    circle_radius_a: float = setting(10.0, lo=0.0, hi=1e5)
    circle_period_tu: float = setting(500.0, lo=0.0, lo_open=True, hi=1e8)
    guard_speed_u: float = setting(2.0, lo=0.0, lo_open=True, hi=1e3)
    path: tuple[tuple[float, float, float], ...] = ()
    seen_as: str = setting("channel", choices=("channel", "individual", "both"))

    def __post_init__(self) -> None:
        validate(self, "anchor.")
        if self.motion == "path":
            if not self.path:
                raise ConfigError("anchor.path: needs at least one (t_tu, x_a, y_a) waypoint for motion = 'path'")
            times = [w[0] for w in self.path]
            if any(b <= a for a, b in zip(times, times[1:])):
                raise ConfigError(f"anchor.path: waypoint times must increase, got {times}")
            if not np.all(np.isfinite(np.asarray(self.path, dtype=float))):
                raise ConfigError("anchor.path: waypoints must be finite")

    def guard(self, dt_tu: float, speed: float) -> np.ndarray:
        """The guard dog's parameters for :func:`sim.kernels.guard_dog_step`: ``(4,)``
        ``[on, radius (a), angular rate (rad per time unit), longest step (a)]``; all zero
        unless ``motion == "guard"``."""
        if self.motion != "guard":
            return np.zeros(4)
        return np.array(
            [1.0, self.circle_radius_a, 2.0 * np.pi / self.circle_period_tu, self.guard_speed_u * speed * dt_tu]
        )

    def positions(self, t_tu: np.ndarray, centre: tuple[float, float]) -> np.ndarray:
        """``(T, 2)`` anchor positions at times ``t_tu`` ``(T,)`` (a guard dog: ``centre``,
        a placeholder; it moves with the agents)."""
        t = np.asarray(t_tu, dtype=np.float64)
        if self.motion == "circle":
            angle = 2.0 * np.pi * t / self.circle_period_tu
            return np.stack(
                [centre[0] + self.circle_radius_a * np.cos(angle), centre[1] + self.circle_radius_a * np.sin(angle)],
                axis=1,
            )
        if self.motion == "path":
            w = np.asarray(self.path, dtype=np.float64)
            return np.stack([np.interp(t, w[:, 0], w[:, 1]), np.interp(t, w[:, 0], w[:, 2])], axis=1)
        return np.tile(np.asarray(centre, dtype=np.float64), (t.shape[0], 1))


@dataclass(frozen=True)
class SimConfig:
    """One simulated run (or each run of a batch)."""

    n_agents: int = setting(10, lo=1, hi=100000)
    dt_tu: float = setting(0.1, lo=0.0, lo_open=True, hi=10.0)
    duration_tu: float = setting(5000.0, lo=0.0, lo_open=True, hi=1e8)
    window_tu: float = setting(1000.0, lo=0.0, lo_open=True, hi=1e8)
    sample_every_tu: float = setting(1.0, lo=0.0, lo_open=True, hi=1e6)
    speed: float = setting(1.0, lo=0.0, hi=1e3, doc="U in a per time unit")
    radius: float = setting(1.0, lo=0.0, lo_open=True, hi=1e3, doc="agent radius a")
    anchor_xy_a: tuple[float, float] = (0.0, 0.0)
    anchor: AnchorScene = field(default_factory=AnchorScene)
    init: InitialConditions = field(default_factory=InitialConditions)

    def __post_init__(self) -> None:
        validate(self)
        if self.window_tu > self.duration_tu:
            raise ConfigError(f"window_tu = {self.window_tu!r}: longer than duration_tu = {self.duration_tu!r}")
        for name in ("duration_tu", "sample_every_tu"):
            value = getattr(self, name)
            steps = value / self.dt_tu
            if abs(steps - round(steps)) > 1e-6:
                raise ConfigError(f"{name} = {value!r}: not a whole number of steps of dt_tu = {self.dt_tu!r}")

    @property
    def steps(self) -> int:
        return int(round(self.duration_tu / self.dt_tu))

    @property
    def sample_every(self) -> int:
        return int(round(self.sample_every_tu / self.dt_tu))

    @property
    def n_samples(self) -> int:
        return self.steps // self.sample_every

    @property
    def window_samples(self) -> int:
        return max(1, int(round(self.window_tu / self.sample_every_tu)))
