"""The live view of ``flock run`` (``[live]``), fed by the administrator.

:class:`LiveFeed` serves the page (:class:`administrator.live.LiveServer`), writes its address
to ``live.json`` in the run folder, and hands it a snapshot of a frame once that frame's
answers are in (:meth:`LiveFeed.hold`, then :meth:`LiveFeed.flush`: computed while the
workers answer, it would take their CPU), at most ``live.update_hz`` per second of wall time.
What the page asks for comes back through it: a stop (``request_stop``) and an anchor moved
by hand (:attr:`LiveFeed.anchor_request`).
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from administrator.live import FrameRate, LiveServer, LiveState, frame_metrics, run_health, snapshot
from deploy.run.clock import RunClock
from deploy.run.config import RunConfig


class LiveFeed:
    """The run's live view, opened on ``es`` (closed with it). ``vision``: the run's
    :class:`administrator.pipeline.Administrator` (its calibration gives the arena's extent,
    its anchor the one drawn); ``request_stop(source)``: what a stop from the page calls;
    ``health()``: the workers' health table (:func:`administrator.live.health_table`);
    ``emit``: where the ``live`` progress line goes."""

    def __init__(
        self,
        es: contextlib.ExitStack,
        cfg: RunConfig,
        folder: Path,
        vision,
        request_stop: Callable[[str], None],
        health: Callable[[], dict],
        emit: Callable[[dict], None],
    ) -> None:
        s = cfg.live
        self.cfg, self.vision, self.health = cfg, vision, health
        self.robots = list(range(cfg.run.robots))
        cam = cfg.admin.camera
        corners = vision.calibration.px_to_arena(
            [[0.0, 0.0], [cam.width_px, 0.0], [0.0, cam.height_px], [cam.width_px, cam.height_px]]
        )
        lo, hi = np.min(corners, axis=0), np.max(corners, axis=0)
        pano = cfg.admin.panorama
        half = float(cfg.world.arena_half_m)  # the walls: the world's square arena, centred
        info = {
            "robots": cfg.run.robots,
            "clock": cfg.run.clock,
            "arena_m": [lo.tolist(), hi.tolist()],
            "robot_radius_m": pano.robot_radius_m,
            "anchor_radius_m": pano.anchor_radius_m,
            "anchor": vision.anchor_m is not None,
            "camera_view": bool(cfg.run.video_every),
            "history_points": s.history_points,
            "frame_period_s": cfg.run.frame_period_s,
            "arena_outline_m": [[-half, -half], [half, half]],
        }
        self.server = es.enter_context(LiveServer(s, LiveState(info, s.history_points), request_stop))
        self.state: LiveState = self.server.state
        self._held_s = 0.0  # run time of the frame held last (hold)
        tmp = folder / "live.json.tmp"
        tmp.write_text(
            json.dumps(
                {
                    "url": self.server.url,
                    "host": s.host,
                    "port": self.server.port,
                    "token_required": self.server.token is not None,
                    "pid": os.getpid(),
                }
            )
            + "\n",
            encoding="utf-8",
        )
        tmp.replace(folder / "live.json")
        emit({"event": "live", "url": self.server.url})
        self._next = 0.0
        self._pending: tuple | None = None
        self._inactive: set[int] = set()  # the robots the loop no longer waited for, at the last update
        self.clock = RunClock()  # the page's times: seconds since the run's first frame
        per = "scene second" if cfg.run.clock == "lockstep" else "wall second"
        self.rate = FrameRate(1.0 / cfg.run.frame_period_s, per)

    @property
    def anchor_request(self) -> tuple[float, float] | None:
        """Where the page put the anchor (arena m; held there until reset), or ``None``."""
        return self.state.anchor_request

    def set_phase(self, phase: str) -> None:
        """``running``, ``stopping``, ``ended``: what the page says the run is doing."""
        self.state.phase = phase

    def hold(
        self,
        frame_index: int,
        snap,
        res,
        published: list[int],
        pans: list,
        anchor_m: tuple[float, float] | None,
        virtual_m: np.ndarray | None,
    ) -> None:
        """Keep frame ``frame_index`` (``snap`` the world's snapshot, ``res`` vision's
        result, the panoramas ``pans`` sent to ``published``, a moving anchor and the virtual
        agents in m) for :meth:`flush`."""
        run_s = self.clock.seconds(snap.scene_ns)  # every frame passes here, frame 0 first: the run's start
        self._held_s = run_s
        seen = int((np.isfinite(res.heading_m) & np.isfinite(res.xy_m).all(axis=1)).sum())
        # the world's frame counter: a gap is frames the pipeline was too slow for (realtime);
        # a snapshot without one (a stand-in world) counts none
        self.rate.frame(time.monotonic(), run_s, getattr(snap, "frame", None), seen, len(self.robots))
        self._pending = (frame_index, snap, res, published, pans, anchor_m, virtual_m)

    def _run_health(self, inactive: set[int], final: bool = False) -> dict:
        h = self.cfg.health
        lost = sorted(inactive)
        return run_health(
            self.rate.figures(),
            lost,
            h.min_rate_fraction,
            h.max_skipped_fraction,
            h.max_robots_lost,
            final,
            h.min_tracked_fraction,
        )

    def latencies(self, samples_ms: list[float]) -> None:
        """The capture -> command latencies (ms) the acknowledgements of the frame held last
        reported: into the page's latency plot, every frame's."""
        if samples_ms:
            self.state.add_latencies(self._held_s, samples_ms)

    def flush(self, inactive: set[int]) -> None:
        """Hand the page the frame held, if one is and an update is due (``inactive``: the
        robots the loop no longer waits for, shown as lost)."""
        pending, self._pending = self._pending, None
        if pending is None:
            return
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + 1.0 / self.cfg.live.update_hz
        frame_index, snap, res, published, pans, anchor_m, virtual_m = pending
        xy, h = res.xy_m, res.heading_m
        seen = np.isfinite(h) & np.isfinite(xy).all(axis=1)
        rows = [
            {
                "id": i,
                "x_m": float(xy[i, 0]),
                "y_m": float(xy[i, 1]),
                "heading_rad": float(h[i]),
                "status": "lost" if i in inactive else ("seen" if seen[i] else "unseen"),
            }
            for i in self.robots
        ]
        panos = {i: {"edges": p.edges, "anchor": p.anchor} for i, p in zip(published, pans)}
        metrics = frame_metrics(xy[seen], h[seen], [p.edges for p in pans], self.cfg.admin.panorama.robot_radius_m)
        self.state.update(
            snapshot(
                frame_index,
                self.clock.seconds(snap.scene_ns),
                now,
                rows,
                anchor_m or self.vision.anchor_m,
                virtual_m,
                panos,
                metrics,
                self.health(),
                self.rate.figures(),
                self._run_health(inactive),
            )
        )
        self._inactive = set(inactive)

    def ended(self) -> None:
        """The run is over: the page shows the final health table and the run's health as
        the administrator saw it (``summary.json`` has the last word)."""
        self.state.phase = "ended"
        self.state.update_health(self.health())
        self.state.update_run_health(self.rate.figures(), self._run_health(self._inactive, final=True))
