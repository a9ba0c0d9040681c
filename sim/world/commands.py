"""``flock world``: the simulated world process (emulated BOLTs behind spherov2's TCP protocol)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("world", help="run the simulated world: N emulated Sphero BOLTs spherov2 can drive")
    p.add_argument("--config", type=Path, default=None, help="TOML file with a [world] table")
    p.add_argument("--robots", type=int, default=None, help="number of emulated BOLTs")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default=None)
    p.add_argument("--frame-period", type=float, default=None, help="seconds per frame")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--tcp-port", type=int, default=None, help="spherov2 TCP relay port (0: any free)")
    p.add_argument("--control", default=None, help="ZeroMQ control endpoint to bind")
    p.add_argument("--poses", default=None, help="ZeroMQ poses endpoint to bind")
    p.set_defaults(handler=_world)


def _world(args: argparse.Namespace) -> int:
    from shared.config import from_mapping
    from sim.world.config import WorldConfig
    from sim.world.server import run_world

    data: dict = {}
    if args.config is not None:
        from shared.config import read_toml

        data = read_toml(args.config).get("world", {})
    base = dict(data)  # validated once, after the command line's overrides
    for key, value in (
        ("robots", args.robots),
        ("clock", args.clock),
        ("frame_period_s", args.frame_period),
        ("seed", args.seed),
        ("tcp_port", args.tcp_port),
        ("control", args.control),
        ("poses", args.poses),
    ):
        if value is not None:
            base[key] = value
    cfg = from_mapping(WorldConfig, base, prefix="world.")

    def ready(info: dict) -> None:
        # One JSON line on stdout: how a parent learns the endpoints (ports were picked free).
        print(json.dumps(info), flush=True)

    return run_world(cfg, ready)
