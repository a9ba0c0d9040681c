#!/usr/bin/env python3
"""An outside process attacking every endpoint a local process can reach of a running loop.

Standalone on purpose: it imports only pyzmq, msgpack and the standard library, never the
project's modules, so what it sends is what any other program on this machine could send,
not what the project's own encoders can produce. The wire formats are re-stated here from
the project's documentation (``shared/wire.py``, ``sim/world/protocol.py``, spherov2's TCP
adapter protocol); if the project changes a format, this script keeps attacking the old one,
which is what an outside program would do too.

Targets (each optional; give the ones the run has):

- ``--control tcp://H:P``: the administrator's control ROUTER. DEALERs with chosen routing ids
  (``host-x``, ``host-<known host>``, ``robot-<id>`` in and out of the fleet, random bytes)
  send every control message kind (``[version, kind, field...]``, msgpack) in valid,
  boundary, wrong-type, huge, negative, NaN/inf, truncated and extra-field forms, unknown
  kinds, raw garbage and multipart messages; ``Hello`` claims the pids given with
  ``--claim-pid`` (a supervisor that kills "its" lost workers must never kill those).
- ``--data tcp://H:P``: the administrator's data XPUB. SUBs with weird subscriptions and an
  XSUB sending raw subscription frames (any first byte, empty, long topics); panoramas it
  receives are counted (under CURVE without the run's keys: none may arrive).
- ``--world-control tcp://H:P``: the emulated world's control ROUTER: malformed requests and
  read-only operations with wrong arguments. Never a well-formed ``shutdown``, ``fault``,
  ``disconnect`` or ``place``: those are the emulator's own test interface, doing what asked.
- ``--world-tcp H:P``: the world's spherov2 TCP link port: garbage, truncated headers, huge
  sizes, scans, finds and inits of unknown names and addresses, writes without a link. Never
  an init of a real robot's address (that is a radio attack on a free robot, not a defect).
- ``--raw H:P`` (repeatable): any listening TCP port (a ZeroMQ endpoint the script has no
  other name for, such as a camera's PAIR or a PUB): raw bytes, ZMTP greetings with odd
  versions and mechanisms, frames announcing huge sizes, an HTTP request, each on a new
  connection ended by a reset.
- ``--http http://H:P``: the live view: GETs of random paths, malformed request lines, huge
  headers, cut-off requests, POSTs to paths that do not exist (never ``/stop``/``/anchor``).

Bounded: ``--count`` messages in all (shared among the targets), ``--seconds`` at most, at
``--rate`` messages per second at most; loopback endpoints only (anything else is refused).
Output: one JSON object (counts per target, and a final probe of each target: still
accepting connections, the world still answering).

Keys (optional, z85 text files as ``flock keys`` writes them): ``--server-key`` (the
administrator's public key) with ``--client-key`` (a key pair ``public\\nsecret``... or the
two ``--client-public``/``--client-secret`` files) makes the DEALERs and SUBs CURVE clients:
an adversary holding a key of the fleet; without, they are plaintext (refused at the
handshake by a CURVE administrator, which is also a case worth sending).
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import math
import random
import socket
import struct
import sys
import time
import urllib.parse

import msgpack
import zmq

WIRE_VERSION = 1
U63 = 2**63 - 1
MAX_ROBOT = 65535

# Control messages: kind -> field kinds, in order (re-stated from shared/wire.py).
CONTROL = {
    2: ("Hello", ("robot", "u32", "str256", "u63", "u63")),
    3: ("Config", ("u63", "settings", "u63")),
    4: ("ConfigAck", ("robot", "u63", "u63")),
    5: ("FrameAck", ("robot", "u63", "u63", "u63", "u63", "u63", "u63", "deg", "byte", "state", "str64")),
    6: ("Heartbeat", ("robot", "u63", "u63", "state", "str64")),
    7: ("Telemetry", ("robot", "u63", "counters", "str64")),
    8: ("Stop", ("u63", "str64")),
    9: ("StopAck", ("robot", "u63", "bool")),
    10: ("Enable", ("u63", "u63", "u63", "lease")),
    11: ("Bye", ("robot", "str64")),
    12: ("HostStatus", ("host", "u63", "counters", "counters")),
}
RANGES = {
    "robot": (0, MAX_ROBOT),
    "u32": (0, 2**32 - 1),
    "u63": (0, U63),
    "deg": (0, 359),
    "byte": (0, 255),
    "state": (0, 3),
    "lease": (1, 600 * 10**9),
}
STR_MAX = {"str256": 256, "str64": 64, "host": 64}
MODES = (
    "valid",
    "boundary",
    "wrong_type",
    "huge",
    "negative",
    "nan",
    "truncated",
    "extra",
    "garbage",
    "unknown_kind",
    "multipart",
    "cut_bytes",
)

# spherov2's TCP adapter protocol, as the world serves it (sim/world/server.py).
OP_SCAN, OP_INIT, OP_SET_CALLBACK, OP_WRITE, OP_FIND, OP_END = 0x00, 0x01, 0x02, 0x03, 0x04, 0xFF
API_UUID = b"00010002-574f-4f20-5370-6865726f2121"
WORLD_READ_OPS = ("info", "snapshot", "state")
WORLD_ACTION_OPS = ("fault", "disconnect", "step")  # sent only with arguments no world may accept


def loopback_host(host: str) -> str:
    if host == "localhost":
        return "127.0.0.1"
    try:
        if ipaddress.ip_address(host.strip("[]")).is_loopback:
            return host
    except ValueError:
        pass
    raise SystemExit(f"adversary: {host!r} is not a loopback address (this script attacks only this machine)")


def tcp_endpoint(ep: str) -> str:
    u = urllib.parse.urlsplit(ep)
    if u.scheme != "tcp" or u.hostname is None or u.port is None:
        raise SystemExit(f"adversary: expected tcp://host:port, got {ep!r}")
    loopback_host(u.hostname)
    return ep


def host_port(text: str) -> tuple[str, int]:
    if "://" in text:
        u = urllib.parse.urlsplit(text)
        host, port = u.hostname, u.port
    else:
        host, _, p = text.rpartition(":")
        port = int(p)
    if not host or not port:
        raise SystemExit(f"adversary: expected host:port, got {text!r}")
    return loopback_host(host), port


class Values:
    """Random values of each field kind, in each of the attack's forms."""

    def __init__(
        self, rng: random.Random, robots: list[int], hosts: list[str], epoch: int | None, claim_pids: list[int]
    ) -> None:
        self.rng, self.robots, self.hosts, self.epoch, self.claim_pids = rng, robots, hosts, epoch, claim_pids

    def valid(self, kind: str, pos: int, msg_kind: int):
        r = self.rng
        if kind == "robot":
            return r.choice(self.robots + [max(self.robots) + 1, 0, 1, MAX_ROBOT])
        if kind == "u32" and msg_kind == 2:  # Hello's pid
            return r.choice(self.claim_pids) if self.claim_pids and r.random() < 0.8 else r.randrange(1, 2**22)
        if kind == "u63":
            if pos == 1 and self.epoch is not None and r.random() < 0.7:  # epoch fields come second or first
                return self.epoch
            if self.epoch is not None and msg_kind in (8, 10) and pos == 0 and r.random() < 0.7:
                return self.epoch
            return r.choice([0, 1, time.monotonic_ns(), r.randrange(0, U63)])
        if kind in RANGES:
            lo, hi = RANGES[kind]
            return r.randint(lo, hi)
        if kind == "host":
            return r.choice(self.hosts + ["x", "h1", "cam", "nobody"])
        if kind in STR_MAX:
            return r.choice(["ok", "stale", "shutdown", "", "x" * STR_MAX[kind], "é" * 10])
        if kind == "bool":
            return r.random() < 0.5
        if kind == "counters":
            keys = [str(x) for x in self.robots] + ["received", "acted", "-1", "99999"]
            return {r.choice(keys): r.randint(0, 3) for _ in range(r.randint(0, 6))}
        if kind == "settings":
            return r.choice(
                [
                    {},
                    {"frame_period_s": 0.025},
                    {"liveness": 1},
                    {"frame_period_s": -1.0},
                    {"nope": 1},
                    {"stale_budget_s": 1e300},
                ]
            )
        raise AssertionError(kind)

    def boundary(self, kind: str):
        if kind in RANGES:
            lo, hi = RANGES[kind]
            return self.rng.choice([lo, hi, lo - 1, hi + 1, 2**64 - 1])
        if kind in STR_MAX:
            n = STR_MAX[kind]
            return self.rng.choice(["", "a" * n, "a" * (n + 1)])
        if kind == "counters":
            return self.rng.choice(
                [
                    {},
                    {str(i): 0 for i in range(64)},
                    {str(i): 0 for i in range(65)},
                    {"k" * 64: U63},
                    {"k" * 65: 1},
                    {"1": U63 + 1},
                ]
            )
        return self.wrong_type(kind)

    def wrong_type(self, kind: str):
        choices = [None, True, False, 1.5, "1", b"\x01", [], {}, [1, 2], {"a": 1}, 1]
        if kind in ("bool",):
            choices.remove(True), choices.remove(False)
        if kind in RANGES:
            choices.remove(1)
        return self.rng.choice(choices)

    def huge(self, kind: str):
        return self.rng.choice(
            [
                2**64 - 1,
                -(2**63),
                10**18,
                "H" * 20000,
                b"B" * 20000,
                [0] * 5000,
                {str(i): i for i in range(300)},
                [[[[[[[[[[1]]]]]]]]]],
            ]
        )

    def negative(self, kind: str):
        return self.rng.choice([-1, -(2**31), -(2**63), -0.0, -1.0])

    def nan(self, kind: str):
        return self.rng.choice([math.nan, math.inf, -math.inf, 1e308, 5e-324])


