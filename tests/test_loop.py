"""The closed loop without vision, on real processes over loopback: the world's true poses ->
panoramas -> publish -> worker processes -> spherov2 -> emulated BOLTs -> the world moves.

Stop rules and failures are timed against their budgets with a margin for this shared 2-core
machine; the margins are stated where they are used.
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from administrator.hub import LoopHub, kill_if_local
from administrator.truth import ClosedLoop
from deploy.processes import stop
from shared.bolt import default_identity
from shared.loop_settings import LoopSettings
from shared.model.params import interpretation, with_variant
from shared.palette import PaletteConfig
from shared.wire import STATE_DRIVING, PanoramaMsg
from sim.world.client import PoseSubscriber

from loophelp import wait_for, worker_processes, world_process

pytestmark = pytest.mark.rig

PARAMS = with_variant(interpretation(), "anchor").replace(k_noise=0.0)
SLACK_S = 0.12  # scheduling margin on a loaded 2-core machine
LINK_INTERVAL_S = 0.075 + 0.03  # a stop may wait behind the BOLT's command interval, then
# takes the emulated BOLT's actuation latency to act


def realtime_settings(**kw) -> LoopSettings:
    return LoopSettings(clock="realtime", frame_period_s=0.025, model=PARAMS, **kw)


class Rig:
    """A running realtime loop: world, hub, workers, and the administrator's loop stepped by
    the test (``run`` serves it while waiting for a condition)."""

    def __init__(self, hub: LoopHub, loop: ClosedLoop, world, children: dict) -> None:
        self.hub, self.loop, self.world, self.children = hub, loop, world, children
        self.publishing = True
        self.servicing = True
        self.events: list = []

    def tick(self) -> None:
        if self.publishing and self.servicing:
            self.loop.step_realtime(0.2)
        elif self.publishing:  # data only: the control plane falls silent
            snap = self.loop.poses.recv(0.2)
            if snap is not None:
                self.hub.publish_frame(self.loop.perceive(snap))
        elif self.servicing:
            self.hub.service(0.01)
        else:
            time.sleep(0.005)
        self.events.extend(self.hub.events)
        self.hub.events.clear()

    def run(self, condition, timeout_s: float, what: str):
        return wait_for(condition, timeout_s, what, between=self.tick)

    def robots(self) -> list[dict]:
        return self.world.state()["robots"]

    def driving(self, robot: int) -> bool:
        """Its worker reports driving and the command in effect on its BOLT has speed > 0."""
        ack = self.hub.control.workers[robot].last_ack if robot in self.hub.control.workers else None
        r = self.robots()[robot]
        return ack is not None and ack.state == STATE_DRIVING and r["drive"]["speed"] > 0

    def stopped(self, robot: int) -> bool:
        """The drive command in effect on the emulated BOLT (after its actuation latency) has
        speed 0: a stop command took effect, or the link dropped."""
        return self.robots()[robot]["drive"]["speed"] == 0

    def time_to_stop(self, robots, since_ns: int, timeout_s: float) -> dict[int, float]:
        out: dict[int, float] = {}

        def all_stopped() -> bool:
            for r in robots:
                if r not in out and self.stopped(r):
                    out[r] = (time.monotonic_ns() - since_ns) / 1e9
            return len(out) == len(robots)

        self.run(all_stopped, timeout_s, f"robots {sorted(robots)} to stop")
        return out


@pytest.fixture
def rig_factory():
    stack = []

    def make(n: int, settings: LoopSettings) -> Rig:
        import contextlib

        es = contextlib.ExitStack()
        stack.append(es)
        _, info, world = es.enter_context(world_process(n, "realtime"))
        hub = es.enter_context(LoopHub(settings, robots=range(n)))
        children = es.enter_context(worker_processes(range(n), hub.endpoints, info))
        poses = es.enter_context(PoseSubscriber(info["poses"]))
        hub.wait_ready(range(n), 60)
        loop = ClosedLoop(hub, list(range(n)), info["radius_m"], world=world, poses=poses)
        rig = Rig(hub, loop, world, children)
        rig.run(lambda: all(rig.driving(r) for r in range(n)), 30, "every robot to calibrate and drive")
        return rig

    yield make
    for es in reversed(stack):
        es.close()


def test_stop_rules_stop_the_robot_on_time(rig_factory) -> None:
    s = realtime_settings()
    rig = rig_factory(2, s)

    # 1. Panoramas stop coming (vision died): every robot stops within the staleness budget.
    rig.publishing = False
    last_capture = rig.loop.snapshot.wall_ns
    took = rig.time_to_stop([0, 1], last_capture, 3)
    assert max(took.values()) <= s.stale_budget_s + LINK_INTERVAL_S + SLACK_S, took
    rig.publishing = True
    rig.run(lambda: rig.driving(0) and rig.driving(1), 10, "driving again")

    # 2. One robot's enable is withheld: it stops within the lease, the other carries on.
    rig.hub.control.set_enabled(0, False)
    t0 = time.monotonic_ns()
    took = rig.time_to_stop([0], t0, 3)
    assert took[0] <= s.enable_lease_s + LINK_INTERVAL_S + SLACK_S, took
    assert rig.driving(1)
    rig.hub.control.set_enabled(0, True)
    rig.run(lambda: rig.driving(0), 10, "robot 0 driving again")

    # 3. The control plane falls silent while data still flows: admin-silent stops both.
    rig.servicing = False
    t0 = time.monotonic_ns()
    took = rig.time_to_stop([0, 1], t0, 3)
    assert max(took.values()) <= s.silence_s + LINK_INTERVAL_S + SLACK_S, took
    rig.servicing = True
    rig.run(lambda: rig.driving(0) and rig.driving(1), 10, "driving again after the silence")
    reasons = {a.reason for w in rig.hub.control.workers.values() for a in w.acks.values()}
    assert "admin-silent" in reasons

    # 4. Garbage and out-of-sequence frames on robot 0's topic: dropped and counted. With
    # CONFLATE each one replaces the frame before it, so send them now and then, after a frame.
    frame = rig.loop.perceive(rig.loop.snapshot)
    old = PanoramaMsg(0, rig.hub.epoch, 1, frame.capture_ns, frame.scene_ns, frame.headings[0], frame.panoramas[0])
    ticks = [0]

    def tick_and_inject() -> None:
        rig.tick()
        ticks[0] += 1
        if ticks[0] % 6 == 0:
            rig.hub.publisher.send_frame(b"pano/0/" + b"\xc1\x00garbage")
        elif ticks[0] % 6 == 3:
            rig.hub.publisher.publish(old)

    def counted():
        t = rig.hub.control.workers[0].telemetry
        return t is not None and t.counters["invalid_dropped"] >= 1 and t.counters["out_of_sequence"] >= 1 and t

    tele = wait_for(counted, 15, "the drops to show in robot 0's telemetry", between=tick_and_inject)
    assert tele.counters["acted"] > 10
    rig.run(lambda: rig.driving(0), 5, "robot 0 to drive on")


def test_lost_workers_are_noticed_and_their_robots_stop(rig_factory) -> None:
    s = realtime_settings()
    rig = rig_factory(3, s)
    w0, w1, w2 = (rig.children[r] for r in range(3))

    def lost(robot: int):
        return next((e for e in rig.events if e.kind == "lost" and e.robot == robot), None)

    # SIGSTOP: the process hangs with its link up. The administrator notices it within
    # liveness heartbeats; the supervisor kills it (only a pid it started itself) and, since
    # the Bluetooth stack keeps a dead client's link (BlueZ does, and so does the world),
    # releases its robot at the stack; its BOLT stops.
    os.kill(w2.pid, signal.SIGSTOP)
    t0 = time.monotonic_ns()
    event = rig.run(lambda: lost(2), 5, "the hung worker to be noticed")
    assert (event.at_ns - t0) / 1e9 <= s.silence_s + SLACK_S
    assert not kill_if_local(event, set())  # a pid it did not start: never
    assert kill_if_local(event, {c.pid for c in rig.children.values()})
    rig.world.disconnect(robot=2)
    took = rig.time_to_stop([2], t0, 5)
    assert took[2] <= s.silence_s + 2 * SLACK_S, took
    assert not rig.robots()[2]["connected"]
    assert rig.driving(0) and rig.driving(1)  # the others carry on

    # SIGKILL: noticed the same way; its link outlives it (held), so the supervisor releases
    # the robot once the loss is noticed, and its BOLT stops.
    os.kill(w1.pid, signal.SIGKILL)
    t0 = time.monotonic_ns()
    event = rig.run(lambda: lost(1), 5, "the killed worker to be noticed")
    assert (event.at_ns - t0) / 1e9 <= s.silence_s + SLACK_S
    rig.world.disconnect(robot=1)
    took = rig.time_to_stop([1], t0, 5)
    assert took[1] <= s.silence_s + 2 * SLACK_S + LINK_INTERVAL_S, took
    sent = rig.robots()[0]["counts"]["drives"]
    rig.run(lambda: rig.robots()[0]["counts"]["drives"] > sent + 3, 5, "robot 0 to keep receiving commands")
    assert rig.driving(0)

    # SIGTERM: a clean exit: stop, goodbye, disconnect.
    t0 = time.monotonic_ns()
    w0.popen.send_signal(signal.SIGTERM)
    took = rig.time_to_stop([0], t0, 5)
    assert took[0] <= LINK_INTERVAL_S + SLACK_S, took
    assert stop(w0, 5) == 0
    rig.run(lambda: any(e.kind == "bye" and e.robot == 0 for e in rig.events), 5, "robot 0's goodbye")
    assert not rig.robots()[0]["connected"]
    for r, robot in enumerate(rig.robots()):
        assert tuple(robot["front"]) == default_identity(r).front  # each showed its own pattern


def lockstep_run(n: int, frames: int, seed: int) -> dict:
    settings = LoopSettings(clock="lockstep", frame_period_s=0.025, model=PARAMS)
    with (
        world_process(n, "lockstep", "--seed", str(seed)) as (_, info, world),
        LoopHub(settings, robots=range(n)) as hub,
        worker_processes(range(n), hub.endpoints, info),
    ):
        hub.wait_ready(range(n), 60)
        loop = ClosedLoop(hub, list(range(n)), info["radius_m"], world=world)
        start = world.snapshot()
        missing = 0
        stages = {"perceive": [], "publish": [], "acks": [], "world_step": []}
        for _ in range(frames):
            res = loop.step_lockstep()
            missing += len(res.missing)
            for k, v in res.stage_ns.items():
                stages[k].append(v)
        end = loop.snapshot
        state = world.state()
        acks = {r: w.last_ack for r, w in hub.control.workers.items()}
        return {
            "start": start,
            "end": end,
            "state": state,
            "acks": acks,
            "missing": missing,
            "latency_ms": hub.latencies_ms(),
            "stages": stages,
        }


def test_lockstep_loop_moves_the_world_deterministically() -> None:
    n, frames = 3, 160
    a = lockstep_run(n, frames, seed=5)
    assert a["missing"] == 0
    assert a["end"].frame == frames
    moved = np.hypot(*(a["end"].positions - a["start"].positions).T)
    assert np.all(moved > 0.15), moved  # 4 s of world time at up to 0.14 m/s, after calibration
    assert np.all(a["end"].speeds > 0.1)
    for r, robot in enumerate(a["state"]["robots"]):
        ack = a["acks"][r]
        assert ack.state == STATE_DRIVING
        # what the worker says it commanded is what the BOLT decoded from spherov2's packets
        if ack.queued_ns:
            assert robot["last_received"]["heading_deg"] == ack.heading_deg
            assert robot["last_received"]["speed"] == ack.speed == 18
        pattern = PaletteConfig().pattern(r)  # the one palette: what vision identifies robots by
        assert tuple(robot["front"]) == pattern.front_rgb
        assert tuple(robot["back"]) == pattern.back_rgb
        assert robot["counts"]["interval_violations"] == 0  # paced in world time
    b = lockstep_run(n, frames, seed=5)
    np.testing.assert_array_equal(a["end"].positions, b["end"].positions)
    np.testing.assert_array_equal(a["end"].headings, b["end"].headings)
    assert np.percentile(a["latency_ms"], 99) < 20  # lockstep also waits for each BOLT's answer
