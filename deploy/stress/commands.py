"""Stress commands: ``flock faults``, ``flock fuzz``, ``flock soak``. Handlers import what they
need themselves (``flock --help`` stays fast)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    f = sub.add_parser("faults", help="fault scenarios on real processes: detect, stop, recover times")
    f.add_argument("--hosts", type=int, default=2)
    f.add_argument("--robots-per-host", type=int, default=2)
    f.add_argument("--only", action="append", default=None, help="scenario name (repeatable)")
    f.add_argument("--loopback", action="store_true", help="no network namespaces (partition is skipped)")
    f.add_argument("--json", action="store_true")
    f.set_defaults(handler=_faults)

    z = sub.add_parser("fuzz", help="fuzz every message decoder and the fleet loader (hypothesis)")
    z.add_argument("--cases", type=int, default=100_000, help="total cases over all targets")
    z.add_argument("--seed", type=int, default=0)
    z.add_argument("--json", action="store_true")
    z.set_defaults(handler=_fuzz)

    s = sub.add_parser("soak", help="the closed loop for minutes with random kills and restarts")
    s.add_argument("--minutes", type=float, default=10.0)
    s.add_argument("--hosts", type=int, default=2)
    s.add_argument("--robots-per-host", type=int, default=3)
    s.add_argument("--kill-every", type=float, default=20.0, help="mean seconds between kills")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--loopback", action="store_true")
    s.add_argument("--json", action="store_true")
    s.set_defaults(handler=_soak)


def _faults(args) -> int:
    from deploy.stress.faults import main

    return main(args)


def _fuzz(args) -> int:
    from deploy.stress.fuzz import main

    return main(args)


def _soak(args) -> int:
    from deploy.stress.soak import main

    return main(args)