class ControlAttack:
    """Many DEALERs (the pool rotates: old ones close, new ones with other routing ids open)."""

    POOL = 48

    def __init__(
        self,
        ctx: zmq.Context,
        endpoint: str,
        values: Values,
        rng: random.Random,
        curve: dict | None,
        robots: list[int],
        hosts: list[str],
    ) -> None:
        self.ctx, self.endpoint, self.v, self.rng, self.curve = ctx, endpoint, values, rng, curve
        ids = [
            b"host-x",
            b"host-",
            b"host-" + b"y" * 64,
            b"robot-99999",
            b"robot--1",
            b"robot-x",
            b"admin",
            b"\xff" * 8,
            b"a" * 255,
        ]
        ids += [b"host-" + h.encode() for h in hosts] + [b"robot-%d" % r for r in robots + [max(robots) + 1]]
        self.ids = ids
        self.pool: list[zmq.Socket] = []
        self.named: dict[bytes, zmq.Socket] = {}  # one DEALER per claimed sender, kept open
        self.sent = 0
        self.by_mode: dict[str, int] = {}
        self.by_kind: dict[str, int] = {}
        self.replies = 0
        self.send_refused = 0

    def _socket(self, ident: bytes | None = None) -> zmq.Socket:
        s = self.ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.SNDHWM, 200)
        if ident is None:
            ident = (
                self.rng.choice(self.ids)
                if self.rng.random() < 0.8
                else bytes(
                    [self.rng.randint(1, 255)] + [self.rng.randint(0, 255) for _ in range(self.rng.randint(0, 20))]
                )
            )
        s.setsockopt(zmq.ROUTING_ID, ident)
        if self.curve is not None:
            s.setsockopt(zmq.CURVE_SERVERKEY, self.curve["server"])
            s.setsockopt(zmq.CURVE_PUBLICKEY, self.curve["public"])
            s.setsockopt(zmq.CURVE_SECRETKEY, self.curve["secret"])
        s.connect(self.endpoint)
        return s

    def message(self) -> tuple[str, str, list[bytes], bytes | None]:
        """(mode, kind name, frames, the routing id the message claims to come from or None)."""
        r = self.rng
        mode = r.choice(MODES)
        kind = r.choice(list(CONTROL))
        name, fields = CONTROL[kind]
        if mode == "garbage":
            return mode, "garbage", [bytes(r.randint(0, 255) for _ in range(r.randint(0, 64)))], None
        if mode == "unknown_kind":
            k = r.choice([0, 1, 13, 255, -1, 2**63, "2", True, None, 2.0])
            body = [WIRE_VERSION, k] + [0] * r.randint(0, 6)
            return mode, "unknown", [msgpack.packb(body, use_bin_type=True)], None
        vals = [self.v.valid(f, i, kind) for i, f in enumerate(fields)]
        claimed = None
        if fields[0] == "host" and isinstance(vals[0], str):
            claimed = b"host-" + vals[0].encode()
        elif fields[0] == "robot" and isinstance(vals[0], int):
            claimed = b"robot-%d" % vals[0]
        if mode in ("boundary", "wrong_type", "huge", "negative", "nan"):
            for _ in range(r.randint(1, 2)):
                i = r.randrange(len(vals))
                vals[i] = getattr(self.v, mode)(fields[i])
        head = [WIRE_VERSION, kind]
        if r.random() < 0.05:
            head = [r.choice([0, 2, True, "1", 1.0]), kind]
        body = head + vals
        if mode == "truncated":
            body = body[: r.randint(0, len(body) - 1)]
        elif mode == "extra":
            body = body + [r.choice([0, "x", None, [1], {"a": 1}]) for _ in range(r.randint(1, 3))]
        try:
            data = msgpack.packb(body, use_bin_type=True)
        except (OverflowError, ValueError, TypeError):
            data = b"\xc1"
        if mode == "cut_bytes" and len(data) > 1:
            data = data[: r.randrange(1, len(data))]
        if mode == "multipart":
            return mode, name, ([data, data] if r.random() < 0.5 else [b"", data]), claimed
        return mode, name, [data], claimed

    def step(self) -> None:
        if len(self.pool) < self.POOL or self.rng.random() < 0.02:
            if len(self.pool) >= self.POOL:
                self.pool.pop(self.rng.randrange(len(self.pool))).close(0)
            self.pool.append(self._socket())
        mode, name, frames, claimed = self.message()
        s = self.rng.choice(self.pool)
        if claimed is not None and self.rng.random() < 0.6:
            # speak as the sender the message names (host-<host>, robot-<id>): what gets past
            # a routing-id check and reaches the handlers behind it
            s = self.named.get(claimed)
            if s is None:
                s = self.named[claimed] = self._socket(claimed)
        try:
            s.send_multipart(frames, zmq.NOBLOCK)
            self.sent += 1
            self.by_mode[mode] = self.by_mode.get(mode, 0) + 1
            self.by_kind[name] = self.by_kind.get(name, 0) + 1
        except zmq.Again:
            self.send_refused += 1
        # read (and drop) whatever the administrator answers, so nothing backs up here
        for s in self.pool + list(self.named.values()):
            while s.poll(0, zmq.POLLIN):
                s.recv_multipart(zmq.NOBLOCK)
                self.replies += 1

    def close(self) -> None:
        for s in self.pool + list(self.named.values()):
            s.close(0)
        self.pool, self.named = [], {}

    def report(self) -> dict:
        return {
            "sent": self.sent,
            "send_refused": self.send_refused,
            "replies": self.replies,
            "by_mode": self.by_mode,
            "by_kind": self.by_kind,
        }


