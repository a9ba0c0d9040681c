"""Wire messages of the closed loop: what the administrator and the workers say to each other.

Two planes (see docs/reference/wire.md):

- **Data plane** (PUB/SUB): one :class:`PanoramaMsg` per robot per frame, in ONE ZeroMQ
  frame that starts with the robot's topic (``b"pano/<id>/"``) so a SUB socket with
  ``CONFLATE=1`` keeps exactly the newest panorama of its own robot. The payload (msgpack
  array) carries version, epoch, sequence number, capture time, scene time, the robot's own
  heading and the edges as little-endian float64 ``[rise, fall]`` pairs, the anchor pair last.
- **Control plane** (ROUTER/DEALER): hello, config, acknowledgements, heartbeats both ways,
  telemetry, stop and its acknowledgement, the enable lease, goodbye. Each is a msgpack array
  ``[version, kind, field...]``.

Decoding is strict: size limits, exact types (an int is not a float, a bool is not an int),
ranges, finite floats, edges validated by :meth:`Panorama.from_edges`, settings validated by
their dataclass. Anything wrong raises :class:`ProtocolError`; callers drop the message and
count it, they never act on it.

Times: ``*_ns`` are integer nanoseconds. ``capture_ns`` and every ``sent_ns`` are on the
sender's monotonic clock (``time.monotonic_ns``), which is shared by every process of one host;
across hosts the worker estimates the offset (see ``pyrobot.rules.ClockOffset``).
``scene_ns`` is the scene's own clock (camera timestamps, or the simulated world's time): the
model's time steps come from it, latencies and staleness from ``capture_ns``.

Nothing here opens a socket; the socket options are plain data for the two sides to apply.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, ClassVar

import msgpack
import numpy as np

from shared.config import from_mapping, setting, to_mapping, validate
from shared.errors import ConfigError, InputError, ProtocolError
from shared.loop_settings import LoopSettings
from shared.panorama import Panorama

WIRE_VERSION = 1
MAX_ROBOT = 65535
MAX_EDGES = 512  # retinal objects per panorama (10 robots make at most 9)
MAX_DATA_BYTES = 128 + 16 * (MAX_EDGES + 1)
MAX_CONTROL_BYTES = 16384
MAX_STR = 256
MAX_COUNTERS = 64
U63 = 2**63 - 1
TOPIC_PREFIX = b"pano/"


class Kind(IntEnum):
    PANORAMA = 1
    HELLO = 2
    CONFIG = 3
    CONFIG_ACK = 4
    FRAME_ACK = 5
    HEARTBEAT = 6
    TELEMETRY = 7
    STOP = 8
    STOP_ACK = 9
    ENABLE = 10
    BYE = 11
    HOST_STATUS = 12


def topic(robot: int) -> bytes:
    """The data-plane topic of ``robot``. The trailing ``/`` keeps robot 1's subscription from
    matching robot 10's messages (ZeroMQ subscriptions are byte prefixes)."""
    if isinstance(robot, bool) or not isinstance(robot, int) or not 0 <= robot <= MAX_ROBOT:
        raise InputError(f"robot: expected an integer 0..{MAX_ROBOT}, got {robot!r}")
    return b"%s%d/" % (TOPIC_PREFIX, robot)


# ---------------------------------------------------------------------------------------------
# Strict field checkers


def _int(lo: int, hi: int) -> Callable[[str, Any], int]:
    def check(name: str, v: Any) -> int:
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise ProtocolError(f"{name}: expected an integer in [{lo}, {hi}], got {v!r:.60}")
        return v

    return check


def _float(lo: float, hi: float) -> Callable[[str, Any], float]:
    def check(name: str, v: Any) -> float:
        if not isinstance(v, float) or not math.isfinite(v) or not lo <= v <= hi:
            raise ProtocolError(f"{name}: expected a finite float in [{lo}, {hi}], got {v!r:.60}")
        return v

    return check


def _str(max_len: int = MAX_STR) -> Callable[[str, Any], str]:
    def check(name: str, v: Any) -> str:
        if not isinstance(v, str) or len(v) > max_len:
            raise ProtocolError(f"{name}: expected a string of at most {max_len} characters, got {v!r:.60}")
        return v

    return check


