"""The virtual agents of ``flock run`` (``[virtual]``, mixed reality), in the administrator's metres.

:class:`sim.virtual.VirtualFlock` runs the loop's model in robot radii, one step per frame;
:class:`VirtualAgents` places it around the run's anchor and steps it on what the robots'
panoramas were built from: the robots' poses as vision found them in that frame (and the
anchor, when it is seen as an individual).
"""

from __future__ import annotations

import numpy as np

from deploy.run.config import RunConfig
from shared.bolt import TIME_UNIT_S
from sim.virtual import VirtualFlock


class VirtualAgents:
    """``[virtual] agents`` virtual agents around ``anchor_m`` (the run's anchor, m; the
    arena's origin when it has none), started from ``[run] seed`` and ``[virtual] seed``."""

    def __init__(self, cfg: RunConfig, anchor_m: tuple[float, float] | None) -> None:
        v = self.settings = cfg.virtual
        a = self.radius_m = cfg.admin.panorama.robot_radius_m
        anchor = anchor_m or (0.0, 0.0)
        self.flock = VirtualFlock(
            v.agents,
            cfg.loop.model,
            cfg.run.frame_period_s / TIME_UNIT_S,
            np.random.default_rng([cfg.run.seed, v.seed, 0x717]),
            anchor_xy_a=(anchor[0] / a, anchor[1] / a),
            disc_radius_a=v.disc_radius_a,
            min_separation_a=v.min_separation_a,
        )

    @property
    def positions_a(self) -> np.ndarray:
        """``(M, 2)`` robot radii, a fresh array."""
        return self.flock.positions

    def positions_m(self) -> np.ndarray:
        """``(M, 2)`` arena metres, a fresh array (a background thread may keep it)."""
        return self.flock.positions * self.radius_m

    def step(
        self,
        seen_xy_m: np.ndarray,
        seen_h: np.ndarray,
        anchor_m: tuple[float, float] | None,
        anchor_disc_m: np.ndarray | None,
    ) -> None:
        """One frame: the robots as vision saw them (``(N, 2)`` m, ``(N,)`` rad, NaN where
        unseen), a moving anchor this frame (m) and the anchor as a disc among the agents
        (``(1, 2)`` m) when it is seen as an individual."""
        a = self.radius_m
        if anchor_m is not None:
            self.flock.anchor = (anchor_m[0] / a, anchor_m[1] / a)
        others_xy, others_h = seen_xy_m / a, seen_h
        if anchor_disc_m is not None:
            others_xy, others_h = np.vstack([others_xy, anchor_disc_m / a]), np.append(others_h, 0.0)
        self.flock.step(others_xy, others_h)


def virtual_agents(cfg: RunConfig, anchor_m: tuple[float, float] | None) -> VirtualAgents | None:
    """The run's virtual agents, or ``None`` when ``[virtual] agents = 0``."""
    return VirtualAgents(cfg, anchor_m) if cfg.virtual.agents else None
