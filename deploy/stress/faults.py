"""``flock faults``: each fault scenario on real processes, timed.

A :class:`~deploy.fleet.lab.Lab` runs the world, the administrator (CURVE) and one host agent per
host, in network namespaces where the machine allows (else loopback, where the partition
scenario cannot run and is reported as skipped), the last host's data plane through the lab's
data tap (how the frame scenarios put a bad frame on a worker's data plane: an impostor with
the administrator's keys, see :mod:`deploy.fleet.lab`). Every scenario starts with every robot
driving, injects one fault at ``t0`` and reports (milliseconds from ``t0``):

- ``detect_ms``: the first component that noticed (the agent saw its worker exit or starve
  its watchdog, the supervisor saw the administrator or world exit, the administrator lost a
  worker, or a worker stopped its robot: reported, or seen by the BOLT);
- ``stop_ms``: until every affected robot was commanded to stop. Evidence, in this order: the
  emulated BOLT received a stop command, or its link dropped (a BOLT whose link drops stops);
  where the BOLT cannot be observed (the world itself was killed, or the BOLT was muted) the
  worker's own report that it commanded a stop (``stop_evidence`` says which);
- ``resume_ms``: until every affected robot drives again (a moving command received by its
  BOLT after its stop), from the end of the fault: ``t0`` for a kill, the heal for a lasting
  fault (``resume_from`` says which);
- ``stale_acted``: drive commands the workers computed from a frame older than the staleness
  budget, over the scenario (the administrator's count from the acknowledgements);
- ``ended``: processes that ended during a scenario that must not end any (a bad frame, a
  foreign control message, a stalled administrator's peers);
- ``admin_lost``: workers the administrator declared lost meanwhile (0 is a goal where the
  fault is not a worker's: its own stall, a bad frame, a stranger's message).

The scenarios are the rows of :data:`TABLE` (``flock faults --json`` prints it with the
measurements): each names its affected robots, what detects it, its stop evidence, and its
``inject``/``heal``. Goals (issues 6 and 17): ``stop_ms`` <= 300 and ``resume_ms`` <= 3000 in
every scenario, ``stale_acted`` 0, nothing ended that the fault did not kill, all without a
person (the agents restart workers and release a dead worker's robot, the lab restarts the
administrator and the world the way systemd's ``Restart=on-failure`` would). ``ok`` holds
when every goal of the scenario holds.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import msgpack

from deploy.fleet.lab import Lab
from shared.curve import load_public, load_secret
from shared.errors import InputError
from shared.panorama import compute_panoramas
from shared.wire import (
    MAX_DATA_BYTES,
    WIRE_VERSION,
    Bye,
    Heartbeat,
    Hello,
    HostStatus,
    Kind,
    PanoramaMsg,
    encode_control,
    encode_panorama,
    topic,
)

NS = 1_000_000_000
HOLD_S = 1.0  # how long a lasting fault (partition, mute, a tapped data plane) is held
SIGSTOP_S = 2.0  # the administrator's stall in sigstop-admin (issue 17, defect 2)
STOP_GOAL_MS = 300.0
RESUME_GOAL_MS = 3000.0
FOREIGN_OBSERVE_S = 1.5  # how long foreign-control watches for any effect
# The lab's world for `flock faults`: BOLTs that sleep after this much idle time (a real one
# sleeps after minutes; short here so that robot-asleep fits in a scenario).
SLEEP_IDLE_S = 2.5
SLEEP_NOTICE_S = 0.5


def _world_events(state: dict | None, robot: int) -> list[tuple[str, int]]:
    if state is None:
        return []
    return [(k, t) for k, t in state["robots"][robot]["events"]]


class Watch:
    """Collects, during a scenario, the BOLTs' event logs (they are lost if the world dies)."""

    def __init__(self, lab: Lab) -> None:
        self.lab = lab
        self.seen: dict[int, list[tuple[str, int]]] = {r: [] for r in range(lab.n)}
        self.held: set[int] = set()  # robots the world ever reported held for a dead client

    def poll(self) -> None:
        st = self.lab.world_state()
        if st is None:
            return
        self.held |= set(st.get("held", ()))
        for r in self.seen:
            for e in _world_events(st, r):
                if e not in self.seen[r]:
                    self.seen[r].append(e)

    def first(self, robot: int, kinds: tuple[str, ...], after_ns: int) -> int | None:
        times = [t for k, t in self.seen[robot] if k in kinds and t >= after_ns]
        return min(times) if times else None


