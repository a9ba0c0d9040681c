"""Vision and panoramas of ``flock run``, one camera frame at a time.

:class:`RunVision` holds the run's :class:`administrator.pipeline.Administrator` (detection,
demosaic, identification, tracking, calibration, panoramas): it compiles vision's kernels on
frames like the run's before the run (:meth:`RunVision.warm_up`), sees a frame with whatever
else the robots must see (virtual agents, the anchor as an individual, a moving anchor), and
says which robots are sent which panorama.
"""

from __future__ import annotations

import numpy as np

from administrator.frames import Frame
from administrator.pipeline import Administrator, FrameResult
from deploy.run.config import RunConfig

NS = 1_000_000_000


class RunVision:
    """The run's vision (``cfg.admin``); ``anchor_m``, ``calibration`` and ``stats`` are the
    administrator's."""

    def __init__(self, cfg: RunConfig) -> None:
        self.cfg = cfg
        self.admin = Administrator(cfg.admin)
        self.anchor_m: tuple[float, float] | None = self.admin.anchor_m
        self.calibration = self.admin.calibration
        self.stats = self.admin.stats

    @staticmethod
    def warm_up(cfg: RunConfig, camera, snap) -> None:
        """Compile vision's kernels on frames like the run's (``camera`` draws ``snap``, the
        palette where the robots stand: they show nothing yet), so the first real frame does
        not stall the control plane for the compiler; the tracker used here is discarded."""
        warm = Administrator(cfg.admin)
        for k in range(2):
            raw, _, _ = camera.request("warm", snap)
            warm.process(Frame(raw, k * cfg.run.frame_period_s, k, "BayerRG10"))

    def anchor_disc(self, anchor_m: tuple[float, float] | None) -> np.ndarray | None:
        """The anchor as an individual (``[anchor] seen_as`` ``individual`` or ``both``): one
        more disc of a robot's size among the neighbours, occluding and occluded, wherever
        the anchor is this frame (``anchor_m``, else the configured one); ``(1, 2)`` m or
        ``None``."""
        where = anchor_m if anchor_m is not None else self.anchor_m
        if self.cfg.anchor.seen_as == "channel" or where is None:
            return None
        return np.array([where], dtype=np.float64)

    def see(
        self,
        raw: np.ndarray,
        scene_ns: int,
        frame_index: int,
        anchor_m: tuple[float, float] | None,
        virtual_m: np.ndarray | None,
        anchor_disc_m: np.ndarray | None,
    ) -> FrameResult:
        """Frame ``frame_index`` (``raw``: the camera's ``(H, W)`` RG10 mosaic at scene time
        ``scene_ns``): poses and every robot's panorama, with the virtual agents ``(M, 2)``
        and the anchor's disc ``(1, 2)`` (m) among what the robots see."""
        discs = (
            virtual_m
            if anchor_disc_m is None
            else (anchor_disc_m if virtual_m is None else np.vstack([virtual_m, anchor_disc_m]))
        )
        return self.admin.process(
            Frame(raw, scene_ns / NS, frame_index, "BayerRG10"),
            virtual_agents_m=discs,
            anchor_m=anchor_m,
            anchor_channel=self.cfg.anchor.seen_as != "individual",
        )

    @staticmethod
    def to_publish(res: FrameResult, robots: list[int], inactive: set[int]) -> tuple[list[int], list[float], list]:
        """Who is sent what: the robots of ``robots`` that have a panorama and are not
        ``inactive``, their headings (rad) and panoramas."""
        published, headings, pans = [], [], []
        for i in robots:
            if i in res.panoramas and i not in inactive:
                published.append(i)
                headings.append(float(res.heading_m[i]))
                pans.append(res.panoramas[i])
        return published, headings, pans

    def between_frames(self) -> None:
        self.admin.between_frames()
