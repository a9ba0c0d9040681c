"""One frame in, every robot's pose, identity and panorama out.

:class:`Administrator` chains vision (:mod:`administrator.vision`), the identity tracker
(:mod:`administrator.tracking`), the calibration to arena coordinates
(:mod:`administrator.calibration`) and the model core's panoramas
(:func:`shared.panorama.compute_panoramas`, compiled, the same kernels the simulator runs).

A frame that cannot be processed (empty, wrong type or size, corrupted values, a cluttered
image) is a counted drop (``stats.drops[reason]``) and the tracker is not advanced; with
``vision.strict`` it raises ``InputError`` instead.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from administrator.calibration import Calibration
from administrator.config import AdminConfig
from administrator.frames import Frame, frame_problem
from administrator.tracking import COASTING, STATUS_NAMES, TRACKED, Tracker, TrackState
from administrator.vision import Detections, Vision
from shared.errors import InputError
from shared.panorama import Panorama, compute_panoramas

STAGES = ("detect", "demosaic", "identify", "track", "panoramas")


@dataclass(eq=False)
class FrameResult:
    """What the administrator knows after one frame.

    ``state``: the tracker's per-identity state (image coordinates); ``xy_m`` ``(N, 2)`` and
    ``heading_m`` ``(N,)``: the same in arena coordinates (m, rad counter-clockwise);
    ``panoramas``: id to :class:`~shared.panorama.Panorama` for every robot with a pose;
    ``detections``: the raw per-frame detections; ``dropped``: why the frame was dropped, or
    ``None``; ``timings_s``: seconds per stage (``STAGES``).
    """

    frame_id: int
    capture_time_s: float
    state: TrackState | None
    xy_m: np.ndarray
    heading_m: np.ndarray
    panoramas: dict[int, Panorama]
    detections: Detections
    dropped: str | None = None
    timings_s: dict[str, float] = field(default_factory=dict)

    def robots(self) -> list[dict]:
        """Per robot (id order): id, image and arena pose, confidence, status, contacts."""
        if self.state is None:
            return []
        s = self.state
        touching: dict[int, list[int]] = {}
        for a, b in s.contacts:
            touching.setdefault(a, []).append(b)
            touching.setdefault(b, []).append(a)
        out = []
        for i, ident in enumerate(s.ids.tolist()):

            def num(x: float) -> float | None:
                return None if not math.isfinite(x) else float(x)

            out.append(
                {
                    "id": ident,
                    "x_px": num(s.xy_px[i, 0]),
                    "y_px": num(s.xy_px[i, 1]),
                    "heading_rad": num(s.heading_rad[i]),
                    "x_m": num(self.xy_m[i, 0]),
                    "y_m": num(self.xy_m[i, 1]),
                    "heading_arena_rad": num(self.heading_m[i]),
                    "confidence": float(s.confidence[i]),
                    "status": STATUS_NAMES[s.status[i]],
                    "contact": sorted(touching.get(ident, [])),
                }
            )
        return out

    def edge_tuples(self, ident: int) -> list[tuple[float, float]]:
        """Robot ``ident``'s panorama as the paper sends it: (rise, fall) per retinal object,
        the anchor's tuple last (when there is an anchor)."""
        pan = self.panoramas[ident]
        tuples = [(float(a), float(b)) for a, b in pan.edges]
        if pan.anchor is not None:
            tuples.append((float(pan.anchor[0]), float(pan.anchor[1])))
        return tuples


@dataclass
class PipelineStats:
    """Frames seen and processed, drops by reason, and the tracker's front/back flips so far
    (:attr:`administrator.tracking.Tracker.heading_flips`: ``corrected``, ``unsettled``)."""

    frames: int = 0
    processed: int = 0
    drops: Counter = field(default_factory=Counter)
    heading_flips: dict = field(default_factory=lambda: {"corrected": 0, "unsettled": 0})