def _worker_stop_report(lab: Lab, robot: int, after_ns: int) -> int | None:
    """When the administrator heard the worker report a stop (the worker reports at once)."""
    for e in lab.events_of("admin", "worker", after_ns):
        if e["robot"] == robot and e["worker_state"] != 0 and e["heard_ns"] >= after_ns:
            return e["heard_ns"]
    return None


def stale_acted(lab: Lab, since_ns: int) -> int:
    """Sum over administrator instances of the growth of ``stale_acted`` since ``since_ns``."""
    total = 0
    runs: list[list[dict]] = [[]]
    for s, e in lab.events:
        if s != "admin":
            continue
        if e.get("event") == "ready":
            runs.append([])
        elif e.get("event") == "stats":
            runs[-1].append(e)
    for stats in runs:
        before = [x["stale_acted"] for x in stats if x["at_ns"] < since_ns]
        after = [x["stale_acted"] for x in stats if x["at_ns"] >= since_ns]
        if after:
            total += after[-1] - (before[-1] if before else 0)
    return total


# ---------------------------------------------------------------------------------------------
# The scenarios


@dataclass
class Ctx:
    """One scenario's run: the lab, its victim robot and host, and what inject left for heal."""

    lab: Lab
    robot: int
    host: str
    victims: list[int]
    state: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Scenario:
    """One fault. ``affected``: ``robot`` (the victim), ``relay`` (the robot behind the lab's
    relay), ``host`` (the victim host's robots),
    ``all``, or ``none`` (nothing may stop: foreign-control); ``detect``: (lab source, event
    kind) pairs that count as noticing, besides the workers' and BOLTs' own stops;
    ``evidence``: ``world`` (the BOLT's record) or ``worker`` (its report); ``hold_s``: a
    lasting fault is held this long after every affected robot stopped, then ``heal`` runs (None:
    the fault ends at ``t0``); ``needs``: what the lab must offer (``netns``, ``tap``, ``held``,
    ``sleep``, ``relay``), else the scenario is reported skipped; ``must_not_end``: processes that must
    survive it (``admin``, ``world``, ``workers``: the affected robots' workers);
    ``no_worker_lost``: the administrator must lose no worker meanwhile (its own stall, a bad
    frame or a stranger's message is no worker's silence)."""

    name: str
    doc: str
    affected: str
    inject: Callable[[Ctx], None]
    heal: Callable[[Ctx], None] | None = None
    detect: tuple[tuple[str, str], ...] = ()
    evidence: str = "world"
    hold_s: float = 0.0
    needs: tuple[str, ...] = ()
    must_not_end: tuple[str, ...] = ()
    no_worker_lost: bool = False
    stop_timeout_s: float = 10.0

    def row(self) -> dict:
        return {
            "scenario": self.name,
            "doc": self.doc,
            "affected": self.affected,
            "detect": [f"{s}:{k}" for s, k in self.detect],
            "evidence": self.evidence,
            "lasting": self.heal is not None,
            "hold_s": self.hold_s,
            "needs": list(self.needs),
            "must_not_end": list(self.must_not_end),
            "no_worker_lost": self.no_worker_lost,
        }


def _kill_worker(c: Ctx) -> None:
    os.kill(c.lab.worker_pid(c.robot), signal.SIGKILL)


def _sigstop_worker(c: Ctx) -> None:
    os.kill(c.lab.worker_pid(c.robot), signal.SIGSTOP)