def _bool(name: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise ProtocolError(f"{name}: expected true or false, got {v!r:.60}")
    return v


def _counters(name: str, v: Any) -> dict[str, int]:
    if not isinstance(v, dict) or len(v) > MAX_COUNTERS:
        raise ProtocolError(f"{name}: expected a map of at most {MAX_COUNTERS} counters")
    for k, x in v.items():
        if not isinstance(k, str) or len(k) > 64:
            raise ProtocolError(f"{name}: counter names must be strings of at most 64 characters")
        if isinstance(x, bool) or not isinstance(x, int) or not 0 <= x <= U63:
            raise ProtocolError(f"{name}.{k}: expected a non-negative integer, got {x!r:.60}")
    return dict(v)


def _settings(name: str, v: Any) -> LoopSettings:
    if not isinstance(v, dict):
        raise ProtocolError(f"{name}: expected a map")
    try:
        return from_mapping(LoopSettings, v)
    except (ConfigError, InputError, TypeError) as exc:
        raise ProtocolError(f"{name}: {exc}") from None


_ROBOT = _int(0, MAX_ROBOT)
_HEADING = _float(-math.pi, math.pi)
_F8 = np.dtype("<f8")
_U63 = _int(0, U63)
_U32 = _int(0, 2**32 - 1)
_DEG = _int(0, 359)
_BYTE = _int(0, 255)


def _unpack(data: bytes, limit: int) -> Any:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"expected bytes, got {type(data).__name__}")
    if len(data) > limit:
        raise ProtocolError(f"message of {len(data)} bytes exceeds the limit of {limit}")
    try:
        return msgpack.unpackb(
            data,
            raw=False,
            use_list=True,
            strict_map_key=True,
            max_ext_len=0,
            max_str_len=limit,
            max_bin_len=limit,
            max_array_len=MAX_EDGES * 2 + 64,
            max_map_len=256,
        )
    except Exception as exc:  # msgpack raises several unrelated types; all mean "malformed"
        raise ProtocolError(f"malformed msgpack ({type(exc).__name__}: {exc})") from None


# ---------------------------------------------------------------------------------------------
# Data plane


@dataclass(frozen=True, eq=False)
class PanoramaMsg:
    """One robot's panorama of one frame.

    ``robot``: id; ``epoch``: the administrator run it belongs to; ``seq``: frame number,
    increasing within an epoch; ``capture_ns``: when the frame was captured (administrator's
    monotonic clock); ``scene_ns``: the scene's clock at capture; ``heading_rad``: the robot's
    own heading as seen (world frame, CCW, ``[-pi, pi]``); ``panorama``: what it sees.
    """

    robot: int
    epoch: int
    seq: int
    capture_ns: int
    scene_ns: int
    heading_rad: float
    panorama: Panorama


def encode_panorama(msg: PanoramaMsg) -> bytes:
    """One ZeroMQ frame: the robot's topic, then the msgpack payload."""
    pan = msg.panorama
    if pan.count > MAX_EDGES:
        raise InputError(f"panorama: {pan.count} objects exceed the wire limit of {MAX_EDGES}")
    rows = pan.edges if pan.anchor is None else np.vstack([pan.edges, pan.anchor[None, :]])
    blob = np.ascontiguousarray(rows, dtype="<f8").tobytes()
    heading = float(msg.heading_rad)
    if not math.isfinite(heading):
        raise InputError(f"heading_rad: must be finite, got {heading!r}")
    heading = heading - 2 * math.pi * math.floor((heading + math.pi) / (2 * math.pi))
    body = msgpack.packb(
        [
            WIRE_VERSION,
            int(Kind.PANORAMA),
            int(msg.robot),
            int(msg.epoch),
            int(msg.seq),
            int(msg.capture_ns),
            int(msg.scene_ns),
            heading,
            pan.anchor is not None,
            blob,
        ],
        use_bin_type=True,
    )
    return topic(msg.robot) + body


