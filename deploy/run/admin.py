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

:class:`LiveAdmin` runs the clocks, the workers' answers and events, and the end of the run;
each other job is a part of its own: vision and panoramas (:mod:`deploy.run.vision`), a
moving anchor or guard dog (:mod:`sim.motion`), virtual agents (:mod:`deploy.run.virtual`),
the live view (:mod:`deploy.run.liveview`), the recorder and the video
(:mod:`deploy.run.outputs`), the log's records (:mod:`deploy.run.log`).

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
``{"event": "warming", "control": ..., "data": ...}`` with the endpoints the workers connect to
once they are bound (the workers start while vision warms up), then ``{"event": "ready", ...}``.
SIGINT/SIGTERM end the run at the next frame boundary: every robot is sent STOP (and must
acknowledge it) before anything closes; in lockstep the world is then advanced until the stops
have taken effect, and the final state of every BOLT is logged.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import selectors
import signal
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zmq

from administrator.hub import LoopHub, PanoramaFrame
from administrator.live import health_table
from deploy.keys import load_run_keys
from deploy.run.camera import CameraClient
from deploy.run.config import RunConfig, read_run_config
from deploy.run.liveview import LiveFeed
from deploy.run.log import (
    FRAMES_DIR,
    LOG_NAME,
    RunLog,
    ack_row,
    end_record,
    event_record,
    frame_record,
    ready_record,
    start_record,
    state_record,
    stop_record,
    world_error_record,
)
from deploy.run.outputs import Recording, VideoOutput
from deploy.run.virtual import virtual_agents
from deploy.run.vision import RunVision
from shared.bolt import TIME_UNIT_S
from shared.errors import ConfigError, DeadlineError, InputError
from shared.heap import settle_heap
from shared.metrics import milling, polarization
from shared.priority import FrameUrgency, enter_fifo
from sim.motion import AnchorMotion
from sim.world.client import PoseSubscriber, WorldClient

NS = 1_000_000_000
VIDEO_NAME = "video.avi"

log = logging.getLogger(__name__)


