"""The administrator process of ``flock run``: vision, panoramas, the run log.

Per frame: the world's snapshot is rendered by the camera process (:mod:`deploy.run.camera`,
the simulated overhead camera of :mod:`sim.camera.feed`: it draws what every emulated BOLT
actually shows), the frame goes through the administrator's vision (:class:`administrator.pipeline.Administrator`:
detection, demosaic, identification, tracking, calibration, panoramas), each robot's panorama
is published (:class:`administrator.hub.LoopHub`), and everything is appended to the run log
(:mod:`deploy.run.log`): true poses, seen poses, panoramas, the workers' answers with their
timestamps, events. Every ``record_every``-th raw frame is kept for ``flock replay`` and every
``video_every``-th becomes a video frame; both are written by background threads, so the PNG
encoder and the video codec do not hold up the loop.

Clocks (``[run] clock``):

- ``lockstep``: publish, wait until every robot that got a panorama answered (each worker
  answers once its command reached its emulated BOLT), then tell the world to advance one
  frame. A worker that falls silent is noticed after ``loop.liveness`` heartbeats, dropped
  from the wait (killed when ``kill_lost_workers``: a hung worker cannot stop its robot) and
  the other robots carry on.
- ``realtime``: the newest published snapshot is rendered and processed; the world does not
  wait. Frames the pipeline was too slow for are skipped (counted).

The time a frame counts as *captured* is when the camera's frame is in this process's memory:
rendering and the transfer stand in for the camera's exposure and transfer, which on the
paper's rig cost the administrator no CPU. The snapshot's own time is logged too.

Progress goes to stdout as JSON lines (``{"event": "progress", ...}``); the first line is
``{"event": "ready", "control": ..., "data": ...}`` with the endpoints the workers connect to.
SIGINT/SIGTERM end the run at the next frame boundary: every robot is sent STOP (and must
acknowledge it) before anything closes; in lockstep the world is then advanced until the stops
have taken effect, and the final state of every BOLT is logged.
"""

from __future__ import annotations

import json
import math
import os
import queue
import signal
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any, Callable

import numpy as np

from deploy.run.config import RunConfig, read_run_config
from shared.heap import settle_heap
from shared.priority import FrameUrgency, background_thread, enter_fifo
from deploy.run.log import RunLog

NS = 1_000_000_000
LOG_NAME = "log.bin"
FRAMES_DIR = "camera"
VIDEO_NAME = "video.avi"


def f8(a: np.ndarray) -> bytes:
    """Little-endian float64 bytes of an array (how arrays travel in the run log)."""
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


class Background:
    """One worker thread taking jobs from a bounded queue (the PNG recorder, the video).

    ``offer`` waits at most ``wait_s`` for room; a job that does not fit is counted in
    ``skipped``, never silently lost. ``close`` finishes the queue within a deadline."""

    def __init__(self, name: str, job: Callable[[Any], None], size: int = 4) -> None:
        self._q: queue.Queue = queue.Queue(maxsize=size)
        self._job = job
        self.done = 0
        self.skipped = 0
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        background_thread()  # bulk work: under SCHED_FIFO it would hold a CPU against the workers
        while True:
            item = self._q.get()
            if item is None:
                return
            if self.error is not None:
                continue
            try:
                self._job(item)
                self.done += 1
            except BaseException as exc:  # reported by the loop; the run goes on without it
                self.error = exc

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