def _parse_topic(frame: bytes) -> tuple[int, int]:
    if not frame.startswith(TOPIC_PREFIX):
        raise ProtocolError("data frame does not start with a panorama topic")
    end = frame.find(b"/", len(TOPIC_PREFIX), len(TOPIC_PREFIX) + 7)
    digits = frame[len(TOPIC_PREFIX) : end] if end > 0 else b""
    if not digits.isdigit() or (len(digits) > 1 and digits.startswith(b"0")):
        raise ProtocolError("data frame has a malformed topic")
    robot = int(digits)
    if robot > MAX_ROBOT:
        raise ProtocolError(f"topic robot {robot} exceeds {MAX_ROBOT}")
    return robot, end + 1


def decode_panorama(frame: bytes, robot: int | None = None) -> PanoramaMsg:
    """The panorama in ``frame``; ``robot``, when given, must be the robot it is for."""
    if not isinstance(frame, (bytes, bytearray)):
        raise ProtocolError(f"expected bytes, got {type(frame).__name__}")
    if len(frame) > MAX_DATA_BYTES:
        raise ProtocolError(f"data frame of {len(frame)} bytes exceeds the limit of {MAX_DATA_BYTES}")
    topic_robot, start = _parse_topic(bytes(frame))
    obj = _unpack(frame[start:], MAX_DATA_BYTES)
    if not isinstance(obj, list) or len(obj) != 10:
        raise ProtocolError("panorama payload: expected an array of 10 fields")
    version, kind, rid, epoch, seq, capture_ns, scene_ns, heading, has_anchor, blob = obj
    if version != WIRE_VERSION or isinstance(version, bool):
        raise ProtocolError(f"version: expected {WIRE_VERSION}, got {version!r:.20}")
    if kind != Kind.PANORAMA or isinstance(kind, bool):
        raise ProtocolError(f"kind: expected {int(Kind.PANORAMA)}, got {kind!r:.20}")
    rid = _ROBOT("robot", rid)
    if rid != topic_robot:
        raise ProtocolError(f"robot {rid} in a message on robot {topic_robot}'s topic")
    if robot is not None and rid != robot:
        raise ProtocolError(f"panorama for robot {rid}, expected {robot}")
    epoch, seq = _U63("epoch", epoch), _U63("seq", seq)
    capture_ns, scene_ns = _U63("capture_ns", capture_ns), _U63("scene_ns", scene_ns)
    heading = _HEADING("heading_rad", heading)
    has_anchor = _bool("has_anchor", has_anchor)
    if not isinstance(blob, bytes) or len(blob) % 16:
        raise ProtocolError("edges: expected bytes holding float64 [rise, fall] pairs")
    n_rows = len(blob) // 16
    if has_anchor and n_rows == 0:
        raise ProtocolError("edges: the anchor flag is set but there is no anchor pair")
    if n_rows - int(has_anchor) > MAX_EDGES:
        raise ProtocolError(f"edges: more than {MAX_EDGES} objects")
    # native float64 and writable (a copy); from_rows, not from_edges: its conversions of
    # arbitrary input were half of decoding a frame, which a worker does for every one
    rows = np.frombuffer(blob, dtype=_F8).astype(np.float64).reshape(-1, 2)
    try:
        pan = Panorama.from_rows(rows, has_anchor)
    except InputError as exc:
        raise ProtocolError(f"edges: {exc}") from None
    return PanoramaMsg(rid, epoch, seq, capture_ns, scene_ns, heading, pan)


# ---------------------------------------------------------------------------------------------
# Control plane


class _Control:
    """Base of control messages: fields in declaration order, each with a strict checker."""

    KIND: ClassVar[Kind]
    CHECKS: ClassVar[tuple[Callable[[str, Any], Any], ...]]
    # set once per class below (_layout): field names, and their labels for error messages;
    # dataclasses.fields() on every message was a third of encoding or decoding one (a frame
    # answer: 3.0 -> 1.8 us to encode, 8.1 -> 5.4 us to decode)
    NAMES: ClassVar[tuple[str, ...]] = ()
    LABELS: ClassVar[tuple[str, ...]] = ()
    HEAD: ClassVar[tuple[int, int]] = (0, 0)

    def _values(self) -> list[Any]:
        return [getattr(self, name) for name in self.NAMES]


@dataclass(frozen=True)
class Hello(_Control):
    """Worker -> administrator, until configured: who it is. ``session`` tells a restarted
    worker process from its predecessor (its start time on the worker's clock)."""

    robot: int
    pid: int
    host: str
    session: int
    sent_ns: int
    KIND: ClassVar[Kind] = Kind.HELLO
    CHECKS: ClassVar = (_ROBOT, _U32, _str(), _U63, _U63)


