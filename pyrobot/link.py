"""The link from a worker to its robot: one protocol, spherov2's BOLT client behind it.

:class:`RobotLink` is what the worker calls. :class:`SpheroLink` implements it on spherov2's
BOLT toy (the toy/command layer: ``drive_with_heading``, LED and matrix commands), never the
EDU layer, whose background thread re-sends the last speed every 0.8 s and so keeps a robot
rolling when its controller hangs.

The transport is configuration (:class:`LinkConfig`):

- ``bleak``: spherov2's ``BleakAdapter`` on one of this host's Bluetooth adapters
  (``bt_adapter``, handed to bleak as ``bluez={"adapter": ...}``); the device found by the
  scan (a ``BLEDevice``) and ``connect_timeout_s`` go to bleak's connect, so bleak does not
  scan again inside spherov2's fixed 5 s;
- ``tcp``: spherov2's TCP adapter (its unbounded waits bounded: :func:`tcp_adapter_class`) to
  a relay that speaks spherov2's TCP protocol: the project's ``flock relay``
  (:mod:`pyrobot.relay`; spherov2's own ``tcp_server`` is broken with bleak 3) in front of a
  Bluetooth adapter on another host, or the simulated world's emulated BOLTs
  (:mod:`sim.world`). The worker's code is the same for all three.

Timing (why the mailbox): spherov2's sender thread sleeps 75 ms (``cmd_safe_interval``) after
every packet and ``_execute`` blocks until the robot answers. The control loop never calls
spherov2: it posts the newest command into a one-slot, latest-wins mailbox and returns at once;
a sender thread owned by the link takes whatever is newest when spherov2 can write it at once
(one interval after the last write: handed over earlier, a command would sit in spherov2's
queue during its sleep and go out up to 75 ms stale; measured with ``flock calibrate delay``). All
spherov2 calls (connect, identity, drive, teardown) happen on that one thread.

Failures: an acknowledgement later than ``ack_timeout_s`` counts as a timeout (spherov2's own
wait is 10 s, too long to notice a dead link); ``max_ack_timeouts`` in a row, or any transport
error, drops the link and reconnects with exponential backoff, then re-sends the identity
pattern and the newest command. spherov2's sender thread ends on the first write its transport
refuses (a relay answering ERROR because the robot's side dropped): the link counts that as a
transport error at once, not as acknowledgement timeouts. The backoff counts from the start of
the failed attempt (a scan that found nothing has waited already), and while a relay refuses
connections it is probed every ``backoff_initial_s``, so a relay or robot that is back is used
at once rather than after a grown backoff. :meth:`SpheroLink.close` sends a stop, waits for it
(bounded) and disconnects. Once closing, no drive command is accepted: stopping wins.

Robot errors: every answer's error code is checked (spherov2 ignores them): a refused command
is not delivered, and its code is counted (``LinkStats.error_codes``) and logged. ``target
unavailable`` (0x0A) means the robot sleeps or, just after a wake, is not ready: the link wakes
it, shows the identity pattern again (retrying while the robot is not ready, up to
``wake_retry_s``) and re-sends the newest command.

Sleep and battery: a BOLT sleeps after some idle time and then ignores drive commands. When
nothing was written for ``keepalive_s`` the link sends a wake (harmless when awake); on the
BOLT's will-sleep notification it sends one at once; on did-sleep it wakes the robot, shows the
identity again and re-sends the newest command. New lights (:meth:`SpheroLink.show_identity`,
a calibration's) go out on the live link at the sender's next slot, before a drive command
waiting but never before a stop, and on every reconnect after. The battery's voltage state (19/23) and voltage
(19/3) are read at connect and every ``battery_period_s`` (``LinkStats.battery_state``,
``battery_v``); the worker holds a robot whose battery is critical.

Connecting: Bluetooth controllers fail when two connects run at once on one adapter, so every
connect (scan, connect, handshake, identity pattern) holds an :class:`AdapterLock`: an
exclusive ``flock`` on a file named after the adapter, shared by every process on the host.
The kernel releases a ``flock`` when its holder dies, so a crashed worker never wedges the
adapter. The lock does not span hosts: a relay host serialises its own connects.
"""

from __future__ import annotations

import asyncio
import errno
import fcntl
import logging
import os
import re
import socket
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple, Protocol

import bleak
from spherov2.adapter.bleak_adapter import BleakAdapter
from spherov2.adapter.tcp_adapter import get_tcp_adapter
from spherov2.commands.drive import DriveFlags
from spherov2.controls.v2 import Packet
from spherov2.toy.bolt import BOLT
from spherov2.types import ToyType

from shared.bolt import COMMAND_INTERVAL_S, IdentityPattern
from shared.config import setting, validate
from shared.errors import ConfigError, DeadlineError, HardwareError

TRANSPORTS = ("tcp", "bleak")
TARGET_UNAVAILABLE = 0x0A  # spherov2's Packet.Error.target_unavailable
BATTERY_STATES = ("unknown", "ok", "low", "critical")  # spherov2's BatteryVoltageStates 0..3

