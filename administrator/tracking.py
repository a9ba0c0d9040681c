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

from dataclasses import dataclass, field

import numpy as np

from administrator.config import TrackerConfig
from administrator.vision import Detections, contact_pairs

UNSEEN, TRACKED, COASTING, LOST = 0, 1, 2, 3
STATUS_NAMES = ("unseen", "tracked", "coasting", "lost")
_INFEASIBLE = 1e9


@dataclass(eq=False)
class TrackState:
    """Every identity's state after one frame (``N`` identities, in id order).

    ``xy_px`` ``(N, 2)`` and ``heading_rad`` ``(N,)``: measured this frame (``tracked``), the
    prediction (``coasting``), the last known (``lost``) or NaN (``unseen``); ``velocity_px_s``
    ``(N, 2)``; ``status`` ``(N,)`` codes (``STATUS_NAMES``); ``confidence`` ``(N,)`` in [0, 1];
    ``detection`` ``(N,)`` index of the detection assigned this frame or -1; ``contacts``
    pairs of ids in contact; ``events`` ``(kind, id)`` with kind ``found``, ``lost``,
    ``contact`` (start), ``separated``.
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

    def visible(self, include_coasting: bool = True) -> np.ndarray:
        """``(N,)`` bool: robots with a usable pose this frame."""
        ok = self.status == TRACKED
        return ok | (self.status == COASTING) if include_coasting else ok


class Tracker:
    """Identity-keeping tracker for the identities ``ids``.

    ``radius_px``: a robot's radius in the image (for contacts); ``contact_margin_px``: how much
    further apart than touching still counts as contact.
    """

    def __init__(self, cfg: TrackerConfig, ids: np.ndarray | list[int], radius_px: float,
                 contact_margin_px: float = 3.0) -> None:
        self.cfg = cfg
        self.ids = np.asarray(ids, dtype=np.int64)
        n = self.ids.shape[0]
        self.radius = float(radius_px)
        self.margin = float(contact_margin_px)
        self.pos = np.full((n, 2), np.nan)
        self.vel = np.zeros((n, 2))
        self.heading = np.full(n, np.nan)
        self.t_seen = np.full(n, -np.inf)
        self.status = np.full(n, UNSEEN, np.int64)
        self.evidence = np.zeros(n)
        self.quality = np.zeros(n)
        self._contacts: set[tuple[int, int]] = set()
        self._k = None
        self.frames = 0

    def _assign(self, cost: np.ndarray) -> np.ndarray:
        """Row index (detection) assigned to each column, -1 for none."""
        if self._k is None:
            from shared.compile import compiled

            self._k = compiled("administrator.kernels")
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
        self._k.assign(np.ascontiguousarray(cost), row_of_col, u, v, p, way, minv, used)
        return row_of_col

    def update(self, t_s: float, det: Detections) -> TrackState:
        """Advance to time ``t_s`` (seconds, the frame's capture time) with ``det``."""
        cfg = self.cfg
        n = self.ids.shape[0]
        d = len(det)
        dt = np.where(np.isfinite(self.t_seen), t_s - self.t_seen, np.inf)
        active = (self.status == TRACKED) | (self.status == COASTING)
        active &= dt <= cfg.lost_after_s
        dt_a = np.where(active, dt, 0.0)
        pred = np.where(active[:, None], self.pos + self.vel * dt_a[:, None], self.pos)
        events: list[tuple[str, int]] = []
        assigned = np.full(n, -1, np.int64)
        if d:
            ll = det.identity_loglik  # (D, N), each row's best is near 0
            colour = cfg.colour_weight * (ll.max(axis=1, keepdims=True) - ll)
            cost = np.full((d, n + d), _INFEASIBLE)
            # motion, for robots seen recently
            sigma = cfg.sigma_px + 0.5 * cfg.accel_px_s2 * dt_a ** 2
            gate = cfg.gate_px + cfg.max_speed_px_s * dt_a
            diff = det.xy_px[:, None, :] - pred[None, :, :]
            dist = np.hypot(diff[..., 0], diff[..., 1])
            with np.errstate(invalid="ignore"):
                motion = dist ** 2 / (2.0 * sigma[None, :] ** 2)
            ok_motion = active[None, :] & (dist <= gate[None, :])
            cost[:, :n] = np.where(ok_motion, motion + colour, _INFEASIBLE)
            # (re)acquisition by colour, for robots not seen recently
            posterior = np.exp(ll)
            ok_colour = (~active)[None, :] & (posterior >= cfg.reacquire_confidence)
            cost[:, :n] = np.where(ok_colour, cfg.reacquire_cost + colour, cost[:, :n])
            cost[np.arange(d), n + np.arange(d)] = cfg.unassigned_cost
            row_of_col = self._assign(cost)[:n]
            for i in np.flatnonzero(row_of_col >= 0):
                j = row_of_col[i]
                if cost[j, i] >= _INFEASIBLE:
                    continue
                assigned[i] = j
        matched = assigned >= 0
        # update matched tracks (vectorised: this runs every frame for every robot)
        mi = np.flatnonzero(matched)
        if mi.size:
            mj = assigned[mi]
            z = det.xy_px[mj]
            was_active = active[mi]
            step = was_active & (dt[mi] > 0)
            si = mi[step]
            if si.size:
                v_meas = (z[step] - self.pos[si]) / dt[si][:, None]
                self.vel[si] += cfg.velocity_gain * (v_meas - self.vel[si])
            self.vel[mi[~was_active]] = 0.0
            events.extend(("found", int(self.ids[i])) for i in mi[~was_active])
            self.pos[mi] = z
            self.heading[mi] = det.heading_rad[mj]
            self.t_seen[mi] = t_s
            p = np.exp(det.identity_loglik[mj, mi])
            fresh = (self.status[mi] == UNSEEN) | (self.status[mi] == LOST)
            mem = cfg.identity_memory
            self.evidence[mi] = np.where(fresh, p, mem * self.evidence[mi] + (1.0 - mem) * p)
            self.quality[mi] = det.quality[mj]
            self.status[mi] = TRACKED
        # coast or lose the others
        ui = np.flatnonzero(~matched & (self.status != UNSEEN))
        if ui.size:
            coast = active[ui] & (dt[ui] <= cfg.lost_after_s)
            self.status[ui[coast]] = COASTING
            newly_lost = ui[~coast & (self.status[ui] != LOST)]
            self.status[newly_lost] = LOST
            events.extend(("lost", int(self.ids[i])) for i in newly_lost)
        xy = np.where((self.status == COASTING)[:, None], pred, self.pos)
        age = np.where(np.isfinite(self.t_seen), t_s - self.t_seen, np.inf)
        conf = np.where(self.status == TRACKED, self.evidence * self.quality,
                        np.where(self.status == COASTING,
                                 self.evidence * self.quality * np.exp(-age / cfg.confidence_tau_s), 0.0))
        # contacts among robots with a pose
        vis = np.flatnonzero((self.status == TRACKED) | (self.status == COASTING))
        pairs = [(int(self.ids[vis[a]]), int(self.ids[vis[b]]))
                 for a, b in contact_pairs(xy[vis], self.radius, self.margin)]
        now = set(pairs)
        for pair in sorted(now - self._contacts):
            events.append(("contact", pair[0]))
            events.append(("contact", pair[1]))
        for pair in sorted(self._contacts - now):
            events.append(("separated", pair[0]))
            events.append(("separated", pair[1]))
        self._contacts = now
        self.frames += 1
        return TrackState(self.ids.copy(), xy.copy(), self.heading.copy(), self.vel.copy(), self.status.copy(),
                          np.clip(conf, 0.0, 1.0), assigned, sorted(pairs), events)
