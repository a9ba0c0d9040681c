"""Messages between the simulated world and whoever drives its clock or watches it (pure).

Control (DEALER -> the world's ROUTER), msgpack arrays:
request ``[version, op, request_id, args]``, reply ``[version, ok, request_id, payload]``
where ``payload`` is the result (``ok``) or an error message. Operations:

- ``info``: names, addresses, endpoints, clock, frame period, radius, arena;
- ``snapshot``: the poses now (:class:`WorldSnapshot`);
- ``step {frames}``: lockstep only: advance ``frames`` frame periods, publish and return the
  snapshot at the end;
- ``state``: what every emulated BOLT was told (drive command, LEDs, matrix, counters), and
  ``held``: the robots whose link a dead client left up;
- ``fault {robot, mode}``: fault injection: ``drop`` closes that BOLT's link (radio loss: a
  live client's connection or a link held for a dead client), ``mute`` makes it ignore
  everything it is sent (a hung robot: no effect, no answer), ``ok`` clears ``mute``;
- ``disconnect {robot | address | name}``: what BlueZ's ``org.bluez.Device1.Disconnect`` does: the
  link goes down whoever holds it (a live client, or none: a client killed without ending its
  link leaves it held, see :mod:`sim.world.server`), and the BOLT stops as on any link loss;
  replies ``{robot, address, was: "connected" | "held" | "idle", connected: false}``;
- ``shutdown``: stop every robot, close, exit.

Poses (the world's PUB, one frame per message, topic ``b"poses/"`` then msgpack): the
snapshot after every frame, for the simulated camera feed (subscribe with ``CONFLATE``).
"""

from __future__ import annotations

from dataclasses import dataclass

import msgpack
import numpy as np

from shared.errors import ProtocolError

VERSION = 1
POSES_TOPIC = b"poses/"
MAX_BYTES = 4 * 1024 * 1024
OPS = ("info", "snapshot", "step", "state", "fault", "disconnect", "place", "shutdown")


@dataclass(frozen=True, eq=False)
class WorldSnapshot:
    """The world at one instant.

    ``frame``: frames completed; ``scene_ns``: world time (ns); ``wall_ns``: the world's
    monotonic clock when taken (the capture time a camera would stamp); ``positions`` ``(N, 2)``
    m; ``headings`` ``(N,)`` rad (world frame, CCW); ``speeds`` ``(N,)`` m/s; ``front``,
    ``back`` ``(N, 3)`` uint8 LED colours; ``matrix`` ``(N, 8, 8, 3)`` uint8 ``[robot, y, x]``;
    ``contacts``: disc pairs in contact in the last frame (summed over physics steps);
    ``wall_contacts`` likewise with the walls.
    """

    frame: int
    scene_ns: int
    wall_ns: int
    positions: np.ndarray
    headings: np.ndarray
    speeds: np.ndarray
    front: np.ndarray
    back: np.ndarray
    matrix: np.ndarray
    contacts: int
    wall_contacts: int

    @property
    def n(self) -> int:
        return int(self.positions.shape[0])

    def to_wire(self) -> dict:
        return {
            "frame": self.frame,
            "scene_ns": self.scene_ns,
            "wall_ns": self.wall_ns,
            "n": self.n,
            "positions": np.ascontiguousarray(self.positions, "<f8").tobytes(),
            "headings": np.ascontiguousarray(self.headings, "<f8").tobytes(),
            "speeds": np.ascontiguousarray(self.speeds, "<f8").tobytes(),
            "front": np.ascontiguousarray(self.front, np.uint8).tobytes(),
            "back": np.ascontiguousarray(self.back, np.uint8).tobytes(),
            "matrix": np.ascontiguousarray(self.matrix, np.uint8).tobytes(),
            "contacts": self.contacts,
            "wall_contacts": self.wall_contacts,
        }

    @classmethod
    def from_wire(cls, d: object) -> WorldSnapshot:
        if not isinstance(d, dict):
            raise ProtocolError("snapshot: expected a map")
        try:
            n = _int(d["n"], 0, 100000)

            def arr(key: str, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
                blob = d[key]
                if not isinstance(blob, bytes):
                    raise ProtocolError(f"snapshot.{key}: expected bytes")
                a = np.frombuffer(blob, dtype=dtype)
                if a.size != int(np.prod(shape)):
                    raise ProtocolError(f"snapshot.{key}: expected {shape}, got {a.size} values")
                return a.reshape(shape).copy()

            snap = cls(
                _int(d["frame"], 0, 2**63 - 1),
                _int(d["scene_ns"], 0, 2**63 - 1),
                _int(d["wall_ns"], 0, 2**63 - 1),
                arr("positions", "<f8", (n, 2)),
                arr("headings", "<f8", (n,)),
                arr("speeds", "<f8", (n,)),
                arr("front", "u1", (n, 3)),
                arr("back", "u1", (n, 3)),
                arr("matrix", "u1", (n, 8, 8, 3)),
                _int(d["contacts"], 0, 2**63 - 1),
                _int(d["wall_contacts"], 0, 2**63 - 1),
            )
        except KeyError as exc:
            raise ProtocolError(f"snapshot: missing {exc}") from None
        for name in ("positions", "headings", "speeds"):
            if not np.all(np.isfinite(getattr(snap, name))):
                raise ProtocolError(f"snapshot.{name}: not finite")
        return snap


def _int(v: object, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ProtocolError(f"expected an integer in [{lo}, {hi}], got {v!r:.40}")
    return v


def _unpack(data: bytes) -> object:
    if len(data) > MAX_BYTES:
        raise ProtocolError(f"world message of {len(data)} bytes exceeds {MAX_BYTES}")
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=True, max_ext_len=0)
    except Exception as exc:  # malformed msgpack in any of its forms
        raise ProtocolError(f"malformed msgpack ({type(exc).__name__})") from None


def encode_request(op: str, request_id: int, args: dict | None = None) -> bytes:
    return msgpack.packb([VERSION, op, request_id, args or {}], use_bin_type=True)


def decode_request(data: bytes) -> tuple[str, int, dict]:
    obj = _unpack(data)
    if not isinstance(obj, list) or len(obj) != 4 or obj[0] != VERSION:
        raise ProtocolError("world request: expected [version, op, id, args]")
    _, op, rid, args = obj
    if op not in OPS:
        raise ProtocolError(f"world request: unknown op {op!r:.40}")
    if not isinstance(args, dict):
        raise ProtocolError("world request: args must be a map")
    return op, _int(rid, 0, 2**63 - 1), args


def encode_reply(request_id: int, ok: bool, payload: object) -> bytes:
    return msgpack.packb([VERSION, ok, request_id, payload], use_bin_type=True)


def decode_reply(data: bytes) -> tuple[int, bool, object]:
    obj = _unpack(data)
    if not isinstance(obj, list) or len(obj) != 4 or obj[0] != VERSION or not isinstance(obj[1], bool):
        raise ProtocolError("world reply: expected [version, ok, id, payload]")
    return _int(obj[2], 0, 2**63 - 1), obj[1], obj[3]


def encode_poses(snap: WorldSnapshot) -> bytes:
    return POSES_TOPIC + msgpack.packb(snap.to_wire(), use_bin_type=True)


def decode_poses(frame: bytes) -> WorldSnapshot:
    if not frame.startswith(POSES_TOPIC):
        raise ProtocolError("poses: missing topic")
    return WorldSnapshot.from_wire(_unpack(frame[len(POSES_TOPIC) :]))