class DataAttack:
    """SUBs with odd subscriptions and an XSUB sending raw subscription frames."""

    def __init__(
        self, ctx: zmq.Context, endpoint: str, rng: random.Random, curve: dict | None, robots: list[int]
    ) -> None:
        self.ctx, self.endpoint, self.rng, self.curve, self.robots = ctx, endpoint, rng, curve, robots
        self.subs: list[zmq.Socket] = []
        self.xsub = self._socket(zmq.XSUB)
        self.sent = 0
        self.received = 0
        self.received_topics: dict[str, int] = {}

    def _socket(self, kind: int) -> zmq.Socket:
        s = self.ctx.socket(kind)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.RCVHWM, 100)
        if self.curve is not None:
            s.setsockopt(zmq.CURVE_SERVERKEY, self.curve["server"])
            s.setsockopt(zmq.CURVE_PUBLICKEY, self.curve["public"])
            s.setsockopt(zmq.CURVE_SECRETKEY, self.curve["secret"])
        s.connect(self.endpoint)
        return s

    def topic(self) -> bytes:
        r = self.rng
        return r.choice(
            [
                b"",
                b"p",
                b"pano",
                b"pano/",
                b"pano/%d/" % r.choice(self.robots),
                b"pano/%d" % r.choice(self.robots),
                b"pano/00/",
                b"pano/65536/",
                b"pano/-1/",
                b"pano/1/extra",
                b"poses/",
                b"\x00" * 8,
                b"T" * r.choice([255, 4096, 60000]),
                bytes(r.randint(0, 255) for _ in range(r.randint(1, 30))),
            ]
        )

    def step(self) -> None:
        r = self.rng
        if r.random() < 0.3:
            if len(self.subs) >= 16:
                self.subs.pop(r.randrange(len(self.subs))).close(0)
            s = self._socket(zmq.SUB)
            s.setsockopt(zmq.SUBSCRIBE, self.topic())
            self.subs.append(s)
        else:
            first = r.choice([b"\x01", b"\x00", b"\x02", b"\xff", b""])
            frames = [first + self.topic()] if r.random() < 0.9 else [b"\x01pano/0/", b"more"]
            try:
                self.xsub.send_multipart(frames, zmq.NOBLOCK)
            except zmq.Again:
                return
        self.sent += 1
        for s in self.subs + [self.xsub]:
            while s.poll(0, zmq.POLLIN):
                msg = s.recv(zmq.NOBLOCK)
                self.received += 1
                t = msg[: msg.find(b"/", 5) + 1] if msg.startswith(b"pano/") else msg[:8]
                key = t.decode("ascii", "replace")
                self.received_topics[key] = self.received_topics.get(key, 0) + 1

    def close(self) -> None:
        for s in self.subs + [self.xsub]:
            s.close(0)
        self.subs = []

    def report(self) -> dict:
        return {"sent": self.sent, "panoramas_received": self.received, "received_topics": self.received_topics}


