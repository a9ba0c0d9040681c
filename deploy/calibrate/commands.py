"""``flock calibrate delay`` and ``flock calibrate yaw``: measuring the rig, on the emulated rig
(``--sim``) or on a fleet's own robots on one host (``--fleet FLEET --source SPEC``). The
measurements are :mod:`deploy.calibrate.delay` and :mod:`deploy.calibrate.yaw`; handlers import
them themselves (``flock --help`` stays fast). ``flock calibrate camera`` (the lens and the
arena's plane, :mod:`deploy.calibrate.camera`) works from frames: the simulated camera's
(``--sim``), image files or a frame source."""

from __future__ import annotations

import json
import math
from pathlib import Path

from shared.errors import ConfigError


def delay_command(args) -> int:
    """``flock calibrate delay``."""
    from tqdm import tqdm

    from deploy.calibrate.delay import measure_delay_fleet, measure_delay_sim

    emulated = _emulated_fleet(args, "delay", seed=args.seed, delay_s=args.delay)
    fleet = _fleet_args(args, "delay") if emulated is None else None
    robots = args.robots if emulated is None else emulated.run.robots
    total = robots * args.steps if fleet is None else None
    with tqdm(total=total, unit="step", desc="delay", dynamic_ncols=True) as bar:

        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.n = done
            bar.refresh()

        if fleet is None:
            report = measure_delay_sim(
                robots, args.steps, args.delay, args.period, args.seed, progress=progress, out=args.out, cfg=emulated
            )
        else:
            report = measure_delay_fleet(
                fleet,
                args.source,
                args.vision,
                args.world_poses,
                args.host,
                args.steps,
                args.period,
                args.seed,
                progress=progress,
                out=args.out,
            )
    if args.json:
        print(json.dumps(report))
        return 0
    if args.out is not None:
        print(f"run folder: {args.out}  (calibration.json: this report)")
    o = report["overall"]
    if o["n"] == 0:
        print("no step measured")
        return 1
    configured = report.get("configured_delay_s")
    print(
        f"delay over {o['n']} steps: median {1000 * o['median_s']:.0f} ms (p10 {1000 * o['p10_s']:.0f}, "
        f"p90 {1000 * o['p90_s']:.0f})"
        + ("" if configured is None else f"; configured {1000 * configured:.0f} ms")
        + f"; tau = {report['tau_tu']:.2f} a/U"
    )
    for r, s in report["per_robot"].items():
        if s["n"]:
            print(f"  robot {r}: median {1000 * s['median_s']:.0f} ms over {s['n']} steps")
    return 0


FLEET_HELP = (
    "fleet file: measure its robots (with --source); a fleet of relay = 'world' adapters is the emulated rig "
    "(as --sim, with its robots, palette, arena and loop)"
)


def _emulated_fleet(args, what: str, **overrides):
    """The emulated rig's resolved configuration when ``--fleet FLEET`` is the emulated rig
    described as a fleet (its adapters ``relay = "world"``): the calibration then runs as
    ``--sim`` with the fleet's robots, palette, arena and loop, in realtime (``overrides``:
    the ``[run]`` values the calibration sets, e.g. its seed). ``None``: no such fleet."""
    from deploy.run.config import emulated_run_config

    if args.fleet is None or not Path(args.fleet).exists():
        return None
    cfg = emulated_run_config(args.fleet, {**overrides, "clock": "realtime"})
    if cfg is not None:
        for option in ("source", "vision", "world_poses"):
            if getattr(args, option, None) is not None:
                raise ConfigError(
                    f"flock calibrate {what} --{option.replace('_', '-')}: {args.fleet}'s robots are the emulated "
                    "world's (relay = 'world'): the calibration runs on the emulated rig, its own camera"
                )
    return cfg


def _fleet_args(args, what: str):
    """The fleet of ``flock calibrate ... --fleet FLEET --source SPEC`` (its own robots), or
    ``None`` for the emulated rig (``--sim``); one of the two is required."""
    if args.sim:
        return None
    if args.fleet is None or args.source is None:
        raise ConfigError(
            f"flock calibrate {what}: --sim (the emulated rig), or --fleet FLEET --source SPEC "
            "(the fleet's robots on one host, seen through its camera)"
        )
    from deploy.fleet.plan import load_fleet

    return load_fleet(args.fleet)


def add_out_argument(p) -> None:
    """``--out``: the calibration's run folder (:mod:`deploy.calibrate.record`)."""
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="write the calibration's run folder here (empty or new): the files a run on the same rig writes "
        "(log.bin, camera/, video.avi, summary.json, ...) and calibration.json, its report",
    )