log = logging.getLogger(__name__)


class RobotError(HardwareError):
    """The robot answered a command with an error code (``code``, spherov2's
    ``Packet.Error``) for command ``(did, cid)``."""

    def __init__(self, code: int, did: int, cid: int) -> None:
        self.code, self.did, self.cid = code, did, cid
        super().__init__(f"robot answered {_error_name(code)} (0x{code:02X}) to command {did}/{cid}")


def _error_name(code: int) -> str:
    try:
        return Packet.Error(code).name
    except ValueError:
        return "unknown error"


@dataclass(frozen=True)
class LinkConfig:
    """How a worker reaches its robot.

    ``name``: the BOLT's Bluetooth name (``SB-XXXX``); ``address``: its address, to skip the
    scan; ``tcp_host``/``tcp_port``: the relay for ``transport = "tcp"``; ``bt_adapter``: the
    adapter whose connect lock this link takes (for a relay, name the relay's adapter, e.g.
    ``"relay-host:hci0"``; only local processes share the lock).
    """

    transport: str = setting("tcp", choices=TRANSPORTS)
    name: str = "SB-0000"
    address: str = ""
    tcp_host: str = "127.0.0.1"
    tcp_port: int = setting(50004, lo=1, hi=65535)
    bt_adapter: str = "hci0"
    scan_timeout_s: float = setting(5.0, lo=0.1, hi=120.0)
    connect_timeout_s: float = setting(20.0, lo=0.5, hi=600.0)
    lock_timeout_s: float = setting(60.0, lo=0.0, hi=3600.0)
    ack_timeout_s: float = setting(0.5, lo=0.01, hi=10.0)
    max_ack_timeouts: int = setting(3, lo=1, hi=1000)
    backoff_initial_s: float = setting(0.2, lo=0.01, hi=60.0)
    backoff_max_s: float = setting(5.0, lo=0.01, hi=600.0)
    command_interval_s: float = setting(COMMAND_INTERVAL_S, lo=0.0, hi=1.0)
    close_timeout_s: float = setting(
        2.0, lo=0.05, hi=60.0, doc="how long close() waits for its stop, through a reconnect if the link is down"
    )
    keepalive_s: float = setting(10.0, lo=0.1, hi=600.0, doc="wake a robot nothing was sent to for this long")
    battery_period_s: float = setting(30.0, lo=0.5, hi=3600.0, doc="how often the battery state is read")
    wake_retry_s: float = setting(2.0, lo=0.0, hi=60.0, doc="how long a robot may answer 'not ready' after a wake")
    max_speed_m_s: float = setting(2.0, lo=0.01, hi=10.0, doc="ground speed at speed byte 255 (calibrate)")
    identity: IdentityPattern = field(default_factory=IdentityPattern)

    def __post_init__(self) -> None:
        validate(self, "link.")
        if not re.fullmatch(r"[A-Za-z0-9_.:-]{1,64}", self.bt_adapter):
            raise ConfigError(f"link.bt_adapter = {self.bt_adapter!r}: letters, digits and _.:- only")
        if not self.name and not self.address:
            raise ConfigError("link.name: a Bluetooth name or an address is needed")


class LinkStats(NamedTuple):
    state: str  # "idle", "connecting", "up", "unresponsive" (an ack timed out), "down", "closed"
    posted: int  # commands handed to the mailbox
    sent: int  # commands handed to spherov2
    coalesced: int  # commands replaced in the mailbox by a newer one before sending
    ack_timeouts: int
    errors: int
    connects: int  # successful connects (1 + reconnects)
    last_write_ns: int  # when the newest command was handed to spherov2 (monotonic)
    robot_errors: int = 0  # answers with an error code (any command)
    error_codes: tuple = ()  # ((code, count), ...) of those answers, by code
    wakes: int = 0  # wakes after a sleep or a "not ready" (identity shown again)
    sleeps: int = 0  # did-sleep notifications
    keepalives: int = 0  # wakes sent to keep an idle robot awake
    battery_state: str = ""  # "", or one of BATTERY_STATES (last read)
    battery_v: float = 0.0  # last read battery voltage (V), 0 before the first read


class RobotLink(Protocol):
    """What a worker needs from its robot. Headings are BOLT degrees 0..359 (clockwise, the
    robot's yaw frame), speeds the BOLT's byte 0..255. ``drive`` and ``stop`` never block;
    they return a ticket for :meth:`wait_delivered`."""

    def connect(self, timeout_s: float | None = None, abort: Callable[[], bool] | None = None) -> None: ...
    def set_identity(self, pattern: IdentityPattern) -> None: ...
    def show_identity(self, pattern: IdentityPattern, timeout_s: float) -> bool: ...
    def drive(self, heading_deg: int, speed: int) -> int: ...
    def stop(self) -> int: ...
    def wait_delivered(self, ticket: int, timeout_s: float) -> bool: ...
    def set_command_interval(self, seconds: float) -> None: ...
    def close(self) -> None: ...
    def stats(self) -> LinkStats: ...
    def __enter__(self) -> RobotLink: ...
    def __exit__(self, *exc: object) -> None: ...


