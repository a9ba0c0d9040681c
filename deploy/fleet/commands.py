"""Fleet commands: ``flock deploy ...``, ``flock host``, ``flock relay``, ``flock loop admin``.
Handlers import what they need themselves (``flock --help`` stays fast)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _print(obj, as_json: bool, text: str | None = None) -> None:
    print(json.dumps(obj, indent=2) if as_json or text is None else text)


def register(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser("relay", help="one Bluetooth adapter's robots behind spherov2's TCP relay protocol")
    r.add_argument("--adapter", required=True, help="BlueZ adapter (hci0, hci1, ...)")
    r.add_argument("--port", type=int, required=True, help="TCP port workers connect to (0: any free one)")
    r.add_argument("--bind", default="127.0.0.1", help="address to listen on (default 127.0.0.1; 0.0.0.0: all)")
    r.add_argument("--max-links", type=int, default=None, help="robots on this adapter at once (default 7)")
    r.add_argument(
        "--world",
        default=None,
        metavar="HOST:PORT",
        help="emulated radio: the robots of the simulated world's link endpoint, through bleak's "
        "front end on an emulated backend (fault tests; default: BlueZ)",
    )
    r.add_argument(
        "--world-control",
        default=None,
        metavar="ENDPOINT",
        help="with --world: the world's control endpoint, for releasing a robot bleak could not disconnect",
    )
    r.set_defaults(handler=_relay)
    d = sub.add_parser("deploy", help="fleets over Bluetooth hosts: plan, keys, up/down/status, units")
    dsub = d.add_subparsers(dest="deploy_command", required=True, metavar="ACTION")
    p = dsub.add_parser("plan", help="which robot runs on which host and adapter")
    p.add_argument("fleet", type=Path)
    p.add_argument("--per-adapter", type=int, default=None, help="robots per adapter (default: limits.per_adapter, 6)")
    p.add_argument("--camera-host", type=int, default=None, help="robots on the camera host (default 5)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_plan)
    p = dsub.add_parser("keys", help="CurveZMQ certificates for the administrator, every worker and host agent")
    p.add_argument("fleet", type=Path)
    p.add_argument("--force", action="store_true", help="make new keys even where keys exist")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_keys)
    p = dsub.add_parser("live-token", help="the live view's access token, derived from the fleet's administrator key")
    p.add_argument("fleet", type=Path)
    p.add_argument("--out", type=Path, required=True, help="file to write it to (mode 0600), for [live] token_file")
    p.set_defaults(handler=_live_token)
    for op, text in (
        ("up", "start the fleet's host agents (and administrator) over SSH"),
        ("down", "stop them (every worker stops its robot)"),
        ("status", "what runs where"),
    ):
        p = dsub.add_parser(op, help=text)
        p.add_argument("fleet", type=Path)
        p.add_argument("--host", action="append", default=None, help="only this host (repeatable)")
        p.add_argument("--json", action="store_true")
        p.set_defaults(handler=_remote, op=op)
    p = dsub.add_parser("units", help="render the systemd units for a host")
    p.add_argument("fleet", type=Path)
    p.add_argument("--host", required=True)
    p.add_argument("--out", type=Path, required=True)
    p.set_defaults(handler=_units)

    h = sub.add_parser("host", help="the host agent: run this host's workers, restart them, report health")
    h.add_argument("fleet", type=Path)
    h.add_argument("--name", required=True, help="this host's name in the fleet file")
    h.add_argument(
        "--state-dir", type=Path, default=None, help="status, worker configs, logs (default: host.state_dir)"
    )
    h.add_argument("--keys", type=Path, default=None, help="key directory (default: the fleet's)")
    h.add_argument("--status", action="store_true", help="print the running agent's status and exit")
    h.add_argument("--stop", action="store_true", help="stop the running agent (SIGTERM) and wait")
    h.add_argument(
        "--world-control",
        default=None,
        metavar="ENDPOINT",
        help="the robots are the emulated world's: release a dead worker's robot through "
        "the world's disconnect request (default: BlueZ over D-Bus)",
    )
    h.add_argument("--json", action="store_true")
    h.set_defaults(handler=_host)

    lp = sub.add_parser(
        "loop",
        help="a fleet's closed loop: its administrator (through vision on a camera, or on the "
        "emulated world's true poses); latency and scale benchmarks",
    )
    lsub = lp.add_subparsers(dest="loop_command", required=True, metavar="ACTION")
    p = lsub.add_parser(
        "admin",
        help="a fleet's administrator: on a camera through vision (--source), or on the simulated world's true poses",
    )
    p.add_argument("fleet", type=Path)
    p.add_argument(
        "--source",
        default=None,
        help="frames through vision: world (the emulated world drawn by the simulated camera), "
        "daheng, harvesters, camera:INDEX, video:PATH, replay:DIR (default: the world's true poses)",
    )
    p.add_argument("--vision", type=Path, default=None, help="TOML with the [admin] table: camera, vision, calibration")
    p.add_argument("--world-control", default=None, help="the emulated world's control endpoint")
    p.add_argument("--world-poses", default=None, help="the emulated world's snapshot stream")
    p.add_argument(
        "--write-yaw",
        type=Path,
        default=None,
        metavar="FLEET_FILE",
        help="on exit, write every yaw offset the workers measured into this fleet file",
    )
    p.add_argument(
        "--series",
        type=Path,
        default=None,
        metavar="CSV",
        help="write every frame's P, M, O and contacts (perceived poses) to this CSV file",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="(started by flock run --fleet) with --source: write the run log, recorded frames and "
        "video into the run folder DIR prepared by flock run (its config.toml)",
    )
    p.add_argument("--keys", type=Path, default=None, help="key directory (default: the fleet's)")
    p.add_argument("--stats-s", type=float, default=1.0)
    p.add_argument("--duration", type=float, default=None, help="seconds (default: until SIGTERM)")
    p.set_defaults(handler=_loop_admin)


# ---------------------------------------------------------------------------------------------


def _plan(args) -> int:
    from deploy.fleet.plan import format_plan, load_fleet, plan

    fleet = load_fleet(args.fleet)
    p = plan(fleet, args.per_adapter, args.camera_host)
    _print(p.to_json(), args.json, format_plan(fleet, p))
    return 0


def _keys(args) -> int:
    from deploy.fleet.plan import load_fleet
    from deploy.keys import make_keys

    fleet = load_fleet(args.fleet)
    made = make_keys(fleet, overwrite=args.force)
    report = {
        "directory": str(fleet.keys_dir),
        "made": [n for n, m in made if m],
        "kept": [n for n, m in made if not m],
    }
    _print(
        report,
        args.json,
        f"{fleet.keys_dir}: made {len(report['made'])} key pairs, kept {len(report['kept'])} (secrets mode 0600)",
    )
    return 0


def _live_token(args) -> int:
    """The token whoever holds the fleet's credentials (its administrator key) can derive:
    written where ``[live] token_file`` points, readable by its owner only."""
    import os

    from administrator.live import fleet_token
    from deploy.fleet.plan import load_fleet
    from deploy.keys import ADMIN
    from shared.curve import load_secret, secret_path

    fleet = load_fleet(args.fleet)
    _, secret = load_secret(secret_path(fleet.keys_dir, ADMIN))
    fd = os.open(args.out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(fleet_token(secret) + "\n")
    os.chmod(args.out, 0o600)
    print(f"{args.out}: the live view's token (set [live] token_file = {str(args.out)!r})")
    return 0


def _remote(args) -> int:
    from deploy.fleet.plan import load_fleet
    from deploy.fleet.remote import fleet_op

    fleet = load_fleet(args.fleet)
    out = fleet_op(fleet, args.fleet, args.op, args.host)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for r in out:
            if "error" in r:
                print(f"{r['host']}: ERROR {r['error']}")
            elif args.op == "status":
                ws = r.get("workers", [])
                line = ", ".join(f"#{w['robot']} {w['state']} (restarts {w['restarts']})" for w in ws)
                print(f"{r['host']}: {'up' if r.get('alive') else 'DOWN'} pid {r.get('pid', '-')}: {line}")
            else:
                print(f"{r['host']}: {json.dumps({k: v for k, v in r.items() if k != 'host'})}")
    failed = any("error" in r for r in out) or (args.op == "status" and not all(r.get("alive") for r in out))
    return 1 if failed else 0


def _units(args) -> int:
    from deploy.fleet.plan import load_fleet
    from deploy.fleet.remote import admin_args, render_unit, shell_join

    fleet = load_fleet(args.fleet)
    host = fleet.host(args.host)
    args.out.mkdir(parents=True, exist_ok=True)
    written = []
    (args.out / "visflock-host@.service").write_text(render_unit("visflock-host@.service", host), encoding="utf-8")
    written.append("visflock-host@.service")
    if host.name == fleet.administrator.host and fleet.administrator.command:
        (args.out / "visflock-admin.service").write_text(
            render_unit("visflock-admin.service", host, shell_join(*admin_args(fleet, host))), encoding="utf-8"
        )
        written.append("visflock-admin.service")
    print("\n".join(str(args.out / w) for w in written))
    return 0


def _host(args) -> int:
    from deploy.fleet.host import HostAgent, read_status, stop_agent
    from deploy.fleet.plan import load_fleet

    fleet = load_fleet(args.fleet)
    host = fleet.host(args.name)
    state = args.state_dir or Path(host.state_dir)
    if args.status:
        st = read_status(state, args.name)
        _print(st, args.json, json.dumps(st, indent=1))
        return 0 if st["alive"] else 1
    if args.stop:
        out = stop_agent(state, args.name, timeout_s=fleet.agent.stop_timeout_s + 10)
        _print(out, args.json, json.dumps(out))
        return 0
    import signal

    disconnect = None
    if args.world_control:
        from sim.world.client import WorldDisconnect

        disconnect = WorldDisconnect(args.world_control)
    agent = HostAgent(fleet, args.name, state, args.keys, disconnect=disconnect)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, agent.request_stop)
    return agent.run()


def _loop_admin(args) -> int:
    import dataclasses

    from deploy.fleet.admin import run_admin
    from deploy.fleet.plan import load_fleet

    fleet = load_fleet(args.fleet)
    if args.keys is not None:
        fleet = dataclasses.replace(fleet, security=dataclasses.replace(fleet.security, keys=str(args.keys.resolve())))
    return run_admin(
        fleet,
        args.world_control,
        args.world_poses,
        args.stats_s,
        args.duration,
        source=args.source,
        vision_path=args.vision,
        write_yaw=args.write_yaw,
        series=args.series,
        out=args.out,
    )


def _relay(args: argparse.Namespace) -> int:
    from pyrobot.relay import RelayConfig, run_relay
    from shared.config import from_mapping

    data = {"adapter": args.adapter, "port": args.port, "bind": args.bind}
    if args.max_links is not None:
        data["max_links"] = args.max_links
    cfg = from_mapping(RelayConfig, data, prefix="relay.")
    kw: dict = {}
    if args.world is not None:
        from shared.errors import InputError
        from sim.world.bleak_backend import WorldRadio
        from sim.world.client import WorldDisconnect

        host, sep, port = args.world.rpartition(":")
        if not sep or not port.isdigit() or not host:
            raise InputError(f"--world {args.world!r}: expected HOST:PORT")
        client_backend, scanner_backend = WorldRadio(host, int(port)).backends
        kw = {
            "client_backend": client_backend,
            "scanner_backend": scanner_backend,
            "release": WorldDisconnect(args.world_control) if args.world_control else None,
        }
    elif args.world_control is not None:
        from shared.errors import InputError

        raise InputError("--world-control needs --world")
    return run_relay(cfg, lambda info: print(json.dumps(info), flush=True), **kw)