def add_rig_arguments(p) -> None:
    """The options of a calibration on a fleet's own robots."""
    g = p.add_argument_group("on a fleet's robots (without --sim)")
    g.add_argument(
        "--source",
        default=None,
        help="frames: daheng, harvesters, camera:INDEX, video:PATH, replay:DIR or world (--world-poses)",
    )
    g.add_argument("--vision", type=Path, default=None, help="TOML with the [admin] table for vision")
    g.add_argument("--world-poses", default=None, help="an emulated world's snapshots (--source world)")
    g.add_argument("--host", default="", help="the fleet host whose robots are measured (default: the administrator's)")


def yaw_command(args) -> int:
    """``flock calibrate yaw``."""
    from tqdm import tqdm

    from deploy.calibrate.yaw import measure_yaw_fleet, measure_yaw_sim, write_yaw_offsets

    emulated = _emulated_fleet(args, "yaw", seed=args.seed)
    own = _fleet_args(args, "yaw") if emulated is None and not (args.sim and args.fleet is not None) else None
    fleet = own
    robots = args.robots if emulated is None else emulated.run.robots
    # an emulated fleet's yaw offsets are the world's (drawn from its seed): not written into it
    if emulated is None and args.sim and args.fleet is not None:  # the emulated rig stands in for the fleet's robots
        from deploy.fleet.plan import load_fleet

        fleet = load_fleet(args.fleet)
        robots = len(fleet.robots)
        if robots == 0:
            raise ConfigError(f"{args.fleet}: no robots")
    with tqdm(total=robots * 4 if own is None else None, unit="leg", desc="yaw", dynamic_ncols=True) as bar:

        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.n = done
            bar.refresh()

        if own is None:
            report = measure_yaw_sim(
                robots, args.seed, args.leg, args.settle, args.speed, progress=progress, out=args.out, cfg=emulated
            )
        else:
            report = measure_yaw_fleet(
                own,
                args.source,
                args.vision,
                args.world_poses,
                args.host,
                args.seed,
                args.leg,
                args.settle,
                args.speed,
                progress=progress,
                out=args.out,
            )
    measured = {int(r): v["yaw_offset_deg"] for r, v in report["robots"].items() if "yaw_offset_deg" in v}
    if fleet is not None and measured:
        write_yaw_offsets(args.fleet, measured)
        report["written"] = {"fleet": str(args.fleet), "robots": sorted(measured)}
    if args.json:
        print(json.dumps(report))
    else:
        for r, v in report["robots"].items():
            if "yaw_offset_deg" in v:
                truth = (
                    f"; true {v['true_yaw_offset_deg']:.2f}, error {v['error_deg']:+.2f}" if "error_deg" in v else ""
                )
                print(
                    f"robot {r}: yaw offset {v['yaw_offset_deg']:8.2f} deg (legs {v['accepted']}/{v['legs']}, "
                    f"spread {v['spread_deg']:.2f}; LED heading says "
                    f"{v.get('seen_heading_yaw_offset_deg', math.nan):.2f}{truth})"
                )
            else:
                print(f"robot {r}: not measured (no accepted leg)")
        if fleet is not None:
            print(f"written to {args.fleet}: robots {sorted(measured)}")
        if args.out is not None:
            print(f"run folder: {args.out}  (calibration.json: this report)")
    return 0 if len(measured) == len(report["robots"]) else 1


def register(sub) -> None:
    p = sub.add_parser(
        "calibrate", help="measure the rig: the loop's delay, the robots' yaw offsets and colours, the camera's lens"
    )
    csub = p.add_subparsers(dest="calibrate_command", required=True)
    _register_yaw(csub)
    _register_colours(csub)
    _register_camera(csub)
    d = csub.add_parser("delay", help="heading steps seen by the camera: the delay's distribution (sets tau)")
    d.add_argument("--sim", action="store_true", help="on the emulated rig (world, simulated camera, vision)")
    d.add_argument("--fleet", type=Path, default=None, help=FLEET_HELP)
    d.add_argument("--robots", type=int, default=3, help="robots measured at once (--sim; default 3)")
    d.add_argument("--steps", type=int, default=12, help="heading steps per robot (default 12)")
    d.add_argument("--period", type=float, default=2.0, help="seconds between a robot's steps (default 2)")
    d.add_argument("--delay", type=float, default=0.6, help="the emulated rig's configured delay, s (default 0.6)")
    d.add_argument("--seed", type=int, default=0)
    add_rig_arguments(d)
    add_out_argument(d)
    d.add_argument("--json", action="store_true")
    d.set_defaults(handler=delay_command)


