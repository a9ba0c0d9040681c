"""Score detections and tracks against known truth (simulated frames).

Truth and estimates are in image pixels and image headings (see :mod:`administrator.vision`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from administrator.tracking import TRACKED, TrackState
from administrator.vision import Detections


def wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def truth_arrays(poses) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(ids (N,), xy (N, 2), heading (N,))`` of a list of ``RobotPose``."""
    ids = np.array([p.id for p in poses], dtype=np.int64)
    xy = np.array([[p.x_px, p.y_px] for p in poses], dtype=np.float64).reshape(-1, 2)
    th = np.array([p.heading_rad for p in poses], dtype=np.float64)
    return ids, xy, th


def in_contact(xy: np.ndarray, radius_px: float, margin_px: float = 3.0) -> np.ndarray:
    """``(N,)`` bool: robot touches (within ``margin_px`` of) another."""
    if xy.shape[0] < 2:
        return np.zeros(xy.shape[0], bool)
    d = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
    np.fill_diagonal(d, np.inf)
    return d.min(axis=1) < 2 * radius_px + margin_px


@dataclass
class Score:
    """Accumulated per-robot results over frames."""

    pos_err_px: list[float] = field(default_factory=list)
    heading_err_deg: list[float] = field(default_factory=list)
    truth: int = 0
    found: int = 0
    false_positives: int = 0
    id_correct_free: int = 0
    id_total_free: int = 0
    id_correct_contact: int = 0
    id_total_contact: int = 0

    def add_detections(self, det: Detections, poses, radius_px: float) -> None:
        """Match each true robot to the nearest detection within one radius (one-to-one)."""
        ids, xy, th = truth_arrays(poses)
        contact = in_contact(xy, radius_px)
        self.truth += len(ids)
        if len(det) == 0:
            return
        d = np.hypot(xy[:, None, 0] - det.xy_px[None, :, 0], xy[:, None, 1] - det.xy_px[None, :, 1])
        taken = np.zeros(len(det), bool)
        for i in np.argsort(d.min(axis=1)):
            j = int(np.argmin(np.where(taken, np.inf, d[i])))
            if taken[j] or d[i, j] > radius_px:
                continue
            taken[j] = True
            self.found += 1
            self.pos_err_px.append(float(d[i, j]))
            self.heading_err_deg.append(float(abs(math.degrees(wrap(det.heading_rad[j] - th[i])))))
            ok = int(det.identity[j] == ids[i])
            if contact[i]:
                self.id_total_contact += 1
                self.id_correct_contact += ok
            else:
                self.id_total_free += 1
                self.id_correct_free += ok
        self.false_positives += int((~taken).sum())

    def summary(self) -> dict:
        pe = np.asarray(self.pos_err_px)
        he = np.asarray(self.heading_err_deg)

        def q(a: np.ndarray, p: float) -> float:
            return float(np.percentile(a, p)) if a.size else math.nan

        return {
            "robots": self.truth,
            "recall": self.found / self.truth if self.truth else math.nan,
            "false_positives": self.false_positives,
            "position_error_px": {"median": q(pe, 50), "p99": q(pe, 99), "max": q(pe, 100)},
            "heading_error_deg": {"median": q(he, 50), "p99": q(he, 99), "max": q(he, 100)},
            "identity_accuracy_no_contact": (
                self.id_correct_free / self.id_total_free if self.id_total_free else math.nan
            ),
            "identity_accuracy_contact": (
                self.id_correct_contact / self.id_total_contact if self.id_total_contact else math.nan
            ),
            "robots_in_contact": self.id_total_contact,
        }


@dataclass
class TrackScore:
    """Identity keeping over a sequence: per frame and robot, is the track of identity ``k``
    on robot ``k``?"""

    frames: int = 0
    robot_frames: int = 0
    correct: int = 0
    contact_robot_frames: int = 0
    contact_correct: int = 0
    swaps: int = 0
    _last_ok: dict = field(default_factory=dict)

    def add(self, state: TrackState, poses, radius_px: float) -> None:
        ids, xy, _ = truth_arrays(poses)
        contact = in_contact(xy, radius_px)
        col = {int(k): i for i, k in enumerate(state.ids)}
        self.frames += 1
        for i, ident in enumerate(ids.tolist()):
            j = col[ident]
            ok = (
                bool(state.status[j] == TRACKED or state.status[j] == 2)
                and math.hypot(*(state.xy_px[j] - xy[i])) < 0.5 * radius_px
            )
            self.robot_frames += 1
            self.correct += ok
            if contact[i]:
                self.contact_robot_frames += 1
                self.contact_correct += ok
            # a track that was right and now sits on another robot has swapped
            if self._last_ok.get(ident) and not ok and state.status[j] == TRACKED:
                others = np.hypot(*(xy - state.xy_px[j]).T)
                if np.any((others < 0.5 * radius_px) & (ids != ident)):
                    self.swaps += 1
            self._last_ok[ident] = ok

    def summary(self) -> dict:
        return {
            "frames": self.frames,
            "identity_kept": self.correct / self.robot_frames if self.robot_frames else math.nan,
            "identity_kept_in_contact": (
                self.contact_correct / self.contact_robot_frames if self.contact_robot_frames else math.nan
            ),
            "contact_robot_frames": self.contact_robot_frames,
            "swaps": self.swaps,
        }
