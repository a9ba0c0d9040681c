"""``flock loop admin FLEET``: a fleet's administrator on the simulated world's true poses.

It binds the fleet's control and data endpoints (CURVE with its ZAP authenticator unless the
fleet asks for plain loopback), expects exactly the fleet's robots, hears the host agents'
health, and drives the closed loop from the world's true poses
(:class:`administrator.truth.ClosedLoop`, realtime). Vision is not in it: this is the
administrator the fleet, fault and scale figures run on, and the seam where the vision
pipeline's ``perceive`` replaces :func:`administrator.truth.truth_frame`.

Output: JSON lines on stdout, ``at_ns`` on the host's monotonic clock: ``ready`` (endpoints,
epoch), ``worker`` whenever a worker's reported state or stop reason changes (the worker
reports a stop at once), ``lost``/``joined``/``returned``/``bye``, ``host-up``/``host-lost``,
and ``stats`` every ``--stats-s`` (frames published, acknowledgements, latency capture ->
command in the link, ``stale_acted``: acknowledged drive commands computed from a frame older
than the staleness budget, the authenticator's and topic gate's counters).
"""

from __future__ import annotations

import json
import signal
import time

import numpy as np

from deploy.fleet import Fleet
from shared.errors import ConfigError
from shared.wire import STATE_DRIVING, FrameAck

NS = 1_000_000_000


def emit(event: str, **fields) -> None:
    print(json.dumps({"event": event, "at_ns": time.monotonic_ns(), **fields}), flush=True)


class AckStats:
    """Running figures over the acknowledgements (``stale_acted`` counts every acted frame
    whose capture was older than the budget when its command went to the link)."""

    def __init__(self, budget_s: float) -> None:
        self.budget_ns = int(budget_s * NS)
        self.acks = 0
        self.acted = 0
        self.stale_acted = 0
        self.window: list[float] = []

    def on_ack(self, ack: FrameAck) -> None:
        self.acks += 1
        if ack.queued_ns and ack.state == STATE_DRIVING:
            self.acted += 1
            age = ack.queued_ns - ack.capture_ns
            if age > self.budget_ns:
                self.stale_acted += 1
            self.window.append(age / 1e6)

    def take(self) -> dict:
        w = np.asarray(self.window)
        self.window = []
        out = {"acks": self.acks, "acted": self.acted, "stale_acted": self.stale_acted, "n": int(w.size)}
        if w.size:
            out.update(p50_ms=round(float(np.percentile(w, 50)), 3), p99_ms=round(float(np.percentile(w, 99)), 3),
                       max_ms=round(float(w.max()), 3))
        return out


def run_admin(fleet: Fleet, world_control: str, world_poses: str, stats_s: float = 1.0,
              duration_s: float | None = None, epoch: int | None = None) -> int:
    from administrator.loop import LoopHub
    from administrator.truth import ClosedLoop
    from deploy.keys import server_keys
    from sim.world.client import PoseSubscriber, WorldClient

    settings = fleet.loop
    if settings.clock != "realtime":
        raise ConfigError(f"loop.clock = {settings.clock!r}: a fleet runs in realtime")
    keys = server_keys(fleet) if fleet.curve else None
    stop = {"flag": False}
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.__setitem__("flag", True))
    a = fleet.administrator
    ids = fleet.robot_ids
    with WorldClient(world_control, timeout_s=10) as world:
        info = world.info()
    names = list(info["names"])
    if [r.name for r in fleet.robots] != names[:len(fleet.robots)] or len(names) < len(fleet.robots):
        raise ConfigError(f"world robots {names[:4]}...: the fleet's robots must be the world's, in order")
    with LoopHub(settings, control=a.bind_control, data=a.bind_data, robots=ids, epoch=epoch, keys=keys) as hub, \
            PoseSubscriber(world_poses) as poses:
        stats = AckStats(settings.stale_budget_s)
        hub.control.on_ack = stats.on_ack
        loop = ClosedLoop(hub, ids, info["radius_m"], poses=poses)
        anchor = tuple(fleet.arena.anchor_m) if settings.model.anchor else None
        if anchor != (0.0, 0.0) and anchor is not None:
            from administrator.truth import truth_frame

            loop.perceive = lambda snap: truth_frame(snap, ids, info["radius_m"], anchor, settings.model.anchor_radius_a)
        emit("ready", control=hub.endpoints["control"], data=hub.endpoints["data"], epoch=hub.epoch,
             robots=ids, curve=keys is not None)
        seen: dict[int, tuple] = {}
        frames = 0
        next_stats = time.monotonic() + stats_s
        end = None if duration_s is None else time.monotonic() + duration_s
        try:
            while not stop["flag"] and (end is None or time.monotonic() < end):
                res = loop.step_realtime(0.2)
                frames += res is not None
                for ev in list(hub.events):
                    if ev.kind.startswith("host-"):
                        emit(ev.kind, host=ev.host, ev_ns=ev.at_ns)
                    else:
                        emit(ev.kind, robot=ev.robot, ev_ns=ev.at_ns, pid=ev.worker.pid, host=ev.worker.host)
                hub.events.clear()
                for r, w in hub.control.workers.items():
                    key = (w.state, w.worker_state, w.reason)
                    if seen.get(r) != key:
                        seen[r] = key
                        emit("worker", robot=r, state=w.state, worker_state=w.worker_state, reason=w.reason,
                             heard_ns=w.last_heard_ns)
                if time.monotonic() >= next_stats:
                    auth = hub.auth.counts.as_dict() if hub.auth is not None else {}
                    emit("stats", frames=frames, **stats.take(), invalid=hub.control.invalid,
                         unauthorised=hub.control.unauthorised, refused=hub.control.refused, auth=auth,
                         topics=hub.publisher.gate.counts.as_dict(),
                         hosts={h: r.state for h, r in hub.control.hosts.items()})
                    next_stats = time.monotonic() + stats_s
        finally:
            acked = hub.stop_all(1.0, reason="administrator exit")
            emit("stopped", acked=sorted(acked))
    return 0