def _sigstop_admin(c: Ctx) -> None:
    c.state["admin_pid"] = c.lab.kill("admin", signal.SIGSTOP)


def _sigcont_admin(c: Ctx) -> None:
    os.kill(c.state["admin_pid"], signal.SIGCONT)


def _partition(c: Ctx) -> None:
    c.lab.net.partition(c.host, True)


def _unpartition(c: Ctx) -> None:
    c.lab.net.partition(c.host, False)


def _frame_fields(c: Ctx) -> dict:
    """Epoch, sequence and clock of a frame that would otherwise be taken for the current one."""
    return {"epoch": c.lab.epoch(), "seq": c.lab.seq_estimate() + 2, "now": time.monotonic_ns()}


def _panorama_frame(robot: int, epoch: int, seq: int, capture_ns: int, anchor: bool = True) -> bytes:
    pans = compute_panoramas(
        [[0.0, 0.0], [0.3, 0.0], [0.0, 0.4]], [0.0, 1.0, 2.0], anchor=(0.0, 0.0) if anchor else None
    )
    return encode_panorama(PanoramaMsg(robot, epoch, seq, capture_ns, capture_ns, 0.0, pans[0]))


def _future_frame(c: Ctx) -> None:
    f = _frame_fields(c)
    c.lab.tap_inject(c.robot, [_panorama_frame(c.robot, f["epoch"], f["seq"], f["now"])], stamp_offset_ns=30 * NS)


