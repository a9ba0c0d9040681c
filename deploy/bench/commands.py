"""Benchmark commands: ``flock admin bench`` (vision on simulated frames), ``flock loop bench``
and ``flock loop scale`` (closed-loop latency and scale), ``flock run-bench`` (the emulated rig's
latency per stage), ``flock record-bench`` (the run's recorder at a camera's rate). ``admin bench`` and ``loop ...`` join the groups ``administrator.commands`` and
``deploy.fleet.commands`` made. Handlers import what they need themselves (``flock --help``
stays fast)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from deploy.cli import subcommands


def register(sub: argparse._SubParsersAction) -> None:
    admin = subcommands(sub, "admin")
    p = admin.add_parser(
        "bench",
        help="accuracy and speed of the vision pipeline on simulated frames",
        description="Accuracy for N = 10, 20, 40 on simulated frames with noise, blur and "
        "contacts, identity keeping through contacts, and per-stage time per "
        "1920x1200 frame on one core, with a naive full-frame pipeline for "
        "comparison.",
    )
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.add_argument("--frames", type=int, default=10, help="frames per N for accuracy (default 10)")
    p.add_argument("--repeats", type=int, default=200, help="timed runs per stage (default 200)")
    p.add_argument("--seed", type=int, default=0, help="seed of scenes and noise (default 0)")
    p.add_argument("--quick", action="store_true", help="a few frames and repeats (a smoke test)")
    p.add_argument(
        "--robustness",
        action="store_true",
        help="also N = 20 with each realism control pushed past its default (noise, blur, exposure, "
        "vignetting, white balance, bleeding, halo, speed)",
    )
    p.set_defaults(handler=_admin_bench)

    loop = subcommands(sub, "loop")
    p = loop.add_parser("bench", help="closed-loop latency on one host, capture -> command in the link")
    p.add_argument("--robots", type=int, default=10)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--warmup", type=float, default=3.0)
    p.add_argument("--frame-period", type=float, default=0.006)
    p.add_argument("--compiled", action="store_true")
    p.add_argument("--link-samples", type=int, default=40)
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_loop_bench)
    p = loop.add_parser("scale", help="N emulated robots over H host agents: loop rate, latency, phase")
    p.add_argument("--robots", type=int, default=40)
    p.add_argument("--hosts", type=int, default=7)
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--frame-period", type=float, default=0.025)
    p.add_argument("--k-att", type=float, default=0.07)
    p.add_argument("--k-par", type=float, default=0.16)
    p.add_argument("--loopback", action="store_true", help="no network namespaces")
    p.add_argument("--json", action="store_true")
    p.add_argument(
        "--heartbeat-s",
        type=float,
        default=0.05,
        help="heartbeat interval of every peer (default 0.05; raise it on a crowded machine)",
    )
    p.add_argument("--liveness", type=int, default=4, help="missed heartbeats before a peer is lost (default 4)")
    p.set_defaults(handler=_loop_scale)

    p = sub.add_parser("run-bench", help="closed-loop latency with vision: a realtime flock run, per stage")
    p.add_argument("--robots", type=int, default=10)
    p.add_argument("--seconds", type=float, default=30.0, help="scene seconds measured")
    p.add_argument("--out", type=Path, required=True, help="the run folder of the benchmark run")
    p.add_argument("--compiled", action="store_true", help="numba-compiled model kernels in the workers")
    p.add_argument(
        "--camera-nice",
        type=int,
        default=0,
        help="niceness of the simulated camera's process (0-19; a real camera takes no CPU)",
    )
    p.add_argument(
        "--world-nice",
        type=int,
        default=0,
        help="niceness of the emulated BOLTs' world process (0-19; real BOLTs take no CPU)",
    )
    p.add_argument(
        "--camera-idle",
        action="store_true",
        help="the simulated camera under SCHED_IDLE (Linux): the loop preempts it at once",
    )
    p.add_argument("--world-idle", action="store_true", help="the emulated BOLTs' world under SCHED_IDLE (Linux)")
    p.add_argument(
        "--loop-fifo",
        type=int,
        default=0,
        metavar="PRIORITY",
        help="the administrator and the workers under SCHED_FIFO at PRIORITY (1-99; Linux, needs "
        "root or CAP_SYS_NICE; 0: the ordinary policy)",
    )
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_run_bench)

    p = sub.add_parser(
        "record-bench",
        help="the run's recorder at a camera's rate: frames/s written, drops, MB/min",
        description="Offers every frame to the run's recorder (camera/ of a run folder) at --rate "
        "for --seconds, never waiting for room, while the loop's vision runs on each frame: frames "
        "written and dropped, frames/s written, MB written per minute, how long an offer took and "
        "how late the loop started its frames.",
    )
    p.add_argument(
        "--format",
        action="append",
        choices=("rg10", "mono8", "bgr8"),
        help="1920x1200 frames: rg10 (Bayer RG10, 16 bits a pixel), mono8, bgr8 (colour); repeat for "
        "several (default: all three)",
    )
    p.add_argument("--rate", type=float, default=40.0, help="frames offered per second (default 40)")
    p.add_argument("--seconds", type=float, default=10.0, help="seconds offered per format (default 10)")
    p.add_argument(
        "--layout",
        choices=("raw", "png", "none"),
        default="raw",
        help="raw chunks (the recorder), png (the layout before) or none (the loop alone, no recorder)",
    )
    p.add_argument("--no-vision", action="store_true", help="the loop offers frames without running vision on them")
    p.add_argument("--busy", type=int, default=0, help="processes spinning beside the loop (default 0)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_record_bench)


def _admin_bench(args: argparse.Namespace) -> int:
    from deploy.bench.vision import format_report, run_bench
    from shared.errors import InputError

    if args.frames < 1 or args.repeats < 1:
        raise InputError("--frames and --repeats must be >= 1")
    frames, repeats = (2, 10) if args.quick else (args.frames, args.repeats)
    report = run_bench(frames=frames, repeats=repeats, seed=args.seed, with_robustness=args.robustness)
    print(json.dumps(report, indent=1) if args.json else format_report(report))
    return 0


def _loop_bench(args) -> int:
    from deploy.bench.latency import loop_latency

    return loop_latency(args)


def _loop_scale(args) -> int:
    from deploy.bench.latency import scale

    return scale(args)


def _run_bench(args: argparse.Namespace) -> int:
    from deploy.bench.closed_loop import bench_command

    return bench_command(
        args.robots,
        args.seconds,
        args.out,
        args.json,
        args.compiled,
        args.camera_nice,
        args.world_nice,
        args.camera_idle,
        args.world_idle,
        args.loop_fifo,
    )


def _record_bench(args: argparse.Namespace) -> int:
    from deploy.bench.recording import record_bench_command

    return record_bench_command(
        args.format or ["rg10", "mono8", "bgr8"],
        args.rate,
        args.seconds,
        args.layout,
        not args.no_vision,
        args.busy,
        args.json,
    )