class AdapterLock:
    """Exclusive, cross-process lock on one Bluetooth adapter (an ``flock`` on
    ``$VISFLOCK_LOCK_DIR/visflock-bt-<adapter>.lock``, default directory ``/tmp``).

    ``acquire`` polls with a deadline instead of blocking, so a worker asked to exit while
    waiting for its turn exits. Released by ``release``, or by the kernel if the process dies.
    """

    def __init__(self, adapter: str, directory: str | Path | None = None) -> None:
        d = Path(directory or os.environ.get("VISFLOCK_LOCK_DIR", "/tmp"))
        safe = re.sub(r"[^A-Za-z0-9_.-]", "_", adapter)
        self.path = d / f"visflock-bt-{safe}.lock"
        self._fd: int | None = None

    def acquire(self, timeout_s: float, cancelled: threading.Event | None = None) -> None:
        deadline = time.monotonic() + timeout_s
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    self._fd = fd
                    return
                except OSError as exc:
                    if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                        raise
                if time.monotonic() >= deadline or (cancelled is not None and cancelled.is_set()):
                    raise DeadlineError(
                        f"Bluetooth adapter {self.path.name}: another connect held it for more than {timeout_s:g} s"
                    )
                time.sleep(0.02)
        except BaseException:
            if self._fd is None:
                os.close(fd)
            raise

    def release(self) -> None:
        if self._fd is not None:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            finally:
                os.close(self._fd)
                self._fd = None

    def __enter__(self) -> AdapterLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


_BOLT_CLASS = None


def bolt_class():
    """spherov2's BOLT toy with three knobs made explicit: how long ``_execute`` waits for the
    robot's answer (``ack_timeout_s``; spherov2 waits 10 s), the command interval (per instance
    ``toy_type``), and the answer's error code, which raises :class:`RobotError` (spherov2
    passes ``check_error=False``: any answer would count as delivered). Everything else,
    packets included, is spherov2's own code."""
    global _BOLT_CLASS
    if _BOLT_CLASS is None:

        class PacedBOLT(BOLT):
            ack_timeout_s = 0.5
            sender_error: BaseException | None = None  # why spherov2's sender thread ended

            def _Toy__process_packet(self):
                # spherov2's sender thread (started by Toy.__enter__) ends on the first write
                # its transport refuses (a relay's ERROR answer, a lost connection); every
                # command after that would sit in its queue and only time out. Record why,
                # and fail the answers waited for now: the link sees a transport error at
                # once, not max_ack_timeouts acknowledgement timeouts later.
                try:
                    super()._Toy__process_packet()
                except BaseException as exc:  # noqa: BLE001 (the thread's end is reported, not raised)
                    self.sender_error = exc
                    log.debug("robot %s: spherov2's sender ended: %s", self.name, exc)
                    lost = ConnectionError(f"the transport refused a write: {exc}")
                    for waiting in list(self._Toy__waiting.values()):
                        while not waiting.empty():
                            future = waiting.get()
                            if not future.done():
                                future.set_exception(lost)

            def _sender_lost(self) -> ConnectionError | None:
                exc = self.sender_error
                return None if exc is None else ConnectionError(f"the transport refused a write: {exc}")

            def _wait_packet(self, key, timeout=None, check_error=False):
                try:
                    return super()._wait_packet(key, self.ack_timeout_s if timeout is None else timeout, check_error)
                except TimeoutError:
                    lost = self._sender_lost()  # it ended before this wait was registered
                    if lost is not None:
                        raise lost from None
                    raise

            def _execute(self, packet):
                lost = self._sender_lost()
                if lost is not None:
                    raise lost  # nobody would write it
                answer = super()._execute(packet)
                if int(answer.err) != 0:
                    raise RobotError(int(answer.err), packet.did, packet.cid)
                return answer

        _BOLT_CLASS = PacedBOLT
    return _BOLT_CLASS


# private attributes of spherov2 0.12's Toy that PacedBOLT overrides or reads (name-mangled;
# tests/test_link_versions.py checks the installed spherov2 still has them)
TOY_PRIVATES = ("_Toy__process_packet", "_Toy__waiting", "_Toy__packet_queue")

# private attributes of spherov2 0.12's BleakAdapter that AdapterBleak sets and cleans up
# (name-mangled; tests/test_link_versions.py checks the installed spherov2 still uses them)
BLEAK_ADAPTER_PRIVATES = (
    "_BleakAdapter__event_loop",
    "_BleakAdapter__device",
    "_BleakAdapter__lock",
    "_BleakAdapter__thread",
    "_BleakAdapter__execute",
)

_BLEAK_CLASSES: dict[tuple, type] = {}


