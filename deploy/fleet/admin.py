"""``flock loop admin FLEET``: a fleet's administrator.

It binds the fleet's control and data endpoints (CURVE with its ZAP authenticator unless the
fleet asks for plain loopback), expects exactly the fleet's robots, hears the host agents'
health, serves the live view (``[live]``) and drives the closed loop, realtime, from one of:

- a frame source through vision (``--source``, :mod:`deploy.fleet.vision`): the lab's camera, a
  recording, or the emulated world drawn by the simulated camera;
- the world's true poses (no ``--source``: :class:`administrator.truth.ClosedLoop`): the
  administrator the fleet, fault and scale figures run on, which measure messaging,
  supervision and links, not vision.

Output: JSON lines on stdout, ``at_ns`` on the host's monotonic clock: ``ready`` (endpoints,
epoch), ``worker`` whenever a worker's reported state or stop reason changes (the worker
reports a stop at once), ``lost``/``joined``/``returned``/``bye``, ``flapping`` (a worker lost
and back again and again: which, and the silences seen), ``host-up``/``host-lost``,
and ``stats`` every ``--stats-s`` (frames published, acknowledgements, latency capture ->
command in the link, ``stale_acted``: acknowledged drive commands computed from a frame older
than the staleness budget, the authenticator's and topic gate's counters).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import signal
import time
from pathlib import Path

import numpy as np

from administrator.hub import LoopHub
from administrator.live import (
    WORKER_GONE,
    FrameRate,
    LiveServer,
    LiveState,
    frame_metrics,
    health_table,
    run_health,
    snapshot,
)
from administrator.pipeline import Administrator, FrameResult
from administrator.truth import ClosedLoop, truth_frame
from deploy.calibrate.yaw import write_yaw_offsets
from deploy.fleet.plan import Fleet, load_fleet
from deploy.fleet.record import FleetRecorder
from deploy.fleet.vision import VisionLoop, WorldFeed, open_source, rig_admin_config
from deploy.keys import server_keys
from deploy.run.clock import RunClock
from deploy.run.config import HealthSettings, read_run_config
from shared.errors import ConfigError, DeadlineError
from shared.wire import STATE_CALIBRATING, STATE_DRIVING, STATE_DROPPED, STATE_STOPPED, FrameAck
from sim.world.client import PoseSubscriber, WorldClient

NS = 1_000_000_000

# its records go to stderr, which flock run --fleet files in the run's run.log (as the
# emulated administrator's: when it serves, each worker's state, every worker ready, the stop)
log = logging.getLogger(__name__)
WORKER_STATES = {
    STATE_DRIVING: "driving",
    STATE_STOPPED: "stopped",
    STATE_CALIBRATING: "calibrating",
    STATE_DROPPED: "dropping frames",
}


def emit(event: str, **fields) -> None:
    print(json.dumps({"event": event, "at_ns": time.monotonic_ns(), **fields}), flush=True)


class AckStats:
    """Running figures over the acknowledgements (``stale_acted`` counts every acted frame
    whose capture was older than the budget when its command went to the link)."""

    def __init__(
        self, budget_s: float, latest_ms: dict[int, float] | None = None, samples_ms: list[float] | None = None
    ) -> None:
        self.budget_ns = int(budget_s * NS)
        self.latest_ms = latest_ms  # robot -> its newest capture -> command (ms), for the live view
        self.samples_ms = samples_ms  # every acted frame's capture -> command (ms), for the live plot
        self.acks = 0
        self.acted = 0
        self.stale_acted = 0
        self.window: list[float] = []

    def on_ack(self, ack: FrameAck) -> None:
        self.acks += 1
        if ack.queued_ns and ack.state == STATE_DRIVING:
            self.acted += 1
            age = ack.queued_ns - ack.capture_ns
            if self.latest_ms is not None:
                self.latest_ms[ack.robot] = age / 1e6
            if self.samples_ms is not None:
                self.samples_ms.append(age / 1e6)
            if age > self.budget_ns:
                self.stale_acted += 1
            self.window.append(age / 1e6)

    def take(self) -> dict:
        w = np.asarray(self.window)
        self.window = []
        out = {"acks": self.acks, "acted": self.acted, "stale_acted": self.stale_acted, "n": int(w.size)}
        if w.size:
            out.update(
                p50_ms=round(float(np.percentile(w, 50)), 3),
                p99_ms=round(float(np.percentile(w, 99)), 3),
                max_ms=round(float(w.max()), 3),
            )
        return out


def run_admin(
    fleet: Fleet,
    world_control: str | None,
    world_poses: str | None,
    stats_s: float = 1.0,
    duration_s: float | None = None,
    epoch: int | None = None,
    source: str | None = None,
    vision_path: str | Path | None = None,
    write_yaw: str | Path | None = None,
    series: str | Path | None = None,
    out: str | Path | None = None,
) -> int:
    """The fleet's administrator: on the world's true poses, or with ``source`` on a frame
    source through vision (:mod:`deploy.fleet.vision`). ``write_yaw``: a fleet file (normally the
    lab's own copy of this fleet) into which every yaw offset the workers measured is
    written when the administrator stops. ``series``: a CSV file of every published frame's
    P, M, O and share of robots in contact, from the poses as this administrator perceived
    them (what a campaign's phase is computed from). ``out``: a run folder prepared by
    ``flock run --fleet`` (its ``config.toml``): the run log, recorded frames and video go
    there (:mod:`deploy.fleet.record`), vision takes its ``[admin]``, and the run lasts its
    ``run.duration_s`` from the moment every worker is ready (``run.ready_timeout_s`` at
    most)."""
    run_cfg = None
    if out is not None:
        if source is None:
            raise ConfigError("--out: a run folder is written from a frame source (--source)")
        run_cfg = read_run_config(Path(out) / "config.toml")
        if duration_s is not None:
            raise ConfigError("--out: the run's duration is its config.toml's run.duration_s, not --duration")
    settings = fleet.loop
    if settings.clock != "realtime":
        raise ConfigError(f"loop.clock = {settings.clock!r}: a fleet runs in realtime")
    if source is None and not (world_control and world_poses):
        raise ConfigError(
            "without --source the administrator runs on the world's true poses: "
            "--world-control and --world-poses are needed"
        )
    keys = server_keys(fleet) if fleet.curve else None
    stop = {"flag": False}
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.__setitem__("flag", True))
    a = fleet.administrator
    ids = fleet.robot_ids
    if world_control:
        with WorldClient(world_control, timeout_s=10) as world:
            info = world.info()
        names = list(info["names"])
        if [r.name for r in fleet.robots] != names[: len(fleet.robots)] or len(names) < len(fleet.robots):
            raise ConfigError(f"world robots {names[:4]}...: the fleet's robots must be the world's, in order")
    with contextlib.ExitStack() as es:
        frames_in = cfg = None
        if source is not None:
            cfg = rig_admin_config(fleet, vision_path) if run_cfg is None else run_cfg.admin
            frames_in = es.enter_context(open_source(source, cfg, fleet, world_poses, seed=settings.seed))
            # before the planes exist: the first frames compile the renderer's and vision's
            # kernels, a second of silence a worker's handshake could fall into (a recording's
            # frames are the run's own: none is spent on it)
            if source.partition(":")[0] not in ("video", "replay"):
                warm_up(frames_in, cfg)
        hub = es.enter_context(
            LoopHub(
                settings,
                control=a.bind_control,
                data=a.bind_data,
                robots=ids,
                epoch=epoch,
                keys=keys,
                hosts=[h.name for h in fleet.hosts],
            )
        )
        live = es.enter_context(_live_view(fleet, ids, lambda _source: stop.__setitem__("flag", True)))
        stats = AckStats(
            settings.stale_budget_s,
            live.latency_ms if live is not None else None,
            live.latency_samples if live is not None else None,
        )
        hub.control.on_ack = stats.on_ack
        recorder = None
        if source is not None:
            vision = Administrator(cfg)
            loop = VisionLoop(hub, frames_in, vision, ids, fleet.identity_indices)
            if run_cfg is not None:
                recorder = FleetRecorder(es, Path(out), run_cfg, fleet, source, vision.calibration, world_control)
                hub.control.on_ack = lambda ack: (stats.on_ack(ack), recorder.on_ack(ack))
                recorder.start(hub.epoch)
        else:
            poses = es.enter_context(PoseSubscriber(world_poses))
            loop = ClosedLoop(hub, ids, info["radius_m"], poses=poses)
            anchor = tuple(fleet.arena.anchor_m) if settings.model.anchor else None
            if anchor != (0.0, 0.0) and anchor is not None:
                loop.perceive = lambda snap: truth_frame(
                    snap, ids, info["radius_m"], anchor, settings.model.anchor_radius_a
                )
        log.info(
            "serving %d robots of fleet %s: control %s, data %s (%s); frames from %s",
            len(ids),
            fleet.name,
            hub.endpoints["control"],
            hub.endpoints["data"],
            "CURVE" if keys is not None else "plain",
            source or "the world's true poses",
        )
        emit(
            "ready",
            control=hub.endpoints["control"],
            data=hub.endpoints["data"],
            epoch=hub.epoch,
            robots=ids,
            curve=keys is not None,
            live=live.server.url if live is not None else None,
        )
        series_out = es.enter_context(_SeriesWriter(series, fleet)) if series is not None else None
        seen: dict[int, tuple] = {}
        frames = 0
        next_stats = time.monotonic() + stats_s
        end = None if duration_s is None else time.monotonic() + duration_s
        run = None if recorder is None else _RunClock(run_cfg, recorder, hub, ids)
        reason = "done"
        try:
            while not stop["flag"] and (end is None or time.monotonic() < end):
                res = loop.step_realtime(0.2)
                frames += res is not None
                if live is not None:
                    live.frame(frames, res, hub)
                if series_out is not None and res is not None:
                    series_out.write(res)
                if run is not None:
                    if res is not None:
                        run.frame(res, loop, frames_in)
                    if run.over():
                        break
                emit_events(hub, None if recorder is None else recorder.event)
                for r, w in hub.control.workers.items():
                    key = (w.state, w.worker_state, w.reason)
                    if seen.get(r) != key:
                        if seen.get(r, (None,))[0] != w.state:  # joined, lost, gone: not every frame's state
                            doing = WORKER_STATES.get(w.worker_state, str(w.worker_state))
                            log.info("robot %d: worker %s, %s (%s)", r, w.state, doing, w.reason or "-")
                        seen[r] = key
                        emit(
                            "worker",
                            robot=r,
                            state=w.state,
                            worker_state=w.worker_state,
                            reason=w.reason,
                            heard_ns=w.last_heard_ns,
                        )
                if time.monotonic() >= next_stats:
                    auth = hub.auth.counts.as_dict() if hub.auth is not None else {}
                    emit(
                        "stats",
                        frames=frames,
                        **stats.take(),
                        invalid=hub.control.invalid,
                        unauthorised=hub.control.unauthorised,
                        refused=hub.control.refused,
                        auth=auth,
                        stalls=hub.control.stalls,
                        silence_ms=round(hub.control.silence_ns / 1e6, 1),
                        longest_gap_ms=round(hub.control.longest_gap_ns / 1e6, 1),
                        topics=hub.publisher.gate.counts.as_dict(),
                        hosts={h: r.state for h, r in hub.control.hosts.items()},
                    )
                    next_stats = time.monotonic() + stats_s
            if stop["flag"]:
                reason = "signal"
        except Exception as exc:
            reason = f"error: {type(exc).__name__}: {exc}"
            raise
        finally:
            if live is not None:
                live.server.state.phase = "stopping"
            if run is not None and run.failed:
                reason = run.failed
            t_stop = time.monotonic_ns()
            acked = hub.stop_all(1.0, reason="administrator exit")
            log.info("stopping (%s): %d of %d robots acknowledged STOP", reason, len(acked), len(ids))
            emit("stopped", acked=sorted(acked))
            if recorder is not None:
                emit_events(hub, recorder.event)
                recorder.stop(t_stop, reason, sorted(acked))
                recorder.end(reason, hub, vision.stats)
                emit("end", reason=reason)
            if write_yaw is not None:
                _write_yaw(fleet, hub, write_yaw)
            if live is not None:
                live.ended(hub)
    return 0


def warm_up(source, cfg, frames: int = 2, timeout_s: float = 30.0) -> None:
    """Read ``frames`` frames from ``source`` and run them through a throwaway vision
    pipeline (``cfg``), so that compiling kernels happens before anyone waits on this process;
    a source that gives no frame within ``timeout_s`` is left to the loop to report."""
    warm = Administrator(cfg)
    for _ in range(frames):
        try:
            warm.process(source.read(timeout_s))
        except DeadlineError:
            return


class _RunClock:
    """A run folder's clock on a fleet: the run starts when every worker is ready (the
    ``ready`` record; ``run.ready_timeout_s`` at most, else the run fails) and lasts
    ``run.duration_s`` of the frames' own time; frames are logged from the first one on (the
    workers measure their yaw offsets on them). Progress lines as ``flock run``'s."""

    def __init__(self, cfg, recorder: FleetRecorder, hub, ids: list[int]) -> None:
        self.cfg, self.recorder, self.hub, self.ids = cfg, recorder, hub, ids
        self.t0 = time.monotonic()
        self.ready_deadline = self.t0 + cfg.run.ready_timeout_s
        self.ready_at: int | None = None  # the first frame's scene time (ns) once every worker was ready
        self.last_ns: int | None = None
        self.failed = ""
        self._next_progress = self.t0

    def frame(self, res, loop: VisionLoop, source) -> None:
        rec = self.recorder
        truth = source.last_snapshot if isinstance(source, WorldFeed) else None
        raw = loop.last_frame
        t = loop.times_ns
        snap_ns = int(raw.meta["received_monotonic"] * NS) if "received_monotonic" in raw.meta else t["capture"]
        times = {"snap": snap_ns, "render": snap_ns, "vision0": t["capture"], **t}
        figures = rec.frame(res, raw, truth, times)
        self.last_ns = res.frame.scene_ns
        if self.ready_at is None and set(self.ids) <= self.hub.control.ready(enabled=True):
            self.ready_at = self.last_ns
            rec.ready(sorted(self.hub.control.ready()))
            log.info("every worker ready: %d robots, %g s to go", len(self.ids), self.cfg.run.duration_s)
            emit("started", robots=len(self.ids))
        now = time.monotonic()
        if now >= self._next_progress:
            self._next_progress = now + self.cfg.run.progress_s
            tele = [w.telemetry.counters for w in self.hub.control.workers.values() if w.telemetry is not None]
            emit(
                "progress",
                **figures,
                scene_s=0.0 if self.ready_at is None else (self.last_ns - self.ready_at) / NS,
                duration_s=self.cfg.run.duration_s,
                wall_s=now - self.t0,
                fps=rec.frames / (now - self.t0) if now > self.t0 else 0.0,
                stale_dropped=int(sum(x.get("stale_dropped", 0) for x in tele)),
                invalid_dropped=int(sum(x.get("invalid_dropped", 0) for x in tele)),
                vision_dropped=int(rec.counts["vision_dropped"]),
                skipped=int(rec.counts["skipped"]),
                ready=self.ready_at is not None,
            )

    def over(self) -> bool:
        """The run's time is up, or its workers were not ready in time (:attr:`failed`)."""
        if self.ready_at is None:
            if time.monotonic() >= self.ready_deadline:
                missing = sorted(set(self.ids) - self.hub.control.ready(enabled=True))
                self.failed = f"error: workers not ready within {self.cfg.run.ready_timeout_s:g} s: robots {missing}"
                return True
            return False
        return self.last_ns is not None and self.last_ns - self.ready_at >= self.cfg.run.duration_s * NS


