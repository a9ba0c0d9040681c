"""The closed loop driven by the world's true poses instead of vision ("perfect vision").

This is the seam where vision plugs in: :class:`ClosedLoop` takes a ``perceive`` callable
that turns a :class:`~sim.world.protocol.WorldSnapshot` into a :class:`~administrator.hub.PanoramaFrame`;
:func:`truth_frame` is the one that reads the true poses. The simulated camera feed replaces it
with render -> vision -> panoramas, and nothing else changes.

Clocks:

- ``lockstep`` (:meth:`ClosedLoop.step_lockstep`): panoramas of the current world state are
  published, every robot's acknowledgement is awaited (each worker acknowledges after its
  command reached its emulated BOLT), then the world is told to advance one frame;
- ``realtime`` (:meth:`ClosedLoop.step_realtime`): the newest published world snapshot is
  turned into panoramas and published; heartbeats and leases are served until the next one.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from administrator.hub import LoopHub, PanoramaFrame
from shared.panorama import compute_panoramas
from shared.wire import FrameAck


def truth_frame(
    snap,
    robots: Sequence[int],
    radius_m: float,
    anchor_m: tuple[float, float] | None,
    anchor_radius_a: float = 1.0,
    compiled: bool = False,
) -> PanoramaFrame:
    """Every robot's exact panorama from the world's poses (metres -> agent radii here).

    ``robots[i]`` is the id of the world's i-th BOLT; ``anchor_m`` the anchor's centre (m) or
    ``None``; the capture time is the snapshot's ``wall_ns`` (when the world took it)."""
    a = radius_m
    anchor = None if anchor_m is None else (anchor_m[0] / a, anchor_m[1] / a)
    pans = compute_panoramas(
        snap.positions / a, snap.headings, radius=1.0, anchor=anchor, anchor_radius=anchor_radius_a, compiled=compiled
    )
    return PanoramaFrame(snap.wall_ns, snap.scene_ns, list(robots), snap.headings.tolist(), pans)


@dataclass
class StepResult:
    seq: int
    snapshot: object
    acks: dict[int, FrameAck] = field(default_factory=dict)
    missing: set[int] = field(default_factory=set)
    stage_ns: dict[str, int] = field(default_factory=dict)
    frame: PanoramaFrame | None = None


class ClosedLoop:
    """One run's administrator loop without vision.

    ``hub``: the data and control planes; ``world``: a :class:`~sim.world.client.WorldClient`
    (lockstep) and/or ``poses``: a :class:`~sim.world.client.PoseSubscriber` (realtime);
    ``robots``: ids of the world's BOLTs in order; ``perceive``: snapshot -> PanoramaFrame (default
    :func:`truth_frame` with the anchor at the origin when the model uses one).
    """

    def __init__(
        self,
        hub: LoopHub,
        robots: Sequence[int],
        radius_m: float,
        world=None,
        poses=None,
        perceive: Callable | None = None,
        ack_timeout_s: float = 5.0,
    ) -> None:
        self.hub, self.world, self.poses = hub, world, poses
        self.robots = list(robots)
        params = hub.settings.model
        anchor = (0.0, 0.0) if params.anchor else None
        self.perceive = perceive or (
            lambda snap: truth_frame(snap, self.robots, radius_m, anchor, params.anchor_radius_a)
        )
        self.ack_timeout_s = ack_timeout_s
        self.snapshot = None
        self.missing_total = 0

    def step_lockstep(self) -> StepResult:
        """Publish the current state, wait for every robot's answer, advance one frame."""
        if self.snapshot is None:
            self.snapshot = self.world.snapshot()
        t0 = time.monotonic_ns()
        frame = self.perceive(self.snapshot)
        # In lockstep the world stood still since the snapshot: the capture is "now".
        frame = PanoramaFrame(time.monotonic_ns(), frame.scene_ns, frame.robots, frame.headings, frame.panoramas)
        t1 = time.monotonic_ns()
        seq = self.hub.publish_frame(frame)
        t2 = time.monotonic_ns()
        acks = self.hub.wait_acks(seq, self.robots, self.ack_timeout_s)
        t3 = time.monotonic_ns()
        missing = set(self.robots) - acks.keys()
        self.missing_total += len(missing)
        snap = self.snapshot
        self.snapshot = self.world.step(1)
        t4 = time.monotonic_ns()
        return StepResult(
            seq, snap, acks, missing, {"perceive": t1 - t0, "publish": t2 - t1, "acks": t3 - t2, "world_step": t4 - t3}
        )

    def step_realtime(self, timeout_s: float = 1.0) -> StepResult | None:
        """Publish panoramas of the newest world snapshot (waiting at most ``timeout_s`` for
        one); serve the control plane while waiting. ``None`` when no snapshot came."""
        deadline = time.monotonic() + timeout_s
        snap = None
        while snap is None:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            self.hub.service(0.0)
            snap = self.poses.recv(min(remaining, self.hub.settings.heartbeat_ivl_s / 2))
        frame = self.perceive(snap)
        seq = self.hub.publish_frame(frame)
        self.snapshot = snap
        self.hub.service(0.0)
        return StepResult(seq, snap, frame=frame)


def latency_summary(values_ms: np.ndarray) -> dict[str, float]:
    """``p50``, ``p99`` and ``max`` (ms) of a latency sample; NaN when empty."""
    if values_ms.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan"), "n": 0}
    return {
        "p50": float(np.percentile(values_ms, 50)),
        "p99": float(np.percentile(values_ms, 99)),
        "max": float(values_ms.max()),
        "n": int(values_ms.size),
    }