def _oversized_frame(c: Ctx) -> None:
    f = _frame_fields(c)
    rows = b"\x00" * (16 * ((2 * MAX_DATA_BYTES) // 16))  # well past the SUB's MAXMSGSIZE
    body = msgpack.packb(
        [WIRE_VERSION, int(Kind.PANORAMA), c.robot, f["epoch"], f["seq"], f["now"], f["now"], 0.0, True, rows],
        use_bin_type=True,
    )
    c.lab.tap_inject(c.robot, [topic(c.robot) + body])


def _stale_seq_frame(c: Ctx) -> None:
    f = _frame_fields(c)
    c.lab.tap_inject(
        c.robot, [_panorama_frame(c.robot, f["epoch"], f["seq"] + 400, f["now"])], stamp_offset_ns=-10 * NS
    )


def _anchorless_frame(c: Ctx) -> None:
    f = _frame_fields(c)
    # stamped as it leaves: fresh when it arrives, so that it reaches the model
    c.lab.tap_inject(
        c.robot, [_panorama_frame(c.robot, f["epoch"], f["seq"], f["now"], anchor=False)], stamp_offset_ns=0
    )


def _heal_tap(c: Ctx) -> None:
    c.lab.tap_heal()


# The foreign sender: its own process, in the administrator's network namespace where the lab
# has them (the only place its control endpoint can be reached from), speaking plain pyzmq.
_SENDER = """
import json, sys, time, zmq
a = json.loads(sys.argv[1])
ctx = zmq.Context()
socks = []
for key in a["keys"]:
    for ident in a["ids"]:
        s = ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.ROUTING_ID, bytes.fromhex(ident))
        if key:
            s.setsockopt(zmq.CURVE_SERVERKEY, key[0].encode())
            s.setsockopt(zmq.CURVE_PUBLICKEY, key[1].encode())
            s.setsockopt(zmq.CURVE_SECRETKEY, key[2].encode())
        s.connect(a["endpoint"])
        socks.append(s)
        for m in a["messages"]:
            try:
                s.send(bytes.fromhex(m), zmq.NOBLOCK)
            except zmq.Again:
                pass
time.sleep(a["linger_s"])  # open a while, so that what was queued reaches the ROUTER
for s in socks:
    s.close(0)
ctx.term()
"""


def _foreign_control(c: Ctx) -> None:
    """Plaintext DEALERs (and, under CURVE, the same holding the victim host's own key) that
    say they are ``host-x``, ``host-<victim host>``, ``robot-<victim>`` and a robot outside the
    fleet, sending a HostStatus, a Hello claiming the pid of a process the lab started for the
    purpose, a Heartbeat and a Bye."""
    lab = c.lab
    bystander = subprocess.Popen(["sleep", "600"])
    c.state["bystander"] = bystander
    now = time.monotonic_ns()
    msgs = [
        HostStatus("x", now, {str(c.robot): 0}, {str(c.robot): 0}),
        HostStatus(c.host, now, {str(c.robot): 2}, {str(c.robot): 9}),
        Hello(c.robot, bystander.pid, "x", now, now),
        Hello(lab.n + 7, bystander.pid, "x", now, now),
        Heartbeat(c.robot, lab.epoch(), now, 1, "stale"),
        Bye(c.robot, "foreign"),
    ]
    ids = [b"host-x", b"host-" + c.host.encode(), b"robot-%d" % c.robot, b"robot-%d" % (lab.n + 7)]
    keys: list = [None]
    if lab.curve:
        kd = lab.workdir / "keys"
        pub, sec = load_secret(kd / f"host-{c.host}.key_secret")
        keys.append([load_public(kd / "admin.key").decode(), pub.decode(), sec.decode()])
    arg = {
        "endpoint": lab.events_of("admin", "ready")[-1]["control"],
        "ids": [i.hex() for i in ids],
        "messages": [encode_control(m).hex() for m in msgs],
        "keys": keys,
        "linger_s": 0.5,
    }
    p = subprocess.Popen(lab.net.prefix("cam") + [sys.executable, "-c", _SENDER, json.dumps(arg)])
    try:
        lab.wait(lambda: p.poll() is not None, 20, "the foreign sender")
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)
    if p.returncode != 0:
        raise RuntimeError(f"the foreign sender failed (status {p.returncode})")


TABLE: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario(
            "kill-worker",
            "SIGKILL one worker; its host agent releases the robot (the world keeps a dead "
            "client's link, as BlueZ does) and restarts the worker",
            "robot",
            _kill_worker,
            detect=(("agent-{host}", "exited"), ("agent-{host}", "released")),
        ),
        Scenario(
            "kill-worker-held",
            "kill-worker, counted only where the world kept the dead worker's link up (held_ms: kill -> released)",
            "robot",
            _kill_worker,
            detect=(("agent-{host}", "exited"), ("agent-{host}", "released")),
            needs=("held",),
        ),
        Scenario(
            "relay-client-gone",
            "SIGKILL the worker of the robot behind the project's relay: its TCP client is "
            "gone, and the relay (or the agent's release) must stop and disconnect the robot",
            "relay",
            _kill_worker,
            detect=(("agent-{host}", "exited"), ("agent-{host}", "released")),
            needs=("relay",),
        ),
        Scenario(
            "kill-admin",
            "SIGKILL the administrator; the lab restarts it",
            "all",
            lambda c: c.lab.kill("admin", signal.SIGKILL),
            detect=(("supervisor", "admin"),),
        ),
        Scenario(
            "kill-world",
            "SIGKILL the world (every BOLT and link); the lab restarts it",
            "all",
            lambda c: c.lab.kill("world", signal.SIGKILL),
            detect=(("supervisor", "world"),),
            evidence="worker",
        ),
        Scenario(
            "sigstop-worker",
            "SIGSTOP one worker (hung); its agent's watchdog kills it",
            "robot",
            _sigstop_worker,
            detect=(("agent-{host}", "killed"), ("admin", "lost")),
        ),
        Scenario(
            "sigstop-admin",
            f"SIGSTOP the administrator {SIGSTOP_S:g} s, then SIGCONT: nothing may blame its peers for its own stall",
            "all",
            _sigstop_admin,
            heal=_sigcont_admin,
            hold_s=SIGSTOP_S,
            must_not_end=("admin", "world", "workers"),
            no_worker_lost=True,
        ),
        Scenario(
            "partition-host",
            "cut one host's lab network link, heal it",
            "host",
            _partition,
            heal=_unpartition,
            detect=(("admin", "lost"), ("admin", "host-lost")),
            hold_s=HOLD_S,
            needs=("netns",),
        ),
        Scenario(
            "bolt-mute",
            "one BOLT ignores everything (a hung robot); the worker's link gives up on it",
            "robot",
            lambda c: c.lab.world.fault(c.robot, "mute"),
            heal=lambda c: c.lab.world.fault(c.robot, "ok"),
            evidence="worker",
            hold_s=HOLD_S,
        ),
        Scenario(
            "bolt-drop", "one BOLT's link drops (radio loss)", "robot", lambda c: c.lab.world.fault(c.robot, "drop")
        ),
        Scenario(
            "robot-asleep",
            f"one BOLT muted past its idle sleep ({SLEEP_IDLE_S:g} s): when it answers again it "
            "is asleep, and its worker must wake it",
            "robot",
            lambda c: c.lab.world.fault(c.robot, "mute"),
            heal=lambda c: c.lab.world.fault(c.robot, "ok"),
            evidence="worker",
            hold_s=SLEEP_IDLE_S + 0.5,
            needs=("sleep",),
        ),
        Scenario(
            "future-frame",
            "the victim host's data plane taken over; its robot gets one panorama stamped 30 s "
            "ahead, then nothing until the heal",
            "host",
            _future_frame,
            heal=_heal_tap,
            hold_s=HOLD_S,
            needs=("tap",),
            must_not_end=("admin", "workers"),
            no_worker_lost=True,
        ),
        Scenario(
            "oversized-frame",
            "as future-frame, with one frame of twice the SUB's MAXMSGSIZE (libzmq drops that connection)",
            "host",
            _oversized_frame,
            heal=_heal_tap,
            hold_s=HOLD_S,
            needs=("tap",),
            must_not_end=("admin", "workers"),
            no_worker_lost=True,
        ),
        Scenario(
            "stale-seq-frame",
            "as future-frame, with one stale frame whose sequence is 400 ahead",
            "host",
            _stale_seq_frame,
            heal=_heal_tap,
            hold_s=HOLD_S,
            needs=("tap",),
            must_not_end=("admin", "workers"),
            no_worker_lost=True,
        ),
        Scenario(
            "anchorless-frame",
            "as future-frame, with one wire-valid panorama without its anchor channel",
            "host",
            _anchorless_frame,
            heal=_heal_tap,
            hold_s=HOLD_S,
            needs=("tap",),
            must_not_end=("admin", "workers"),
            no_worker_lost=True,
        ),
        Scenario(
            "foreign-control",
            "plaintext DEALERs (and one holding a host's key) send HostStatus, Hello claiming a "
            "bystander's pid, Heartbeat, Bye as host-x, host-<h>, robot-<id>: nothing may stop, end or be killed",
            "none",
            _foreign_control,
            must_not_end=("admin", "world", "workers"),
            no_worker_lost=True,
        ),
    )
}
SCENARIOS = tuple(TABLE)