def bleak_adapter_class(adapter: str, backends: tuple[type, type] | None = None):
    """spherov2's ``BleakAdapter`` on a chosen BlueZ adapter (``hci0``, ``hci1``, ...).

    spherov2's adapter always uses the host's default adapter, scans again inside its connect
    (it passes bleak an address) with a fixed 5 s timeout, and leaks its event-loop thread when
    bleak's ``disconnect`` raises. This subclass passes ``bluez={"adapter": ...}`` to bleak's
    scanner and client, takes a ``BLEDevice`` (or an address) and a connect timeout
    (``AdapterBleak(device, connect_timeout_s=...)``), and stops, joins and closes its event
    loop whatever ``close`` meets. Anything not named ``hciN`` (a lock name such as
    ``relay-host:hci0``) means the default adapter.

    ``backends``: ``(client backend, scanner backend)`` classes handed to bleak's
    ``BleakClient(..., backend=)`` / ``BleakScanner(backend=)`` (tests: the emulated BOLTs of
    :mod:`sim.world.bleak_backend`); ``None``: bleak's platform backend."""
    if not re.fullmatch(r"hci\d+", adapter):
        adapter = ""
    key = (adapter, backends)
    cls = _BLEAK_CLASSES.get(key)
    if cls is not None:
        return cls

    common = {"bluez": {"adapter": adapter}} if adapter else {}
    client_kw = dict(common, **({"backend": backends[0]} if backends else {}))
    scan_kw = dict(common, **({"backend": backends[1]} if backends else {}))

    class AdapterBleak(BleakAdapter):
        @staticmethod
        def scan_toys(timeout: float = 5.0):
            return asyncio.run(bleak.BleakScanner.discover(timeout, **scan_kw))

        @staticmethod
        def scan_toy(name: str, timeout: float = 5.0):
            return asyncio.run(
                bleak.BleakScanner.find_device_by_filter(lambda _, a: a.local_name == name, timeout, **scan_kw)
            )

        def __init__(self, address_or_device, connect_timeout_s: float = 5.0):
            # spherov2's __init__ with the client made our way; its private attributes are
            # name-mangled to _BleakAdapter__*, which its other methods use.
            self._BleakAdapter__event_loop = asyncio.new_event_loop()
            self._BleakAdapter__device = bleak.BleakClient(address_or_device, timeout=connect_timeout_s, **client_kw)
            self._BleakAdapter__lock = threading.Lock()
            self._BleakAdapter__thread = threading.Thread(
                target=self._BleakAdapter__event_loop.run_forever, name="bleak-loop", daemon=True
            )
            self._BleakAdapter__thread.start()
            try:
                self._BleakAdapter__execute(self._BleakAdapter__device.connect())
            except BaseException:
                self.close(False)
                raise

        def close(self, disconnect=True):
            try:
                super().close(disconnect)
            finally:
                # spherov2 stops its loop only after a disconnect that did not raise
                loop, thread = self._BleakAdapter__event_loop, self._BleakAdapter__thread
                if not loop.is_closed():
                    loop.call_soon_threadsafe(loop.stop)
                    thread.join(5.0)
                    if not thread.is_alive():
                        loop.close()

    AdapterBleak.adapter_name = adapter or "default"
    _BLEAK_CLASSES[key] = AdapterBleak
    return AdapterBleak


def tcp_adapter_class(host: str, port: int, request_timeout_s: float):
    """spherov2's ``TCPAdapter`` to the relay at ``host:port``, with its one unbounded wait
    bounded. spherov2 waits for the relay's answer to each request without a deadline, and when
    the relay closes the connection its receiver thread ends but leaves every request in flight
    waiting for ever: the toy's sender thread hangs in ``write``, the toy's teardown (which
    joins that thread) never returns, and the link stays down for good. Here the receiver's end
    fails every waiting request, and no request waits longer than ``request_timeout_s`` (the
    relay's connect to its robot included)."""
    base = get_tcp_adapter(host, port)

    class RelayAdapter(base):
        # spherov2's private names, as its own methods spell them (name-mangled)
        def _TCPAdapter__recv(self):  # the receiver thread spherov2's __init__ starts
            try:
                super()._TCPAdapter__recv()
            finally:
                waiting = self._TCPAdapter__sequence_wait
                lost = ConnectionError(f"relay {host}:{port} closed the connection")
                for seq in list(waiting):
                    future = waiting.pop(seq, None)
                    if future is not None and not future.done():
                        future.set_exception(lost)

        def _TCPAdapter__send(self, op, payload):
            if not self._TCPAdapter__thread.is_alive():
                raise ConnectionError(f"relay {host}:{port}: connection lost")
            seq = self._TCPAdapter__sequence
            self._TCPAdapter__sequence = (seq + 1) % 0x100
            answer = self._TCPAdapter__sequence_wait[seq] = Future()
            self._TCPAdapter__socket.sendall(op + bytes([seq]) + payload)
            try:
                answer.result(request_timeout_s)
            except TimeoutError:
                self._TCPAdapter__sequence_wait.pop(seq, None)
                raise TimeoutError(f"relay {host}:{port}: no answer within {request_timeout_s:g} s") from None

    return RelayAdapter


class _Device(NamedTuple):
    name: str
    address: str
    handle: object = None  # what the transport connects with (bleak: the scanned BLEDevice)


class _LinkDown(Exception):
    """The transport failed; reconnect."""


