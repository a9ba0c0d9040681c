"""Closed-loop latency: capture -> command handed to the robot link, per stage, on one host.

Runs the real pieces as separate processes over loopback: the simulated world (realtime, N
emulated BOLTs behind spherov2's TCP protocol, snapshots at the camera's frame rate), N
pyrobot workers (spherov2 client, real stop rules and model), and this script as the
administrator, which turns each snapshot into panoramas (true poses; vision excluded),
publishes them and collects every worker's frame acknowledgement.

Stages (all on the host's monotonic clock):

- ``world->admin``: the snapshot's capture time -> the administrator has it (stands in for the
  camera's transfer; in the real system the camera timestamp starts the clock);
- ``panoramas``: every robot's panorama from the poses;
- ``publish``: encoding and sending that robot's message (from the end of ``panoramas``);
- ``transport``: sent -> the worker received it;
- ``worker``: received -> the drive command is in the link's mailbox (decode, stop rules,
  model, mailbox);
- ``total``: capture -> command in the mailbox ("written to the robot link"). The BOLT's
  75 ms command interval comes after this point and is excluded, as the goal says.

Then, separately, the link itself on an idle robot: mailbox -> spherov2's
``drive_with_heading`` call, and -> the emulated BOLT's acknowledgement.

    flock loop bench --robots 10 --seconds 20
"""

from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from administrator.hub import LoopHub
from administrator.truth import truth_frame
from deploy.fleet.lab import Lab
from deploy.processes import Child, flock_argv, spawn, stop
from pyrobot.link import LinkConfig, SpheroLink
from shared.benchmarks import cpu_model, percentiles
from shared.bolt import TIME_UNIT_S
from shared.errors import DeadlineError
from shared.loop_settings import LoopSettings
from shared.metrics import classify, milling, polarization
from shared.model.params import interpretation, with_variant
from shared.wire import STATE_DRIVING, FrameAck, PanoramaMsg, encode_panorama
from sim.world.client import PoseSubscriber, WorldClient

WORLD_BENCH = Path(__file__).resolve().parents[1] / "examples" / "world-bench.toml"


def link_idle_latency(info: dict, samples: int) -> dict:
    """Mailbox -> spherov2 write, and -> the BOLT's answer, on a link with nothing queued."""
    cfg = LinkConfig(
        transport="tcp",
        name=info["names"][-1],
        tcp_host=info["tcp_host"],
        tcp_port=info["tcp_port"],
        bt_adapter="bench",
    )
    to_write, to_ack = [], []
    with SpheroLink(cfg) as link:
        link.connect(timeout_s=30)
        for k in range(samples):
            time.sleep(0.08)  # past spherov2's 75 ms pause: the sender is idle
            t0 = time.monotonic_ns()
            ticket = link.drive(k % 360, 0)
            if not link.wait_delivered(ticket, 2.0):
                continue
            t2 = time.monotonic_ns()
            to_write.append((link.stats().last_write_ns - t0) / 1e6)
            to_ack.append((t2 - t0) / 1e6)
    return {"mailbox->spherov2": percentiles(to_write), "mailbox->BOLT ack": percentiles(to_ack)}


def spawn_workers(hub: LoopHub, info: dict, n: int, compiled: bool) -> list[Child]:
    """One ``flock worker`` per robot of the world ``info`` (its ``tcp_host``, ``tcp_port``,
    ``names``), connected to ``hub``: one after another, as on one Bluetooth adapter."""
    extra = ["--compiled"] if compiled else []
    return [
        spawn(
            flock_argv(
                "worker",
                "--robot",
                str(r),
                "--control",
                hub.endpoints["control"],
                "--data",
                hub.endpoints["data"],
                "--link",
                f"tcp://{info['tcp_host']}:{info['tcp_port']}",
                "--name",
                info["names"][r],
                *extra,
            )
        )
        for r in range(n)
    ]


