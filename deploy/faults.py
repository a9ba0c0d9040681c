"""``flock faults``: each fault scenario on real processes, timed.

A :class:`~deploy.lab.Lab` runs the world, the administrator (CURVE) and one host agent per
host, in network namespaces where the machine allows (else loopback, where the partition
scenario cannot run and is reported as skipped). Every scenario starts with every robot
driving, injects one fault at ``t0`` and reports (milliseconds from ``t0``):

- ``detect_ms``: the first component that noticed (the agent saw its worker exit or starve
  its watchdog, the supervisor saw the administrator or world exit, the administrator lost a
  worker, or a worker stopped its robot: reported, or seen by the BOLT);
- ``stop_ms``: until every affected robot was commanded to stop. Evidence, in this order: the
  emulated BOLT received a stop command, or its link dropped (a BOLT whose link drops stops);
  where the BOLT cannot be observed (the world itself was killed, or the BOLT was muted) the
  worker's own report that it commanded a stop (``stop_evidence`` says which);
- ``recover_ms``: until every affected robot drives again (a moving command received by its
  BOLT after the stop), measured from the end of the fault (``t0`` for kills; the heal for
  the partition and the mute);
- ``stale_acted``: drive commands the workers computed from a frame older than the staleness
  budget, over the scenario (the administrator's count from the acknowledgements).

Goals (issue 6): ``stop_ms`` <= 300 in every scenario, ``stale_acted`` 0, recovery without a
person (the agents restart workers, the lab restarts the administrator and the world the
way systemd's ``Restart=on-failure`` would).
"""

from __future__ import annotations

import json
import os
import signal
import tempfile
import time

from deploy.lab import Lab

NS = 1_000_000_000
SCENARIOS = ("kill-worker", "kill-admin", "kill-world", "sigstop-worker", "partition-host", "bolt-mute", "bolt-drop")
HOLD_S = 1.0          # how long a lasting fault (partition, mute) is held before it is healed
STOP_GOAL_MS = 300.0


def _world_events(state: dict | None, robot: int) -> list[tuple[str, int]]:
    if state is None:
        return []
    return [(k, t) for k, t in state["robots"][robot]["events"]]


class Watch:
    """Collects, during a scenario, the BOLTs' event logs (they are lost if the world dies)."""

    def __init__(self, lab: Lab) -> None:
        self.lab = lab
        self.seen: dict[int, list[tuple[str, int]]] = {r: [] for r in range(lab.n)}

    def poll(self) -> None:
        st = self.lab.world_state()
        if st is None:
            return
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


def _stale_acted(lab: Lab, since_ns: int) -> int:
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


