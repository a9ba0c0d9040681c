"""One emulated Sphero BOLT: the command side of its firmware, as spherov2 talks to it.

It receives the bytes spherov2 writes to the API characteristic, reassembles API v2 packets
(:mod:`sim.world.packets`), executes the commands the loop uses and answers like the robot:
a response packet with the same device id, command id and sequence number, ids swapped, an
error code, and data where the command returns some. It records what it was told: the drive
command (heading, speed, flags), the front and back LEDs, the 8x8 matrix, and counters.

Fidelity notes (docs/explanations/closed-loop.md has the full list):

- Commands are routed by target processor as spherov2 sends them to a BOLT: drive and
  matrix to the secondary processor (0x12), the LED mask to the primary (0x11); a command at
  the wrong processor gets ``bad target id``. Packets without a target go to the primary.
- A drive command takes effect ``actuation_latency_s`` of world time after it arrives.
- Commands before the unlock handshake (``usetheforce...band``) get no answer.
- Commands faster than ``min_command_interval_s`` are executed but counted
  (``interval_violations``): spherov2 keeps 75 ms between packets, so a count here means a
  client bypassed that.
- Unknown commands answer ``bad command id`` (known device) or ``bad device id``; the battery
  percentage command (19/16), which spherov2's BOLT toy does not use, is unknown here.
- Sleep (:class:`~sim.world.config.BoltPower`): after ``sleep_after_idle_s`` without a command
  the BOLT sends will-sleep (19/25) ahead and did-sleep (19/26), stops, goes dark and answers
  ``target unavailable`` (0x0A) to everything but power (19) and ping commands, executing
  nothing, until a wake (19/13); for ``wake_ready_s`` after that wake the secondary processor
  (drive, matrix) still answers ``target unavailable``. Notifications carry sequence 0xFF
  (spherov2's listener keys) and go out with the next answer or from :meth:`EmulatedBolt.tick`.
- Battery: voltage (19/3, centivolts, two bytes big-endian) and voltage state (19/23: 1 ok,
  2 low, 3 critical) from a battery that drains linearly in world time.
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
from sim.world.config import BoltPower

PRIMARY, SECONDARY = 0x11, 0x12
UNLOCK = b"usetheforce...band"
FLAG_BACKWARD = 0x01

# (device id, command id) -> (name, processor it lives on or None for any)
COMMANDS: dict[tuple[int, int], tuple[str, int | None]] = {
    (16, 0): ("ping", None),
    (19, 1): ("sleep", None),
    (19, 13): ("wake", None),
    (19, 3): ("battery_voltage", None),
    (19, 23): ("battery_voltage_state", None),
    (22, 6): ("reset_yaw", SECONDARY),
    (22, 7): ("drive_with_heading", SECONDARY),
    (22, 12): ("set_stabilization", SECONDARY),
    (26, 28): ("set_all_leds_8_bit_mask", PRIMARY),
    (26, 45): ("matrix_pixel", SECONDARY),
    (26, 47): ("matrix_one_colour", SECONDARY),
    (26, 62): ("matrix_fill", SECONDARY),
}
KNOWN_DIDS = {did for did, _ in COMMANDS}
POWER_DID, PING = 19, (16, 0)
WILL_SLEEP, DID_SLEEP = (19, 25), (19, 26)
NOTIFY_SEQ = 0xFF
VOLTAGE_OK, VOLTAGE_LOW, VOLTAGE_CRITICAL = 1, 2, 3  # spherov2's BatteryVoltageStates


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
    command's arrival to its effect; ``min_command_interval_ns``: see the module docstring;
    ``power``: sleep and battery. World time starts at the first time the BOLT is told.
    """

    def __init__(
        self,
        index: int,
        name: str,
        address: str,
        actuation_latency_ns: int,
        min_command_interval_ns: int,
        require_unlock: bool = True,
        power: BoltPower | None = None,
    ) -> None:
        self.index, self.name, self.address = index, name, address
        self.actuation_latency_ns = actuation_latency_ns
        self.min_interval_ns = min_command_interval_ns
        self.require_unlock = require_unlock
        self.collector = P.Collector()
        self.unlocked = not require_unlock
        self.connected = False
        self.muted = False
        self.power = power or BoltPower()
        self.asleep = False
        self._t0_ns: int | None = None  # world time of the first call: battery and idle start
        self._now_ns = 0  # latest world time seen
        self._active_ns = 0  # last command that keeps the BOLT awake
        self._ready_ns = 0  # secondary processor ready again (after a wake)
        self._warned = False  # will-sleep sent for this idle spell
        self._notices: list[bytes] = []  # notifications not yet sent
        self.drive = DriveCommand(0, 0, 0, 0)  # the command in effect
        self._pending: deque[DriveCommand] = deque()
        self.last_received: DriveCommand | None = None
        self.front = (0, 0, 0)
        self.back = (0, 0, 0)
        self.matrix = np.zeros((8, 8, 3), dtype=np.uint8)  # [y, x, rgb]
        self.yaw_resets: deque[int] = deque()  # world times of reset_yaw commands, taken by the world
        self.counts = dict(
            packets=0,
            bad_packets=0,
            locked_dropped=0,
            drives=0,
            led_commands=0,
            matrix_commands=0,
            unknown=0,
            wrong_target=0,
            bad_data=0,
            interval_violations=0,
            connects=0,
            disconnects=0,
            muted_dropped=0,
            not_ready=0,
            asleep_refused=0,
            sleeps=0,
            wakes=0,
        )
        self.min_interval_seen_ns: int | None = None
        self.events: deque[tuple[str, int]] = deque(maxlen=256)
        self._moving_received = False

    def _event(self, kind: str) -> None:
        self.events.append((kind, time.monotonic_ns()))

    @property
    def awake(self) -> bool:
        return not self.asleep

    # -- power --------------------------------------------------------------------------------

    def _start(self, now_ns: int) -> None:
        if self._t0_ns is None:
            self._t0_ns = self._active_ns = now_ns

    def battery_v(self, now_ns: int) -> float:
        """Battery voltage at world time ``now_ns``."""
        self._start(now_ns)
        p = self.power
        return max(0.0, p.battery_start_v - p.battery_drain_v_h * (now_ns - self._t0_ns) / 3.6e12)

    def voltage_state(self, now_ns: int) -> int:
        v, p = self.battery_v(now_ns), self.power
        return VOLTAGE_CRITICAL if v < p.battery_critical_v else VOLTAGE_LOW if v < p.battery_low_v else VOLTAGE_OK

    def _notify(self, key: tuple[int, int]) -> None:
        if self.connected:
            pkt = P.ApiPacket(
                P.FLAG_IS_ACTIVITY | P.FLAG_HAS_TARGET | P.FLAG_HAS_SOURCE,
                key[0],
                key[1],
                NOTIFY_SEQ,
                tid=0x01,
                sid=PRIMARY,
            )
            self._notices.append(P.encode(pkt))

    def fall_asleep(self, now_ns: int) -> None:
        """Sleep now (as after the idle time, or a sleep command): did-sleep, stop, go dark."""
        self.asleep = True
        self.counts["sleeps"] += 1
        self._event("sleep")
        self._notify(DID_SLEEP)
        self._moving_received = False
        self._pending.clear()
        self.drive = DriveCommand(self.drive.heading_deg, 0, 0, now_ns)
        self.front = self.back = (0, 0, 0)
        self.matrix[:] = 0

    def _advance(self, now_ns: int) -> None:
        """Sleep when idle long enough (world time ``now_ns``)."""
        self._start(now_ns)
        self._now_ns = max(self._now_ns, now_ns)
        idle_s = self.power.sleep_after_idle_s
        if self.asleep or idle_s <= 0:
            return
        idle_ns = now_ns - self._active_ns
        if not self._warned and idle_ns >= (idle_s - self.power.will_sleep_notice_s) * 1e9:
            self._warned = True
            self._notify(WILL_SLEEP)
        if idle_ns >= idle_s * 1e9:
            self.fall_asleep(now_ns)

    def tick(self, now_ns: int) -> list[bytes]:
        """Advance sleep to world time ``now_ns``; the notifications to send (API packets)."""
        self._advance(now_ns)
        out, self._notices = self._notices, []
        return out

    # -- link events --------------------------------------------------------------------------

    def link_up(self) -> None:
        self.connected = True
        self.unlocked = not self.require_unlock
        self.collector = P.Collector()
        self._notices = []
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
        out: list[bytes] = []
        if self.muted:
            self.counts["muted_dropped"] += 1
            return out
        self._advance(now_ns)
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
        out[:0], self._notices = self._notices, []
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
        if self.asleep and pkt.did != POWER_DID and key != PING:
            self.counts["asleep_refused"] += 1
            return P.ERR_TARGET_UNAVAILABLE, b""
        if target == SECONDARY and now_ns < self._ready_ns:
            self.counts["not_ready"] += 1
            return P.ERR_TARGET_UNAVAILABLE, b""
        # any command the BOLT executes restarts its idle time
        self._active_ns = now_ns
        self._warned = False
        d = pkt.data
        if name == "ping":
            return P.ERR_SUCCESS, d
        if name == "wake":
            if self.asleep:
                self.asleep = False
                self.counts["wakes"] += 1
                self._event("wake")
                self._ready_ns = now_ns + int(self.power.wake_ready_s * 1e9)
            return P.ERR_SUCCESS, b""
        if name == "sleep":
            if not self.asleep:
                self.fall_asleep(now_ns)
            return P.ERR_SUCCESS, b""
        if name == "battery_voltage":
            return P.ERR_SUCCESS, int(round(self.battery_v(now_ns) * 100)).to_bytes(2, "big")
        if name == "battery_voltage_state":
            return P.ERR_SUCCESS, bytes([self.voltage_state(now_ns)])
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
                self.matrix[min(y1, y2) : max(y1, y2) + 1, min(x1, x2) : max(x1, x2) + 1] = list(d[4:7])
            self.counts["matrix_commands"] += 1
            return P.ERR_SUCCESS, b""
        raise AssertionError(f"unhandled command {name}")  # COMMANDS and this method disagree

    def apply_due(self, now_ns: int) -> DriveCommand:
        """The drive command in effect at world time ``now_ns`` (after the actuation latency)."""
        self._advance(now_ns)
        while self._pending and self._pending[0].received_ns + self.actuation_latency_ns <= now_ns:
            self.drive = self._pending.popleft()
        return self.drive

    def state(self) -> dict:
        """What this BOLT was told, as plain data."""
        last = self.last_received
        return {
            "name": self.name,
            "address": self.address,
            "connected": self.connected,
            "awake": self.awake,
            "unlocked": self.unlocked,
            "muted": self.muted,
            "drive": {"heading_deg": self.drive.heading_deg, "speed": self.drive.speed, "flags": self.drive.flags},
            "last_received": None
            if last is None
            else {
                "heading_deg": last.heading_deg,
                "speed": last.speed,
                "flags": last.flags,
                "received_ns": last.received_ns,
            },
            "front": list(self.front),
            "back": list(self.back),
            "matrix": self.matrix.tolist(),
            "counts": dict(self.counts),
            "events": [list(e) for e in self.events],
            "min_interval_s": None if self.min_interval_seen_ns is None else self.min_interval_seen_ns / 1e9,
            "asleep": self.asleep,
            "battery_v": None if self._t0_ns is None else round(self.battery_v(self._now_ns), 3),
        }
