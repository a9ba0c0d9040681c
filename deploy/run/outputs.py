"""What ``flock run``'s administrator writes beside the loop: the raw frames and the video.

Every ``record_every``-th raw frame is kept (for ``flock replay``) by :class:`Recording` and
every ``video_every``-th becomes a frame of ``video.avi`` by :class:`VideoOutput` (drawn by
:mod:`deploy.run.video`; also the live view's camera picture when it is due). Each runs on a
:class:`Background` thread, so the disk and the video codec do not hold up the loop; a frame
that does not fit the queue in time is counted as skipped, never silently lost.

The frames are kept raw by default (``[run] record_format = "raw"``:
:class:`administrator.recording.ChunkRecorder`, ``.npy`` chunks, a copy into the page cache
per frame), so a camera's full rate can be recorded, or as PNGs (``"png"``: slow strides,
small folders); :class:`administrator.recording.RecordedFrames` reads either.
"""

from __future__ import annotations

import contextlib
import os
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from administrator.frames import Frame
from administrator.recording import ChunkRecorder
from administrator.sources import FrameRecorder
from deploy.run.clock import RunClock
from deploy.run.config import RECORD_FORMATS, RunConfig
from deploy.run.video import VideoWriter, draw_overlay, gamma_lut, preview
from shared.errors import InputError
from shared.metrics import milling, polarization
from shared.priority import background_thread

NS = 1_000_000_000
BACKGROUND_NICE = 10  # a bulk thread's niceness above its process's
RECORD_LAYOUTS = RECORD_FORMATS  # [run] record_format


class Background:
    """One worker thread taking jobs from a bounded queue (the recorder, the video).

    ``offer`` waits at most ``wait_s`` for room; a job that does not fit is counted in
    ``skipped``, never silently lost. ``close`` finishes the queue within a deadline. The
    thread runs ``nice`` steps below the loop (Linux: per thread; a realtime loop's outputs,
    :data:`BACKGROUND_NICE`), so when the cores are short the loop preempts it and the queue
    overflows, counted, instead of the loop being late (a full-rate recording's copy into the
    page cache is most of a core); a lockstep loop waits for its outputs, which then run at
    its own priority."""

    def __init__(self, name: str, job: Callable[[Any], None], size: int = 4, nice: int = 0) -> None:
        self._nice = nice
        self._q: queue.Queue = queue.Queue(maxsize=size)
        self._job = job
        self.done = 0
        self.skipped = 0
        self.busy_s = 0.0  # seconds spent in jobs: how close the writer is to its limit
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        background_thread()  # bulk work: under SCHED_FIFO it would hold a CPU against the workers
        if self._nice > 0 and hasattr(os, "setpriority"):
            tid = threading.get_native_id()
            with contextlib.suppress(OSError):  # raising one's own niceness is always allowed
                os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + self._nice))
        while True:
            item = self._q.get()
            if item is None:
                return
            if self.error is not None:
                continue
            t0 = time.perf_counter()
            try:
                self._job(item)
                self.done += 1
            except BaseException as exc:  # reported by the loop; the run goes on without it
                self.error = exc
            self.busy_s += time.perf_counter() - t0

    def offer(self, item: Any, wait_s: float) -> bool:
        try:
            self._q.put(item, timeout=wait_s)
            return True
        except queue.Full:
            self.skipped += 1
            return False

    def close(self, timeout_s: float) -> bool:
        """Finish the queued jobs (``timeout_s`` at most); whether the thread ended. Closing
        again returns at once."""
        if not self._thread.is_alive():
            return True
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self._q.put(None, timeout=0.05)
                break
            except queue.Full:
                if time.monotonic() >= deadline:
                    break
        self._thread.join(max(0.0, deadline - time.monotonic()))
        return not self._thread.is_alive()

    def report(self, timeout_s: float) -> dict:
        """Close (``timeout_s``) and say how it went: ``done``, ``skipped``, ``finished``,
        ``busy_s`` (seconds in jobs), ``error`` (the end record's ``outputs``)."""
        finished = self.close(timeout_s)
        return {
            "done": self.done,
            "skipped": self.skipped,
            "finished": finished,
            "busy_s": self.busy_s,
            "error": None if self.error is None else str(self.error),
        }


class Recording:
    """Every ``every``-th raw frame into ``folder``: ``layout`` ``"raw"`` (chunks,
    :class:`administrator.recording.ChunkRecorder`: a camera's full rate) or ``"png"`` (the
    layout before, :class:`administrator.sources.FrameRecorder`: a quarter of the disk for an
    RG10 frame, at about 45 ms of a core each). ``wait_s``: how long a frame may wait for room
    (lockstep waits so the recording is complete; realtime never waits); ``queue_frames``: the
    frames the queue holds while the disk is slow (memory: that many frames). Opened on
    ``es``, which closes the thread (bounded) before the recorder."""

    def __init__(
        self,
        es: contextlib.ExitStack,
        folder: Path,
        every: int,
        wait_s: float,
        queue_frames: int = 16,
        layout: str = "raw",
    ) -> None:
        if layout not in RECORD_LAYOUTS:
            raise InputError(f"recording layout {layout!r}: one of {', '.join(RECORD_LAYOUTS)}")
        rec = es.enter_context(ChunkRecorder(folder) if layout == "raw" else FrameRecorder(folder))
        self.every, self.wait_s = every, wait_s
        self.thread = Background("recorder", rec.write, queue_frames, BACKGROUND_NICE if wait_s == 0 else 0)
        es.callback(self.thread.close, 30.0)

    def offer(self, frame_index: int, raw: np.ndarray, scene_ns: int, pixel_format: str = "BayerRG10") -> None:
        """``raw``: the camera's image of frame ``frame_index`` (``(H, W)`` RG10 mosaic, or
        what ``pixel_format`` says: :class:`administrator.frames.Frame`); kept, not copied,
        until written (a source gives a fresh array per frame)."""
        if frame_index % self.every == 0:
            self.thread.offer(Frame(raw, scene_ns / NS, frame_index, pixel_format), self.wait_s)