@dataclass(frozen=True)
class Config(_Control):
    """Administrator -> worker: the run's epoch and settings (the worker drives only data of
    this epoch)."""

    epoch: int
    settings: LoopSettings
    sent_ns: int
    KIND: ClassVar[Kind] = Kind.CONFIG
    CHECKS: ClassVar = (_U63, _settings, _U63)

    def _values(self) -> list[Any]:
        return [self.epoch, to_mapping(self.settings), self.sent_ns]


@dataclass(frozen=True)
class ConfigAck(_Control):
    robot: int
    epoch: int
    session: int
    KIND: ClassVar[Kind] = Kind.CONFIG_ACK
    CHECKS: ClassVar = (_ROBOT, _U63, _U63)


# State codes a worker reports with every frame acknowledgement and heartbeat.
STATE_DRIVING = 0
STATE_STOPPED = 1  # a stop rule holds (see ``reason``)
STATE_CALIBRATING = 2  # measuring the yaw offset, robot held still
STATE_DROPPED = 3  # the frame was dropped (stale, out of sequence, duplicate): not acted on


@dataclass(frozen=True)
class FrameAck(_Control):
    """Worker -> administrator after handling frame ``seq``: what it commanded and when.

    ``recv_ns``, ``queued_ns`` (the command handed to the robot link), ``delivered_ns`` (the
    robot acknowledged it; 0 when not waited for) are on the worker's monotonic clock.
    ``heading_deg``/``speed`` are the BOLT command; ``state`` one of the ``STATE_*`` codes.
    """

    robot: int
    epoch: int
    seq: int
    capture_ns: int
    recv_ns: int
    queued_ns: int
    delivered_ns: int
    heading_deg: int
    speed: int
    state: int
    reason: str
    KIND: ClassVar[Kind] = Kind.FRAME_ACK
    CHECKS: ClassVar = (_ROBOT, _U63, _U63, _U63, _U63, _U63, _U63, _DEG, _BYTE, _int(0, 3), _str(64))


@dataclass(frozen=True)
class Heartbeat(_Control):
    """Both ways every ``heartbeat_ivl_s``. ``robot`` is the sender's robot (0 from the
    administrator); ``state`` the worker's ``STATE_*`` code and ``reason`` the stop rule that
    holds (``"ok"`` when none; see ``pyrobot.rules``), both empty-valued from the administrator."""

    robot: int
    epoch: int
    sent_ns: int
    state: int
    reason: str
    KIND: ClassVar[Kind] = Kind.HEARTBEAT
    CHECKS: ClassVar = (_ROBOT, _U63, _U63, _int(0, 3), _str(64))


@dataclass(frozen=True)
class Telemetry(_Control):
    """Worker -> administrator every ``telemetry_ivl_s``: counters and the link's state."""

    robot: int
    epoch: int
    counters: dict
    link: str
    KIND: ClassVar[Kind] = Kind.TELEMETRY
    CHECKS: ClassVar = (_ROBOT, _U63, _counters, _str(64))


@dataclass(frozen=True)
class Stop(_Control):
    """Administrator -> worker: stop the robot and stay stopped for the rest of the epoch."""

    epoch: int
    reason: str
    KIND: ClassVar[Kind] = Kind.STOP
    CHECKS: ClassVar = (_U63, _str(64))


@dataclass(frozen=True)
class StopAck(_Control):
    """Worker -> administrator: the stop command was handed to the link (``delivered``: and
    the robot acknowledged it)."""

    robot: int
    epoch: int
    delivered: bool
    KIND: ClassVar[Kind] = Kind.STOP_ACK
    CHECKS: ClassVar = (_ROBOT, _U63, _bool)


@dataclass(frozen=True)
class Enable(_Control):
    """Administrator -> worker: permission to drive until ``sent_ns + lease_ns`` (sender's
    clock). Without a live permission a worker holds its robot still."""

    epoch: int
    token: int
    sent_ns: int
    lease_ns: int
    KIND: ClassVar[Kind] = Kind.ENABLE
    CHECKS: ClassVar = (_U63, _U63, _U63, _int(1, 600 * 10**9))