def _register_yaw(csub) -> None:
    y = csub.add_parser("yaw", help="each robot's yaw offset: drive straight, watch with the camera (-> fleet file)")
    y.add_argument("--sim", action="store_true", help="on the emulated rig (world, simulated camera, vision)")
    y.add_argument("--robots", type=int, default=3, help="robots to calibrate (--sim; default 3)")
    y.add_argument(
        "--fleet",
        type=Path,
        default=None,
        help="fleet file: each measured yaw_offset_deg is written into it (with --sim the emulated "
        "rig stands in for its robots; with --source its own robots on one host are driven); a fleet of "
        "relay = 'world' adapters is the emulated rig (as --sim, with its robots; nothing written)",
    )
    y.add_argument("--leg", type=float, default=2.5, help="seconds per straight leg (default 2.5)")
    y.add_argument(
        "--settle",
        type=float,
        default=1.4,
        help="seconds of each leg left out: the turn and the rig's delay (default 1.4)",
    )
    y.add_argument("--speed", type=float, default=0.14, help="driving speed, m/s (default 0.14 = U)")
    y.add_argument("--seed", type=int, default=0)
    add_rig_arguments(y)
    add_out_argument(y)
    y.add_argument("--json", action="store_true")
    y.set_defaults(handler=yaw_command)


def colours_command(args) -> int:
    """``flock calibrate colours``."""
    from tqdm import tqdm

    from deploy.calibrate.colours import (
        candidate_colours,
        choose_and_write,
        measure_colours_fleet,
        measure_colours_sim,
        write_colour_model,
    )

    emulated = _emulated_fleet(args, "colours", seed=args.seed)
    if emulated is not None and args.config is not None:
        raise ConfigError(f"flock calibrate colours --config: {args.fleet} is the emulated rig's configuration")
    fleet = _fleet_args(args, "colours") if emulated is None else None
    candidates = candidate_colours(args.candidates) if args.choose is not None else None
    with tqdm(total=None, unit="round", desc="colours", dynamic_ncols=True) as bar:

        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.n = done
            bar.refresh()

        if fleet is None:
            model, report = measure_colours_sim(
                args.robots,
                args.seed,
                args.config,
                args.frames,
                args.settle,
                progress=progress,
                candidates=candidates,
                cfg=emulated,
                out=args.run_folder,
            )
        else:
            model, report = measure_colours_fleet(
                fleet,
                args.source,
                args.vision,
                args.world_poses,
                args.host,
                args.seed,
                args.frames,
                args.settle,
                progress=progress,
                candidates=candidates,
                out=args.run_folder,
            )
    if args.choose is not None:
        model, report["choice"] = choose_and_write(model, report, args.choose, args.colours)
    write_colour_model(args.out, model)
    report["written"] = str(args.out)
    if args.json:
        print(json.dumps(report))
    else:
        print(f"measured robots {report['located']} of {report['robots']}, {report['misses']} misses")
        for c, g in enumerate(report["pooled"]):
            print(f"  colour {c}: " + ("not measured" if g is None else f"rg {g['mean']} over {g['n']}"))
        if report["separations"]:
            s = report["separations"][0]
            print(f"closest pair: colours {s['colours']}, {s['sigmas']} sigmas apart")
        if "choice" in report:
            ch = report["choice"]
            worst = ch["chosen_worst"]
            print(
                f"chosen colours {ch['chosen']}: closest pair {worst['colours']}, Bhattacharyya {worst['bhattacharyya']}"
            )
            if "palette_worst" in ch:
                print(f"  (the palette's own closest pair: Bhattacharyya {ch['palette_worst']['bhattacharyya']})")
            print(f"palette written to {args.choose}: set [admin.palette] file = {json.dumps(str(args.choose))}")
        print(f"written to {args.out}: set [admin.vision] colour_model = {json.dumps(str(args.out))}")
        if args.run_folder is not None:
            print(f"run folder: {args.run_folder}  (calibration.json: the measurement's report)")
    return 0 if len(report["located"]) == len(report["robots"]) else 1


