"""``flock campaign``: the command line of a campaign on the emulated rig (``--sim``,
:mod:`deploy.campaign.emulated`; also ``--fleet`` of a fleet whose adapters are the emulated
world's relay) or on a fleet's robots (``--fleet``, :mod:`deploy.campaign.fleet`)."""

from __future__ import annotations

import json
from pathlib import Path

from shared.errors import ConfigError, InputError


def campaign_command(args) -> int:
    """``flock campaign`` (see :func:`register`)."""
    from deploy.campaign.emulated import run_campaign
    from deploy.campaign.grid import CampaignSpec, run_config
    from shared.progress import bar, set_done
    from sim.sweep import parse_axis

    if args.sim == (args.fleet is not None):
        raise ConfigError("flock campaign: give exactly one of --sim (the emulated rig) and --fleet FLEET")
    emulated = _emulated_fleet(args)
    if args.fleet is not None and emulated is None:
        return _fleet_campaign(args)
    robots = args.robots if emulated is None else emulated[0].run.robots
    if robots < 2:
        raise InputError(f"--robots {robots}: a flock needs at least 2 robots")
    text = ""
    if emulated is not None:
        # the fleet resolved as the short form: each run's [run] then takes the point's gains,
        # the repeat's seed and the campaign's duration, as any --sim campaign's
        text = emulated[1]
    elif args.config is not None:
        try:
            text = Path(args.config).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ConfigError(f"{args.config}: no such configuration file") from None
    spec = CampaignSpec(
        parse_axis("--k-att", args.k_att),
        parse_axis("--k-par", args.k_par),
        args.repeats,
        args.duration,
        robots,
        args.seed,
        args.sim_repeats,
        text,
        args.video,
    )
    run_config(spec, 0, 0, 0)  # configuration errors now, not after the first run
    with bar(len(spec.runs()), "campaign", unit="run") as line:

        def progress(done: int, total: int, what: str) -> None:
            line.set_postfix_str(what, refresh=False)
            set_done(line, done)

        report = run_campaign(spec, args.out, progress)
    return _print_report(report, args)


def _emulated_fleet(args):
    """The emulated rig's configuration and the campaign's text of it
    (:func:`deploy.campaign.grid.emulated_campaign_config`) when the campaign's fleet
    (``--fleet``, or the fleet ``--config`` names or holds) is the emulated rig described as a
    fleet (its adapters ``relay = "world"``), else ``None``: such a campaign runs as ``--sim``
    does, with the fleet's robots, palette, arena and loop. ``--sim`` with a real fleet's file
    is refused, as are a real rig's options with an emulated fleet."""
    from deploy.campaign.grid import emulated_campaign_config
    from deploy.run.config import configured_fleet

    if args.fleet is not None:
        if not Path(args.fleet).exists():
            return None  # check_rig names what is missing
        path, overrides = (args.fleet, None) if args.config is None else (args.config, {"fleet": str(args.fleet)})
    elif args.config is not None and Path(args.config).exists():
        path, overrides = args.config, None
    else:
        return None
    emulated = emulated_campaign_config(path, overrides)
    if emulated is None and args.sim and configured_fleet(path, overrides) is not None:
        raise ConfigError(
            f"--sim --config {path}: its fleet's robots are real (a relay other than 'world'): "
            "run the campaign on them with --fleet"
        )
    if emulated is not None and args.fleet is not None:
        for option, value in (
            ("--source", args.source),
            ("--vision", args.vision),
            ("--world-control", args.world_control),
            ("--world-poses", args.world_poses),
        ):
            if value is not None:
                raise ConfigError(
                    f"{option}: {args.fleet}'s robots are the emulated world's (relay = 'world'): "
                    "the campaign runs on the emulated rig, its own camera and world"
                )
    return emulated


def _print_report(report: dict, args) -> int:
    if args.json:
        print(json.dumps(report))
    else:
        print(
            f"image MSE {report['mse']:.2f} %, phase agreement {100 * report['phase_agreement']:.0f} % over "
            f"{len(report['points'])} points ({report['runs']} runs; simulated tau = {report['tau_tu']:g})"
        )
        print(f"figure: {Path(args.out) / 'comparison.png'}")
    return 0