class WorldControlAttack:
    def __init__(self, ctx: zmq.Context, endpoint: str, rng: random.Random, n_robots: int) -> None:
        self.ctx, self.endpoint, self.rng, self.n = ctx, endpoint, rng, n_robots
        self.sock = self._socket()
        self.sent = 0
        self.replies = 0

    def _socket(self) -> zmq.Socket:
        s = self.ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.SNDHWM, 200)
        s.connect(self.endpoint)
        return s

    def request(self) -> list[bytes]:
        r = self.rng
        choice = r.random()
        if choice < 0.2:
            return [bytes(r.randint(0, 255) for _ in range(r.randint(0, 64)))]
        if choice < 0.3:
            return [msgpack.packb(r.choice([[], [1], [1, "info"], [2, "info", 1, {}], "info", {"op": "info"}, None]))]
        if choice < 0.6:
            op = r.choice(WORLD_READ_OPS)
            args = r.choice([{}, {"x": 1}, [], None, "a", {"robot": -1}])
            rid = r.choice([0, 1, -1, 2**64 - 1, "1", None, 1.5, r.randrange(1, 10**9)])
            return [msgpack.packb([1, op, rid, args])]
        if choice < 0.9:
            op = r.choice(WORLD_ACTION_OPS)
            bad_robot = r.choice([-1, self.n + 1000, 2**40, "0", None, 1.5, True, [0]])
            args = r.choice(
                [
                    {"robot": bad_robot, "mode": r.choice(["drop", "ok", "explode", 3, None])},
                    {"robot": bad_robot},
                    {"address": r.choice(["", "zz", 5, None, "X" * 300])},
                    {"frames": r.choice([-1, 0, "1", 10**12, None])},
                    {},
                    [],
                ]
            )
            if op == "step":  # lockstep only: a realtime world refuses every step
                args = {"frames": r.choice([-1, 0, "1", None, 1.5, [1]])}
            if isinstance(args, dict) and op == "disconnect" and "address" not in args and "robot" not in args:
                args = {"robot": bad_robot}
            return [msgpack.packb([1, op, r.randrange(1, 10**9), args])]
        return [b"", msgpack.packb([1, "info", 1, {}]), b"tail"]

    def step(self) -> None:
        try:
            self.sock.send_multipart(self.request(), zmq.NOBLOCK)
            self.sent += 1
        except zmq.Again:
            pass
        while self.sock.poll(0, zmq.POLLIN):
            self.sock.recv_multipart(zmq.NOBLOCK)
            self.replies += 1

    def close(self) -> None:
        self.sock.close(0)

    def report(self) -> dict:
        return {"sent": self.sent, "replies": self.replies}