def emit_events(hub, record=None) -> None:
    """One JSON line per control-plane event, taken off ``hub.events``: host events name the
    host (they have no worker), ``flapping`` carries what was seen; ``record``: also given
    each event (a run folder's log)."""
    while hub.events:
        ev = hub.events.popleft()
        if record is not None:
            record(ev)
        if ev.worker is None:
            emit(ev.kind, host=ev.host, ev_ns=ev.at_ns)
        elif ev.kind == "flapping":
            emit(ev.kind, robot=ev.robot, ev_ns=ev.at_ns, detail=ev.detail)
        else:
            emit(ev.kind, robot=ev.robot, ev_ns=ev.at_ns, pid=ev.worker.pid, host=ev.worker.host)


def measured_yaw_deg(hub) -> dict[int, float]:
    """Robot id -> the yaw offset (degrees, in (-180, 180]) its worker last reported."""
    out = {}
    for robot, w in hub.control.workers.items():
        mdeg = w.telemetry.counters.get("yaw_offset_mdeg") if w.telemetry is not None else None
        if mdeg is not None:
            deg = mdeg / 1000.0
            out[robot] = round(deg - 360.0 if deg > 180.0 else deg, 2)
    return out


def _write_yaw(fleet: Fleet, hub, path: str | Path) -> None:
    """Store the workers' measured yaw offsets in the fleet file at ``path`` (its robots must
    be this fleet's, in order); reported as a ``yaw`` event, errors included."""
    measured = measured_yaw_deg(hub)
    try:
        target = load_fleet(path)
        if [r.name for r in target.robots] != [r.name for r in fleet.robots]:
            raise ConfigError(f"{path}: its robots are not this fleet's")
        index = {rid: i for i, rid in enumerate(fleet.robot_ids)}
        write_yaw_offsets(path, {index[r]: deg for r, deg in measured.items() if r in index})
        emit("yaw", written=str(path), yaw_offset_deg={str(r): d for r, d in sorted(measured.items())})
    except ConfigError as exc:
        emit("yaw", error=str(exc), yaw_offset_deg={str(r): d for r, d in sorted(measured.items())})