class _RelayUnreachable(HardwareError):
    """The relay (``transport = "tcp"``) refused or did not answer a TCP connect."""


class SpheroLink:
    """:class:`RobotLink` on spherov2's BOLT client (see the module docstring).

    ``bleak_backends``: ``(client, scanner)`` backend classes for bleak (transport ``bleak``
    only; tests pass :mod:`sim.world.bleak_backend`'s); ``None``: bleak's platform backend."""

    def __init__(self, config: LinkConfig, bleak_backends: tuple[type, type] | None = None) -> None:
        self.config = config
        self._bleak_backends = bleak_backends
        self._cond = threading.Condition()
        self._pending: tuple[int, int, int] | None = None  # (ticket, heading, speed)
        self._ticket = 0
        self._delivered = 0
        self._closing = False
        self._want_connect = False
        self._connected_once = threading.Event()
        self._connect_error: BaseException | None = None
        self._cancel = threading.Event()
        self._identity = config.identity
        # lights asked for on the live link, and the newest request the robot has shown
        self._show_wanted = 0
        self._show_done = 0
        self._stop_wanted = False  # stop() or close() posted: that command goes before any lights
        self._interval = config.command_interval_s
        self._last_heading = 0
        self._state = "idle"
        self._toy = None
        self._counts = dict(
            posted=0,
            sent=0,
            coalesced=0,
            ack_timeouts=0,
            errors=0,
            connects=0,
            robot_errors=0,
            wakes=0,
            sleeps=0,
            keepalives=0,
        )
        self._error_codes: dict[int, int] = {}
        self._battery = ("", 0.0)
        self._last_cmd: tuple[int, int, int] | None = None  # the newest command sent
        # housekeeping, all on the sender thread: a wake is owed (the robot slept or was not
        # ready), the next keep-alive and the next battery read are due (monotonic ns)
        self._need_wake = False
        self._keepalive_due_ns = 0
        self._battery_due_ns = 0
        self._last_write_ns = 0
        self._idle_at_ns = 0  # monotonic ns when spherov2's sender has slept its interval
        # the sender thread waits for a command (not for spherov2's interval to pass): only
        # then does a new command need to wake it
        self._awaiting_command = False
        self._thread = threading.Thread(target=self._run, name=f"link-{config.name}", daemon=True)
        self._started = False

    # -- RobotLink ----------------------------------------------------------------------------

    def connect(self, timeout_s: float | None = None, abort: Callable[[], bool] | None = None) -> None:
        """Connect (in the sender thread) and wait for the first connection; the link keeps
        reconnecting by itself afterwards. ``abort()`` true ends the wait early (no error).
        Raises DeadlineError (with the last connect error) when the deadline passes."""
        timeout = self.config.connect_timeout_s if timeout_s is None else timeout_s
        with self._cond:
            self._want_connect = True
            self._connect_error = None
            if not self._started:
                self._started = True
                self._thread.start()
            self._cond.notify_all()
        deadline = time.monotonic() + timeout
        while not self._connected_once.wait(min(0.05, max(0.0, deadline - time.monotonic()))):
            if abort is not None and abort():
                return
            if time.monotonic() >= deadline:
                err = self._connect_error
                raise DeadlineError(
                    f"robot {self.config.name}: not connected within {timeout:g} s"
                    + (f" (last error: {err})" if err else "")
                )

    def set_identity(self, pattern: IdentityPattern) -> None:
        """Use ``pattern``; sent on every (re)connect. Set it before :meth:`connect`."""
        self._identity = pattern

    def show_identity(self, pattern: IdentityPattern, timeout_s: float) -> bool:
        """Show ``pattern`` now, on the live link (a reconnect would cost a scan, a connect
        and the adapter's lock), and on every reconnect from now on. True once the robot
        has acknowledged it within ``timeout_s``; False past it (still shown when the link
        allows) or when the link is closing. The pattern's three packets go out at the sender's
        next slot, before a drive command waiting then (not before a :meth:`stop`), which
        follows them: meant for a robot at speed 0 (a calibration), not between a moving
        robot's commands."""
        with self._cond:
            if self._closing:
                return False
            self._identity = pattern
            self._show_wanted += 1
            wanted = self._show_wanted
            self._cond.notify_all()
            deadline = time.monotonic() + timeout_s
            while self._show_done < wanted:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._closing:
                    return False
                self._cond.wait(remaining)
            return True

    def set_command_interval(self, seconds: float) -> None:
        """The pause spherov2's sender keeps after each packet. ``0`` when the caller paces
        commands itself (the lockstep clock paces them in simulated time)."""
        self._interval = max(0.0, float(seconds))
        toy = self._toy
        if toy is not None:
            self._apply_interval(toy)

    def drive(self, heading_deg: int, speed: int) -> int:
        heading_deg, speed = int(heading_deg) % 360, max(0, min(255, int(speed)))
        with self._cond:
            if self._closing:
                return self._ticket  # stopping wins: nothing after close
            return self._post(heading_deg, speed)

    def stop(self) -> int:
        with self._cond:
            self._stop_wanted = True
            return self._post(self._last_heading, 0, force=True)

    def wait_delivered(self, ticket: int, timeout_s: float) -> bool:
        """Wait until command ``ticket`` (or a newer one) was acknowledged by the robot."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._delivered < ticket:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True

    def close(self) -> None:
        """Stop the robot (bounded wait for its acknowledgement), then disconnect.

        The wait covers a link that is down and reconnecting too: a robot whose link dropped
        may keep rolling its last command (whether a BOLT stops when its link drops is not
        known), and the stop is the last chance to stop it. A link that never connected sent
        nothing, so it does not wait."""
        with self._cond:
            self._closing = True
            self._stop_wanted = True
            ticket = self._post(self._last_heading, 0, force=True)
            self._cond.notify_all()
        if self._started and self._connected_once.is_set():
            self.wait_delivered(ticket, self.config.close_timeout_s)
        self._cancel.set()
        with self._cond:
            self._cond.notify_all()
        if self._started:
            self._thread.join(self.config.close_timeout_s)
        self._state = "closed"

    def stats(self) -> LinkStats:
        c = self._counts
        return LinkStats(
            self._state,
            c["posted"],
            c["sent"],
            c["coalesced"],
            c["ack_timeouts"],
            c["errors"],
            c["connects"],
            self._last_write_ns,
            c["robot_errors"],
            tuple(sorted(self._error_codes.items())),
            c["wakes"],
            c["sleeps"],
            c["keepalives"],
            *self._battery,
        )

    @property
    def delivered_ticket(self) -> int:
        return self._delivered

    def __enter__(self) -> SpheroLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals ----------------------------------------------------------------------------

    def _post(self, heading: int, speed: int, force: bool = False) -> int:
        """Put a command in the mailbox (caller holds the lock): the newest replaces any unsent."""
        if self._pending is not None:
            self._counts["coalesced"] += 1
        self._ticket += 1
        self._pending = (self._ticket, heading, speed)
        self._last_heading = heading
        self._counts["posted"] += 1
        if self._awaiting_command:
            # Else the sender sleeps out spherov2's interval and takes the newest command when
            # it wakes; woken now it would only go back to sleep, and take the GIL from the
            # worker's loop mid-frame to do so (one wake-up per frame per worker).
            self._cond.notify_all()
        return self._ticket

    def _apply_interval(self, toy) -> None:
        t = type(toy).toy_type
        toy.toy_type = ToyType(t.display_name, t.prefix, t.filter_prefix, self._interval)

    def _chore_due_ns(self) -> int:
        """When the sender next has housekeeping to do (0: now)."""
        if self._need_wake or self._show_done < self._show_wanted:
            return 0
        return min(self._keepalive_due_ns, self._battery_due_ns)

    def _run(self) -> None:
        backoff = self.config.backoff_initial_s
        timeouts = 0
        while True:
            with self._cond:
                while not self._cancel.is_set() and not (self._want_connect and self._toy is None):
                    if self._toy is None:
                        self._awaiting_command = True
                        self._cond.wait(0.5)
                        self._awaiting_command = False
                        continue
                    now = time.monotonic_ns()
                    chore_ns = self._chore_due_ns()
                    if self._pending is None and now < chore_ns:
                        self._awaiting_command = True
                        self._cond.wait(min(0.5, (chore_ns - now) / 1e9))
                        self._awaiting_command = False
                        continue
                    # Hand spherov2 a packet only when its sender can write it at once: it
                    # sleeps one interval after every packet, and a command queued during that
                    # sleep would go out up to an interval stale while newer ones wait here.
                    # spherov2 wrote the last packet before its answer came: one interval after
                    # the answer, its sender is idle.
                    wait_s = (self._idle_at_ns - now) / 1e9
                    if wait_s <= 0:
                        break
                    self._cond.wait(wait_s)
                if self._cancel.is_set():
                    break
                need_connect = self._toy is None
                cmd = None
                # a sleeping robot is woken first, and lights asked for are shown before the
                # commands waiting, but for a stop: stopping wins
                show_first = self._show_done < self._show_wanted and not self._stop_wanted
                if not need_connect and not self._need_wake and not show_first:
                    cmd, self._pending = self._pending, None
                    if cmd is not None:
                        self._stop_wanted = False
            if need_connect:
                started = time.monotonic()
                try:
                    self._open()
                    backoff = self.config.backoff_initial_s
                    timeouts = 0
                except Exception as exc:  # any failure to connect: back off and retry
                    self._connect_error = exc
                    self._counts["errors"] += 1
                    self._state = "down"
                    if isinstance(exc, RobotError):
                        self._robot_error(exc)
                    if self._back_off(started, backoff, exc):
                        break
                    backoff = min(backoff * 2, self.config.backoff_max_s)
                continue
            try:
                if cmd is None:
                    self._chores()
                else:
                    self._send(cmd[1], cmd[2])
                    self._last_cmd = cmd
                    with self._cond:
                        self._delivered = max(self._delivered, cmd[0])
                        self._cond.notify_all()
                timeouts = 0
                if self._state == "unresponsive":
                    self._state = "up"
            except RobotError as exc:
                # answered, so the link lives; the command was refused, not delivered
                timeouts = 0
                if self._state == "unresponsive":
                    self._state = "up"
                self._robot_error(exc)
                if exc.code == TARGET_UNAVAILABLE:
                    self._need_wake = True
                    if cmd is not None:
                        self._requeue(cmd)
            except TimeoutError:
                # Unconfirmed: send it again unless something newer is waiting (a drive
                # command is idempotent); too many in a row means the link is dead.
                self._counts["ack_timeouts"] += 1
                timeouts += 1
                # Not "up" from the first timeout: the worker holds the robot (stop rule
                # "link") instead of waiting max_ack_timeouts for the link to be dropped.
                self._state = "unresponsive"
                if timeouts >= self.config.max_ack_timeouts:
                    self._drop(cmd)
                elif cmd is not None:
                    self._requeue(cmd)
            except Exception:  # transport failure of any kind: the link is down
                self._counts["errors"] += 1
                self._drop(cmd)
        self._teardown()

    def _back_off(self, started: float, backoff: float, exc: Exception) -> bool:
        """Wait before the next connect attempt, ``backoff`` s from ``started`` (monotonic s, the
        failed attempt's start); True when closed.

        The backoff counts from the start of the failed attempt: one that failed slowly (a
        scan that found nothing for ``scan_timeout_s``) has waited already. When the relay
        itself could not be reached, it is probed every ``backoff_initial_s`` meanwhile and
        the next attempt starts as soon as it accepts: a restarted relay is used at once, not
        a grown backoff later. Once the link is closing, a stop is owed: the backoff is the
        shortest, ``backoff_initial_s``, not the grown one (the wait is in steps of it, so a
        close during a long backoff is noticed)."""
        probe = isinstance(exc, _RelayUnreachable)
        step = self.config.backoff_initial_s
        while True:
            remaining = started + (step if self._closing else backoff) - time.monotonic()
            if remaining <= 0:
                return self._cancel.is_set()
            if self._cancel.wait(min(remaining, step)):
                return True
            if probe and self._relay_reachable():
                return self._cancel.is_set()

    def _relay_reachable(self) -> bool:
        cfg = self.config
        try:
            socket.create_connection((cfg.tcp_host, cfg.tcp_port), timeout=min(0.5, cfg.connect_timeout_s)).close()
        except OSError:
            return False
        return True

    def _robot_error(self, exc: RobotError) -> None:
        self._counts["robot_errors"] += 1
        n = self._error_codes[exc.code] = self._error_codes.get(exc.code, 0) + 1
        if n & (n - 1) == 0:  # the 1st, 2nd, 4th, 8th ... of each code: a refusing robot cannot flood the log
            log.warning("robot %s: %s (%d so far)", self.config.name, exc, n)

    def _chores(self) -> None:
        """Housekeeping on the sender thread: the wake owed, else the battery read or the
        keep-alive that is due."""
        toy = self._toy
        if self._need_wake:
            # cleared first: a refusal other than "not ready" is not retried (the handler in
            # _run sets it again for "not ready")
            self._need_wake = False
            self._wake_and_show(toy)
            self._counts["wakes"] += 1
            # the robot stopped when it slept: the newest command again, unless a newer waits
            if self._last_cmd is not None:
                self._requeue(self._last_cmd)
        elif self._show_done < self._show_wanted:
            self._show_identity(toy)
        elif time.monotonic_ns() >= self._battery_due_ns:
            self._battery_due_ns = time.monotonic_ns() + int(self.config.battery_period_s * 1e9)
            self._read_battery(toy)
        else:
            self._wrote()
            toy.wake()
            self._counts["keepalives"] += 1
        self._answered()

    def _wrote(self) -> None:
        self._keepalive_due_ns = time.monotonic_ns() + int(self.config.keepalive_s * 1e9)

    def _answered(self) -> None:
        # spherov2 wrote the packet before its answer came and sleeps one interval from then
        # (after a timeout, longer than the interval, its sender is idle already)
        self._idle_at_ns = time.monotonic_ns() + int(self._interval * 1e9)

    def _drop(self, cmd: tuple[int, int, int] | None) -> None:
        """Tear the link down; keep ``cmd`` for the next connection unless a newer one waits."""
        self._teardown()
        self._state = "down"
        if cmd is not None:
            self._requeue(cmd)

    def _requeue(self, cmd: tuple[int, int, int]) -> None:
        with self._cond:
            if self._pending is None:
                self._pending = cmd

    def _send(self, heading: int, speed: int) -> None:
        self._last_write_ns = time.monotonic_ns()
        self._wrote()
        self._counts["sent"] += 1
        self._toy.drive_with_heading(speed, heading, DriveFlags.FORWARD)
        self._answered()

    def _read_battery(self, toy) -> None:
        """Voltage state (19/23) and voltage (19/3). A robot that refuses them is counted and
        its battery "unknown": no reason to drop a link that drives."""
        self._wrote()
        try:
            state = int(toy.get_battery_voltage_state())
            volts = float(toy.get_battery_voltage())
        except RobotError as exc:
            self._robot_error(exc)
            self._battery = ("unknown", self._battery[1])
            return
        self._battery = (BATTERY_STATES[state] if 0 <= state < len(BATTERY_STATES) else "unknown", volts)

    def _on_will_sleep(self) -> None:
        # spherov2 calls listeners on a thread of their own: the sender thread does the work
        with self._cond:
            self._keepalive_due_ns = 0
            self._cond.notify_all()

    def _on_did_sleep(self) -> None:
        with self._cond:
            self._counts["sleeps"] += 1
            self._need_wake = True
            self._cond.notify_all()

    def _find(self, adapter_cls) -> _Device:
        cfg = self.config
        if cfg.address:
            return _Device(cfg.name or cfg.address, cfg.address)
        found = adapter_cls.scan_toy(cfg.name, cfg.scan_timeout_s)
        if found is None:
            raise HardwareError(f"robot {cfg.name}: not found within {cfg.scan_timeout_s:g} s")
        return _Device(found.name or cfg.name, found.address, found)

    def _adapter_class(self):
        cfg = self.config
        if cfg.transport == "bleak":
            return bleak_adapter_class(cfg.bt_adapter, self._bleak_backends)
        # spherov2 connects without a timeout (minutes when the relay host is down): probe first.
        try:
            socket.create_connection((cfg.tcp_host, cfg.tcp_port), timeout=min(2.0, cfg.connect_timeout_s)).close()
        except OSError as exc:
            raise _RelayUnreachable(f"relay {cfg.tcp_host}:{cfg.tcp_port}: {exc}") from None
        return tcp_adapter_class(cfg.tcp_host, cfg.tcp_port, cfg.connect_timeout_s)

    def _open(self) -> None:
        self._state = "connecting"
        cfg = self.config
        lock = AdapterLock(cfg.bt_adapter)
        lock.acquire(cfg.lock_timeout_s, self._cancel)
        try:
            adapter_cls = self._adapter_class()
            device = self._find(adapter_cls)
            opener = adapter_cls
            if cfg.transport == "bleak":
                # spherov2 hands its adapter the address only: give bleak the scanned device
                # (no second scan) and our connect timeout instead of spherov2's 5 s
                def opener(address, _cls=adapter_cls, _dev=device.handle):
                    return _cls(_dev if _dev is not None else address, connect_timeout_s=cfg.connect_timeout_s)

            toy = bolt_class()(device, opener)
            toy.ack_timeout_s = cfg.ack_timeout_s
            self._apply_interval(toy)
            toy.__enter__()
            try:
                toy.add_will_sleep_notify_listener(self._on_will_sleep)
                toy.add_did_sleep_notify_listener(self._on_did_sleep)
                self._need_wake = False
                self._wake_and_show(toy)
                self._read_battery(toy)
            except BaseException:
                self._exit_toy(toy)
                raise
        finally:
            lock.release()
        self._battery_due_ns = time.monotonic_ns() + int(cfg.battery_period_s * 1e9)
        self._answered()
        self._toy = toy
        self._counts["connects"] += 1
        self._state = "up"
        self._connected_once.set()

    def _wake_and_show(self, toy) -> None:
        """Wake the robot and show the identity pattern; while the robot answers that it is not
        ready (just after a wake), retry for up to ``wake_retry_s``."""
        deadline = time.monotonic() + self.config.wake_retry_s
        self._wrote()
        toy.wake()
        while True:
            try:
                self._show_identity(toy)
                return
            except RobotError as exc:
                if exc.code != TARGET_UNAVAILABLE or time.monotonic() >= deadline:
                    raise
                self._robot_error(exc)
            if self._cancel.wait(0.05):
                raise HardwareError(f"robot {self.config.name}: closed while waking")
            toy.wake()

    def _show_identity(self, toy) -> None:
        with self._cond:  # the pattern and the request it answers, read together
            p, wanted = self._identity, self._show_wanted
        self._wrote()
        # Front and back LEDs in one command: mask bits 0..5 = front R, G, B, back R, G, B.
        toy.set_all_leds_with_8_bit_mask(0x3F, [*p.front, *p.back])
        toy.draw_compressed_frame_player_fill(0, 0, 7, 7, 0, 0, 0)
        x1, y1, x2, y2 = p.matrix_region
        toy.draw_compressed_frame_player_fill(x1, y1, x2, y2, p.matrix_level, p.matrix_level, p.matrix_level)
        with self._cond:
            self._show_done = max(self._show_done, wanted)
            self._cond.notify_all()

    def _teardown(self) -> None:
        toy, self._toy = self._toy, None
        if toy is not None:
            self._exit_toy(toy)

    @staticmethod
    def _exit_toy(toy) -> None:
        try:
            toy.__exit__(None, None, None)
        except Exception:
            # A broken transport can raise in spherov2's teardown before it releases its
            # sender thread; release it so the process can exit (it is not a daemon thread).
            try:
                toy._Toy__packet_queue.put(None)
            except Exception:
                pass