class LiveAdmin:
    """One run's administrator (see the module docstring).

    ``cfg``: the resolved run configuration; ``folder``: the run folder; ``world_control``:
    the world's control endpoint; ``emit``: where progress lines go (one dict each)."""

    def __init__(
        self,
        cfg: RunConfig,
        folder: Path,
        world_control: str,
        camera_endpoint: str,
        emit: Callable[[dict], None] | None = None,
        keys_dir: Path | None = None,
    ) -> None:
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
        self._lost: dict[int, tuple] = {}
        self._flapping: dict[int, str] = {}  # robot -> what the control plane saw of its flapping
        self.counts: Counter = Counter()
        self._acks: list = []
        self._latency_ms: dict[int, float] = {}  # robot -> its newest capture -> command (ms)
        # the parts, made once vision is ready (see run)
        self.vision: RunVision | None = None
        self.motion: AnchorMotion | None = None
        self.virtual = None  # VirtualAgents, when [virtual] agents
        self.live: LiveFeed | None = None  # when [live] enabled
        self.recorder: Recording | None = None
        self.video: VideoOutput | None = None
        self._urgency: FrameUrgency | None = None  # under SCHED_FIFO: see _process

    def request_stop(self, reason: str = "signal") -> None:
        """Safe from a signal handler: the loop stops at its next frame boundary."""
        if not self.stop_reason:
            self.stop_reason = reason
        self._stop.set()

    # -- the run ----------------------------------------------------------------------------

    def run(self) -> int:
        cfg, r = self.cfg, self.cfg.run
        with contextlib.ExitStack() as es:
            ctx = zmq.Context()
            es.callback(ctx.term)
            # lockstep steps take milliseconds; 10 s covers a badly overloaded machine and
            # bounds the wait for a world that died
            world = es.enter_context(WorldClient(self.world_control, ctx=ctx, timeout_s=10))
            info = world.info()
            if info["robots"] != self.n or info["clock"] != r.clock:
                raise ConfigError(
                    f"world has {info['robots']} robots on the {info['clock']} clock; "
                    f"the run wants {self.n} on {r.clock}"
                )
            poses = es.enter_context(PoseSubscriber(info["poses"], ctx=ctx)) if r.clock == "realtime" else None
            keys = None if self.keys_dir is None else load_run_keys(self.keys_dir, self.robots)
            # hosts=(): a run has no host agents, so no health report is taken from anyone
            hub = es.enter_context(LoopHub(cfg.loop, robots=self.robots, ctx=ctx, keys=keys, hosts=()))
            hub.control.on_ack = self._acks.append
            self.hub, self.world, self.poses = hub, world, poses
            self.camera = es.enter_context(CameraClient(ctx, self.camera_endpoint))
            es.callback(self.camera.stop)
            snap = world.snapshot()
            log.info(
                "world: %d robots on the %s clock; warming up vision (its kernels compile on the first run)",
                self.n,
                r.clock,
            )
            self.emit({"event": "warming", "pid": os.getpid(), **hub.endpoints})
            t_warm = time.monotonic()
            RunVision.warm_up(cfg, self.camera, snap)
            self.vision = RunVision(cfg)
            log.info("vision ready after %.1f s", time.monotonic() - t_warm)
            settle_heap()
            self._start_parts(es)
            self.log = es.enter_context(RunLog(self.folder / LOG_NAME))
            self._start_outputs(es)
            self.emit({"event": "ready", "pid": os.getpid(), "curve": keys is not None, **hub.endpoints})
            self.log.write(
                start_record(
                    hub.epoch,
                    self.n,
                    r.clock,
                    r.frame_period_s,
                    info,
                    world.state()["yaw_offset_rad"],
                    cfg.world.dynamics.actuation_latency_s,
                    cfg.worker.link.command_interval_s,
                    {
                        "metres_per_px": cfg.placement.metres_per_px,
                        "origin_px": list(cfg.placement.origin_px),
                        "y_up": cfg.placement.y_up,
                    },
                )
            )
            log.info(
                "serving: control %s, data %s%s",
                hub.endpoints.get("control"),
                hub.endpoints.get("data"),
                " (CURVE)" if keys is not None else "",
            )
            try:
                self._wait_ready()
                log.info("every worker ready: %d robots, %d frames to go", self.n, r.frames)
                if r.loop_fifo_priority:  # set-up is over: from here on the loop runs first
                    enter_fifo(r.loop_fifo_priority)
                    self._urgency = FrameUrgency(r.loop_fifo_priority)
                    self._urgency.yielding()
                self.log.write(ready_record(sorted(hub.control.ready())))
                self.emit({"event": "started", "robots": self.n})
                if self.live is not None:
                    self.live.set_phase("running")
                if r.clock == "lockstep":
                    self._lockstep(snap)
                else:
                    self._realtime()
                if not self.stop_reason:
                    self.stop_reason = "done"
            except Exception as exc:
                self.stop_reason = f"error: {type(exc).__name__}: {exc}"
                log.error("the run failed: %s", self.stop_reason)
                raise
            finally:
                self._finish()
        return 0

    def _start_parts(self, es: contextlib.ExitStack) -> None:
        """What depends on vision's calibration: the anchor's motion, the virtual agents and
        the live view (``[live]``, served from here on)."""
        cfg = self.cfg
        a = cfg.admin.panorama.robot_radius_m
        self.motion = AnchorMotion(cfg.anchor, self.vision.anchor_m, a, cfg.run.frame_period_s / TIME_UNIT_S)
        self.virtual = virtual_agents(cfg, self.vision.anchor_m)
        if cfg.live.enabled:
            self.live = LiveFeed(es, cfg, self.folder, self.vision, self.request_stop, self._health, self.emit)

    def _health(self) -> dict:
        return health_table(self.hub.control, self.robots, self._latency_ms)

    def _start_outputs(self, es: contextlib.ExitStack) -> None:
        r = self.cfg.run
        # each thread is finished (bounded) before the file it writes is closed
        if r.record_every:
            # lockstep waits (bounded) for the recorder so the recording is complete; realtime
            # never waits: a frame the recorder cannot take is counted as skipped
            self.recorder = Recording(
                es,
                self.folder / FRAMES_DIR,
                r.record_every,
                2.0 if r.clock == "lockstep" else 0.0,
                layout=r.record_format,
            )
        if r.video_every:
            self.video = VideoOutput(
                es,
                self.folder / VIDEO_NAME,
                self.cfg,
                self.vision.calibration,
                None if self.live is None else self.live.state,
            )

    def _wait_ready(self) -> None:
        """Every worker configured and holding a live enable lease (else its first frame would
        be refused and the run would depend on timing); stop requests end the wait."""
        deadline = time.monotonic() + self.cfg.run.ready_timeout_s
        while not set(self.robots) <= self.hub.control.ready(enabled=True):
            if self._stop.is_set():
                return
            if time.monotonic() >= deadline:
                missing = sorted(set(self.robots) - self.hub.control.ready(enabled=True))
                flaps = "; ".join(self._flapping[r] for r in missing if r in self._flapping)
                raise DeadlineError(
                    f"workers not ready within {self.cfg.run.ready_timeout_s:g} s: robots {missing}"
                    + (f" (flapping: {flaps})" if flaps else "")
                )
            self.hub.service(0.05)
            self._events()

    # -- one frame --------------------------------------------------------------------------

    def _anchor_at(self, scene_ns: int) -> tuple[float, float] | None:
        """The anchor's arena position (m) at ``scene_ns`` for a moving anchor (``[anchor]``)
        or one moved from the live page, ``None`` for the configured static one."""
        if self.vision.anchor_m is not None and self.live is not None:
            asked = self.live.anchor_request
            if asked is not None:  # moved from the live page: held there until reset
                return asked
        return self.motion.at(scene_ns / NS / TIME_UNIT_S)

    def _process(self, snap, frame_index: int) -> dict:
        """Render, see, publish one snapshot; returns the frame's log record (acks added by
        the caller)."""
        t_render = time.monotonic_ns()
        raw, t_capture = self._render(snap)
        urgency = self._urgency
        if urgency is not None:
            urgency.urgent()  # from capture until the panoramas are out, no worker preempts this
        t_vis0 = t_capture
        vision, virtual = self.vision, self.virtual
        anchor_m = self._anchor_at(snap.scene_ns)
        virtual_m = None if virtual is None else virtual.positions_m()
        anchor_disc = vision.anchor_disc(anchor_m)
        res = vision.see(raw, snap.scene_ns, frame_index, anchor_m, virtual_m, anchor_disc)
        if virtual is not None:
            # the virtual agents see what the robots' panoramas were built from: the robots'
            # poses as vision found them in this frame (and each other)
            virtual.step(res.xy_m, res.heading_m, anchor_m, anchor_disc)
        t_vision = time.monotonic_ns()
        if self.motion.follows_flock:
            a = self.cfg.admin.panorama.robot_radius_m
            seen = res.xy_m[np.isfinite(res.xy_m).all(axis=1)] / a
            self.motion.saw(seen if virtual is None else np.vstack([seen, virtual.positions_a]))
        robots, headings, pans = vision.to_publish(res, self.robots, self.inactive)
        seq = self.hub.publish_frame(PanoramaFrame(t_capture, snap.scene_ns, robots, headings, pans))
        t_pub = time.monotonic_ns()
        if urgency is not None:
            urgency.yielding()  # the rest of the frame waits for the workers it just woke
        vision.between_frames()
        if self.live is not None:
            # the live view's snapshot is taken once this frame's answers are in (flush):
            # computed here it would share the CPU with the workers while they answer
            self.live.hold(frame_index, snap, res, robots, pans, anchor_m, virtual_m)
        if res.dropped is not None:
            self.counts["vision_dropped"] += 1
        record = frame_record(
            seq,
            frame_index,
            snap,
            {
                "snap": snap.wall_ns,
                "render": t_render,
                "capture": t_capture,
                "vision0": t_vis0,
                "vision": t_vision,
                "publish": t_pub,
            },
            res,
            robots,
            pans,
            anchor_m,
            virtual_m,
            self.n,
        )
        if self.recorder is not None:
            self.recorder.offer(frame_index, raw, snap.scene_ns)
        if self.video is not None:
            # virtual_m is a fresh array each frame: the video thread may keep it
            self.video.offer(frame_index, raw, res, snap.positions, snap.scene_ns, robots, pans, virtual_m, anchor_m)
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

    def _live_flush(self) -> None:
        """The live view's snapshot of the frame just answered."""
        if self.live is not None:
            self.live.flush(self.inactive)

    # -- the workers' answers and events -----------------------------------------------------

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
            rec = event_record(ev.kind, ev.robot, ev.at_ns, ev.pid)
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
            log.log(
                logging.WARNING if ev.kind in ("lost", "flapping") else logging.INFO,
                "robot %s: worker %s%s",
                ev.robot,
                ev.kind,
                f" ({ev.detail})" if ev.kind == "flapping" else "",
            )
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
                    log.warning(
                        "robot %d: worker silent %.1f s after it was lost: asking the supervisor to kill it",
                        robot,
                        (now - since) / NS,
                    )
                    self.emit({"event": "kill", "robot": robot})
                    self.log.write(
                        event_record("killed", robot, time.monotonic_ns(), ev.pid, killed="asked the supervisor")
                    )
                    self._lost.pop(robot, None)

    def _take_acks(self) -> list:
        acks, self._acks[:] = list(self._acks), []
        samples = []
        for a in acks:  # for the live view: capture -> command in the link, as summary.json counts it
            if a.queued_ns and a.capture_ns:
                self._latency_ms[a.robot] = (a.queued_ns - a.capture_ns) / 1e6
                samples.append(self._latency_ms[a.robot])
        if self.live is not None:
            self.live.latencies(samples)
        return [ack_row(a) for a in acks]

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
        cov = [
            float(np.clip((np.frombuffer(b, "<f8").reshape(-1, 2) @ [-1.0, 1.0]).sum() / (2 * math.pi), 0, 1))
            for b in record["pano"]
        ]
        elapsed = time.monotonic() - t0
        tele = [w.telemetry.counters for w in self.hub.control.workers.values() if w.telemetry is not None]
        self.emit(
            {
                "event": "progress",
                "frame": frame_index,
                "scene_s": (snap.scene_ns - first_ns) / NS,
                "duration_s": self.cfg.run.duration_s,
                "wall_s": elapsed,
                "fps": (frame_index + 1) / elapsed if elapsed > 0 else 0.0,
                "P": float(polarization(snap.headings)),
                "M": float(milling(snap.positions, snap.headings)),
                "O": float(np.mean(cov)) if cov else 0.0,
                "stale_dropped": int(sum(t.get("stale_dropped", 0) for t in tele)),
                "invalid_dropped": int(sum(t.get("invalid_dropped", 0) for t in tele)),
                "vision_dropped": int(self.counts["vision_dropped"]),
                "skipped": int(self.counts["skipped"]),
                "inactive": sorted(self.inactive),
            }
        )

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
            self.live.set_phase("stopping")
        try:  # what every BOLT decoded last, before the stops overwrite it
            asked = time.monotonic_ns()
            before = self.world.request("state", timeout_s=3.0)
            self.log.write(state_record(asked, before))
        except Exception as exc:  # the world is gone: nothing to record
            self.log.write(world_error_record(str(exc)))
        t_stop = time.monotonic_ns()
        before = {rb: id(w.telemetry) for rb, w in hub.control.workers.items()}
        acked = hub.stop_all(timeout_s=min(3.0, r.stop_timeout_s), reason="end of run")
        self._events()
        self.log.write(stop_record(t_stop, self.stop_reason, sorted(acked), self._take_acks()))
        log.log(
            logging.INFO if len(acked) == self.n else logging.WARNING,
            "stopping (%s): %d of %d robots acknowledged STOP",
            self.stop_reason,
            len(acked),
            self.n,
        )
        self.emit({"event": "stopping", "reason": self.stop_reason, "stop_acked": sorted(acked)})
        latency = self.cfg.world.dynamics.actuation_latency_s
        if r.clock == "lockstep":
            # the world stands still: advance it until every stop command is in effect
            frames = int(math.ceil((latency + 0.05) / r.frame_period_s)) + 1
            try:
                self.world.step(frames, timeout_s=5.0)
            except Exception as exc:  # the world is gone or refuses: recorded, nothing else to do
                self.log.write(world_error_record(str(exc)))
        # fresh telemetry (the counters as of the stop), bounded by one telemetry interval
        deadline = time.monotonic() + self.cfg.loop.telemetry_ivl_s + 0.3
        if r.clock == "realtime":
            deadline = max(deadline, time.monotonic() + latency + 0.1)
        live = {rb for rb, w in hub.control.workers.items() if w.state in ("ready", "hello")}
        while time.monotonic() < deadline and any(
            id(hub.control.workers[rb].telemetry) == before.get(rb) for rb in live
        ):
            hub.service(0.02)
        final: dict = {}
        try:
            final = self.world.request("state", timeout_s=3.0)
        except Exception as exc:
            final = {"error": str(exc)}
        outputs = {
            name: part.thread.report(30.0)
            for name, part in (("recorder", self.recorder), ("video", self.video))
            if part is not None
        }
        self.log.write(end_record(self.stop_reason, self.counts, hub, final, self.vision.stats, outputs))
        log.info(
            "end (%s): %s",
            self.stop_reason,
            ", ".join(f"{k} {v}" for k, v in sorted(self.counts.items())) or "nothing dropped or skipped",
        )
        if self.live is not None:
            self.live.ended()
        self.emit({"event": "end", "reason": self.stop_reason})