@dataclass(frozen=True)
class Bye(_Control):
    """Worker -> administrator on a clean exit, after its robot was stopped."""

    robot: int
    reason: str
    KIND: ClassVar[Kind] = Kind.BYE
    CHECKS: ClassVar = (_ROBOT, _str(64))


# Host agent worker states (HostStatus.states values).
HOST_RUNNING = 0  # the worker process runs and its watchdog is fed
HOST_STARTING = 1  # started, not yet fed its watchdog (connecting its robot)
HOST_BACKOFF = 2  # exited or killed; waiting to be restarted
HOST_STOPPED = 3  # not running and not to be restarted (agent stopping)


@dataclass(frozen=True)
class HostStatus(_Control):
    """Host agent -> administrator every ``agent.health_ivl_s``: its workers' states
    (``HOST_*`` codes) and restart counts, keyed by robot id as a decimal string. The agent's
    routing id is ``host-<host>`` (and, under CURVE, so is its ZAP user id)."""

    host: str
    sent_ns: int
    states: dict
    restarts: dict
    KIND: ClassVar[Kind] = Kind.HOST_STATUS
    CHECKS: ClassVar = (_str(64), _U63, _counters, _counters)


CONTROL_TYPES: dict[int, type] = {
    int(c.KIND): c
    for c in (Hello, Config, ConfigAck, FrameAck, Heartbeat, Telemetry, Stop, StopAck, Enable, Bye, HostStatus)
}


def _layout() -> None:
    for cls in CONTROL_TYPES.values():
        cls.NAMES = tuple(f.name for f in dataclasses.fields(cls))
        cls.LABELS = tuple(f"{cls.__name__}.{name}" for name in cls.NAMES)
        cls.HEAD = (WIRE_VERSION, int(cls.KIND))
        if len(cls.CHECKS) != len(cls.NAMES):
            raise TypeError(f"{cls.__name__}: {len(cls.NAMES)} fields but {len(cls.CHECKS)} checks")


_layout()
ControlMsg = Hello | Config | ConfigAck | FrameAck | Heartbeat | Telemetry | Stop | StopAck | Enable | Bye | HostStatus


def encode_control(msg: _Control) -> bytes:
    """The msgpack bytes of a control message (one ZeroMQ frame)."""
    return msgpack.packb([*msg.HEAD, *msg._values()], use_bin_type=True)


def decode_control(data: bytes, allowed: tuple[type, ...] | None = None) -> ControlMsg:
    """A control message from ``data``; ``allowed`` restricts the kinds this side accepts."""
    obj = _unpack(data, MAX_CONTROL_BYTES)
    if not isinstance(obj, list) or len(obj) < 2:
        raise ProtocolError("control message: expected an array [version, kind, ...]")
    version, kind = obj[0], obj[1]
    if isinstance(version, bool) or version != WIRE_VERSION:
        raise ProtocolError(f"version: expected {WIRE_VERSION}, got {version!r:.20}")
    cls = CONTROL_TYPES.get(kind) if isinstance(kind, int) and not isinstance(kind, bool) else None
    if cls is None:
        raise ProtocolError(f"kind: unknown control message kind {kind!r:.20}")
    if allowed is not None and cls not in allowed:
        raise ProtocolError(f"kind: {cls.__name__} is not accepted here")
    values = obj[2:]
    if len(values) != len(cls.NAMES):
        raise ProtocolError(f"{cls.__name__}: expected {len(cls.NAMES)} fields, got {len(values)}")
    return cls(*[check(label, v) for label, check, v in zip(cls.LABELS, cls.CHECKS, values)])


# ---------------------------------------------------------------------------------------------
# Socket options (plain data; each side applies them to its own sockets)