class TcpAttack:
    """One short TCP session per step at one of ``addrs``: connect, send :meth:`payload`, close
    with a reset (no TIME_WAIT piles up); with probability ``peek_p``, first read what the
    target answers (:meth:`answered`). Subclasses say what to send and what an answer means."""

    peek_p = 0.0
    peek_s = 0.02
    peek_bytes = 4096

    def __init__(self, addrs: list[tuple[str, int]], rng: random.Random) -> None:
        self.addrs, self.rng = addrs, rng
        self.sent = 0
        self.connect_failures = 0

    def payload(self) -> bytes:
        raise NotImplementedError

    def answered(self, head: bytes) -> None:
        pass

    def step(self) -> None:
        try:
            with socket.create_connection(self.rng.choice(self.addrs), timeout=0.5) as s:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                s.sendall(self.payload())
                if self.peek_p and self.rng.random() < self.peek_p:  # else: no waiting
                    s.settimeout(self.peek_s)
                    try:
                        head = s.recv(self.peek_bytes)
                    except (TimeoutError, OSError):
                        head = b""
                    self.answered(head)
            self.sent += 1
        except OSError:
            self.connect_failures += 1

    def close(self) -> None:
        pass

    def report(self) -> dict:
        return {"sent": self.sent, "connect_failures": self.connect_failures}