ENDPOINTS_TIMEOUT_S = 660.0  # the supervisor's waits for the world (60 s) and the camera (600 s)


def read_endpoints(stream, timeout_s: float = ENDPOINTS_TIMEOUT_S) -> dict:
    """The one JSON line ``{"world_control": ..., "camera": ...}`` the supervisor writes on
    this process's stdin once the world and the camera are ready; InputError if the line is
    not that, or if the stream ends first (the supervisor gave up), DeadlineError after
    ``timeout_s``."""
    with selectors.DefaultSelector() as sel:
        sel.register(stream, selectors.EVENT_READ)
        if not sel.select(timeout_s):
            raise DeadlineError(f"flock run-admin: no endpoints on stdin within {timeout_s:g} s")
    line = stream.readline(65536)
    if not line:
        raise InputError("flock run-admin: stdin ended before the endpoints (the supervisor gave up)")
    try:
        item = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"flock run-admin: stdin: not a JSON line of endpoints ({exc})") from exc
    if not isinstance(item, dict) or not all(isinstance(item.get(k), str) for k in ("world_control", "camera")):
        raise InputError('flock run-admin: stdin: expected {"world_control": ..., "camera": ...}')
    return item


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
        log.exception("flock run-admin: %s: %s", type(exc).__name__, exc)
        return 2