@dataclass(frozen=True)
class SocketSettings:
    """ZeroMQ options of every loop socket, with why (docs/reference/wire.md, "Socket options").

    - ``linger_ms``: libzmq's default of -1 can hang shutdown forever; a panorama or command
      that did not leave before close is worthless, so the data plane drops it at once and the
      control plane allows a short grace for the final stop acknowledgement and goodbye.
    - ``heartbeat_*``: ZMTP heartbeats find a dead peer or a partition in about
      ``heartbeat_timeout_ms`` (a hung process is caught by application heartbeats instead).
    - ``reconnect_ivl*``, ``connect_timeout_ms``: a healed link is back within about a second
      instead of several.
    - ``sndhwm``: per-peer queue of the PUB (and ROUTER/DEALER). A PUB at its mark drops the
      *newest* message for that peer, so the mark must not be tiny; it fills only for a peer
      whose I/O thread stopped (a frozen process), because a ``CONFLATE`` SUB's I/O thread
      drains the connection however slow its application is.
    """

    data_linger_ms: int = setting(0, lo=0, hi=60000)
    control_linger_ms: int = setting(200, lo=0, hi=60000)
    heartbeat_ivl_ms: int = setting(100, lo=0, hi=60000)
    heartbeat_timeout_ms: int = setting(300, lo=0, hi=600000)
    heartbeat_ttl_ms: int = setting(500, lo=0, hi=6553500)
    reconnect_ivl_ms: int = setting(100, lo=1, hi=60000)
    reconnect_ivl_max_ms: int = setting(1000, lo=0, hi=600000)
    connect_timeout_ms: int = setting(500, lo=0, hi=600000)
    sndhwm: int = setting(1000, lo=1, hi=1000000)

    def __post_init__(self) -> None:
        validate(self, "sockets.")

    def options(self, role: str) -> list[tuple[str, int]]:
        """``(zmq option name, value)`` pairs for a socket of ``role`` (pub, sub, router, dealer).
        Subscriptions and routing ids are set by the caller."""
        common = [
            ("HEARTBEAT_IVL", self.heartbeat_ivl_ms),
            ("HEARTBEAT_TIMEOUT", self.heartbeat_timeout_ms),
            ("HEARTBEAT_TTL", self.heartbeat_ttl_ms),
            ("RECONNECT_IVL", self.reconnect_ivl_ms),
            ("RECONNECT_IVL_MAX", self.reconnect_ivl_max_ms),
            ("CONNECT_TIMEOUT", self.connect_timeout_ms),
        ]
        if role == "pub":
            return [("LINGER", self.data_linger_ms), ("SNDHWM", self.sndhwm), *common]
        if role == "sub":
            # CONFLATE keeps one frame: the newest panorama (one frame per message by design).
            return [("LINGER", self.data_linger_ms), ("CONFLATE", 1), ("MAXMSGSIZE", MAX_DATA_BYTES), *common]
        if role == "router":
            # MANDATORY: a send to a gone or full worker raises instead of vanishing silently.
            # HANDOVER stays 0: while a worker's connection lives, a second process with the
            # same routing id (a duplicate worker for one robot) is refused by the ROUTER
            # itself; a killed worker's connection closes at once, so its restart gets in.
            return [
                ("LINGER", self.control_linger_ms),
                ("SNDHWM", self.sndhwm),
                ("MAXMSGSIZE", MAX_CONTROL_BYTES),
                ("ROUTER_MANDATORY", 1),
                ("ROUTER_HANDOVER", 0),
                *common,
            ]
        if role == "dealer":
            # IMMEDIATE: nothing queues for an administrator that is not connected; the worker
            # re-sends hello and heartbeats itself, so nothing stale arrives after a reconnect.
            return [
                ("LINGER", self.control_linger_ms),
                ("SNDHWM", self.sndhwm),
                ("MAXMSGSIZE", MAX_CONTROL_BYTES),
                ("IMMEDIATE", 1),
                *common,
            ]
        raise InputError(f"role: expected pub, sub, router or dealer, got {role!r}")


def routing_id(robot: int) -> bytes:
    """The DEALER routing id of ``robot``'s worker (the same for every process of that robot).
    Under CURVE it is also the ZAP user id the administrator gives that worker's key."""
    topic(robot)  # validates robot
    return b"robot-%d" % robot


def host_routing_id(host: str) -> bytes:
    """The DEALER routing id (and ZAP user id) of host ``host``'s agent."""
    if not isinstance(host, str) or not 1 <= len(host) <= 64:
        raise InputError(f"host: expected a name of 1..64 characters, got {host!r}")
    return b"host-" + host.encode()