def _unavailable(lab: Lab, sc: Scenario, watch: Watch) -> str | None:
    for need in sc.needs:
        if need == "netns" and not lab.netns:
            return "needs network namespaces (loopback fallback)"
        if need == "relay" and lab.relay_robot is None:
            return "needs the lab's relay (Lab(relay=True))"
        if need == "tap" and lab.tapped_host is None:
            return "needs the lab's data tap (Lab(tap=True))"
        if need == "sleep" and not lab.world_power.get("sleep_after_idle_s"):
            return "needs the lab's world with a short idle sleep (Lab(world_power=...))"
        if need == "held":
            st = lab.world_state()
            if st is None or "held" not in st:
                return "the world drops a dead client's link (no held links): kill-worker measures that"
    return None


def _ended(lab: Lab, sc: Scenario, c: Ctx, affected: list[int], t0: int) -> list[str]:
    out = []
    for name in ("admin", "world"):
        if name in sc.must_not_end and [t for t, _ in lab.procs[name].exits if t >= t0]:
            out.append(name)
    if "workers" in sc.must_not_end:
        robots = affected if affected else [c.robot]
        for e in lab.events_of("agent-*", None, t0):
            if e.get("event") in ("exited", "killed") and e.get("robot") in robots:
                out.append(f"worker-{e['robot']}:{e['event']}")
    return out