def _register_colours(csub) -> None:
    c = csub.add_parser(
        "colours",
        help="how the camera sees each palette colour on each robot: the robots show them (-> colour model file)",
    )
    c.add_argument("--sim", action="store_true", help="on the emulated rig (world, simulated camera, vision)")
    c.add_argument("--fleet", type=Path, default=None, help=FLEET_HELP)
    c.add_argument("--robots", type=int, default=3, help="robots to measure (--sim; default 3)")
    c.add_argument("--config", type=Path, default=None, help="run configuration of the emulated rig (--sim)")
    c.add_argument("--frames", type=int, default=4, help="frames measured per colour (default 4)")
    c.add_argument("--settle", type=float, default=0.3, help="seconds after the robots changed lights (default 0.3)")
    c.add_argument("--out", type=Path, required=True, help="the colour model file to write (JSON)")
    c.add_argument(
        "--run-folder",
        type=Path,
        default=None,
        metavar="DIR",
        help="write the calibration's run folder here (empty or new), as delay and yaw --out do: the files a run "
        "on the same rig writes (log.bin, camera/, video.avi, summary.json, ...) and calibration.json, its report",
    )
    c.add_argument(
        "--choose",
        type=Path,
        default=None,
        metavar="PALETTE",
        help="show --candidates colours instead, choose the best separated as the palette and write it here "
        "(JSON; [admin.palette] file), --out the chosen colours' model",
    )
    c.add_argument(
        "--candidates", type=int, default=12, help="--choose: hues measured, evenly spaced from red (default 12)"
    )
    c.add_argument("--colours", type=int, default=None, help="--choose: colours chosen (default: the palette's)")
    c.add_argument("--seed", type=int, default=0)
    add_rig_arguments(c)
    c.add_argument("--json", action="store_true")
    c.set_defaults(handler=colours_command)