def run_scenario(lab: Lab, name: str, timeout_s: float = 30.0) -> dict:
    lab.wait_driving(timeout_s=60)
    watch = Watch(lab)
    watch.poll()
    victim_host = lab.host_names[-1]
    victims = [p.robot for p in lab.plan.placements if p.host == victim_host]
    robot = victims[0]
    affected = [robot]
    detect_sources: list[tuple[str, str]] = []   # (lab source pattern, event kind)
    evidence = "world"
    t0 = time.monotonic_ns()
    end_ns = t0
    if name == "kill-worker":
        pid = lab.worker_pid(robot)
        os.kill(pid, signal.SIGKILL)
        detect_sources = [(f"agent-{victim_host}", "exited")]
    elif name == "sigstop-worker":
        pid = lab.worker_pid(robot)
        os.kill(pid, signal.SIGSTOP)
        detect_sources = [(f"agent-{victim_host}", "killed"), ("admin", "lost")]
    elif name == "kill-admin":
        affected = list(range(lab.n))
        lab.kill("admin", signal.SIGKILL)
        detect_sources = [("supervisor", "admin")]
    elif name == "kill-world":
        affected = list(range(lab.n))
        lab.kill("world", signal.SIGKILL)
        detect_sources = [("supervisor", "world")]
        evidence = "worker"
    elif name == "partition-host":
        if not lab.netns:
            return {"scenario": name, "skipped": "needs network namespaces (loopback fallback)"}
        affected = victims
        lab.net.partition(victim_host, True)
        detect_sources = [("admin", "lost"), ("admin", "host-lost")]
    elif name == "bolt-mute":
        lab.world.fault(robot, "mute")
        evidence = "worker"
    elif name == "bolt-drop":
        lab.world.fault(robot, "drop")
    else:
        raise ValueError(f"unknown scenario {name!r}")

    def stop_time(r: int) -> int | None:
        if evidence == "world":
            return watch.first(r, ("stop", "down"), t0)
        return _worker_stop_report(lab, r, t0)

    def stopped() -> bool:
        watch.poll()
        return all(stop_time(r) is not None for r in affected)

    result: dict = {"scenario": name, "robots": affected, "stop_evidence": evidence}
    try:
        lab.wait(stopped, timeout_s, f"{name}: affected robots stopped")
        stops = {r: stop_time(r) for r in affected}
        result["stop_ms"] = round((max(stops.values()) - t0) / 1e6, 1)
        if name == "bolt-mute":
            dropped = [watch.first(r, ("down",), t0) for r in affected]
            lab.wait(lambda: (watch.poll(), all(watch.first(r, ("down",), t0) for r in affected))[1], timeout_s,
                     "the muted BOLT's link to drop")
            dropped = [watch.first(r, ("down",), t0) for r in affected]
            result["link_dropped_ms"] = round((max(dropped) - t0) / 1e6, 1)
        if name in ("partition-host", "bolt-mute"):
            hold_until = time.monotonic() + HOLD_S
            lab.wait(lambda: (watch.poll(), time.monotonic() >= hold_until)[1], HOLD_S + 5, "the fault held")
            # Nothing may have started moving while the fault held.
            result["moved_during_fault"] = any(watch.first(r, ("go",), max(stops.values())) is not None
                                               for r in affected)
            if name == "partition-host":
                lab.net.partition(victim_host, False)
            else:
                lab.world.fault(robot, "ok")
            end_ns = time.monotonic_ns()
        result["recover_from"] = "t0" if end_ns == t0 else "heal"
        after = end_ns

        def recovered() -> bool:
            watch.poll()
            return all(watch.first(r, ("go",), max(after, stops[r])) is not None for r in affected) and \
                set(affected) <= lab.driving()

        lab.wait(recovered, timeout_s, f"{name}: recovery")
        goes = [watch.first(r, ("go",), max(after, stops[r])) for r in affected]
        result["recover_ms"] = round((max(goes) - end_ns) / 1e6, 1)
    except Exception as exc:  # a scenario that failed is reported, the others still run
        result["error"] = str(exc)
        if name == "partition-host":
            lab.net.partition(victim_host, False)
        if name == "bolt-mute":
            lab.world.fault(robot, "ok")
    # detection
    times = []
    for src, kind in detect_sources:
        if src == "supervisor":
            exits = [t for t, _ in lab.procs[kind].exits if t >= t0]
            times += exits[:1]
        else:
            times += [e["at_ns"] for e in lab.events_of(src, kind, t0)
                      if kind.startswith("host") or e.get("robot") in affected][:1]
    reports = [_worker_stop_report(lab, r, t0) for r in affected]
    times += [t for t in reports if t is not None]
    # A worker that commanded a stop had noticed, even where its report cannot reach the
    # administrator (a partitioned host): the BOLT's record of that stop counts too.
    times += [t for t in (watch.first(r, ("stop",), t0) for r in affected) if t is not None]
    # A BOLT whose link drops stops by itself (a killed worker's socket closes): that is a
    # detection too, and it can come before the agent reaps the worker.
    times += [t for t in (watch.first(r, ("down",), t0) for r in affected) if t is not None]
    result["detect_ms"] = round((min(times) - t0) / 1e6, 1) if times else None
    result["stale_acted"] = _stale_acted(lab, t0)
    result["ok"] = ("error" not in result and result.get("stop_ms", 1e9) <= STOP_GOAL_MS
                    and result["stale_acted"] == 0 and not result.get("moved_during_fault", False))
    return result


def run_all(lab: Lab, names=SCENARIOS) -> list[dict]:
    return [run_scenario(lab, n) for n in names]


def main(args) -> int:
    names = tuple(args.only) if args.only else SCENARIOS
    bad = [n for n in names if n not in SCENARIOS]
    if bad:
        from shared.errors import InputError

        raise InputError(f"--only {bad[0]!r}: scenarios are {', '.join(SCENARIOS)}")
    with tempfile.TemporaryDirectory(prefix="visflock-faults-") as d:
        with Lab(d, hosts=args.hosts, robots_per_host=args.robots_per_host,
                 netns=False if args.loopback else None) as lab:
            results = run_all(lab, names)
            mode = "network namespaces" if lab.netns else "loopback"
    out = {"network": mode, "hosts": args.hosts, "robots": args.hosts * args.robots_per_host,
           "goal_stop_ms": STOP_GOAL_MS, "scenarios": results}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"fault scenarios on {mode}: {out['robots']} robots over {args.hosts} host agents, CURVE")
        print(f"{'scenario':<16}{'detect_ms':>10}{'stop_ms':>9}{'recover_ms':>11}{'stale':>6}  evidence  ok")
        for r in results:
            if "skipped" in r:
                print(f"{r['scenario']:<16}  skipped: {r['skipped']}")
                continue
            print(f"{r['scenario']:<16}{_f(r.get('detect_ms')):>10}{_f(r.get('stop_ms')):>9}"
                  f"{_f(r.get('recover_ms')):>11}{r['stale_acted']:>6}  {r['stop_evidence']:<9} "
                  f"{'yes' if r['ok'] else 'NO ' + r.get('error', '')}")
    return 0 if all(r.get("ok", True) for r in results) else 1


def _f(v) -> str:
    return "-" if v is None else f"{v:.1f}"