class VideoOutput:
    """Every ``[run] video_every``-th frame into ``path`` (MJPG AVI), the camera's picture
    with what the loop knew drawn on top (:func:`deploy.run.video.draw_overlay`); also the
    live view's camera picture every ``live.view_every_s`` (``view``: the live view's
    :class:`administrator.live.LiveState`, or ``None``). ``calibration``: vision's, for
    arena metres -> camera pixels. Opened on ``es``, which closes the thread (bounded) before
    the file.

    Its times are the run's clock (:mod:`deploy.run.clock`: the first frame offered is the
    run's start, 0 s). The file opens at the designed rate, ``1 / (frame_period_s *
    video_every)``, and closes at the rate its frames' scene times give (the writer measures
    it): the same in lockstep, where every frame is a step of the scene; in realtime, where
    the loop may skip the world's frames, the rate they were recorded at, so a video of 55 s
    of scene lasts 55 s."""

    def __init__(self, es: contextlib.ExitStack, path: Path, cfg: RunConfig, calibration, view=None) -> None:
        r = cfg.run
        self.cfg, self.calibration, self.view = cfg, calibration, view
        self.every = r.video_every
        self.clock = RunClock()
        self.wait_s = 1.0 if r.clock == "lockstep" else 0.0
        writer = es.enter_context(VideoWriter(path, fps=1.0 / (r.frame_period_s * r.video_every)))
        self._lut = gamma_lut(cfg.render.sensor.bit_depth)
        self._lut8 = gamma_lut(8)  # an 8-bit mosaic (BayerRG8)
        nice = BACKGROUND_NICE if self.wait_s == 0 else 0
        self.thread = Background("video", lambda item: self._job(writer, item), nice=nice)
        es.callback(self.thread.close, 30.0)

    def offer(
        self,
        frame_index: int,
        raw: np.ndarray,
        res,
        true_m: np.ndarray,
        scene_ns: int,
        published: list[int],
        pans: list,
        virtual_m: np.ndarray | None,
        anchor_m: tuple[float, float] | None,
    ) -> None:
        """Frame ``frame_index``: ``raw`` the camera's mosaic, ``res`` vision's result (its
        robots are drawn), ``true_m`` ``(N, 2)`` the true positions (m), ``published``
        and ``pans`` the panoramas sent (the strip shows ``[run] video_robot``'s),
        ``virtual_m`` ``(M, 2)`` virtual agents (a fresh array: the thread keeps it),
        ``anchor_m`` a moving anchor this frame."""
        t_s = self.clock.seconds(scene_ns)  # frame 0 comes first: the run's start
        if frame_index % self.every:
            return
        robot = self.cfg.run.video_robot
        strip = None
        if 0 <= robot and robot in published:
            p = pans[published.index(robot)]
            strip = {"robot": robot, "edges": p.edges.copy(), "anchor": None if p.anchor is None else p.anchor.copy()}
        self.thread.offer((raw, res.robots(), true_m.copy(), t_s, strip, virtual_m, anchor_m), self.wait_s)

    def _job(self, writer: VideoWriter, item: tuple) -> None:
        """One video frame, written; also the live view's camera picture when it is due."""
        img = self.frame(*item)
        writer.write(img, item[3])
        view = self.view
        if view is not None and view.view_age_s() >= self.cfg.live.view_every_s:
            ok, jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
            if ok:
                view.set_view(jpeg.tobytes())

    def frame(self, raw, seen, true_m, t_s, strip, virtual_m=None, anchor_m=None) -> np.ndarray:
        """The video's BGR picture of one frame (see :meth:`offer` for the arguments; ``t_s``
        the frame's time on the run's clock)."""
        scale = self.cfg.run.video_scale
        if raw.ndim == 3:  # a colour camera's BGR picture (camera:INDEX, video:PATH): only resized
            h, w = raw.shape[:2]
            img = cv2.resize(raw, (max(2, int(round(w * scale))), max(2, int(round(h * scale)))))
        else:
            img = preview(raw, self._lut if raw.dtype != np.uint8 else self._lut8, scale)
        true_px, _ = self.cfg.placement.to_image(true_m, np.zeros(true_m.shape[0]))
        anchor_px = self.cfg.admin.panorama.anchor_px
        if anchor_m is not None:  # a moving anchor where it was this frame
            anchor_px = tuple(self.calibration.arena_to_px([anchor_m])[0])
        h = np.array([s["heading_arena_rad"] if s["heading_arena_rad"] is not None else np.nan for s in seen])
        ok = np.isfinite(h)
        xy = np.array([[s["x_m"] or 0.0, s["y_m"] or 0.0] for s in seen])
        pm = f"P {polarization(h[ok]):.2f}  M {milling(xy[ok], h[ok]):.2f}" if ok.sum() > 1 else ""
        text = f"t = {t_s:7.2f} s   {pm}"
        virtual_px = None if virtual_m is None else self.calibration.arena_to_px(virtual_m)
        return draw_overlay(img, scale, seen, true_px, anchor_px, text, strip, virtual_px)