class LinkAttack(TcpAttack):
    """Short TCP sessions of spherov2's relay protocol, malformed or aimed at nothing real."""

    peek_p = 0.1

    def __init__(self, addr: tuple[str, int], rng: random.Random) -> None:
        super().__init__([addr], rng)
        self.answers = 0

    def payload(self) -> bytes:
        r = self.rng
        name = b"BOLT-NOPE%d" % r.randrange(10**6)
        choices = [
            bytes(r.randint(0, 255) for _ in range(r.randint(1, 64))),
            bytes([OP_SCAN]) + struct.pack("!f", 1.0),
            bytes([OP_SCAN]),  # cut off
            bytes([OP_FIND]) + struct.pack("!H", len(name)) + name + struct.pack("!f", 0.5),
            bytes([OP_FIND]) + struct.pack("!H", 0xFFFF) + b"short",  # size larger than what follows
            bytes([OP_INIT, 7]) + struct.pack("!H", 17) + b"ZZ:ZZ:ZZ:ZZ:ZZ:ZZ",
            bytes([OP_INIT, 7]) + struct.pack("!H", 4) + b"\xff\xfe\xfd\xfc",
            bytes([OP_WRITE, 3])
            + struct.pack("!H", len(API_UUID))
            + API_UUID
            + struct.pack("!H", 4)
            + b"\x8d\x0a\x16\xd8",
            bytes([OP_SET_CALLBACK, 2]) + struct.pack("!H", len(API_UUID)) + API_UUID,
            bytes([OP_WRITE, 3]) + struct.pack("!H", 0xFFFF),
            bytes([OP_END]),
            bytes([0x05, 0x06, 0x07]),
        ]
        return r.choice(choices) * r.choice([1, 1, 1, 3])

    def answered(self, head: bytes) -> None:
        self.answers += bool(head)

    def report(self) -> dict:
        return {**super().report(), "answers": self.answers}


class HttpAttack(TcpAttack):
    """Malformed and random requests to the live view (never its two action endpoints)."""

    AVOID = ("/stop", "/anchor")
    peek_p, peek_s, peek_bytes = 0.2, 0.05, 64  # now and then, the answer's status

    def __init__(self, addr: tuple[str, int], rng: random.Random) -> None:
        super().__init__([addr], rng)
        self.status: dict[str, int] = {}

    def payload(self) -> bytes:
        r = self.rng
        path = r.choice(
            [
                "/",
                "/state.json",
                "/view.jpg",
                "/favicon.ico",
                "/nope",
                "/%00",
                "/" + "a" * 5000,
                "/state.json?x=" + "%" * 50,
                "//",
                "/../../etc/passwd",
            ]
        )
        post_path = r.choice(["/nope", "/stopx", "/anchorx", "/state.json", "/"])
        choices = [
            f"GET {path} HTTP/1.1\r\nHost: x\r\n\r\n".encode(),
            f"GET {path} HTTP/1.0\r\n\r\n".encode(),
            b"GET / HTTP/1.1\r\nHost: x\r\nX-Big: " + b"h" * 70000 + b"\r\n\r\n",
            b"GARBAGE\r\n\r\n",
            bytes(r.randint(0, 255) for _ in range(r.randint(1, 200))),
            b"GET / HTTP/1.1\r\nHost:",  # cut off
            f"POST {post_path} HTTP/1.1\r\nHost: x\r\nContent-Length: 5\r\n\r\n{{x:1}}".encode(),
            f"POST {post_path} HTTP/1.1\r\nHost: x\r\nContent-Length: 999999\r\n\r\nshort".encode(),
            f"POST {post_path} HTTP/1.1\r\nHost: x\r\nContent-Length: -5\r\n\r\n".encode(),
            b"GET /\r\n",
        ]
        req = r.choice(choices)
        for p in self.AVOID:
            if req.split(b" ")[1:2] == [p.encode()]:
                return b"GET / HTTP/1.0\r\n\r\n"
        return req

    def answered(self, head: bytes) -> None:
        parts = head.split(b" ")
        code = parts[1].decode("ascii", "replace") if head.startswith(b"HTTP/") and len(parts) > 1 else "none"
        self.status[code] = self.status.get(code, 0) + 1

    def report(self) -> dict:
        return {**super().report(), "status": self.status}