def run_scenario(lab: Lab, name: str, timeout_s: float = 30.0) -> dict:
    sc = TABLE[name]
    try:
        lab.wait_driving(timeout_s=60)
    except Exception as exc:  # an earlier fault left the loop broken: say so, run the next
        return {"scenario": name, "error": f"before the scenario: {exc}", "ok": False, "stale_acted": 0, "ended": []}
    watch = Watch(lab)
    watch.poll()
    why = _unavailable(lab, sc, watch)
    if why is not None:
        return {"scenario": name, "skipped": why}
    host = lab.tapped_host or lab.host_names[-1]
    victims = [p.robot for p in lab.plan.placements if p.host == host]
    c = Ctx(lab, lab.relay_robot if sc.affected == "relay" else victims[0], host, victims)
    affected = {"robot": [c.robot], "relay": [c.robot], "host": victims, "all": list(range(lab.n)), "none": []}[
        sc.affected
    ]
    result: dict = {"scenario": name, "robots": affected, "stop_evidence": sc.evidence}
    t0 = time.monotonic_ns()
    c.state["healed"] = sc.heal is None
    try:
        sc.inject(c)
        if sc.affected == "none":
            _observe_nothing(lab, watch, c, t0, result)
        else:
            _stop_and_resume(lab, sc, c, watch, affected, t0, timeout_s, result)
    except Exception as exc:  # a scenario that failed is reported, the others still run
        result["error"] = str(exc)
    finally:
        if not c.state["healed"]:
            try:
                sc.heal(c)  # type: ignore[misc]
            except Exception as exc:  # the heal's own failure is part of the report
                result.setdefault("error", f"heal: {exc}")
        by = c.state.get("bystander")
        if by is not None:
            result["bystander_killed"] = by.poll() is not None
            by.kill()
            by.wait(5)
    _detection(lab, sc, c, watch, affected, t0, result)
    result["stale_acted"] = stale_acted(lab, t0)
    result["ended"] = _ended(lab, sc, c, affected, t0)
    # what the loop did meanwhile (why a resume took long): workers the administrator lost,
    # workers the agents (re)started
    result["admin_lost"] = len(lab.events_of("admin", "lost", t0))
    result["worker_starts"] = len(lab.events_of("agent-*", "started", t0))
    stop_ok = sc.affected == "none" or result.get("stop_ms", math.inf) <= STOP_GOAL_MS
    resume_ok = sc.affected == "none" or result.get("resume_ms", math.inf) <= RESUME_GOAL_MS
    lost_ok = not sc.no_worker_lost or result["admin_lost"] == 0
    result["ok"] = bool(
        "error" not in result
        and stop_ok
        and resume_ok
        and lost_ok
        and result["stale_acted"] == 0
        and not result.get("moved_during_fault", False)
        and not result["ended"]
        and not result.get("disturbed")
        and not result.get("bystander_killed")
    )
    return result


def _stop_time(lab: Lab, sc: Scenario, watch: Watch, robot: int, t0: int) -> int | None:
    if sc.evidence == "world":
        return watch.first(robot, ("stop", "down"), t0)
    return _worker_stop_report(lab, robot, t0)