class Administrator:
    """Vision, tracking and panoramas for one configuration (one camera, one fleet)."""

    def __init__(self, cfg: AdminConfig | None = None) -> None:
        self.cfg = cfg or AdminConfig()
        self.vision = Vision(self.cfg)
        self.tracker = Tracker(
            self.cfg.tracker, self.vision.ids, self.cfg.vision.robot_radius_px, self.cfg.vision.contact_margin_px
        )
        v = self.cfg.vision
        parallax = (v.principal_point_px, (v.camera_height_m - v.light_height_m) / v.camera_height_m)
        self.calibration = Calibration(self.cfg.calibration, parallax)
        self.stats = PipelineStats()
        anchor = self.cfg.panorama.anchor_px
        self.anchor_m = None if anchor is None else tuple(self.calibration.px_to_arena([anchor])[0])

    def _drop(self, frame: object, reason: str) -> FrameResult:
        self.stats.drops[reason] += 1
        if self.cfg.vision.strict:
            raise InputError(f"frame rejected: {reason.replace('_', ' ')}")
        n = self.vision.ids.shape[0]
        fid = frame.frame_id if isinstance(frame, Frame) else -1
        t = frame.capture_time_s if isinstance(frame, Frame) else math.nan
        return FrameResult(
            fid, t, None, np.full((n, 2), np.nan), np.full(n, np.nan), {}, Detections.empty(n, reason), reason
        )

    def between_frames(self) -> None:
        """Work the last frame left that can wait until its panoramas are out (the floor's
        level, every ``vision.background_every`` frames): call after publishing. Skipped, it
        is done at the start of the next :meth:`process` instead, on the latency's path."""
        self.vision.refresh_background()

    def process(
        self,
        frame: Frame,
        virtual_agents_m: object | None = None,
        anchor_m: tuple[float, float] | None = None,
        anchor_channel: bool = True,
    ) -> FrameResult:
        """Process one frame. ``virtual_agents_m``: ``(M, 2)`` arena positions of virtual
        agents every robot also sees (mixed reality); ``anchor_m``: overrides the configured
        anchor for this frame (a moving anchor); ``anchor_channel``: whether the panoramas
        carry the anchor channel (not when the anchor is seen as an individual instead)."""
        self.stats.frames += 1
        problem = frame_problem(frame, self.cfg.camera.shape)
        if problem is not None:
            return self._drop(frame, problem)
        det = self.vision.detect(frame)
        if det.dropped is not None:
            return self._drop(frame, det.dropped)
        timings = dict(det.timings_s)
        t0 = time.perf_counter()
        state = self.tracker.update(frame.capture_time_s, det)
        self.stats.heading_flips = self.tracker.heading_flips
        n = state.ids.shape[0]
        vis = state.visible(self.cfg.panorama.include_coasting)
        xy_m = np.full((n, 2), np.nan)
        heading_m = np.full(n, np.nan)
        if vis.any():
            xy_m[vis], heading_m[vis] = self.calibration.poses_px_to_arena(state.xy_px[vis], state.heading_rad[vis])
        t1 = time.perf_counter()
        timings["track"] = t1 - t0
        panoramas = self.panoramas(
            state.ids[vis], xy_m[vis], heading_m[vis], virtual_agents_m, anchor_m, anchor_channel
        )
        timings["panoramas"] = time.perf_counter() - t1
        self.stats.processed += 1
        return FrameResult(frame.frame_id, frame.capture_time_s, state, xy_m, heading_m, panoramas, det, None, timings)

    def panoramas(
        self,
        ids: np.ndarray,
        xy_m: np.ndarray,
        heading_m: np.ndarray,
        virtual_agents_m: object | None = None,
        anchor_m: tuple[float, float] | None = None,
        anchor_channel: bool = True,
    ) -> dict[int, Panorama]:
        """Panorama of each robot ``ids[i]`` at ``xy_m[i]`` heading ``heading_m[i]`` among the
        others and the virtual agents, with the anchor channel (unless ``anchor_channel`` is
        false)."""
        if ids.shape[0] == 0:
            return {}
        p = self.cfg.panorama
        anchor = (anchor_m if anchor_m is not None else self.anchor_m) if anchor_channel else None
        pans = compute_panoramas(
            xy_m,
            heading_m,
            radius=p.robot_radius_m,
            anchor=anchor,
            anchor_radius=p.anchor_radius_m,
            extra_positions=virtual_agents_m,
            compiled=True,
        )
        return dict(zip(ids.tolist(), pans))


__all__ = ["Administrator", "FrameResult", "PipelineStats", "STAGES", "TRACKED", "COASTING"]