def camera_command(args) -> int:
    """``flock calibrate camera``."""
    import dataclasses

    from administrator.sources import read_image
    from deploy.calibrate.camera import calibrate_camera, calibrate_camera_sim, load_markers, write_calibration
    from shared.config import from_mapping, read_toml
    from sim.camera.board import BoardSpec
    from sim.camera.config import RenderConfig

    try:
        sx, sy = (int(v) for v in args.squares.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--squares {args.squares!r}: expected COLUMNSxROWS, e.g. 10x7") from None
    spec = BoardSpec(sx, sy, args.square_m, args.marker_m, args.dictionary)
    floor_board = None
    if args.floor_board is not None:
        try:
            floor_board = tuple(float(v) for v in args.floor_board.split(","))
        except ValueError:
            floor_board = ()
        if len(floor_board) != 3:
            raise ConfigError(f"--floor-board {args.floor_board!r}: expected X_M,Y_M,ANGLE_DEG")
    if args.print is not None:
        from deploy.calibrate.camera import print_targets
        from sim.camera.board import default_floor_markers

        markers = load_markers(args.markers)[1] if args.markers is not None else default_floor_markers()
        files = print_targets(args.print, spec, markers, args.dpi)
        print(f"wrote {len(files)} files to {args.print}: board.png, {len(markers)} floor markers, markers.toml")
        return 0
    if args.sim:
        data: dict = {}
        if args.config is not None:
            data = read_toml(args.config)
        render = from_mapping(RenderConfig, data.get("render", {}), prefix="render.")
        lens = render.lens
        if args.barrel is not None:
            lens = dataclasses.replace(lens, model="pinhole", k1=-args.barrel / 100.0 / _corner_radius2(render))
        if args.roll is not None:
            lens = dataclasses.replace(lens, roll_deg=args.roll)
        render = dataclasses.replace(render, lens=lens)
        admin, report = calibrate_camera_sim(render, args.views, args.seed, args.model, spec, floor_board=floor_board)
    else:
        if (args.markers is None and floor_board is None) or not (args.source or (args.board and args.floor)):
            raise ConfigError(
                "flock calibrate camera: --sim, or --board IMAGE... --floor IMAGE... --markers FILE, "
                "or --source SPEC --markers FILE (--floor-board X,Y,ANGLE for the board on the floor)"
            )
        markers = []
        if args.markers is not None:
            dictionary, markers = load_markers(args.markers)
            spec = dataclasses.replace(spec, dictionary=dictionary)
        boards = [read_image(p) for p in args.board]
        floors = [read_image(p) for p in args.floor]
        if args.source:
            from administrator.config import load_admin_config
            from deploy.calibrate.camera import frames_from_source
            from deploy.fleet.vision import open_source

            if args.source.startswith("world"):
                raise ConfigError("flock calibrate camera --source world: use --sim for the simulated camera")
            with open_source(args.source, load_admin_config(args.vision), None) as source:
                seen, floor = frames_from_source(source, spec, markers, args.views, args.seconds)
            boards += seen
            floors = floors or floor
        admin, report = calibrate_camera(boards, floors, spec, markers, args.model, floor_board)
    write_calibration(args.out, admin)
    report["written"] = str(args.out)
    if args.json:
        print(json.dumps(report))
        return 0
    k = report["camera_matrix"]
    print(
        f"lens ({report['lens_model']}) from {report['views']} board views of {report['board_frames']}, "
        f"{report['corners']} corners: reprojection {report['reprojection_rms_px']:.3f} px rms"
    )
    print(f"  focal {k[0][0]:.1f} x {k[1][1]:.1f} px, principal point ({k[0][2]:.1f}, {k[1][2]:.1f}) px")
    print("  distortion " + ", ".join(f"{v:+.5f}" for v in report["distortion"]))
    r = report["plane_residual_mm"]
    print(
        f"arena plane from {len(report['markers_seen'])} floor markers"
        + (f" and {report['floor_board_corners']} board corners" if report["floor_board_corners"] else "")
        + f": residual median {r['median']:.2f} mm, "
        f"max {r['max']:.2f} mm; camera {report['camera_height_m']:.3f} m above it"
    )
    for name, e in report.get("arena_error", {}).items():
        print(
            f"  robots in the arena, {name:>21}: median {e['median_mm']:5.2f} mm, p95 {e['p95_mm']:5.2f} mm, "
            f"heading p95 {e['heading_p95_deg']:.2f} deg ({e['found']}/{e['truth']} found)"
        )
    print(f"written to {args.out}: its [admin.calibration] and [admin.vision] keys go into vision's configuration")
    return 0


def _corner_radius2(render) -> float:
    """The image corner's squared normalised radius for the simulated camera (``--barrel``)."""
    sc, s = render.scene, render.sensor
    f = render.lens.focal_px or sc.camera_height_px
    cx, cy = sc.principal_point_px
    return max(((x - cx) ** 2 + (y - cy) ** 2) / f**2 for x in (0, s.width_px - 1) for y in (0, s.height_px - 1))


def _register_camera(csub) -> None:
    c = csub.add_parser(
        "camera",
        help="the lens (ChArUco board views) and the arena's plane (floor markers) -> [admin.calibration]",
    )
    c.add_argument("--sim", action="store_true", help="on the emulated rig's simulated camera, through its lens")
    c.add_argument("--config", type=Path, default=None, help="TOML whose [render] (with [render.lens]) is the camera")
    c.add_argument("--barrel", type=float, default=None, help="--sim: barrel distortion at the image corner, %%")
    c.add_argument("--roll", type=float, default=None, help="--sim: the camera's roll about its axis, degrees")
    c.add_argument(
        "--views", type=int, default=16, help="board views rendered (--sim) or kept from --source (default 16)"
    )
    c.add_argument(
        "--source",
        default=None,
        help="frames while the board moves under the camera: daheng, harvesters, camera:INDEX, video:PATH, replay:DIR",
    )
    c.add_argument("--seconds", type=float, default=120.0, help="--source: the longest it watches (default 120)")
    c.add_argument("--vision", type=Path, default=None, help="--source: TOML with the [admin] table (camera settings)")
    c.add_argument("--board", nargs="*", default=[], help="images of the ChArUco board, tilted, over the whole view")
    c.add_argument("--floor", nargs="*", default=[], help="images of the floor markers")
    c.add_argument("--markers", type=Path, default=None, help="TOML: dictionary and [[markers]] id, x_m, y_m, side_m")
    c.add_argument(
        "--floor-board",
        default=None,
        metavar="X_M,Y_M,ANGLE_DEG",
        help="the board also lies face up in the floor frames: its printed top-left corner at arena (X, Y), "
        "its top edge ANGLE degrees counter-clockwise from +x (--floor-board=-0.3,0.5,10 for a negative X)",
    )
    c.add_argument("--squares", default="10x7", help="the board's squares, COLUMNSxROWS (default 10x7)")
    c.add_argument("--square-m", type=float, default=0.1, help="a square's side, m (default 0.1)")
    c.add_argument("--marker-m", type=float, default=0.075, help="a board marker's side, m (default 0.075)")
    c.add_argument("--dictionary", default="DICT_4X4_100", help="the board's ArUco dictionary (default DICT_4X4_100)")
    c.add_argument("--model", choices=("pinhole", "fisheye"), default="pinhole", help="lens model (default pinhole)")
    c.add_argument("--out", type=Path, default=Path("camera-calibration.toml"), help="the calibration file to write")
    c.add_argument(
        "--print",
        type=Path,
        default=None,
        metavar="DIR",
        help="write the printable board, floor markers (--markers' or 15 over the view) and markers.toml; no calibration",
    )
    c.add_argument("--dpi", type=int, default=150, help="--print: resolution of the images (default 150)")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--json", action="store_true")
    c.set_defaults(handler=camera_command)