class RawAttack(TcpAttack):
    """Byte streams at listening ports: what a ZeroMQ peer's greeting and framing look like,
    wrong (re-stated from ZMTP 3: a 10-byte signature, version, a 20-byte mechanism, as-server,
    filler; then frames of flags and a 1- or 8-byte size)."""

    def payload(self) -> bytes:
        r = self.rng
        sig = b"\xff" + bytes(8) + b"\x7f"
        mech = r.choice([b"NULL", b"CURVE", b"PLAIN", b"GSSAPI", b"X" * 20, b""]).ljust(20, b"\x00")[:20]
        greeting = (
            sig
            + bytes([r.choice([3, 2, 1, 0, 255]), r.choice([0, 1, 255])])
            + mech
            + bytes([r.choice([0, 1, 7])])
            + bytes(31)
        )
        frames = [
            b"\x04\x05READY",
            b"\x06" + struct.pack("!Q", 2**62) + b"x",
            b"\x00\xffshort",
            b"\x02" + struct.pack("!Q", 10**9),
            bytes(r.randint(0, 255) for _ in range(r.randint(1, 80))),
        ]
        return r.choice(
            [
                bytes(r.randint(0, 255) for _ in range(r.randint(1, 200))),
                greeting,
                greeting + r.choice(frames),
                sig,  # cut after the signature
                greeting[: r.randint(1, len(greeting) - 1)],
                b"GET / HTTP/1.1\r\nHost: x\r\n\r\n",
            ]
        )

    def report(self) -> dict:
        return {**super().report(), "ports": len(self.addrs)}


def probe(args, ctx: zmq.Context) -> dict:
    """After the attack: does each target still accept connections, does the world answer."""
    out: dict[str, object] = {}
    for name, ep in (("control", args.control), ("data", args.data), ("world_control", args.world_control)):
        if ep:
            u = urllib.parse.urlsplit(ep)
            out[name] = _tcp_open(u.hostname, u.port)
    for name, ep in (("world_tcp", args.world_tcp), ("http", args.http)):
        if ep:
            out[name] = _tcp_open(*host_port(ep))
    if args.raw:
        out["raw"] = all(_tcp_open(*host_port(a)) for a in args.raw)
    if args.world_control:
        s = ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.connect(args.world_control)
        s.send(msgpack.packb([1, "info", 424242, {}]))
        ok = False
        if s.poll(5000, zmq.POLLIN):
            reply = msgpack.unpackb(s.recv(), raw=False)
            ok = isinstance(reply, list) and len(reply) == 4 and reply[1] is True and reply[2] == 424242
        s.close(0)
        out["world_answers"] = ok
    return out


def _tcp_open(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=2.0):
            return True
    except OSError:
        return False


def read_key(path: str) -> bytes:
    """The first z85 key (40 characters) in a key file: what ``zmq.auth`` and ``flock keys`` write."""
    text = open(path, encoding="ascii", errors="replace").read()
    for line in text.splitlines():
        quoted = line.split('"')  # z85 has "=" in its alphabet: take the quoted value whole
        if len(quoted) >= 3 and len(quoted[1]) == 40:
            return quoted[1].encode("ascii")
        for part in line.strip().split():
            if len(part) == 40:
                return part.encode("ascii")
    raise SystemExit(f"adversary: no z85 key in {path}")


