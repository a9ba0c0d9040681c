"""``flock run``, ``flock replay`` and ``flock export``: the whole emulated rig end to end.

``flock run-admin`` and ``flock run-camera`` are the administrator and camera processes
``flock run`` starts (not meant to be run by hand: they read the run folder it prepared), hidden
from ``flock --help``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="the closed loop end to end: world, administrator (simulated camera, vision), "
        "N workers; writes a run folder",
        epilog="exit status: 0 the run completed, every robot confirmed stopped, health ok; "
        "3 the same but degraded (summary.json health.degraded says why, thresholds in the "
        "[health] table); 130 stopped early (Ctrl-C, SIGTERM, the live page's stop-all), every "
        "robot stopped; 1 a part failed or a robot was not confirmed stopped; 2 a configuration "
        "or command-line error. flock -v run: debug records in run.log (the supervisor's on the "
        "terminal too); flock -q run: only warnings besides the progress and the end",
    )
    p.add_argument("--robots", type=int, default=None, help="number of robots (default 10)")
    p.add_argument("--k-att", type=float, default=None, help="attraction gain (default 0.07)")
    p.add_argument("--k-par", type=float, default=None, help="alignment gain (default 0.16)")
    p.add_argument("--duration", type=float, default=None, help="scene time in seconds (default 120)")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default=None, help="default lockstep")
    p.add_argument("--seed", type=int, default=None, help="start positions, yaw offsets, camera noise (default 0)")
    p.add_argument(
        "--delay",
        type=float,
        default=None,
        help="the emulated rig's perception-to-action delay, seconds (default 0.6, the paper's median)",
    )
    p.add_argument(
        "--loop-fifo",
        type=int,
        default=None,
        metavar="PRIORITY",
        help="[run] loop_fifo_priority: the administrator and the workers under SCHED_FIFO (1-99, "
        "Linux, root or CAP_SYS_NICE; default 0, the ordinary policy)",
    )
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="TOML with [run], [loop], [world], [admin], [render], [placement], [worker] tables, "
        "and optionally the run's fleet's ([[hosts]], [[robots]], [administrator], ...: one file for either rig)",
    )
    p.add_argument("--out", type=Path, required=True, help="the run folder to create (must be new or empty)")
    p.add_argument(
        "--fleet",
        type=Path,
        default=None,
        help="[run] fleet (or a [fleet] table in --config): run on this fleet's robots and host "
        "agents instead of the emulated rig (run it on the administrator's host; the same run folder); "
        'a fleet whose adapters are relay = "world" (hosts local) is the emulated rig itself',
    )
    p.add_argument(
        "--source",
        default=None,
        help="[run] source, with --fleet: the frames: daheng, harvesters, camera:INDEX, video:PATH, "
        "replay:DIR, or world (the emulated world drawn by the simulated camera, with --world-poses)",
    )
    p.add_argument("--world-poses", default=None, help="with --fleet --source world: the world's snapshot stream")
    p.add_argument(
        "--world-control",
        default=None,
        help="with --fleet: an emulated world's control endpoint (true yaw offsets and the BOLTs' final state)",
    )
    p.set_defaults(handler=_run)

    # internal (started by flock run): registered without a help line, so left out of flock --help
    p = sub.add_parser("run-admin", description="(started by flock run) the administrator process of a run folder")
    p.add_argument("folder", type=Path)
    p.add_argument("--world-control", default=None)
    p.add_argument("--camera", default=None, help="the camera process's endpoint")
    p.add_argument(
        "--endpoints-on-stdin",
        action="store_true",
        help="read both endpoints as one JSON line on stdin (world_control, camera), after the imports",
    )
    p.add_argument("--keys", type=Path, default=None, help="the run's CURVE key directory (made by flock run)")
    p.set_defaults(handler=_run_admin)

    p = sub.add_parser("run-camera", description="(started by flock run) the simulated camera process of a run folder")
    p.add_argument("folder", type=Path)
    p.set_defaults(handler=_run_camera)

    p = sub.add_parser(
        "replay", help="run vision again on a run folder's recorded frames; agreement with the live poses"
    )
    p.add_argument("folder", type=Path)
    p.add_argument("--tol-px", type=float, default=0.5, help="positions closer than this agree (default 0.5 px)")
    p.add_argument("--tol-deg", type=float, default=1.0, help="headings closer than this agree (default 1 deg)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_replay)

    p = sub.add_parser(
        "export",
        help="write a run folder's trajectories.parquet and timeseries.parquet from its "
        "log.bin (for folders made before flock run wrote them)",
    )
    p.add_argument("folder", type=Path)
    p.add_argument("--force", action="store_true", help="overwrite the tables if the folder has them")
    p.set_defaults(handler=_export)


def _overrides(args: argparse.Namespace) -> dict:
    return {
        "robots": args.robots,
        "k_att": args.k_att,
        "k_par": args.k_par,
        "duration_s": args.duration,
        "clock": args.clock,
        "seed": args.seed,
        "delay_s": args.delay,
        "loop_fifo_priority": args.loop_fifo,
        "fleet": None if args.fleet is None else str(args.fleet),
        "source": args.source,
    }


def _run(args: argparse.Namespace) -> int:
    from deploy.run.config import read_run_config, run_fleet
    from deploy.run.supervisor import run_command
    from shared.errors import InputError

    cfg = read_run_config(args.config, _overrides(args))
    fleet = run_fleet(args.config, _overrides(args))
    if fleet is None:
        if args.world_poses or args.world_control:
            raise InputError(
                "--world-poses, --world-control: only with --fleet on host agents (the emulated rig, "
                "also written as a fleet of relay = 'world', has its own world)"
            )
        return run_command(cfg, args.out, getattr(args, "verbosity", 0))
    from deploy.fleet.run import run_fleet_command

    if cfg.run.source == "world" and not args.world_poses:
        raise InputError("--source world: needs --world-poses (the world's snapshots)")
    return run_fleet_command(cfg, args.out, fleet, args.world_control, args.world_poses, getattr(args, "verbosity", 0))


def _run_admin(args: argparse.Namespace) -> int:
    from deploy.run.admin import main_admin, read_endpoints
    from shared.errors import InputError

    if args.endpoints_on_stdin:
        endpoints = read_endpoints(sys.stdin.buffer)
        world_control, camera = endpoints["world_control"], endpoints["camera"]
    elif args.world_control and args.camera:
        world_control, camera = args.world_control, args.camera
    else:
        raise InputError("flock run-admin: --world-control and --camera, or --endpoints-on-stdin")
    return main_admin(args.folder, world_control, camera, args.keys)


def _run_camera(args: argparse.Namespace) -> int:
    from deploy.run.camera import main_camera

    return main_camera(args.folder)


def _replay(args: argparse.Namespace) -> int:
    from deploy.run.replay import replay

    report = replay(args.folder, args.tol_px, args.tol_deg)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    pd, hd = report["position_difference_px"], report["heading_difference_deg"]
    print(
        f"replayed {report['frames']} recorded frames: {report['robot_frames_both']} of "
        f"{report['robot_frames_live']} robot-frames seen live were seen again; agreement "
        f"{100 * report['agreement']:.1f} % within {args.tol_px:g} px and {args.tol_deg:g} deg"
    )
    print(
        f"difference from the live poses: position p50 {pd['p50']:.3f} px, max {pd['max']:.3f} px; "
        f"heading p50 {hd['p50']:.3f} deg, max {hd['max']:.3f} deg"
    )
    ev = report["error_vs_truth_mm"]
    print(
        f"error against the world's truth: live p50 {ev['live']['p50']:.2f} mm, replay p50 {ev['replay']['p50']:.2f} mm"
    )
    return 0


def _export(args: argparse.Namespace) -> int:
    from deploy.run.export import write_tables
    from deploy.run.report import load_run, metric_series, write_readme

    run = load_run(args.folder)
    for path in write_tables(args.folder, run, metric_series(run), force=args.force):
        print(path)
    write_readme(args.folder)  # the folder's README lists the tables now there
    tail = f"; the log's last {run.tail_bytes} bytes were unreadable ({run.tail_reason})" if run.tail_bytes else ""
    print(f"{len(run.frames)} frames x {run.n} robots{tail}")
    return 0
