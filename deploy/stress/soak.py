"""``flock soak``: the fleet's closed loop for minutes with random kills and restarts.

A :class:`~deploy.fleet.lab.Lab` (CURVE, network namespaces where possible) runs while, at random
(exponential gaps, mean ``--kill-every`` s), a worker is SIGKILLed or SIGSTOPped, or an
emulated BOLT's link is dropped; once, half-way, the administrator is SIGKILLed. Every 10 s
it samples the resident memory and open file descriptors of the long-lived processes (the
world, the host agents, and the administrator since its restart) and the administrator's
latency figures. Reported: memory and descriptor growth from the first sample to the last,
latency p99 in the first and the last minute (drift), recoveries, ``stale_acted``.
"""

from __future__ import annotations

import json
import os
import random
import signal
import tempfile
import time

import numpy as np

from deploy.fleet.lab import Lab
from deploy.stress.faults import stale_acted


def _proc(pid: int) -> tuple[int, int] | None:
    """(RSS kB, open fds) of ``pid``, or None if it is gone."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            rss = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
        return rss, len(os.listdir(f"/proc/{pid}/fd"))
    except (OSError, StopIteration, ValueError):
        return None


def main(args) -> int:
    rng = random.Random(args.seed)
    duration = args.minutes * 60.0
    samples: list[dict] = []
    actions: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="visflock-soak-") as d:
        with Lab(
            d, hosts=args.hosts, robots_per_host=args.robots_per_host, netns=False if args.loopback else None
        ) as lab:
            lab.wait_driving(timeout_s=90)
            t_start = time.monotonic()
            next_action = t_start + rng.expovariate(1.0 / args.kill_every)
            next_sample = t_start
            admin_killed = False
            while time.monotonic() - t_start < duration:
                lab.pump(0.05)
                now = time.monotonic()
                if now >= next_sample:
                    roles = {
                        "world": lab.procs["world"].pid,
                        "admin": lab.procs["admin"].pid,
                        **{n: p.pid for n, p in lab.procs.items() if n.startswith("agent")},
                    }
                    s = {"t": round(now - t_start, 1)}
                    for role, pid in roles.items():
                        v = _proc(pid) if pid else None
                        if v:
                            s[role] = {"pid": pid, "rss_kb": v[0], "fds": v[1]}
                    stats = lab.events_of("admin", "stats")
                    if stats:
                        s["p99_ms"] = stats[-1].get("p99_ms")
                    samples.append(s)
                    next_sample = now + 10.0
                if not admin_killed and now - t_start > duration / 2:
                    admin_killed = True
                    lab.kill("admin", signal.SIGKILL)
                    actions.append({"t": round(now - t_start, 1), "action": "kill -9 administrator"})
                    continue
                if now >= next_action:
                    next_action = now + rng.expovariate(1.0 / args.kill_every)
                    robot = rng.randrange(lab.n)
                    kind = rng.choice(["kill-worker", "sigstop-worker", "bolt-drop"])
                    pid = lab.worker_pid(robot)
                    try:
                        if kind == "kill-worker" and pid:
                            os.kill(pid, signal.SIGKILL)
                        elif kind == "sigstop-worker" and pid:
                            os.kill(pid, signal.SIGSTOP)
                        else:
                            lab.world.fault(robot, "drop")
                    except ProcessLookupError:
                        pass
                    actions.append({"t": round(now - t_start, 1), "action": kind, "robot": robot})
            # the end: everything must be back
            try:
                lab.wait_driving(timeout_s=60)
                recovered = True
            except Exception:
                recovered = False
            stats = lab.events_of("admin", "stats")

            stale = stale_acted(lab, 0)
    p99 = [(s["t"], s["p99_ms"]) for s in samples if s.get("p99_ms") is not None]
    first = [v for t, v in p99 if t <= 60]
    last = [v for t, v in p99 if t >= duration - 60]

    def growth(role: str, key: str):
        vals = [(s["t"], s[role][key], s[role]["pid"]) for s in samples if role in s]
        if not vals:
            return None
        pid = vals[-1][2]
        same = [(t, v) for t, v, p in vals if p == pid]  # since its last (re)start
        return {"first": same[0][1], "last": same[-1][1], "over_s": round(same[-1][0] - same[0][0], 1)}

    roles = ["world", "admin"] + sorted(n for n in samples[-1] if n.startswith("agent")) if samples else []
    out = {
        "minutes": args.minutes,
        "robots": args.hosts * args.robots_per_host,
        "hosts": args.hosts,
        "network": "network namespaces" if lab.netns else "loopback",
        "actions": len(actions),
        "action_counts": {k: sum(a["action"] == k for a in actions) for k in {a["action"] for a in actions}},
        "recovered_at_end": recovered,
        "stale_acted": stale,
        "rss_kb": {r: growth(r, "rss_kb") for r in roles},
        "fds": {r: growth(r, "fds") for r in roles},
        "p99_ms_first_minute": float(np.median(first)) if first else None,
        "p99_ms_last_minute": float(np.median(last)) if last else None,
        "samples": samples,
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(json.dumps({k: v for k, v in out.items() if k != "samples"}, indent=1))
    return 0 if recovered and stale == 0 else 1
