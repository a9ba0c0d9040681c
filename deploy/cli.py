"""The ``flock`` command: one entry point, subcommands contributed by each package.

Each module in ``COMMAND_MODULES`` has ``register(subparsers)`` adding its subcommands, each
with a ``handler(args) -> int``. Handlers import their heavy dependencies themselves, so
``flock --help`` stays fast. A :class:`~shared.errors.VisflockError` becomes a one-line
message on stderr and exit status 2. ``-v``/``-q`` set the level of the log records on stderr
(:mod:`shared.logs`; a process ``flock run`` started takes its level and name from the run).
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import importlib.metadata
import json
import os
import sys

from shared.errors import VisflockError
from shared.lifetime import adopt_lifetime
from shared.logs import PROCESS_ENV, configure, env_level, level_of

COMMAND_MODULES = (
    "deploy.cli",
    "sim.commands",
    "sim.world.commands",
    "administrator.commands",
    "pyrobot.commands",
    "deploy.fleet.commands",
    "deploy.stress.commands",
    "deploy.run.commands",
    "deploy.bench.commands",  # after administrator.commands and deploy.fleet.commands: joins their groups
    "deploy.campaign.commands",
    "deploy.calibrate.commands",
)


def subcommands(sub: argparse._SubParsersAction, group: str) -> argparse._SubParsersAction:
    """The subcommands of the group ``group`` (``flock admin``, ``flock loop``) another module
    registered on ``sub`` already, for adding one to it from a package that group's own
    package may not import (``flock admin bench`` needs the simulated camera)."""
    try:
        parser = sub.choices[group]
    except KeyError:
        raise LookupError(f"flock {group}: not registered (yet): check the order of COMMAND_MODULES") from None
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action
    raise LookupError(f"flock {group} has no subcommands")


def _json_list(text: str) -> list:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not valid JSON ({exc.msg} at {exc.pos})") from None
    if not isinstance(value, list):
        raise argparse.ArgumentTypeError("expected a JSON list")
    return value


def _point(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y, got {text!r}") from None
    return x, y


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("panorama", help="one observer's exact binary panorama of a scene")
    p.add_argument("--positions", type=_json_list, required=True, help="JSON list of [x, y]")
    p.add_argument("--headings", type=_json_list, required=True, help="JSON list of radians")
    p.add_argument("--observer", type=int, required=True, help="index of the observer")
    p.add_argument("--radius", type=float, default=1.0, help="disc radius a (default 1)")
    p.add_argument("--anchor", type=_point, default=None, help="anchor centre X,Y")
    p.add_argument("--anchor-radius", type=float, default=1.0, help="anchor disc radius")
    p.add_argument("--json", action="store_true", help="print JSON (the only output format)")
    p.set_defaults(handler=_panorama)
    w = sub.add_parser(
        "warm",
        help="compile every kernel a first command calls (simulator, vision, worker) into the disk cache, "
        "one process per core; make does it at install",
    )
    w.add_argument(
        "--only",
        action="append",
        metavar="FAMILY",
        help="warm only this family (simulator, vision, worker); repeatable",
    )
    w.add_argument("--json", action="store_true", help="print each family's wall time and compiled kernels as JSON")
    w.set_defaults(handler=_warm)


def _warm(args: argparse.Namespace) -> int:
    from deploy.warm import FAMILIES, warm
    from shared.compile import cache_root
    from shared.errors import InputError
    from shared.progress import activity

    if args.only and (bad := [f for f in args.only if f not in FAMILIES]):
        raise InputError(f"--only {bad[0]}: expected one of {', '.join(FAMILIES)}")
    with activity("compiling kernels (first install only, cached after)"):
        done = warm(args.only)
    if args.json:
        print(json.dumps(done, indent=2))
    for name, got in done.items():
        what = f"compiled {len(got['compiled'])} kernels" if got["compiled"] else "already compiled"
        print(f"{name}: {what}, {got['s']:.1f} s", file=sys.stderr)
    print(f"kernel cache: {cache_root()}", file=sys.stderr)
    return 0


def _panorama(args: argparse.Namespace) -> int:
    from shared.errors import InputError
    from shared.panorama import compute_panoramas

    n = len(args.positions)
    if not 0 <= args.observer < n:
        raise InputError(f"--observer {args.observer}: must be in [0, {n - 1}]")
    pans = compute_panoramas(
        args.positions, args.headings, radius=args.radius, anchor=args.anchor, anchor_radius=args.anchor_radius
    )
    print(json.dumps(pans[args.observer].to_json(args.radius)))
    return 0


class FlockParser(argparse.ArgumentParser):
    """argparse, with a mistyped flag reported as itself under its own subcommand's usage.

    Plain argparse reports ``--k-parr`` as "the following arguments are required: --k-par"
    (the required check runs first), and an unknown flag of a subcommand under the top-level
    usage. An unknown command lists only the commands ``--help`` shows. Subcommands inherit this
    class (``add_subparsers`` uses the parent's class)."""

    def _check_value(self, action, value):
        # an unknown command is answered with the commands --help lists: the internal ones,
        # registered without a help line (flock run-admin, run-camera), stay out of sight
        if isinstance(action, argparse._SubParsersAction) and value not in action.choices:
            shown = [c.dest for c in action._choices_actions] or list(action.choices)
            raise argparse.ArgumentError(
                action, f"invalid choice: {value!r} (choose from " + ", ".join(repr(c) for c in shown) + ")"
            )
        super()._check_value(action, value)

    def parse_known_args(self, args=None, namespace=None):
        if self._subparsers is None and args is not None:
            self._refuse_unknown_flags(list(args))
        return super().parse_known_args(args, namespace)

    def _refuse_unknown_flags(self, args: list[str]) -> None:
        known = [o for action in self._actions for o in action.option_strings]
        for arg in args:
            if arg == "--":
                return
            if not arg.startswith("--") or len(arg) == 2:
                continue
            flag = arg.split("=", 1)[0]
            if flag in known or any(o.startswith(flag) for o in known):  # argparse takes abbreviations
                continue
            near = difflib.get_close_matches(flag, known, n=1, cutoff=0.75)
            self.error(f"unrecognized argument {flag}" + (f" (did you mean {near[0]}?)" if near else ""))


def version() -> str:
    try:
        return importlib.metadata.version("visflock")
    except importlib.metadata.PackageNotFoundError:  # a checkout that was never installed
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = FlockParser(prog="flock", description="visflock: visual collective behaviour on robots")
    parser.add_argument("--version", action="version", version=f"%(prog)s {version()}")
    parser.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0,
        help="more log records on stderr than its warnings: -v info, -vv debug (flock run: -v "
        "debug, in its run.log too)",
    )
    parser.add_argument(
        "-q",
        "--quiet",
        action="count",
        default=0,
        help="fewer: -q errors only, -qq none (flock run: -q its warnings, progress and end only)",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    adopt_lifetime()  # a child of flock run: die with it, at the priority it gave
    parser = build_parser()
    args = parser.parse_args(argv)
    args.verbosity = args.verbose - args.quiet
    # a process flock run started logs at the level and under the name the run gave it
    # (its stderr becomes the run's run.log); any other command logs warnings to stderr
    level = env_level()
    configure(
        os.environ.get(PROCESS_ENV) or f"flock-{args.command}", level if level is not None else level_of(args.verbosity)
    )
    try:
        return int(args.handler(args) or 0)
    except VisflockError as exc:
        print(f"flock: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("flock: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
