"""Keep every robot's identity from frame to frame.

Each identity in play has one track. Every frame, detections are assigned to tracks by a
minimum-cost assignment (Hungarian) whose costs are negative log-likelihoods: *motion* (how
far the detection is from where the track's constant-velocity prediction puts it, relative to
the prediction's uncertainty, gated) plus *colour* (how much less likely the detection's LED
colours are under this track's identity than under the detection's best one). A detection
may stay unassigned at a fixed cost (a false blob, an unknown robot).

Statuses: ``unseen`` (never found), ``tracked`` (found this frame), ``coasting`` (not found
this frame but seen within ``lost_after_s``: shown at its prediction; touching robots whose
lights merge coast through the contact), ``lost``. A lost or unseen robot is *found* by a
detection whose colours name it with confidence at least ``reacquire_confidence``.

Touching robots: any two non-lost robots closer than two radii plus a margin are in contact;
both keep their identities because the colour term, not only proximity, decides who is who.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from administrator.config import TrackerConfig
from administrator.kernels.track import AssignScratch, Detected, StepOutput, TrackerParams, Tracks
from administrator.vision import Detections
from shared.compile import compiled

UNSEEN, TRACKED, COASTING, LOST = 0, 1, 2, 3
STATUS_NAMES = ("unseen", "tracked", "coasting", "lost")


@dataclass(eq=False)
class TrackState:
    """Every identity's state after one frame (``N`` identities, in id order).

    ``xy_px`` ``(N, 2)`` and ``heading_rad`` ``(N,)``: measured this frame (``tracked``), the
    prediction (``coasting``), the last known (``lost``) or NaN (``unseen``); ``velocity_px_s``
    ``(N, 2)``; ``status`` ``(N,)`` codes (``STATUS_NAMES``); ``confidence`` ``(N,)`` in [0, 1];
    ``detection`` ``(N,)`` index of the detection assigned this frame or -1; ``contacts``
    pairs of ids in contact; ``events`` ``(kind, id)`` with kind ``found``, ``lost``,
    ``contact`` (start), ``separated``; ``heading_settled`` ``(N,)`` bool: which end is the
    robot's front is settled (by a clear frame, the turn bound or its travel), not a guess.
    """

    ids: np.ndarray
    xy_px: np.ndarray
    heading_rad: np.ndarray
    velocity_px_s: np.ndarray
    status: np.ndarray
    confidence: np.ndarray
    detection: np.ndarray
    contacts: list[tuple[int, int]] = field(default_factory=list)
    events: list[tuple[str, int]] = field(default_factory=list)
    heading_settled: np.ndarray | None = None

    def visible(self, include_coasting: bool = True) -> np.ndarray:
        """``(N,)`` bool: robots with a usable pose this frame."""
        ok = self.status == TRACKED
        return ok | (self.status == COASTING) if include_coasting else ok


class Tracker:
    """Identity-keeping tracker for the identities ``ids``.

    ``radius_px``: a robot's radius in the image (for contacts); ``contact_margin_px``: how much
    further apart than touching still counts as contact.
    """

    def __init__(
        self, cfg: TrackerConfig, ids: np.ndarray | list[int], radius_px: float, contact_margin_px: float = 3.0
    ) -> None:
        self.cfg = cfg
        self.ids = np.asarray(ids, dtype=np.int64)
        n = self.ids.shape[0]
        self.radius = float(radius_px)
        self.margin = float(contact_margin_px)
        self.tracks = Tracks(
            pos=np.full((n, 2), np.nan),
            vel=np.zeros((n, 2)),
            heading=np.full(n, np.nan),
            t_seen=np.full(n, -np.inf),
            status=np.full(n, UNSEEN, np.int64),
            evidence=np.zeros(n),
            quality=np.zeros(n),
            settled=np.zeros(n),
            travel=np.zeros(n),
            flips=np.zeros(n),
            unsettled=np.zeros(n),
        )
        self._contacts: set[tuple[int, int]] = set()
        self._k = None
        self._scratch_arrays: AssignScratch | None = None
        params = TrackerParams(
            sigma_px=float(cfg.sigma_px),
            accel_px_s2=float(cfg.accel_px_s2),
            gate_px=float(cfg.gate_px),
            max_speed_px_s=float(cfg.max_speed_px_s),
            colour_weight=float(cfg.colour_weight),
            unassigned_cost=float(cfg.unassigned_cost),
            reacquire_cost=float(cfg.reacquire_cost),
            reacquire_confidence=float(cfg.reacquire_confidence),
            lost_after_s=float(cfg.lost_after_s),
            velocity_gain=float(cfg.velocity_gain),
            identity_memory=float(cfg.identity_memory),
            confidence_tau_s=float(cfg.confidence_tau_s),
            contact_px=2.0 * self.radius + self.margin,
            max_turn_rad_s=math.radians(cfg.max_turn_deg_s),
            heading_tolerance_rad=math.radians(cfg.heading_tolerance_deg),
            orientation_settle=float(cfg.orientation_settle),
            settle_speed_px_s=float(cfg.settle_speed_px_s),
            settle_frames=float(cfg.settle_frames),
        )
        self._params = np.array(params, dtype=np.float64)  # as track_step takes them (tracker_params)
        self.frames = 0

    @property
    def heading_flips(self) -> dict[str, int]:
        """Readings with front and back swapped that the turn bound or travel turned back
        (``corrected``), and those a quarter turn off that nothing could settle
        (``unsettled``: reported, taken as read), over every track so far."""
        return {"corrected": int(self.tracks.flips.sum()), "unsettled": int(self.tracks.unsettled.sum())}

    @property
    def kernels(self):
        if self._k is None:
            self._k = compiled("administrator.kernels.track")
        return self._k

    def _assign(self, cost: np.ndarray) -> np.ndarray:
        """Row index (detection) assigned to each column of ``cost``, -1 for none."""
        n, m = cost.shape
        row_of_col = np.full(m, -1, np.int64)
        if n == 0:
            return row_of_col
        u = np.zeros(n + 1)
        v = np.zeros(m + 1)
        p = np.zeros(m + 1, np.int64)
        way = np.zeros(m + 1, np.int64)
        minv = np.zeros(m + 1)
        used = np.zeros(m + 1, np.int64)
        self.kernels.assign(np.ascontiguousarray(cost), row_of_col, u, v, p, way, minv, used)
        return row_of_col

    def _scratch(self, d: int) -> AssignScratch:
        """The assignment's arrays for at least ``d`` detections (grown, never shrunk)."""
        n = self.ids.shape[0]
        if self._scratch_arrays is None or self._scratch_arrays.cost.shape[0] < d:
            cap = max(2 * d, 16)
            m = n + cap
            self._scratch_arrays = AssignScratch(
                cost=np.zeros((cap, m)),
                row_of_col=np.zeros(m, np.int64),
                u=np.zeros(cap + 1),
                v=np.zeros(m + 1),
                p=np.zeros(m + 1, np.int64),
                way=np.zeros(m + 1, np.int64),
                minv=np.zeros(m + 1),
                used=np.zeros(m + 1, np.int64),
            )
        return self._scratch_arrays

    def update(self, t_s: float, det: Detections) -> TrackState:
        """Advance to time ``t_s`` (seconds, the frame's capture time) with ``det``."""
        n = self.ids.shape[0]
        d = len(det)
        scratch = self._scratch(d)
        out = StepOutput(
            assigned=np.empty(n, np.int64),
            event=np.empty(n, np.int64),
            xy=np.empty((n, 2)),
            confidence=np.empty(n),
            pairs=np.empty((max(1, n * (n - 1) // 2), 2), np.int64),
        )
        ll = det.identity_loglik if d else np.zeros((0, n))
        detected = Detected(
            xy=np.ascontiguousarray(det.xy_px, dtype=np.float64).reshape(-1, 2),
            heading=det.heading_rad,
            loglik=np.ascontiguousarray(ll),
            quality=det.quality,
            loglik_flipped=np.ascontiguousarray(
                ll if det.identity_loglik_flipped is None else det.identity_loglik_flipped
            ),
            # a detection that says nothing of its orientation is taken as clear (no flip test)
            orientation=det.orientation if det.orientation.shape[0] == d else np.ones(d),
        )
        n_pairs = self.kernels.track_step(float(t_s), self.tracks, detected, d, self._params, scratch, out)
        event, pairs, tracks = out.event, out.pairs, self.tracks
        events: list[tuple[str, int]] = []
        if event.any():
            names = ("", "found", "lost")
            events = [(names[e], int(self.ids[i])) for i, e in enumerate(event.tolist()) if e]
        ids = self.ids
        now = {(int(ids[a]), int(ids[b])) for a, b in pairs[:n_pairs].tolist()}
        for pair in sorted(now - self._contacts):
            events += [("contact", pair[0]), ("contact", pair[1])]
        for pair in sorted(self._contacts - now):
            events += [("separated", pair[0]), ("separated", pair[1])]
        self._contacts = now
        self.frames += 1
        return TrackState(
            ids.copy(),
            out.xy,
            tracks.heading.copy(),
            tracks.vel.copy(),
            tracks.status.copy(),
            out.confidence,
            out.assigned,
            sorted(now),
            events,
            tracks.settled > 0,
        )