class LiveAdmin:
    """One run's administrator (see the module docstring).

    ``cfg``: the resolved run configuration; ``folder``: the run folder; ``world_control``:
    the world's control endpoint; ``emit``: where progress lines go (one dict each)."""

    def __init__(self, cfg: RunConfig, folder: Path, world_control: str, camera_endpoint: str,
                 emit: Callable[[dict], None] | None = None, keys_dir: Path | None = None) -> None:
        """``keys_dir``: the run's CURVE keys (:func:`deploy.keys.write_run_keys`, made by the
        supervisor): both planes are then CURVE servers that know only this run's workers."""
        self.cfg = cfg
        self.keys_dir = keys_dir
        self.folder = Path(folder)
        self.world_control = world_control
        self.camera_endpoint = camera_endpoint
        self.emit = emit or (lambda d: print(json.dumps(d), flush=True))
        self._stop = threading.Event()
        self.stop_reason = ""
        self.n = cfg.run.robots
        self.robots = list(range(self.n))
        self.inactive: set[int] = set()
        self.virtual = None  # the run's virtual agents (mixed reality), made once vision is ready
        self._lost: dict[int, tuple] = {}
        self._flapping: dict[int, str] = {}  # robot -> what the control plane saw of its flapping
        self.counts: Counter = Counter()
        self._acks: list = []
        self._latency_ms: dict[int, float] = {}  # robot -> its newest capture -> command (ms)
        self.live = None  # the live view's server (administrator.live), when [live] enabled
        self._flock_a: np.ndarray | None = None  # the flock vision saw last frame, (F, 2) robot radii
        self._dog_a: np.ndarray | None = None    # the guard dog (``[anchor] motion = "guard"``), robot radii
        self._live_next = 0.0
        self._live_pending: tuple | None = None
        self._urgency: FrameUrgency | None = None  # under SCHED_FIFO: see _process

    def request_stop(self, reason: str = "signal") -> None:
        """Safe from a signal handler: the loop stops at its next frame boundary."""
        if not self.stop_reason:
            self.stop_reason = reason
        self._stop.set()

    # -- set-up -----------------------------------------------------------------------------

    def _vision(self):
        from administrator.pipeline import Administrator

        return Administrator(self.cfg.admin)

    def _warm_up(self, snap) -> None:
        """Compile vision's kernels on frames like the run's (the camera draws the palette
        where the robots stand: they show nothing yet), so the first real frame does not stall
        the control plane for the compiler; the tracker used here is then discarded."""
        from administrator.frames import Frame

        warm = self._vision()
        for k in range(2):
            raw, _, _ = self.camera.request("warm", snap)
            warm.process(Frame(raw, k * self.cfg.run.frame_period_s, k, "BayerRG10"))

    # -- the run ----------------------------------------------------------------------------

    def run(self) -> int:
        import contextlib

        import zmq

        from administrator.hub import LoopHub
        from deploy.run.camera import CameraClient
        from sim.world.client import PoseSubscriber, WorldClient

        cfg, r = self.cfg, self.cfg.run
        with contextlib.ExitStack() as es:
            ctx = zmq.Context()
            es.callback(ctx.term)
            # lockstep steps take milliseconds; 10 s covers a badly overloaded machine and
            # bounds the wait for a world that died
            world = es.enter_context(WorldClient(self.world_control, ctx=ctx, timeout_s=10))
            info = world.info()
            if info["robots"] != self.n or info["clock"] != r.clock:
                from shared.errors import ConfigError

                raise ConfigError(f"world has {info['robots']} robots on the {info['clock']} clock; "
                                  f"the run wants {self.n} on {r.clock}")
            poses = es.enter_context(PoseSubscriber(info["poses"], ctx=ctx)) if r.clock == "realtime" else None
            keys = None
            if self.keys_dir is not None:
                from deploy.keys import load_run_keys

                keys = load_run_keys(self.keys_dir, self.robots)
            # hosts=(): a run has no host agents, so no health report is taken from anyone
            hub = es.enter_context(LoopHub(cfg.loop, robots=self.robots, ctx=ctx, keys=keys, hosts=()))
            hub.control.on_ack = self._acks.append
            self.hub, self.world, self.poses = hub, world, poses
            self.camera = es.enter_context(CameraClient(ctx, self.camera_endpoint))
            es.callback(self.camera.stop)
            snap = world.snapshot()
            self.emit({"event": "warming", "pid": os.getpid()})
            self._warm_up(snap)
            self.vision = self._vision()
            settle_heap()
            self.virtual = self._virtual_flock()
            self._start_live(es)
            self.log = es.enter_context(RunLog(self.folder / LOG_NAME))
            self._start_outputs(es)
            self.emit({"event": "ready", "pid": os.getpid(), "curve": keys is not None, **hub.endpoints})
            self.log.write({"k": "start", "wall_ns": time.monotonic_ns(), "epoch": hub.epoch, "robots": self.n,
                            "clock": r.clock, "frame_period_s": r.frame_period_s, "world": info,
                            "yaw_offset_rad": world.state()["yaw_offset_rad"],
                            "actuation_latency_s": cfg.world.dynamics.actuation_latency_s,
                            "command_interval_s": cfg.worker.link.command_interval_s,
                            "placement": {"metres_per_px": cfg.placement.metres_per_px,
                                          "origin_px": list(cfg.placement.origin_px), "y_up": cfg.placement.y_up}})
            try:
                self._wait_ready()
                if r.loop_fifo_priority:  # set-up is over: from here on the loop runs first
                    enter_fifo(r.loop_fifo_priority)
                    self._urgency = FrameUrgency(r.loop_fifo_priority)
                    self._urgency.yielding()
                self.log.write({"k": "ready", "wall_ns": time.monotonic_ns(), "robots": sorted(hub.control.ready())})
                self.emit({"event": "started", "robots": self.n})
                if self.live is not None:
                    self.live.state.phase = "running"
                if r.clock == "lockstep":
                    self._lockstep(snap)
                else:
                    self._realtime()
                if not self.stop_reason:
                    self.stop_reason = "done"
            except Exception as exc:
                self.stop_reason = f"error: {type(exc).__name__}: {exc}"
                raise
            finally:
                self._finish()
        return 0

    def _start_live(self, es) -> None:
        """Serve the live view (``[live]``) and write its address to ``live.json``."""
        s = self.cfg.live
        if not s.enabled:
            return
        from administrator.live import LiveServer, LiveState

        cam = self.cfg.admin.camera
        corners = self.vision.calibration.px_to_arena([[0.0, 0.0], [cam.width_px, 0.0], [0.0, cam.height_px],
                                                      [cam.width_px, cam.height_px]])
        lo, hi = np.min(corners, axis=0), np.max(corners, axis=0)
        pano = self.cfg.admin.panorama
        info = {"robots": self.n, "clock": self.cfg.run.clock, "arena_m": [lo.tolist(), hi.tolist()],
                "robot_radius_m": pano.robot_radius_m, "anchor_radius_m": pano.anchor_radius_m,
                "anchor": self.vision.anchor_m is not None, "camera_view": bool(self.cfg.run.video_every),
                "history_points": s.history_points, "frame_period_s": self.cfg.run.frame_period_s}
        self.live = es.enter_context(LiveServer(s, LiveState(info, s.history_points), self.request_stop))
        tmp = self.folder / "live.json.tmp"
        tmp.write_text(json.dumps({"url": self.live.url, "host": s.host, "port": self.live.port,
                                   "token_required": self.live.token is not None, "pid": os.getpid()}) + "\n",
                       encoding="utf-8")
        tmp.replace(self.folder / "live.json")
        self.emit({"event": "live", "url": self.live.url})

    def _live_flush(self) -> None:
        """The live view's snapshot of the frame just answered (see :meth:`_live_update`)."""
        pending, self._live_pending = self._live_pending, None
        if pending is not None:
            self._live_update(*pending)

    def _live_update(self, frame_index: int, snap, res, robots: list[int], pans: list, anchor_m,
                     virtual_m) -> None:
        """Hand the live view a snapshot of this frame, at most ``live.update_hz`` per second
        of wall time (its cost stays off every other frame)."""
        now = time.monotonic()
        if self.live is None or now < self._live_next:
            return
        self._live_next = now + 1.0 / self.cfg.live.update_hz
        from administrator.live import frame_metrics, snapshot

        xy, h = res.xy_m, res.heading_m
        seen = np.isfinite(h) & np.isfinite(xy).all(axis=1)
        rows = [{"id": i, "x_m": float(xy[i, 0]), "y_m": float(xy[i, 1]), "heading_rad": float(h[i]),
                 "status": "lost" if i in self.inactive else ("seen" if seen[i] else "unseen")} for i in self.robots]
        panos = {i: {"edges": p.edges, "anchor": p.anchor} for i, p in zip(robots, pans)}
        metrics = frame_metrics(xy[seen], h[seen], [p.edges for p in pans], self.cfg.admin.panorama.robot_radius_m)
        self.live.state.update(snapshot(frame_index, snap.scene_ns / NS, now, rows, anchor_m or self.vision.anchor_m,
                                        virtual_m, panos, metrics, self._health()))

    def _health(self) -> dict:
        from administrator.live import health_table

        return health_table(self.hub.control, self.robots, self._latency_ms)

    def _start_outputs(self, es) -> None:
        from administrator.sources import FrameRecorder
        from deploy.run.video import VideoWriter, gamma_lut

        r = self.cfg.run
        self.recorder = None
        self.video = None
        # each thread is finished (bounded) before the file it writes is closed
        if r.record_every:
            rec = es.enter_context(FrameRecorder(self.folder / FRAMES_DIR))
            self.recorder = Background("recorder", rec.write)
            es.callback(self.recorder.close, 30.0)
        if r.video_every:
            writer = es.enter_context(VideoWriter(self.folder / VIDEO_NAME,
                                                  fps=1.0 / (r.frame_period_s * r.video_every)))
            self._lut = gamma_lut(self.cfg.render.sensor.bit_depth)
            self.video = Background("video", lambda item: self._video_job(writer, item))
            es.callback(self.video.close, 30.0)

    def _wait_ready(self) -> None:
        """Every worker configured and holding a live enable lease (else its first frame would
        be refused and the run would depend on timing); stop requests end the wait."""
        deadline = time.monotonic() + self.cfg.run.ready_timeout_s
        while not set(self.robots) <= self.hub.control.ready(enabled=True):
            if self._stop.is_set():
                return
            if time.monotonic() >= deadline:
                from shared.errors import DeadlineError

                missing = sorted(set(self.robots) - self.hub.control.ready(enabled=True))
                flaps = "; ".join(self._flapping[r] for r in missing if r in self._flapping)
                raise DeadlineError(f"workers not ready within {self.cfg.run.ready_timeout_s:g} s: robots {missing}"
                                    + (f" (flapping: {flaps})" if flaps else ""))
            self.hub.service(0.05)
            self._events()

    # -- one frame --------------------------------------------------------------------------

    def _virtual_flock(self):
        """The run's virtual agents (``[virtual]``), or ``None``: they run the loop's model,
        one step per frame, in robot radii around the anchor."""
        v = self.cfg.virtual
        if v.agents == 0:
            return None
        from shared.bolt import TIME_UNIT_S
        from sim.virtual import VirtualFlock

        a = self.cfg.admin.panorama.robot_radius_m
        anchor = self.vision.anchor_m or (0.0, 0.0)
        return VirtualFlock(v.agents, self.cfg.loop.model, self.cfg.run.frame_period_s / TIME_UNIT_S,
                            np.random.default_rng([self.cfg.run.seed, v.seed, 0x717]),
                            anchor_xy_a=(anchor[0] / a, anchor[1] / a), disc_radius_a=v.disc_radius_a,
                            min_separation_a=v.min_separation_a)

    def _anchor_at(self, scene_ns: int) -> tuple[float, float] | None:
        """The anchor's arena position (m) at ``scene_ns`` for a moving anchor (``[anchor]``),
        ``None`` for the configured static one."""
        scene = self.cfg.anchor
        base = self.vision.anchor_m
        if base is not None and self.live is not None:
            asked = self.live.state.anchor_request
            if asked is not None:  # moved from the live page: held there until reset
                return asked
        if scene.motion == "static" or base is None:
            return None
        from shared.bolt import TIME_UNIT_S

        a = self.cfg.admin.panorama.robot_radius_m
        t_tu = scene_ns / NS / TIME_UNIT_S
        if scene.motion == "guard":
            return self._guard_dog(t_tu, base, a)
        offset = scene.positions(np.array([t_tu]), (0.0, 0.0))[0] * a
        return (float(base[0] + offset[0]), float(base[1] + offset[1]))

    def _guard_dog(self, t_tu: float, base: tuple[float, float], a: float) -> tuple[float, float]:
        """The guard dog's place this frame (m): the simulator's rule
        (:func:`sim.kernels.guard_dog_step`, one step per frame) around the flock as vision saw
        it in the previous frame, the robots and any virtual agents; at the configured anchor
        until a flock has been seen."""
        from shared.bolt import TIME_UNIT_S
        from sim.kernels import guard_dog_step

        flock = self._flock_a
        if flock is None or len(flock) == 0:
            return base if self._dog_a is None else (float(self._dog_a[0] * a), float(self._dog_a[1] * a))
        first = self._dog_a is None
        if first:
            self._dog_a = np.zeros(2)
        guard = self.cfg.anchor.guard(self.cfg.run.frame_period_s / TIME_UNIT_S, 1.0)
        guard_dog_step(self._dog_a, flock[:, 0], flock[:, 1], len(flock), t_tu, first, guard)
        return (float(self._dog_a[0] * a), float(self._dog_a[1] * a))

    def _process(self, snap, frame_index: int) -> dict:
        """Render, see, publish one snapshot; returns the frame's log record (acks added by
        the caller)."""
        from administrator.frames import Frame
        from administrator.hub import PanoramaFrame

        t_render = time.monotonic_ns()
        raw, t_capture = self._render(snap)
        urgency = self._urgency
        if urgency is not None:
            urgency.urgent()  # from capture until the panoramas are out, no worker preempts this
        t_vis0 = t_capture
        anchor_m = self._anchor_at(snap.scene_ns)
        a = self.cfg.admin.panorama.robot_radius_m
        virtual_m = None if self.virtual is None else self.virtual.positions * a
        seen_as = self.cfg.anchor.seen_as
        # the anchor as an individual: one more disc of a robot's size among the neighbours
        # (occluding and occluded), wherever the anchor is this frame
        where = anchor_m if anchor_m is not None else self.vision.anchor_m
        anchor_disc = None if seen_as == "channel" or where is None else np.array([where], dtype=np.float64)
        discs = virtual_m if anchor_disc is None else (
            anchor_disc if virtual_m is None else np.vstack([virtual_m, anchor_disc]))
        res = self.vision.process(Frame(raw, snap.scene_ns / NS, frame_index, "BayerRG10"),
                                  virtual_agents_m=discs, anchor_m=anchor_m, anchor_channel=seen_as != "individual")
        if self.virtual is not None:
            # the virtual agents see what the robots' panoramas were built from: the robots'
            # poses as vision found them in this frame (and each other)
            if anchor_m is not None:
                self.virtual.anchor = (anchor_m[0] / a, anchor_m[1] / a)
            others_xy, others_h = res.xy_m / a, res.heading_m
            if anchor_disc is not None:
                others_xy, others_h = np.vstack([others_xy, anchor_disc / a]), np.append(others_h, 0.0)
            self.virtual.step(others_xy, others_h)
        t_vision = time.monotonic_ns()
        if self.cfg.anchor.motion == "guard":
            seen = res.xy_m[np.isfinite(res.xy_m).all(axis=1)] / a
            self._flock_a = seen if self.virtual is None else np.vstack([seen, self.virtual.positions])
        ids = self.robots
        robots, headings, pans = [], [], []
        for i in ids:
            if i in res.panoramas and i not in self.inactive:
                robots.append(i)
                headings.append(float(res.heading_m[i]))
                pans.append(res.panoramas[i])
        seq = self.hub.publish_frame(PanoramaFrame(t_capture, snap.scene_ns, robots, headings, pans))
        t_pub = time.monotonic_ns()
        if urgency is not None:
            urgency.yielding()  # the rest of the frame waits for the workers it just woke
        self.vision.between_frames()
        # the live view's snapshot is taken once this frame's answers are in (_live_flush):
        # computed here it would share the CPU with the workers while they answer
        self._live_pending = (frame_index, snap, res, robots, pans, anchor_m, virtual_m)
        if res.dropped is not None:
            self.counts["vision_dropped"] += 1
        state = res.state
        n = self.n
        seen_px = state.xy_px if state is not None else np.full((n, 2), np.nan)
        seen_h_px = state.heading_rad if state is not None else np.full(n, np.nan)
        status = state.status if state is not None else np.zeros(n, np.int64)
        conf = state.confidence if state is not None else np.zeros(n)
        record = {
            "k": "frame", "seq": seq, "frame": frame_index, "world_frame": snap.frame, "scene_ns": snap.scene_ns,
            "t": {"snap": snap.wall_ns, "render": t_render, "capture": t_capture, "vision0": t_vis0,
                  "vision": t_vision, "publish": t_pub},
            "vision_s": {k: float(v) for k, v in res.timings_s.items()}, "dropped": res.dropped,
            "true_xy": f8(snap.positions), "true_h": f8(snap.headings), "speed": f8(snap.speeds),
            "contacts": snap.contacts, "wall_contacts": snap.wall_contacts,
            "seen_xy": f8(res.xy_m), "seen_h": f8(res.heading_m), "seen_px": f8(seen_px), "seen_h_px": f8(seen_h_px),
            "status": np.asarray(status, np.uint8).tobytes(), "confidence": f8(conf),
            "published": robots,
            "pano": [f8(p.edges) for p in pans],
            "anchor": [None if p.anchor is None else [float(p.anchor[0]), float(p.anchor[1])] for p in pans],
            "anchor_m": None if anchor_m is None else [float(anchor_m[0]), float(anchor_m[1])],
            "virtual_xy": None if virtual_m is None else f8(virtual_m),
        }
        r = self.cfg.run
        if self.recorder is not None and frame_index % r.record_every == 0:
            # lockstep waits (bounded) for the recorder so the recording is complete; realtime
            # never waits: a frame the recorder cannot take is counted as skipped
            self.recorder.offer(Frame(raw, snap.scene_ns / NS, frame_index, "BayerRG10"),
                                2.0 if r.clock == "lockstep" else 0.0)
        if self.video is not None and frame_index % r.video_every == 0:
            robot = r.video_robot
            strip = None
            if 0 <= robot and robot in robots:
                p = pans[robots.index(robot)]
                strip = {"robot": robot, "edges": p.edges.copy(), "anchor": None if p.anchor is None else p.anchor.copy()}
            # virtual_m is a fresh array each frame (positions * a): the video thread may keep it
            self.video.offer((raw, res.robots(), snap.positions.copy(), snap.scene_ns, strip, virtual_m, anchor_m),
                             1.0 if r.clock == "lockstep" else 0.0)
        return record

    def _render(self, snap) -> tuple[np.ndarray, int]:
        """The camera's frame of ``snap`` and when it was delivered (ns, this host's
        monotonic clock): the capture time. The camera renders in its own process
        (:mod:`deploy.run.camera`); waiting for it, this process keeps serving heartbeats and
        leases (a frame takes tens of milliseconds, hundreds on an overloaded machine, and the
        workers must not think the administrator silent meanwhile). Between delivery and
        publishing nothing else is served: that is the latency."""
        raw, _, delivered = self.camera.request("render", snap, serve=lambda: self.hub.service(0.0))
        return raw, delivered

    def _video_job(self, writer, item) -> None:
        """One video frame, written; also the live view's camera picture when it is due."""
        img = self._video_frame(*item)
        writer.write(img)
        live = self.live
        if live is not None and live.state.view_age_s() >= self.cfg.live.view_every_s:
            import cv2

            ok, jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
            if ok:
                live.state.set_view(jpeg.tobytes())

    def _video_frame(self, raw, seen, true_m, scene_ns, strip, virtual_m=None, anchor_m=None) -> np.ndarray:
        from deploy.run.video import draw_overlay, preview
        from shared.metrics import milling, polarization
        from sim.camera.feed import CameraPlacement

        scale = self.cfg.run.video_scale
        img = preview(raw, self._lut, scale)
        placement: CameraPlacement = self.cfg.placement
        true_px, _ = placement.to_image(true_m, np.zeros(true_m.shape[0]))
        anchor_px = self.cfg.admin.panorama.anchor_px
        if anchor_m is not None:  # a moving anchor where it was this frame
            anchor_px = tuple(self.vision.calibration.arena_to_px([anchor_m])[0])
        h = np.array([s["heading_arena_rad"] if s["heading_arena_rad"] is not None else np.nan for s in seen])
        ok = np.isfinite(h)
        xy = np.array([[s["x_m"] or 0.0, s["y_m"] or 0.0] for s in seen])
        pm = (f"P {polarization(h[ok]):.2f}  M {milling(xy[ok], h[ok]):.2f}" if ok.sum() > 1 else "")
        text = f"t = {scene_ns / NS:7.2f} s   {pm}"
        virtual_px = None if virtual_m is None else self.vision.calibration.arena_to_px(virtual_m)
        return draw_overlay(img, scale, seen, true_px, anchor_px, text, strip, virtual_px)

    def _events(self) -> None:
        """Log the control plane's events and act on them: a lost worker is no longer waited
        for; one still silent ``kill_grace_s`` later, while this process kept serving (so
        its silence is not a backlog this process had not read yet), is to be killed when
        ``kill_lost_workers``: it may be hung with its robot link up. This process did not
        start the workers and a pid is only a worker's claim, so it asks the supervisor (a
        ``kill`` line naming the robot), which kills its own child of that robot, never a pid
        from a message. A ``flapping`` peer is reported at once, with what was seen."""
        now = time.monotonic_ns()
        while self.hub.events:
            ev = self.hub.events.popleft()
            rec: dict = {"k": "event", "kind": ev.kind, "robot": ev.robot, "at_ns": ev.at_ns, "pid": ev.pid}
            if ev.worker is None:  # a host agent's event (none are taken in a run): logged, nothing else
                rec["host"] = ev.host
                self.log.write(rec)
                continue
            if ev.kind == "lost":
                self.inactive.add(ev.robot)
                self._lost[ev.robot] = (now, ev)
            elif ev.kind in ("returned", "joined"):
                self.inactive.discard(ev.robot)
                self._lost.pop(ev.robot, None)
            elif ev.kind == "bye":
                self.inactive.add(ev.robot)
                self._lost.pop(ev.robot, None)
            elif ev.kind == "flapping":
                self._flapping[ev.robot] = ev.detail
                rec["detail"] = ev.detail
            self.log.write(rec)
            if ev.kind in ("lost", "returned", "bye"):
                self.emit({"event": ev.kind, "robot": ev.robot})
            elif ev.kind == "flapping":
                self.emit({"event": "flapping", "robot": ev.robot, "detail": ev.detail})
        if not self.cfg.run.kill_lost_workers:
            return
        grace = int(self.cfg.run.kill_grace_s * NS)
        for robot, (since, ev) in list(self._lost.items()):
            worker = self.hub.control.workers.get(robot)
            if worker is None or worker.state != "lost":
                self._lost.pop(robot, None)
            elif now - since >= grace:
                self.hub.service(0.0)  # read whatever it may have sent after all
                if worker.state == "lost":
                    self.emit({"event": "kill", "robot": robot})
                    self.log.write({"k": "event", "kind": "killed", "robot": robot, "at_ns": time.monotonic_ns(),
                                    "pid": ev.pid, "killed": "asked the supervisor"})
                    self._lost.pop(robot, None)

    def _take_acks(self) -> list:
        acks, self._acks[:] = list(self._acks), []
        for a in acks:  # for the live view: capture -> command in the link, as summary.json counts it
            if a.queued_ns and a.capture_ns:
                self._latency_ms[a.robot] = (a.queued_ns - a.capture_ns) / 1e6
        return [[a.robot, a.seq, a.capture_ns, a.recv_ns, a.queued_ns, a.delivered_ns, a.heading_deg, a.speed,
                 a.state, a.reason] for a in acks]

    def _wait_acks(self, seq: int, want: set[int]) -> set[int]:
        """Lockstep: serve until every robot in ``want`` that is still active answered frame
        ``seq``; returns the robots that did not (a lost worker is dropped from the wait as
        soon as it is noticed)."""
        deadline = time.monotonic() + self.cfg.run.ack_timeout_s
        stopping = False
        while True:
            got = self.hub.acks(seq).keys()
            missing = want - got - self.inactive
            if self._stop.is_set() and not stopping:
                # stopping: the commands of this frame already on their way get 0.2 s to be
                # answered, so nothing is in flight when the robots are told to stop
                stopping = True
                deadline = min(deadline, time.monotonic() + 0.2)
            remaining = deadline - time.monotonic()
            if not missing or remaining <= 0:
                return want - got
            self.hub.wait_acks(seq, missing, min(remaining, 0.2))
            self._events()

    def _progress(self, frame_index: int, snap, record: dict, t0: float, first_ns: int) -> None:
        from shared.metrics import milling, polarization

        cov = [float(np.clip((np.frombuffer(b, "<f8").reshape(-1, 2) @ [-1.0, 1.0]).sum() / (2 * math.pi), 0, 1))
               for b in record["pano"]]
        elapsed = time.monotonic() - t0
        tele = [w.telemetry.counters for w in self.hub.control.workers.values() if w.telemetry is not None]
        self.emit({"event": "progress", "frame": frame_index, "scene_s": (snap.scene_ns - first_ns) / NS,
                   "duration_s": self.cfg.run.duration_s,
                   "wall_s": elapsed, "fps": (frame_index + 1) / elapsed if elapsed > 0 else 0.0,
                   "P": float(polarization(snap.headings)), "M": float(milling(snap.positions, snap.headings)),
                   "O": float(np.mean(cov)) if cov else 0.0,
                   "stale_dropped": int(sum(t.get("stale_dropped", 0) for t in tele)),
                   "invalid_dropped": int(sum(t.get("invalid_dropped", 0) for t in tele)),
                   "vision_dropped": int(self.counts["vision_dropped"]), "skipped": int(self.counts["skipped"]),
                   "inactive": sorted(self.inactive)})

    # -- clocks -----------------------------------------------------------------------------

    def _lockstep(self, snap) -> None:
        r = self.cfg.run
        t0 = time.monotonic()
        next_progress = t0
        first_ns = snap.scene_ns
        for k in range(r.frames):
            if self._stop.is_set():
                break
            record = self._process(snap, k)
            want = set(record["published"])
            missing = self._wait_acks(record["seq"], want)
            t_acks = time.monotonic_ns()
            # stopping: the frame's answers are logged, the world is not advanced any more
            nxt = self.world.step(1) if not self._stop.is_set() else snap
            record["t"]["acks"], record["t"]["step"] = t_acks, time.monotonic_ns()
            record["missing"] = sorted(missing)
            record["acks"] = self._take_acks()
            self._live_flush()
            self.counts["missing"] += len(missing)
            self._events()
            self.log.write(record)
            if time.monotonic() >= next_progress or k == r.frames - 1:
                self._progress(k, snap, record, t0, first_ns)
                next_progress = time.monotonic() + r.progress_s
            snap = nxt

    def _realtime(self) -> None:
        r = self.cfg.run
        t0 = time.monotonic()
        next_progress = t0
        first_ns = None
        last_frame = None
        k = 0
        silent_deadline = time.monotonic() + 5.0
        while not self._stop.is_set():
            snap = self.poses.recv(0.02)
            self.hub.service(0.0)
            self._events()
            if snap is None or snap.frame == last_frame:
                if time.monotonic() > silent_deadline:
                    from shared.errors import DeadlineError

                    raise DeadlineError("realtime: the world published no snapshot for 5 s")
                continue
            silent_deadline = time.monotonic() + 5.0
            if first_ns is None:
                first_ns = snap.scene_ns
            if snap.scene_ns - first_ns >= r.duration_s * NS:
                break
            if last_frame is not None and snap.frame > last_frame + 1:
                self.counts["skipped"] += snap.frame - last_frame - 1
            last_frame = snap.frame
            record = self._process(snap, k)
            # let this frame's answers land in its record (they come within milliseconds);
            # the next snapshot is what the pipeline takes next anyway
            want = set(record["published"])
            end = time.monotonic() + min(0.05, r.frame_period_s)
            while time.monotonic() < end and not (want - self.hub.acks(record["seq"]).keys() - self.inactive):
                self.hub.service(max(0.0, min(0.005, end - time.monotonic())))
            record["t"]["acks"] = time.monotonic_ns()
            record["acks"] = self._take_acks()
            self._live_flush()
            self._events()
            self.log.write(record)
            if time.monotonic() >= next_progress:
                self._progress(k, snap, record, t0, first_ns)
                next_progress = time.monotonic() + r.progress_s
            k += 1

    # -- the end ----------------------------------------------------------------------------

    def _finish(self) -> None:
        """Stop every robot first (STOP, acknowledged), let the stops take effect, log the
        final state, then let the outputs finish. Each step has a deadline."""
        hub, r = self.hub, self.cfg.run
        if self.live is not None:
            self.live.state.phase = "stopping"
        try:  # what every BOLT decoded last, before the stops overwrite it
            asked = time.monotonic_ns()
            before = self.world.request("state", timeout_s=3.0)
            self.log.write({"k": "state", "asked_ns": asked, "at_ns": time.monotonic_ns(), "robots": [
                {k: x.get(k) for k in ("connected", "drive", "last_received", "front", "back", "matrix", "counts")}
                for x in before["robots"]], "yaw_offset_rad": before["yaw_offset_rad"]})
        except Exception as exc:  # the world is gone: nothing to record
            self.log.write({"k": "event", "kind": "world-error", "error": str(exc)})
        t_stop = time.monotonic_ns()
        before = {rb: id(w.telemetry) for rb, w in hub.control.workers.items()}
        acked = hub.stop_all(timeout_s=min(3.0, r.stop_timeout_s), reason="end of run")
        self._events()
        self.log.write({"k": "stop", "at_ns": t_stop, "reason": self.stop_reason, "acked": sorted(acked),
                        "acks": self._take_acks()})
        self.emit({"event": "stopping", "reason": self.stop_reason, "stop_acked": sorted(acked)})
        latency = self.cfg.world.dynamics.actuation_latency_s
        if r.clock == "lockstep":
            # the world stands still: advance it until every stop command is in effect
            frames = int(math.ceil((latency + 0.05) / r.frame_period_s)) + 1
            try:
                self.world.step(frames, timeout_s=5.0)
            except Exception as exc:  # the world is gone or refuses: recorded, nothing else to do
                self.log.write({"k": "event", "kind": "world-error", "error": str(exc)})
        # fresh telemetry (the counters as of the stop), bounded by one telemetry interval
        deadline = time.monotonic() + self.cfg.loop.telemetry_ivl_s + 0.3
        if r.clock == "realtime":
            deadline = max(deadline, time.monotonic() + latency + 0.1)
        live = {rb for rb, w in hub.control.workers.items() if w.state in ("ready", "hello")}
        while time.monotonic() < deadline and any(id(hub.control.workers[rb].telemetry) == before.get(rb)
                                                  for rb in live):
            hub.service(0.02)
        final: dict = {}
        try:
            final = self.world.request("state", timeout_s=3.0)
        except Exception as exc:
            final = {"error": str(exc)}
        workers = {str(rb): {"state": w.state, "pid": w.pid, "lost_count": w.lost_count, "stop_acked": w.stop_acked,
                             "counters": dict(w.telemetry.counters) if w.telemetry is not None else {}}
                   for rb, w in hub.control.workers.items()}
        outputs = {}
        for name in ("recorder", "video"):
            bg = getattr(self, name, None)
            if bg is not None:
                finished = bg.close(30.0)
                outputs[name] = {"done": bg.done, "skipped": bg.skipped, "finished": finished,
                                 "error": None if bg.error is None else str(bg.error)}
        robots_final = [{k: x.get(k) for k in ("connected", "drive", "last_received", "front", "back", "counts")}
                        for x in final.get("robots", [])]
        self.log.write({"k": "end", "at_ns": time.monotonic_ns(), "reason": self.stop_reason,
                        "counts": dict(self.counts), "workers": workers, "robots_final": robots_final,
                        "world_frame": final.get("frame"), "total_contacts": final.get("total_contacts"),
                        "control": {"invalid": hub.control.invalid, "refused": hub.control.refused,
                                    "send_failures": hub.control.send_failures,
                                    "unauthorised": hub.control.unauthorised, "stalls": hub.control.stalls,
                                    "rebinds": hub.control.rebinds, "silence_ms": hub.control.silence_ns / 1e6,
                                    "longest_gap_ms": hub.control.longest_gap_ns / 1e6},
                        "publisher": {"sent": hub.publisher.sent, "dropped": hub.publisher.dropped},
                        "vision": {"frames": self.vision.stats.frames, "processed": self.vision.stats.processed,
                                   "drops": dict(self.vision.stats.drops)},
                        "outputs": outputs})
        if self.live is not None:
            self.live.state.phase = "ended"
            self.live.state.update_health(self._health())
        self.emit({"event": "end", "reason": self.stop_reason})


def main_admin(folder: Path, world_control: str, camera: str, keys_dir: Path | None = None) -> int:
    """``flock run-admin``: run the administrator of the run in ``folder`` (``keys_dir``: the
    run's CURVE keys)."""
    cfg = read_run_config(folder / "config.toml")
    admin = LiveAdmin(cfg, folder, world_control, camera, keys_dir=keys_dir)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: admin.request_stop("signal"))
    try:
        return admin.run()
    except Exception as exc:
        print(json.dumps({"event": "error", "error": f"{type(exc).__name__}: {exc}"}), flush=True)
        print(f"flock run-admin: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