def publish_truth(hub: LoopHub, snap, info: dict, params, n: int, compiled: bool) -> dict:
    """Every robot's panorama from the true poses of ``snap``, published one robot after
    another; returns the frame's times (monotonic ns): ``capture`` (the snapshot's),
    ``got`` (this process had it), ``pan`` (panoramas ready), ``sent`` ``{robot: ns}``, and
    its ``seq``."""
    t_got = time.monotonic_ns()
    frame = truth_frame(snap, list(range(n)), info["radius_m"], (0.0, 0.0), params.anchor_radius_a, compiled=compiled)
    t_pan = time.monotonic_ns()
    hub.seq += 1
    seq = hub.seq
    sent = {}
    for r in range(n):
        msg = PanoramaMsg(r, hub.epoch, seq, snap.wall_ns, snap.scene_ns, frame.headings[r], frame.panoramas[r])
        hub.publisher.send_frame(encode_panorama(msg))
        sent[r] = time.monotonic_ns()
    return {"seq": seq, "capture": snap.wall_ns, "got": t_got, "pan": t_pan, "sent": sent}


def measure(hub: LoopHub, poses: PoseSubscriber, info: dict, params, args) -> dict[int, dict]:
    """Publish every snapshot the world sends; once every robot drives and ``args.warmup``
    more seconds have passed, keep ``args.seconds`` of frames: ``{seq: times}``
    (:func:`publish_truth`). Two minutes at most before the measurement starts."""
    n = args.robots
    admin: dict[int, dict] = {}
    phase_end = None
    measuring = False
    t_end = time.monotonic() + 120
    while time.monotonic() < t_end:
        snap = poses.recv(0.5)
        hub.service(0.0)
        if snap is None:
            continue
        times = publish_truth(hub, snap, info, params, n, args.compiled)
        if measuring:
            admin[times.pop("seq")] = times
        hub.service(0.0)
        if not measuring:
            states = [w.last_ack.state if w.last_ack else None for w in hub.control.workers.values()]
            if len(states) == n and all(s == STATE_DRIVING for s in states):
                if phase_end is None:
                    phase_end = time.monotonic() + args.warmup
                elif time.monotonic() >= phase_end:
                    measuring = True
                    t_end = time.monotonic() + args.seconds
    return admin


def stage_latencies(
    admin: dict[int, dict], acks: dict[tuple[int, int], FrameAck], n: int
) -> tuple[dict[str, list[float]], dict[str, int]]:
    """Per stage, every measured frame's (ms; see the module docstring), and how the frames
    ended per robot (the workers' ``reason``, or ``skipped (conflated)``: never answered)."""
    stats: dict[str, list[float]] = {
        k: [] for k in ("world->admin", "panoramas", "publish", "transport", "worker", "total")
    }
    states: dict[str, int] = {}
    for seq, a in admin.items():
        stats["world->admin"].append((a["got"] - a["capture"]) / 1e6)
        stats["panoramas"].append((a["pan"] - a["got"]) / 1e6)
        for r in range(n):
            ack = acks.get((r, seq))
            if ack is None:
                states["skipped (conflated)"] = states.get("skipped (conflated)", 0) + 1
                continue
            states[ack.reason] = states.get(ack.reason, 0) + 1
            if not ack.queued_ns:
                continue
            stats["publish"].append((a["sent"][r] - a["pan"]) / 1e6)
            stats["transport"].append((ack.recv_ns - a["sent"][r]) / 1e6)
            stats["worker"].append((ack.queued_ns - ack.recv_ns) / 1e6)
            stats["total"].append((ack.queued_ns - a["capture"]) / 1e6)
    return stats, states


def print_latency(result: dict) -> None:
    """The table of :func:`loop_latency`'s ``result``."""
    n, frames, link, states = result["robots"], result["frames"], result["link_idle_ms"], result["frame_outcomes"]
    print(
        f"closed loop latency: N = {n}, {frames} frames in {result['seconds']:g} s ({result['fps']:.0f} fps published),"
        f" compiled={result['compiled']}"
    )
    print(
        f"machine: {result['machine']['cpus']} CPUs, {result['machine']['cpu']}, Python {result['machine']['python']},"
        f" load {', '.join(f'{x:.2f}' for x in result['machine']['load_avg'])}"
    )
    print(f"{'stage':<22}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}{'n':>9}")
    for k, v in result["stages_ms"].items():
        print(f"{k:<22}{v['p50']:>9.3f}{v['p99']:>9.3f}{v['max']:>9.3f}{v['n']:>9}")
    for k, v in link.items():
        print(f"{k:<22}{v['p50']:>9.3f}{v['p99']:>9.3f}{v['max']:>9.3f}{v['n']:>9}  (idle link, not in total)")
    print("frame outcomes:", ", ".join(f"{k} {v}" for k, v in sorted(states.items())))
    print(
        f"BOLT command interval: min {result['bolt_min_interval_s'] * 1000:.1f} ms, "
        f"violations {result['bolt_interval_violations']}"
    )