def perceived(res, identities: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """The fleet's robots' positions ``(N, 2)`` m and headings ``(N,)`` rad as the
    administrator perceived them in step ``res`` (NaN where unseen): vision's poses by pattern
    index, or the world's true poses."""
    seen = res.snapshot
    if isinstance(seen, FrameResult):
        return seen.xy_m[identities], seen.heading_m[identities]
    return np.asarray(seen.positions), np.asarray(seen.headings)


class _SeriesWriter:
    """``--series``: one CSV row per published frame (``t_s`` scene seconds, ``P``, ``M``,
    ``O``, ``collisions``, ``seen`` robots), flushed per row so a killed administrator leaves
    every row but the last."""

    def __init__(self, path: str | Path, fleet: Fleet) -> None:
        self.path, self.fleet = Path(path), fleet
        self.identities = fleet.identity_indices
        self.clock = RunClock()

    def __enter__(self) -> _SeriesWriter:
        self.fh = open(self.path, "w", encoding="utf-8", buffering=1)
        self.fh.write("t_s,P,M,O,collisions,seen\n")
        return self

    def write(self, res) -> None:
        xy, h = perceived(res, self.identities)
        ok = np.isfinite(h) & np.isfinite(xy).all(axis=1)
        frame = res.frame
        m = frame_metrics(xy[ok], h[ok], [p.edges for p in frame.panoramas], self.fleet.arena.radius_m)
        cells = [f"{self.clock.seconds(frame.scene_ns):.4f}"] + [
            "" if m[k] is None else f"{m[k]:.6f}" for k in ("P", "M", "O", "collisions")
        ]
        self.fh.write(",".join(cells) + f",{int(ok.sum())}\n")

    def __exit__(self, *exc: object) -> None:
        self.fh.close()


class _FleetLive:
    """The live view of a fleet's administrator: the robots as it perceives them (the world's
    true poses, or vision's poses on a frame source), every panorama it published, the
    fleet's workers and host agents."""

    def __init__(self, fleet: Fleet, robots: list[int], server) -> None:
        self.fleet, self.robots, self.server = fleet, robots, server
        self.identities = fleet.identity_indices
        self.latency_ms: dict[int, float] = {}
        self.latency_samples: list[float] = []  # the acknowledgements' latencies since the last frame (AckStats)
        self._next = 0.0
        self.clock = RunClock()  # the page says seconds since start: the camera's clock is not
        self.rate = FrameRate(1.0 / fleet.loop.frame_period_s, "wall second")
        # a fleet file has no [health]: the page judges the run against flock run's defaults
        self.thresholds = HealthSettings()

    def health(self, hub) -> dict:
        return health_table(hub.control, self.robots, self.latency_ms)

    def run_health(self, hub, final: bool = False) -> dict:
        """The run's health on the page (:func:`administrator.live.run_health`): a robot
        whose worker is lost, gone or absent counts as lost."""
        lost = [r for r in self.robots if r not in hub.control.workers or hub.control.workers[r].state in WORKER_GONE]
        t = self.thresholds
        return run_health(
            self.rate.figures(),
            lost,
            t.min_rate_fraction,
            t.max_skipped_fraction,
            t.max_robots_lost,
            final,
            t.min_tracked_fraction,
        )

    def ended(self, hub) -> None:
        """The run is over: the final health table and the run's health on the page."""
        self.server.state.phase = "ended"
        self.server.state.update_health(self.health(hub))
        self.server.state.update_run_health(self.rate.figures(), self.run_health(hub, final=True))

    def frame(self, count: int, res, hub) -> None:
        now = time.monotonic()
        if res is None or res.frame is None:
            return
        frame = res.frame
        xy, h = perceived(res, self.identities)
        ok = np.isfinite(h) & np.isfinite(xy).all(axis=1)
        # the source's frame number (the world's snapshot, or the camera's frame): a gap is
        # frames this loop was too slow for
        number = res.snapshot.frame_id if isinstance(res.snapshot, FrameResult) else res.snapshot.frame
        run_s = self.clock.seconds(frame.scene_ns)
        self.rate.frame(now, run_s, number, int(ok.sum()), len(self.robots))
        samples, self.latency_samples[:] = list(self.latency_samples), []
        if samples:
            self.server.state.add_latencies(run_s, samples)
        if now < self._next:
            return
        self._next = now + 1.0 / self.fleet.live.update_hz
        rows = [
            {
                "id": r,
                "x_m": float(xy[i, 0]),
                "y_m": float(xy[i, 1]),
                "heading_rad": float(h[i]),
                "status": hub.control.workers[r].state if r in hub.control.workers else "absent",
            }
            for i, r in enumerate(self.robots)
        ]
        radius = self.fleet.arena.radius_m
        # the page draws the panoramas' edges as angles: the units of their distances do not matter
        panos = {r: {"edges": p.edges, "anchor": p.anchor} for r, p in zip(frame.robots, frame.panoramas)}
        metrics = frame_metrics(xy[ok], h[ok], [p.edges for p in frame.panoramas], radius)
        anchor = list(self.fleet.arena.anchor_m) if self.fleet.loop.model.anchor else None
        self.server.state.update(
            snapshot(
                count,
                self.clock.seconds(frame.scene_ns),
                now,
                rows,
                anchor,
                None,
                panos,
                metrics,
                self.health(hub),
                self.rate.figures(),
                self.run_health(hub),
            )
        )


class _NoLive:
    def __enter__(self):
        return None

    def __exit__(self, *exc: object) -> None:
        pass


def _live_view(fleet: Fleet, robots: list[int], stop_all):
    """The fleet administrator's live view (``[live]`` of the fleet file), or nothing."""
    s = fleet.live
    if not s.enabled:
        return _NoLive()

    if s.token_file and not Path(s.token_file).is_absolute():
        s = dataclasses.replace(s, token_file=str(Path(fleet.base) / s.token_file))
    half = fleet.arena.half_m
    info = {
        "robots": len(robots),
        "clock": "realtime",
        "arena_m": [[-half, -half], [half, half]],
        "robot_radius_m": fleet.arena.radius_m,
        "anchor_radius_m": fleet.loop.model.anchor_radius_a * fleet.arena.radius_m,
        "anchor": False,
        "camera_view": False,
        "history_points": s.history_points,
        "frame_period_s": fleet.loop.frame_period_s,
        "arena_outline_m": [[-half, -half], [half, half]],
    }

    @contextlib.contextmanager
    def serving():
        with LiveServer(s, LiveState(info, s.history_points), stop_all) as server:
            emit("live", url=server.url)
            server.state.phase = "running"
            yield _FleetLive(fleet, robots, server)

    return serving()