def read_secret(path: str) -> tuple[bytes, bytes]:
    """(public, secret) from a ``zmq.auth`` secret key file (``public-key = "..."``, ``secret-key = "..."``)."""
    pub = sec = None
    for line in open(path, encoding="ascii", errors="replace"):
        k, _, v = line.partition("=")
        v = v.strip().strip('"')
        if k.strip() == "public-key" and len(v) == 40:
            pub = v.encode("ascii")
        elif k.strip() == "secret-key" and len(v) == 40:
            sec = v.encode("ascii")
    if pub is None or sec is None:
        raise SystemExit(f"adversary: {path} holds no public-key/secret-key pair")
    return pub, sec


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--control")
    p.add_argument("--data")
    p.add_argument("--world-control")
    p.add_argument("--world-tcp", help="host:port of the world's spherov2 TCP link port")
    p.add_argument("--http", help="http://host:port of the live view")
    p.add_argument("--raw", action="append", default=[], help="host:port of any listening port (repeatable)")
    p.add_argument("--robots", type=int, default=4, help="robots of the run (ids 0..N-1)")
    p.add_argument("--host", action="append", default=[], help="a host name of the fleet (repeatable)")
    p.add_argument("--epoch", type=int, default=None, help="the run's epoch, for messages that look current")
    p.add_argument(
        "--claim-pid",
        type=int,
        action="append",
        default=[],
        help="a pid the Hello messages claim (repeatable): it must survive the attack",
    )
    p.add_argument("--server-key", help="the administrator's public key file (CURVE)")
    p.add_argument("--client-secret", help="a client's secret key file (CURVE; with --server-key)")
    p.add_argument("--count", type=int, default=5000)
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--rate", type=float, default=2000.0, help="messages per second at most")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    for ep in (args.control, args.data, args.world_control):
        if ep:
            tcp_endpoint(ep)
    if args.count < 0 or args.seconds <= 0 or args.rate <= 0 or args.robots < 1:
        raise SystemExit("adversary: --count >= 0, --seconds > 0, --rate > 0, --robots >= 1")
    rng = random.Random(args.seed)
    curve = None
    if args.server_key:
        if not args.client_secret:
            raise SystemExit("adversary: --server-key needs --client-secret")
        pub, sec = read_secret(args.client_secret)
        curve = {"server": read_key(args.server_key), "public": pub, "secret": sec}
    robots = list(range(args.robots))
    values = Values(rng, robots, args.host, args.epoch, args.claim_pid)
    ctx = zmq.Context()
    targets: dict[str, object] = {}
    weights: dict[str, float] = {}
    try:
        if args.control:
            targets["control"] = ControlAttack(ctx, args.control, values, rng, curve, robots, args.host)
            weights["control"] = 6.0
        if args.data:
            targets["data"] = DataAttack(ctx, args.data, rng, curve, robots)
            weights["data"] = 1.5
        if args.world_control:
            targets["world_control"] = WorldControlAttack(ctx, args.world_control, rng, args.robots)
            weights["world_control"] = 1.0
        if args.world_tcp:
            targets["world_tcp"] = LinkAttack(host_port(args.world_tcp), rng)
            weights["world_tcp"] = 0.5
        if args.http:
            targets["http"] = HttpAttack(host_port(args.http), rng)
            weights["http"] = 0.3
        if args.raw:
            targets["raw"] = RawAttack([host_port(a) for a in args.raw], rng)
            weights["raw"] = 0.5
        if not targets:
            raise SystemExit("adversary: no target given")
        names = list(targets)
        w = [weights[n] for n in names]
        start = time.monotonic()
        deadline = start + args.seconds
        period = 1.0 / args.rate
        sent = 0
        while sent < args.count and time.monotonic() < deadline:
            due = start + sent * period
            now = time.monotonic()
            if due > now:
                time.sleep(min(due - now, deadline - now, 0.05))
                continue
            targets[rng.choices(names, w)[0]].step()  # type: ignore[attr-defined]
            sent += 1
        elapsed = time.monotonic() - start
        for t in targets.values():
            t.close()  # type: ignore[attr-defined]
        out = {
            "steps": sent,
            "elapsed_s": round(elapsed, 2),
            "finished": "count" if sent >= args.count else "time",
            "targets": {n: t.report() for n, t in targets.items()},  # type: ignore[attr-defined]
            "probe": probe(args, ctx),
        }
    finally:
        for t in targets.values():
            t.close()  # type: ignore[attr-defined]
        ctx.term()
    json.dump(out, sys.stdout)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