def loop_latency(args) -> int:
    """``flock loop bench``: see the module docstring. The world, then the workers, are
    started; frames are published and timed (:func:`measure`); the robots are stopped and
    the workers ended; the idle link is timed; everything the bench started is stopped."""
    n = args.robots
    params = with_variant(interpretation(), "anchor").replace(k_noise=0.0)
    settings = LoopSettings(clock="realtime", frame_period_s=args.frame_period, stale_budget_frames=8, model=params)
    world = spawn(
        flock_argv("world", "--robots", str(n), "--clock", "realtime", "--frame-period", str(args.frame_period))
        + ["--config", str(WORLD_BENCH)],
        ready=True,
    )
    info = world.info
    workers: list[Child] = []
    acks: dict[tuple[int, int], FrameAck] = {}
    try:
        with (
            LoopHub(settings, robots=range(n)) as hub,
            PoseSubscriber(info["poses"]) as poses,
            WorldClient(info["control"]) as wc,
        ):
            hub.control.on_ack = lambda a: acks.__setitem__((a.robot, a.seq), a)
            workers = spawn_workers(hub, info, n, args.compiled)
            hub.wait_ready(range(n), 120)
            admin = measure(hub, poses, info, params, args)
            hub.service(0.2)
            stats, states = stage_latencies(admin, acks, n)
            world_state = wc.state()
            hub.stop_all(2.0)
            for w in workers:
                stop(w, 5)
            workers = []
            link = link_idle_latency(info, args.link_samples)
            wc.shutdown()
    finally:
        for w in workers:
            stop(w, 5)
        stop(world, 5)

    frames = len(admin)
    result = {
        "command": "flock loop bench " + " ".join(sys.argv[3:]),
        "robots": n,
        "frames": frames,
        "seconds": args.seconds,
        "frame_period_s": args.frame_period,
        "fps": frames / args.seconds if args.seconds else float("nan"),
        "compiled": args.compiled,
        "machine": {
            "cpus": os.cpu_count(),
            "cpu": cpu_model(),
            "python": platform.python_version(),
            "load_avg": os.getloadavg(),
        },
        "stages_ms": {k: percentiles(v) for k, v in stats.items()},
        "link_idle_ms": link,
        "frame_outcomes": states,
        "bolt_min_interval_s": min((r["min_interval_s"] or 1.0) for r in world_state["robots"]),
        "bolt_interval_violations": sum(r["counts"]["interval_violations"] for r in world_state["robots"]),
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print_latency(result)
    return 0


def wait_driving_or_explain(lab, timeout_s: float, slice_s: float = 5.0, say=None) -> None:
    """Wait (``timeout_s``) for every robot of ``lab`` to drive; meanwhile every ``flapping``
    report of the administrator (a worker lost and back again and again: which, the silences
    seen, the budget, the administrator's own scheduling gaps) is printed as soon as it comes,
    and a start that does not get going ends with them in its error, not only "not within"."""
    say = say or (lambda text: print(text, file=sys.stderr, flush=True))
    deadline = time.monotonic() + timeout_s
    told: set[tuple] = set()
    while True:
        remaining = deadline - time.monotonic()
        try:
            lab.wait_driving(timeout_s=max(0.05, min(slice_s, remaining)))
            return
        except DeadlineError as exc:
            flaps = lab.events_of("admin", "flapping")
            for e in flaps:
                key = (e.get("robot"), e.get("ev_ns"))
                if key not in told:
                    told.add(key)
                    say(f"flock loop scale: flapping: {e.get('detail')}")
            if time.monotonic() >= deadline:
                detail = "; ".join(dict.fromkeys(e.get("detail", "") for e in flaps[-8:]))
                raise DeadlineError(
                    f"{exc}" + (f" (flapping: {detail})" if detail else " (no worker flapped: none was lost and back)")
                ) from None


def scale(args) -> int:
    """``flock loop scale``: N emulated robots over H host agents (each in its own network
    namespace where the machine allows), CURVE, the fleet administrator on true poses: loop
    rate, latency capture -> command in the link, and the phase the flock reaches."""
    hosts = args.hosts
    # The camera host takes at most five (the paper's practice); the others share the rest.
    cam = min(5, args.robots // hosts)
    rest = args.robots - cam
    per = [cam] + [rest // (hosts - 1) + (1 if i < rest % (hosts - 1) else 0) for i in range(hosts - 1)]
    t_setup = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="visflock-scale-") as d:
        with Lab(
            d,
            hosts=hosts,
            per_host=per,
            netns=False if args.loopback else None,
            frame_period_s=args.frame_period,
            loop={"liveness": args.liveness, "heartbeat_ivl_s": args.heartbeat_s},
            model={"k_att": args.k_att, "k_par": args.k_par},
        ) as lab:
            wait_driving_or_explain(lab, 300)
            setup_s = time.monotonic() - t_setup
            t0 = time.monotonic_ns()
            P, M, scene = [], [], []
            with PoseSubscriber(lab.world_poses) as poses:
                end = time.monotonic() + args.seconds
                while time.monotonic() < end:
                    lab.pump(0.0)
                    snap = poses.recv(0.2)
                    if snap is None:
                        continue
                    P.append(float(polarization(snap.headings)))
                    M.append(float(milling(snap.positions, snap.headings)))
                    scene.append(snap.scene_ns)
            lab.pump(0.6)
            stats = [e for e in lab.events_of("admin", "stats") if e["at_ns"] >= t0]
            workers_restarts = len(lab.events_of("agent-*", "exited"))
            contacts = (lab.world_state() or {}).get("contacts")
            netns = lab.netns
    frames = stats[-1]["frames"] - stats[0]["frames"] if len(stats) > 1 else 0
    span_s = (stats[-1]["at_ns"] - stats[0]["at_ns"]) / 1e9 if len(stats) > 1 else float("nan")
    p99s = [s["p99_ms"] for s in stats if "p99_ms" in s]
    p50s = [s["p50_ms"] for s in stats if "p50_ms" in s]
    acted = stats[-1]["acted"] - stats[0]["acted"] if len(stats) > 1 else 0
    dt_tu = (np.diff(scene).mean() / 1e9 / TIME_UNIT_S) if len(scene) > 1 else 1.0
    half = len(P) // 2  # the first half is the transient
    phase = classify(np.array(P[half:]), np.array(M[half:]), dt_tu) if len(P) > 10 else None
    result = {
        "command": "flock loop scale " + " ".join(sys.argv[3:]),
        "robots": args.robots,
        "hosts": hosts,
        "per_host": per,
        "network": "network namespaces" if netns else "loopback",
        "security": "curve",
        "seconds": args.seconds,
        "setup_s": round(setup_s, 1),
        "frame_period_s": args.frame_period,
        "heartbeat_s": args.heartbeat_s,
        "liveness": args.liveness,
        "loop_hz": round(frames / span_s, 1) if span_s == span_s else None,
        "target_hz": round(1 / args.frame_period, 1),
        "acted_per_s": round(acted / span_s, 1) if span_s == span_s else None,
        "latency_ms": {
            "p50_median_window": float(np.median(p50s)) if p50s else None,
            "p99_median_window": float(np.median(p99s)) if p99s else None,
            "p99_worst_window": float(np.max(p99s)) if p99s else None,
            "window_s": 0.5,
        },
        "stale_acted": (stats[-1]["stale_acted"] - stats[0]["stale_acted"]) if len(stats) > 1 else None,
        "worker_restarts": workers_restarts,
        "phase": None
        if phase is None
        else {
            "phase": phase.phase,
            "P": round(phase.P, 3),
            "M": round(phase.M, 3),
            "over_tu": round(len(P[half:]) * dt_tu, 1),
        },
        "k_att": args.k_att,
        "k_par": args.k_par,
        "contacts": contacts,
        "machine": {
            "cpus": os.cpu_count(),
            "cpu": cpu_model(),
            "python": platform.python_version(),
            "load_avg": os.getloadavg(),
        },
    }
    print(json.dumps(result, indent=2) if args.json else "\n".join(f"{k}: {v}" for k, v in result.items()))
    return 0