def _fleet_campaign(args) -> int:
    from deploy.campaign.fleet import check_rig, run_fleet_campaign
    from deploy.campaign.grid import CampaignSpec
    from deploy.fleet.plan import load_fleet
    from shared.progress import bar, set_done
    from sim.sweep import parse_axis

    rig = check_rig(args)
    fleet = load_fleet(rig.fleet_path)
    if len(fleet.robots) < 2:
        raise InputError(f"{rig.fleet_path}: a flock needs at least 2 robots")
    # the campaign is its fleet and its rig: a changed fleet file or source is another campaign
    text = json.dumps(
        {
            "fleet": rig.fleet_path.read_text(encoding="utf-8"),
            "source": rig.source,
            "vision": None if rig.vision is None else Path(rig.vision).read_text(encoding="utf-8"),
            **({} if rig.config is None else {"config": rig.config.read_text(encoding="utf-8")}),
            "tau_tu": rig.tau_tu,
        }
    )
    spec = CampaignSpec(
        parse_axis("--k-att", args.k_att),
        parse_axis("--k-par", args.k_par),
        args.repeats,
        args.duration,
        len(fleet.robots),
        args.seed,
        args.sim_repeats,
        text,
    )
    with bar(len(spec.runs()), "campaign", unit="run") as line:

        def progress(done: int, total: int, what: str) -> None:
            line.set_postfix_str(what, refresh=False)
            set_done(line, done)

        def ask(prompt: str) -> str:
            line.clear()
            return input(prompt)

        report = run_fleet_campaign(spec, rig, args.out, progress, ask)
    return _print_report(report, args)


def register(sub) -> None:
    p = sub.add_parser(
        "campaign",
        help="the closed loop over a gain grid; the experimental phase diagram compared with the simulated one",
    )
    p.add_argument("--k-att", default="0.05:0.25:3", help="LO:HI:N or one value (default 0.05:0.25:3)")
    p.add_argument("--k-par", default="0.04:0.24:3", help="LO:HI:N or one value (default 0.04:0.24:3)")
    p.add_argument("--repeats", type=int, default=5, help="runs per point (default 5, as the paper)")
    p.add_argument("--duration", type=float, default=240.0, help="scene seconds per run (default 240, as the paper)")
    p.add_argument("--robots", type=int, default=10, help="robots (default 10)")
    p.add_argument("--seed", type=int, default=0, help="repeat r starts from seed + r")
    p.add_argument("--sim-repeats", type=int, default=10, help="simulated runs per point (default 10)")
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="run configuration TOML (as flock run --config; with a --fleet of real robots its tables, "
        "[live] among them, apply to every run, as flock run --config C --fleet F)",
    )
    p.add_argument("--video", action="store_true", help="keep each run's video and recorded frames")
    p.add_argument("--sim", action="store_true", help="on the emulated rig (world, simulated camera, vision)")
    f = p.add_argument_group("a fleet's campaign (--fleet FLEET): its robots, host agents, a camera")
    f.add_argument(
        "--fleet",
        type=Path,
        default=None,
        help="fleet file: run on its robots (a fleet of relay = 'world' adapters is the emulated rig: "
        "the campaign runs as --sim with its robots, palette, arena and loop)",
    )
    f.add_argument("--source", default=None, help="frame source of the administrator (as flock loop admin --source)")
    f.add_argument("--vision", type=Path, default=None, help="TOML with the [admin] table for vision")
    f.add_argument("--world-control", default=None, help="an emulated world: repositions its robots between runs")
    f.add_argument("--world-poses", default=None, help="the emulated world's snapshots (--source world)")
    f.add_argument("--no-pause", action="store_true", help="do not wait for the robots to be repositioned")
    f.add_argument(
        "--tau",
        type=float,
        default=2.4,
        help="the rig's delay in a/U for the simulated diagram (flock calibrate delay; default 2.4)",
    )
    p.add_argument("--out", type=Path, required=True, help="campaign folder (reused to resume)")
    p.add_argument("--json", action="store_true", help="print the comparison as JSON")
    p.set_defaults(handler=campaign_command)