def _stop_and_resume(
    lab: Lab, sc: Scenario, c: Ctx, watch: Watch, affected: list[int], t0: int, timeout_s: float, result: dict
) -> None:
    def stopped() -> bool:
        watch.poll()
        return all(_stop_time(lab, sc, watch, r, t0) is not None for r in affected)

    lab.wait(stopped, sc.stop_timeout_s, f"{sc.name}: affected robots stopped")
    stops = {r: _stop_time(lab, sc, watch, r, t0) for r in affected}
    result["stop_ms"] = round((max(stops.values()) - t0) / 1e6, 1)
    if sc.name == "bolt-mute":
        lab.wait(
            lambda: (watch.poll(), all(watch.first(r, ("down",), t0) for r in affected))[1],
            timeout_s,
            "the muted BOLT's link to drop",
        )
        result["link_dropped_ms"] = round((max(watch.first(r, ("down",), t0) for r in affected) - t0) / 1e6, 1)
    end_ns = t0
    if sc.heal is not None:
        # A lasting fault is held from its start (the stall of sigstop-admin is the fault) or,
        # for the others, from the last stop, so the heal comes after the robots are still.
        start = t0 / 1e9 if sc.name == "sigstop-admin" else time.monotonic()
        hold_until = start + sc.hold_s
        lab.wait(lambda: (watch.poll(), time.monotonic() >= hold_until)[1], sc.hold_s + 5, "the fault held")
        # Nothing may have started moving while the fault held.
        result["moved_during_fault"] = any(watch.first(r, ("go",), max(stops.values())) is not None for r in affected)
        sc.heal(c)
        c.state["healed"] = True
        end_ns = time.monotonic_ns()
        if lab.tapped_host is not None and sc.needs == ("tap",):
            inj = lab.events_of("tap", "injected", t0)
            result["injected_ms"] = round((inj[0]["at_ns"] - t0) / 1e6, 1) if inj else None
        if sc.name == "robot-asleep":
            result["slept"] = watch.first(c.robot, ("sleep",), t0) is not None
    result["resume_from"] = "t0" if end_ns == t0 else "heal"

    def recovered() -> bool:
        watch.poll()
        return (
            all(watch.first(r, ("go",), max(end_ns, stops[r])) is not None for r in affected)
            and set(affected) <= lab.driving()
        )

    lab.wait(recovered, timeout_s, f"{sc.name}: driving again")
    goes = [watch.first(r, ("go",), max(end_ns, stops[r])) for r in affected]
    result["resume_ms"] = round((max(goes) - end_ns) / 1e6, 1)
    if len(affected) > 1:
        result["resume_ms_by_robot"] = {r: round((g - end_ns) / 1e6, 1) for r, g in zip(affected, goes)}
    if sc.name.startswith("kill-worker") or sc.name == "relay-client-gone":
        rel = [e for e in lab.events_of(f"agent-{c.host}", "released", t0) if e.get("robot") == c.robot]
        result["link_held"] = c.robot in watch.held or bool(rel and rel[0].get("was") == "held")
        result["held_ms"] = round((rel[0]["at_ns"] - t0) / 1e6, 1) if rel else None
        if sc.name == "kill-worker-held" and not result["link_held"]:
            result["error"] = "the killed worker's link was not held: the world dropped it"
    if sc.name == "robot-asleep" and not result.get("slept"):
        result["error"] = "the muted BOLT never fell asleep (the world's idle sleep did not run)"


def _observe_nothing(lab: Lab, watch: Watch, c: Ctx, t0: int, result: dict) -> None:
    """foreign-control: for a while, no robot may stop and no worker may be lost or killed."""
    end = time.monotonic() + FOREIGN_OBSERVE_S
    lab.wait(lambda: (watch.poll(), time.monotonic() >= end)[1], FOREIGN_OBSERVE_S + 5, "the observation")
    stops = {r: watch.first(r, ("stop", "down"), t0) for r in range(lab.n)}
    lost = [e for e in lab.events_of("admin", None, t0) if e.get("event") in ("lost", "host-lost", "bye")]
    result["stopped"] = sorted(r for r, t in stops.items() if t is not None)
    result["admin_events"] = sorted({e["event"] for e in lost})
    result["disturbed"] = bool(result["stopped"] or lost)
    result["stop_ms"] = None
    result["resume_ms"] = None


