"""``flock worker``: run one robot's worker process."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("worker", help="run one robot's worker: panoramas in, drive commands to its BOLT")
    p.add_argument("--config", type=Path, default=None, help="TOML file with a [worker] table")
    p.add_argument("--robot", type=int, default=None, help="robot id (its panorama topic)")
    p.add_argument("--control", default=None, help="administrator's control endpoint (ROUTER)")
    p.add_argument("--data", default=None, help="administrator's panorama endpoint (PUB)")
    p.add_argument(
        "--link",
        default=None,
        metavar="tcp://HOST:PORT|bleak",
        help="robot transport: spherov2's TCP adapter to a relay or the world, or bleak",
    )
    p.add_argument("--name", default=None, help="the BOLT's Bluetooth name (SB-XXXX)")
    p.add_argument("--address", default=None, help="the BOLT's address (skips the scan)")
    p.add_argument("--bt-adapter", default=None, help="adapter whose connect lock to take (default hci0)")
    p.add_argument("--yaw-offset-deg", type=float, default=None, help="known yaw offset; default: measure")
    p.add_argument("--compiled", action="store_true", default=None, help="numba-compiled model kernels")
    p.add_argument("--server-key", default=None, help="administrator's public certificate (CURVE)")
    p.add_argument("--key", default=None, help="this worker's secret certificate (CURVE)")
    p.add_argument(
        "--watchdog-fd", type=int, default=None, help="pipe to feed one byte per loop pass (given by the host agent)"
    )
    p.set_defaults(handler=_worker)


def build_config(args: argparse.Namespace):

    from pyrobot.worker import WorkerConfig
    from shared.config import from_mapping, read_toml, to_mapping
    from shared.errors import InputError

    data: dict = {}
    if args.config is not None:
        data = read_toml(args.config).get("worker", {})
    base = dict(data)  # validated once, after the command line's overrides
    link = base["link"] = dict(base.get("link", {}))
    identity_given = "identity" in link
    for key, value in (
        ("robot", args.robot),
        ("control", args.control),
        ("data", args.data),
        ("yaw_offset_deg", args.yaw_offset_deg),
        ("compiled", args.compiled),
    ):
        if value is not None:
            base[key] = value
    for key, value in (("name", args.name), ("address", args.address), ("bt_adapter", args.bt_adapter)):
        if value is not None:
            link[key] = value
    if args.server_key is not None or args.key is not None:
        base["security"] = {
            **base.get("security", {}),
            **{k: v for k, v in (("server_key", args.server_key), ("key", args.key)) if v is not None},
        }
    if args.link is not None:
        if args.link == "bleak":
            link["transport"] = "bleak"
        elif args.link.startswith("tcp://"):
            host, sep, port = args.link[len("tcp://") :].rpartition(":")
            if not sep or not port.isdigit():
                raise InputError(f"--link {args.link!r}: expected tcp://HOST:PORT")
            link.update(transport="tcp", tcp_host=host, tcp_port=int(port))
        else:
            raise InputError(f"--link {args.link!r}: expected tcp://HOST:PORT or bleak")
    if not identity_given and isinstance(base.get("robot", 0), int):
        from shared.bolt import default_identity

        link["identity"] = to_mapping(default_identity(base.get("robot", 0)))
    return from_mapping(WorkerConfig, base, prefix="worker.")


def _worker(args: argparse.Namespace) -> int:
    import os
    import signal
    import sys
    import threading

    from pyrobot.worker import Worker

    cfg = build_config(args)
    worker = Worker(cfg, watchdog_fd=args.watchdog_fd)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: worker.request_shutdown())
    code = worker.run()
    # spherov2's own threads are not daemons; if a dead relay left one blocked, do not hang
    # here after the robot was already stopped and the link closed.
    if any(t.is_alive() and not t.daemon for t in threading.enumerate() if t is not threading.main_thread()):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code
