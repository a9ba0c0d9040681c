"""``flock sim ...``: simulated runs of the visual model."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from shared.errors import InputError


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def _model_overrides(pairs: list[str]) -> dict[str, object]:
    """``KEY=VALUE`` pairs (``--set att_distance_power=1``) parsed as TOML values."""
    import tomllib

    out: dict[str, object] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise InputError(f"--set {pair!r}: expected KEY=VALUE")
        try:
            out[key.strip()] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = value
    return out


def add_model_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by every command that builds model parameters."""
    from shared.model.params import DEFAULT_INTERPRETATION, INTERPRETATIONS, VARIANTS

    p.add_argument("--variant", default="supplemented", choices=VARIANTS,
                   help="which of the paper's panels (default: supplemented)")
    p.add_argument("--interpretation", default=DEFAULT_INTERPRETATION, choices=sorted(INTERPRETATIONS),
                   help=f"reading of the paper's equations (default: {DEFAULT_INTERPRETATION})")
    p.add_argument("--tau", type=_finite, default=None, help="delay tau in a/U (supplemented: 2.4)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override any model parameter (see docs/model.md), repeatable")


def build_params(args: argparse.Namespace, k_att: float | None = None, k_par: float | None = None):
    from shared.model.params import interpretation, with_variant

    params = interpretation(args.interpretation)
    params = with_variant(params, args.variant, delay_tu=args.tau)
    gains = {}
    if k_att is not None:
        gains["k_att"] = k_att
    if k_par is not None:
        gains["k_par"] = k_par
    return params.replace(**gains, **_model_overrides(args.overrides))


def register(sub: argparse._SubParsersAction) -> None:
    sim = sub.add_parser("sim", help="simulate the visual model")
    ssub = sim.add_subparsers(dest="sim_command", required=True, metavar="SUBCOMMAND")

    p = ssub.add_parser("run", help="one simulation, written to a run folder")
    p.add_argument("--k-att", type=_finite, required=True, help="attraction gain")
    p.add_argument("--k-par", type=_finite, required=True, help="alignment gain")
    p.add_argument("--time", type=_finite, default=5000.0, help="duration in a/U (default 5000)")
    p.add_argument("--window", type=_finite, default=None,
                   help="averaging window at the end, a/U (default min(1000, time / 2))")
    p.add_argument("--dt", type=_finite, default=0.1, help="time step in a/U (default 0.1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the run's generator")
    p.add_argument("--robots", type=int, default=10, help="number of agents N (default 10)")
    add_model_arguments(p)
    p.add_argument("--out", type=Path, required=True, help="run folder to write")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(handler=_run)
    from sim.camera.commands import register_render
    register_render(ssub)


def _run(args: argparse.Namespace) -> int:
    from shared.errors import ConfigError
    from sim.config import SimConfig
    from sim.run import run_to_folder

    if args.time <= 0:
        raise InputError(f"--time {args.time:g}: must be > 0")
    if args.dt <= 0:
        raise InputError(f"--dt {args.dt:g}: must be > 0")
    if args.robots < 1:
        raise InputError(f"--robots {args.robots}: must be >= 1")
    window = args.window if args.window is not None else min(1000.0, args.time / 2)
    if window <= 0 or window > args.time:
        raise InputError(f"--window {window:g}: must be > 0 and at most --time {args.time:g}")
    params = build_params(args, args.k_att, args.k_par)
    sample = max(args.dt, round(1.0 / args.dt) * args.dt) if args.dt < 1 else args.dt
    try:
        cfg = SimConfig(n_agents=args.robots, dt_tu=args.dt, duration_tu=args.time, window_tu=window,
                        sample_every_tu=sample)
        params.delay_steps(args.dt)
    except ConfigError as exc:
        raise InputError(str(exc).replace("duration_tu", "--time").replace("window_tu", "--window")
                         .replace("dt_tu", "--dt").replace("delay_tu", "--tau")) from None
    labels = {"variant": args.variant, "interpretation": args.interpretation}
    summary = run_to_folder(params, cfg, args.seed, args.out, labels, show_progress=sys.stderr.isatty())
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{summary['phase']}: P={summary['P']:.3f} M={summary['M']:.3f} O={summary['O']:.3f} "
              f"collisions={summary['collisions']:.1%}  -> {args.out}")
    return 0