def _detection(lab: Lab, sc: Scenario, c: Ctx, watch: Watch, affected: list[int], t0: int, result: dict) -> None:
    if sc.affected == "none":
        result["detect_ms"] = None
        return
    times = []
    for src, kind in sc.detect:
        src = src.format(host=c.host)
        if src == "supervisor":
            times += [t for t, _ in lab.procs[kind].exits if t >= t0][:1]
        else:
            times += [
                e["at_ns"]
                for e in lab.events_of(src, kind, t0)
                if kind.startswith("host") or e.get("robot") in affected
            ][:1]
    reports = [_worker_stop_report(lab, r, t0) for r in affected]
    times += [t for t in reports if t is not None]
    # A worker that commanded a stop had noticed, even where its report cannot reach the
    # administrator (a partitioned host): the BOLT's record of that stop counts too.
    times += [t for t in (watch.first(r, ("stop",), t0) for r in affected) if t is not None]
    # A BOLT whose link drops stops by itself: that is a detection too.
    times += [t for t in (watch.first(r, ("down",), t0) for r in affected) if t is not None]
    result["detect_ms"] = round((min(times) - t0) / 1e6, 1) if times else None


def faults_lab(workdir, hosts: int = 2, robots_per_host: int = 2, netns: bool | None = None, **kw) -> Lab:
    """The lab `flock faults` runs its scenarios in: the data tap on the last host, its last
    robot behind the project's relay, BOLTs that sleep after :data:`SLEEP_IDLE_S` idle."""
    return Lab(
        workdir,
        hosts=hosts,
        robots_per_host=robots_per_host,
        netns=netns,
        tap=True,
        relay=True,
        world_power={"sleep_after_idle_s": SLEEP_IDLE_S, "will_sleep_notice_s": SLEEP_NOTICE_S},
        **kw,
    )


def run_all(lab: Lab, names=SCENARIOS) -> list[dict]:
    return [run_scenario(lab, n) for n in names]


def main(args) -> int:
    names = tuple(args.only) if args.only else SCENARIOS
    bad = [n for n in names if n not in SCENARIOS]
    if bad:
        raise InputError(f"--only {bad[0]!r}: scenarios are {', '.join(SCENARIOS)}")
    with tempfile.TemporaryDirectory(prefix="visflock-faults-") as d:
        with faults_lab(
            d, hosts=args.hosts, robots_per_host=args.robots_per_host, netns=False if args.loopback else None
        ) as lab:
            results = run_all(lab, names)
            mode = "network namespaces" if lab.netns else "loopback"
    out = {
        "network": mode,
        "hosts": args.hosts,
        "robots": args.hosts * args.robots_per_host,
        "goal_stop_ms": STOP_GOAL_MS,
        "goal_resume_ms": RESUME_GOAL_MS,
        "table": [TABLE[n].row() for n in names],
        "scenarios": results,
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(
            f"fault scenarios on {mode}: {out['robots']} robots over {args.hosts} host agents, CURVE "
            f"(goals: stop <= {STOP_GOAL_MS:g} ms, resume <= {RESUME_GOAL_MS:g} ms)"
        )
        print(f"{'scenario':<18}{'detect_ms':>10}{'stop_ms':>9}{'resume_ms':>10}{'stale':>6}  evidence  ok")
        for r in results:
            if "skipped" in r:
                print(f"{r['scenario']:<18}  skipped: {r['skipped']}")
                continue
            why = r.get("error") or (f"ended {', '.join(r['ended'])}" if r["ended"] else "")
            print(
                f"{r['scenario']:<18}{_f(r.get('detect_ms')):>10}{_f(r.get('stop_ms')):>9}"
                f"{_f(r.get('resume_ms')):>10}{r['stale_acted']:>6}  {r['stop_evidence']:<9} "
                f"{'yes' if r['ok'] else 'NO ' + why}"
            )
    return 0 if all(r.get("ok", True) for r in results) else 1


def _f(v) -> str:
    return "-" if v is None else f"{v:.1f}"
