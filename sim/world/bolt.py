"""One emulated Sphero BOLT: the command side of its firmware, as spherov2 talks to it.

It receives the bytes spherov2 writes to the API characteristic, reassembles API v2 packets
(:mod:`sim.world.packets`), executes the commands the loop uses and answers like the robot:
a response packet with the same device id, command id and sequence number, ids swapped, an
error code, and data where the command returns some. It records what it was told: the drive
command (heading, speed, flags), the front and back LEDs, the 8x8 matrix, and counters.

Fidelity notes (docs/loop.md has the full list):

- Commands are routed by target processor as spherov2 sends them to a BOLT: drive and
  matrix to the secondary processor (0x12), the LED mask to the primary (0x11); a command at
  the wrong processor gets ``bad target id``. Packets without a target go to the primary.
- A drive command takes effect ``actuation_latency_s`` of world time after it arrives.
- Commands before the unlock handshake (``usetheforce...band``) get no answer.
- Commands faster than ``min_command_interval_s`` are executed but counted
  (``interval_violations``): spherov2 keeps 75 ms between packets, so a count here means a
  client bypassed that.
- Unknown commands answer ``bad command id`` (known device) or ``bad device id``.
- ``events`` logs, on the host's monotonic clock (shared by every process and network
  namespace of this machine), when the link went up or down and when a received drive command
  turned the robot from moving to stopped (``stop``) or back (``go``): what a fault test
  needs to time "commanded to stop" without polling fast enough to catch it.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from sim.world import packets as P

PRIMARY, SECONDARY = 0x11, 0x12
UNLOCK = b"usetheforce...band"
FLAG_BACKWARD = 0x01

# (device id, command id) -> (name, processor it lives on or None for any)
COMMANDS: dict[tuple[int, int], tuple[str, int | None]] = {
    (16, 0): ("ping", None),
    (19, 1): ("sleep", None),
    (19, 13): ("wake", None),
    (19, 16): ("battery_percentage", None),
    (22, 6): ("reset_yaw", SECONDARY),
    (22, 7): ("drive_with_heading", SECONDARY),
    (22, 12): ("set_stabilization", SECONDARY),
    (26, 28): ("set_all_leds_8_bit_mask", PRIMARY),
    (26, 45): ("matrix_pixel", SECONDARY),
    (26, 47): ("matrix_one_colour", SECONDARY),
    (26, 62): ("matrix_fill", SECONDARY),
}
KNOWN_DIDS = {did for did, _ in COMMANDS}


@dataclass(frozen=True)
class DriveCommand:
    """A decoded ``drive_with_heading``: BOLT heading (deg, clockwise), speed byte, flags, and
    when it arrived (world time, ns)."""

    heading_deg: int
    speed: int
    flags: int
    received_ns: int


class EmulatedBolt:
    """The firmware side of one BOLT (protocol and recorded state; motion lives in the world).

    ``name``/``address``: what a scan reports; ``actuation_latency_ns``: world time from a drive
    command's arrival to its effect; ``min_command_interval_ns``: see the module docstring.
    """

    def __init__(self, index: int, name: str, address: str, actuation_latency_ns: int,
                 min_command_interval_ns: int, require_unlock: bool = True) -> None:
        self.index, self.name, self.address = index, name, address
        self.actuation_latency_ns = actuation_latency_ns
        self.min_interval_ns = min_command_interval_ns
        self.require_unlock = require_unlock
        self.collector = P.Collector()
        self.unlocked = not require_unlock
        self.connected = False
        self.muted = False
        self.awake = False
        self.drive = DriveCommand(0, 0, 0, 0)      # the command in effect
        self._pending: deque[DriveCommand] = deque()
        self.last_received: DriveCommand | None = None
        self.front = (0, 0, 0)
        self.back = (0, 0, 0)
        self.matrix = np.zeros((8, 8, 3), dtype=np.uint8)  # [y, x, rgb]
        self.yaw_resets: deque[int] = deque()  # world times of reset_yaw commands, taken by the world
        self.counts = dict(packets=0, bad_packets=0, locked_dropped=0, drives=0, led_commands=0,
                           matrix_commands=0, unknown=0, wrong_target=0, bad_data=0,
                           interval_violations=0, connects=0, disconnects=0, muted_dropped=0)
        self.min_interval_seen_ns: int | None = None
        self.events: deque[tuple[str, int]] = deque(maxlen=256)
        self._moving_received = False

    def _event(self, kind: str) -> None:
        self.events.append((kind, time.monotonic_ns()))

    # -- link events --------------------------------------------------------------------------

    def link_up(self) -> None:
        self.connected = True
        self.unlocked = not self.require_unlock
        self.collector = P.Collector()
        self.counts["connects"] += 1
        self._event("up")

    def link_down(self, now_ns: int, stop: bool) -> None:
        """The link dropped; with ``stop`` (the BOLT's behaviour on link loss) it stops at once."""
        self.connected = False
        self.counts["disconnects"] += 1
        self._event("down")
        if stop:
            self._moving_received = False
            self._pending.clear()
            self.drive = DriveCommand(self.drive.heading_deg, 0, 0, now_ns)

    def hold(self, heading_deg: int, now_ns: int) -> None:
        """Stand still at ``heading_deg`` (BOLT frame) at once, dropping commands on their way
        (the robot was picked up and put down elsewhere)."""
        self._moving_received = False
        self._pending.clear()
        self.drive = DriveCommand(heading_deg, 0, 0, now_ns)

    def write_handshake(self, data: bytes) -> None:
        if data == UNLOCK:
            self.unlocked = True

    # -- commands -----------------------------------------------------------------------------

    def write_api(self, data: bytes, now_ns: int) -> list[bytes]:
        """Bytes written to the API characteristic; returns response packets to notify."""
        out = []
        if self.muted:
            self.counts["muted_dropped"] += 1
            return out
        for item in self.collector.feed(data):
            if isinstance(item, P.PacketError):
                self.counts["bad_packets"] += 1
                continue
            self.counts["packets"] += 1
            if not self.unlocked:
                self.counts["locked_dropped"] += 1
                continue
            err, payload = self._execute(item, now_ns)
            if item.wants_response or (item.wants_error_only and err != P.ERR_SUCCESS):
                out.append(P.encode(P.response_to(item, err, payload)))
        return out

    def _execute(self, pkt: P.ApiPacket, now_ns: int) -> tuple[int, bytes]:
        key = (pkt.did, pkt.cid)
        if key not in COMMANDS:
            self.counts["unknown"] += 1
            return (P.ERR_BAD_CID if pkt.did in KNOWN_DIDS else P.ERR_BAD_DID), b""
        name, proc = COMMANDS[key]
        target = pkt.tid if pkt.tid is not None else PRIMARY
        if proc is not None and target != proc:
            self.counts["wrong_target"] += 1
            return P.ERR_BAD_TARGET, b""
        d = pkt.data
        if name == "ping":
            return P.ERR_SUCCESS, d
        if name == "wake":
            self.awake = True
            return P.ERR_SUCCESS, b""
        if name == "sleep":
            self.awake = False
            self._pending.clear()
            self.drive = DriveCommand(self.drive.heading_deg, 0, 0, now_ns)
            return P.ERR_SUCCESS, b""
        if name == "battery_percentage":
            return P.ERR_SUCCESS, bytes([87])
        if name == "drive_with_heading":
            if len(d) != 4:
                self.counts["bad_data"] += 1
                return P.ERR_BAD_DATA_LENGTH, b""
            heading = (d[1] << 8) | d[2]
            if heading > 359:
                self.counts["bad_data"] += 1
                return P.ERR_BAD_PARAMETER, b""
            cmd = DriveCommand(heading, d[0], d[3], now_ns)
            if self.last_received is not None:
                gap = now_ns - self.last_received.received_ns
                if self.min_interval_seen_ns is None or gap < self.min_interval_seen_ns:
                    self.min_interval_seen_ns = gap
                if gap < self.min_interval_ns:
                    self.counts["interval_violations"] += 1
            self.last_received = cmd
            self.counts["drives"] += 1
            if (cmd.speed > 0) != self._moving_received:
                self._moving_received = cmd.speed > 0
                self._event("go" if cmd.speed > 0 else "stop")
            self._pending.append(cmd)
            return P.ERR_SUCCESS, b""
        if name == "reset_yaw":
            self.yaw_resets.append(now_ns)
            return P.ERR_SUCCESS, b""
        if name == "set_stabilization":
            return (P.ERR_SUCCESS, b"") if len(d) == 1 else (P.ERR_BAD_DATA_LENGTH, b"")
        if name == "set_all_leds_8_bit_mask":
            if not d or d[0] & ~0x3F or len(d) != 1 + bin(d[0]).count("1"):
                self.counts["bad_data"] += 1
                return P.ERR_BAD_DATA_LENGTH, b""
            leds = [*self.front, *self.back]
            values = iter(d[1:])
            for bit in range(6):
                if d[0] & (1 << bit):
                    leds[bit] = next(values)
            self.front, self.back = tuple(leds[:3]), tuple(leds[3:])
            self.counts["led_commands"] += 1
            return P.ERR_SUCCESS, b""
        if name in ("matrix_fill", "matrix_pixel", "matrix_one_colour"):
            need = {"matrix_fill": 7, "matrix_pixel": 5, "matrix_one_colour": 3}[name]
            if len(d) != need:
                self.counts["bad_data"] += 1
                return P.ERR_BAD_DATA_LENGTH, b""
            if name == "matrix_one_colour":
                self.matrix[:, :] = list(d)
            elif name == "matrix_pixel":
                x, y = d[0], d[1]
                if x > 7 or y > 7:
                    return P.ERR_BAD_PARAMETER, b""
                self.matrix[y, x] = list(d[2:5])
            else:
                x1, y1, x2, y2 = d[0], d[1], d[2], d[3]
                if max(x1, y1, x2, y2) > 7:
                    return P.ERR_BAD_PARAMETER, b""
                self.matrix[min(y1, y2):max(y1, y2) + 1, min(x1, x2):max(x1, x2) + 1] = list(d[4:7])
            self.counts["matrix_commands"] += 1
            return P.ERR_SUCCESS, b""
        raise AssertionError(f"unhandled command {name}")  # COMMANDS and this method disagree

    def apply_due(self, now_ns: int) -> DriveCommand:
        """The drive command in effect at world time ``now_ns`` (after the actuation latency)."""
        while self._pending and self._pending[0].received_ns + self.actuation_latency_ns <= now_ns:
            self.drive = self._pending.popleft()
        return self.drive

    def state(self) -> dict:
        """What this BOLT was told, as plain data."""
        last = self.last_received
        return {
            "name": self.name, "address": self.address, "connected": self.connected, "awake": self.awake,
            "unlocked": self.unlocked, "muted": self.muted,
            "drive": {"heading_deg": self.drive.heading_deg, "speed": self.drive.speed, "flags": self.drive.flags},
            "last_received": None if last is None else {"heading_deg": last.heading_deg, "speed": last.speed,
                                                        "flags": last.flags, "received_ns": last.received_ns},
            "front": list(self.front), "back": list(self.back), "matrix": self.matrix.tolist(),
            "counts": dict(self.counts), "events": [list(e) for e in self.events],
            "min_interval_s": None if self.min_interval_seen_ns is None else self.min_interval_seen_ns / 1e9,
        }
