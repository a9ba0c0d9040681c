"""The link from a worker to its robot: one protocol, spherov2's BOLT client behind it.

:class:`RobotLink` is what the worker calls. :class:`SpheroLink` implements it on spherov2's
BOLT toy (the toy/command layer: ``drive_with_heading``, LED and matrix commands), never the
EDU layer, whose background thread re-sends the last speed every 0.8 s and so keeps a robot
rolling when its controller hangs.

The transport is configuration (:class:`LinkConfig`):

- ``bleak``: spherov2's ``BleakAdapter`` on this host's default Bluetooth adapter;
- ``tcp``: spherov2's TCP adapter to a relay that speaks spherov2's TCP protocol: spherov2's
  own ``tcp_server`` in front of a Bluetooth adapter on another host, or the simulated world's
  emulated BOLTs (:mod:`sim.world`). The worker's code is the same for all three.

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
pattern and the newest command. :meth:`SpheroLink.close` sends a stop, waits for it (bounded)
and disconnects. Once closing, no drive command is accepted: stopping wins.

Connecting: Bluetooth controllers fail when two connects run at once on one adapter, so every
connect (scan, connect, handshake, identity pattern) holds an :class:`AdapterLock`: an
exclusive ``flock`` on a file named after the adapter, shared by every process on the host.
The kernel releases a ``flock`` when its holder dies, so a crashed worker never wedges the
adapter. The lock does not span hosts: a relay host serialises its own connects.
"""

from __future__ import annotations

import errno
import fcntl
import os
import re
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, NamedTuple, Protocol

from shared.bolt import COMMAND_INTERVAL_S, IdentityPattern
from shared.config import setting, validate
from shared.errors import ConfigError, DeadlineError, HardwareError

TRANSPORTS = ("tcp", "bleak")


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
    close_timeout_s: float = setting(2.0, lo=0.05, hi=60.0)
    max_speed_m_s: float = setting(2.0, lo=0.01, hi=10.0, doc="ground speed at speed byte 255 (calibrate)")
    identity: IdentityPattern = field(default_factory=IdentityPattern)

    def __post_init__(self) -> None:
        validate(self, "link.")
        if not re.fullmatch(r"[A-Za-z0-9_.:-]{1,64}", self.bt_adapter):
            raise ConfigError(f"link.bt_adapter = {self.bt_adapter!r}: letters, digits and _.:- only")
        if not self.name and not self.address:
            raise ConfigError("link.name: a Bluetooth name or an address is needed")


class LinkStats(NamedTuple):
    state: str            # "idle", "connecting", "up", "unresponsive" (an ack timed out), "down", "closed"
    posted: int           # commands handed to the mailbox
    sent: int             # commands handed to spherov2
    coalesced: int        # commands replaced in the mailbox by a newer one before sending
    ack_timeouts: int
    errors: int
    connects: int         # successful connects (1 + reconnects)
    last_write_ns: int    # when the newest command was handed to spherov2 (monotonic)


class RobotLink(Protocol):
    """What a worker needs from its robot. Headings are BOLT degrees 0..359 (clockwise, the
    robot's yaw frame), speeds the BOLT's byte 0..255. ``drive`` and ``stop`` never block;
    they return a ticket for :meth:`wait_delivered`."""

    def connect(self, timeout_s: float | None = None, abort: Callable[[], bool] | None = None) -> None: ...
    def set_identity(self, pattern: IdentityPattern) -> None: ...
    def drive(self, heading_deg: int, speed: int) -> int: ...
    def stop(self) -> int: ...
    def wait_delivered(self, ticket: int, timeout_s: float) -> bool: ...
    def set_command_interval(self, seconds: float) -> None: ...
    def close(self) -> None: ...
    def stats(self) -> LinkStats: ...
    def __enter__(self) -> "RobotLink": ...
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
                    raise DeadlineError(f"Bluetooth adapter {self.path.name}: another connect held it "
                                        f"for more than {timeout_s:g} s")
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

    def __enter__(self) -> "AdapterLock":
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


_BOLT_CLASS = None


def bolt_class():
    """spherov2's BOLT toy with two knobs made explicit: how long ``_execute`` waits for the
    robot's answer (``ack_timeout_s``; spherov2 waits 10 s) and the command interval (per
    instance ``toy_type``). Everything else, packets included, is spherov2's own code."""
    global _BOLT_CLASS
    if _BOLT_CLASS is None:
        from spherov2.toy.bolt import BOLT

        class PacedBOLT(BOLT):
            ack_timeout_s = 0.5

            def _wait_packet(self, key, timeout=None, check_error=False):
                return super()._wait_packet(key, self.ack_timeout_s if timeout is None else timeout, check_error)

        _BOLT_CLASS = PacedBOLT
    return _BOLT_CLASS


_BLEAK_CLASSES: dict[str, type] = {}


def bleak_adapter_class(adapter: str):
    """spherov2's ``BleakAdapter`` on a chosen BlueZ adapter (``hci0``, ``hci1``, ...).

    spherov2's adapter always uses the host's default adapter; bleak takes ``adapter=`` on
    BlueZ for both scanning and connecting, so this subclass passes it through. Anything not
    named ``hciN`` (a lock name such as ``relay-host:hci0``) means the default adapter."""
    if not re.fullmatch(r"hci\d+", adapter):
        adapter = ""
    cls = _BLEAK_CLASSES.get(adapter)
    if cls is not None:
        return cls
    import asyncio

    import bleak
    from spherov2.adapter.bleak_adapter import BleakAdapter

    kw = {"adapter": adapter} if adapter else {}

    class AdapterBleak(BleakAdapter):
        @staticmethod
        def scan_toys(timeout: float = 5.0):
            return asyncio.run(bleak.BleakScanner.discover(timeout, **kw))

        @staticmethod
        def scan_toy(name: str, timeout: float = 5.0):
            return asyncio.run(bleak.BleakScanner.find_device_by_filter(
                lambda _, a: a.local_name == name, timeout, **kw))

        def __init__(self, address):
            # spherov2's __init__ with the client made on our adapter; its private attributes
            # are name-mangled to _BleakAdapter__*, which its other methods use.
            self._BleakAdapter__event_loop = asyncio.new_event_loop()
            self._BleakAdapter__device = bleak.BleakClient(address, timeout=5.0, **kw)
            self._BleakAdapter__lock = threading.Lock()
            self._BleakAdapter__thread = threading.Thread(target=self._BleakAdapter__event_loop.run_forever)
            self._BleakAdapter__thread.start()
            try:
                self._BleakAdapter__execute(self._BleakAdapter__device.connect())
            except BaseException:
                self.close(False)
                raise

    AdapterBleak.adapter_name = adapter or "default"
    _BLEAK_CLASSES[adapter] = AdapterBleak
    return AdapterBleak


class _Device(NamedTuple):
    name: str
    address: str


class _LinkDown(Exception):
    """The transport failed; reconnect."""


class SpheroLink:
    """:class:`RobotLink` on spherov2's BOLT client (see the module docstring)."""

    def __init__(self, config: LinkConfig) -> None:
        self.config = config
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
        self._interval = config.command_interval_s
        self._last_heading = 0
        self._state = "idle"
        self._toy = None
        self._counts = dict(posted=0, sent=0, coalesced=0, ack_timeouts=0, errors=0, connects=0)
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
                raise DeadlineError(f"robot {self.config.name}: not connected within {timeout:g} s"
                                    + (f" (last error: {err})" if err else ""))

    def set_identity(self, pattern: IdentityPattern) -> None:
        """Use ``pattern``; sent on every (re)connect. Set it before :meth:`connect`."""
        self._identity = pattern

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
        """Stop the robot (bounded wait for its acknowledgement), then disconnect."""
        with self._cond:
            self._closing = True
            ticket = self._post(self._last_heading, 0, force=True)
            self._cond.notify_all()
        if self._started and self._toy is not None:
            self.wait_delivered(ticket, self.config.close_timeout_s)
        self._cancel.set()
        with self._cond:
            self._cond.notify_all()
        if self._started:
            self._thread.join(self.config.close_timeout_s)
        self._state = "closed"

    def stats(self) -> LinkStats:
        c = self._counts
        return LinkStats(self._state, c["posted"], c["sent"], c["coalesced"], c["ack_timeouts"], c["errors"],
                         c["connects"], self._last_write_ns)

    @property
    def delivered_ticket(self) -> int:
        return self._delivered

    def __enter__(self) -> "SpheroLink":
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
        from spherov2.types import ToyType

        t = type(toy).toy_type
        toy.toy_type = ToyType(t.display_name, t.prefix, t.filter_prefix, self._interval)

    def _run(self) -> None:
        backoff = self.config.backoff_initial_s
        timeouts = 0
        while True:
            with self._cond:
                while not self._cancel.is_set() and not (self._want_connect and self._toy is None):
                    if self._pending is None or self._toy is None:
                        self._awaiting_command = True
                        self._cond.wait(0.5)
                        self._awaiting_command = False
                        continue
                    # Hand spherov2 a command only when its sender can write it at once: it
                    # sleeps one interval after every packet, and a command queued during that
                    # sleep would go out up to an interval stale while newer ones wait here.
                    # spherov2 wrote the last packet before its answer came: one interval after
                    # the answer, its sender is idle.
                    wait_s = (self._idle_at_ns - time.monotonic_ns()) / 1e9
                    if wait_s <= 0:
                        break
                    self._cond.wait(wait_s)
                if self._cancel.is_set():
                    break
                need_connect = self._toy is None
                cmd = None if need_connect else self._pending
                if cmd is not None:
                    self._pending = None
            if need_connect:
                try:
                    self._open()
                    backoff = self.config.backoff_initial_s
                    timeouts = 0
                except Exception as exc:  # any failure to connect: back off and retry
                    self._connect_error = exc
                    self._counts["errors"] += 1
                    self._state = "down"
                    if self._cancel.wait(backoff):
                        break
                    backoff = min(backoff * 2, self.config.backoff_max_s)
                continue
            ticket, heading, speed = cmd
            try:
                self._send(heading, speed)
                timeouts = 0
                if self._state == "unresponsive":
                    self._state = "up"
                with self._cond:
                    self._delivered = max(self._delivered, ticket)
                    self._cond.notify_all()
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
                else:
                    self._requeue(cmd)
            except Exception:  # transport failure of any kind: the link is down
                self._counts["errors"] += 1
                self._drop(cmd)
        self._teardown()

    def _drop(self, cmd: tuple[int, int, int]) -> None:
        """Tear the link down; keep ``cmd`` for the next connection unless a newer one waits."""
        self._teardown()
        self._state = "down"
        self._requeue(cmd)

    def _requeue(self, cmd: tuple[int, int, int]) -> None:
        with self._cond:
            if self._pending is None:
                self._pending = cmd

    def _send(self, heading: int, speed: int) -> None:
        from spherov2.commands.drive import DriveFlags

        self._last_write_ns = time.monotonic_ns()
        self._counts["sent"] += 1
        self._toy.drive_with_heading(speed, heading, DriveFlags.FORWARD)
        # answered: spherov2 wrote it before the answer came and sleeps one interval from then
        # (after a timeout, longer than the interval, its sender is idle already)
        self._idle_at_ns = time.monotonic_ns() + int(self._interval * 1e9)

    def _find(self, adapter_cls) -> _Device:
        cfg = self.config
        if cfg.address:
            return _Device(cfg.name or cfg.address, cfg.address)
        found = adapter_cls.scan_toy(cfg.name, cfg.scan_timeout_s)
        if found is None:
            raise HardwareError(f"robot {cfg.name}: not found within {cfg.scan_timeout_s:g} s")
        return _Device(found.name, found.address)

    def _adapter_class(self):
        cfg = self.config
        if cfg.transport == "bleak":
            return bleak_adapter_class(cfg.bt_adapter)
        from spherov2.adapter.tcp_adapter import get_tcp_adapter

        # spherov2 connects without a timeout (minutes when the relay host is down): probe first.
        try:
            socket.create_connection((cfg.tcp_host, cfg.tcp_port), timeout=min(2.0, cfg.connect_timeout_s)).close()
        except OSError as exc:
            raise HardwareError(f"relay {cfg.tcp_host}:{cfg.tcp_port}: {exc}") from None
        return get_tcp_adapter(cfg.tcp_host, cfg.tcp_port)

    def _open(self) -> None:
        self._state = "connecting"
        lock = AdapterLock(self.config.bt_adapter)
        lock.acquire(self.config.lock_timeout_s, self._cancel)
        try:
            adapter_cls = self._adapter_class()
            device = self._find(adapter_cls)
            toy = bolt_class()(device, adapter_cls)
            toy.ack_timeout_s = self.config.ack_timeout_s
            self._apply_interval(toy)
            toy.__enter__()
            try:
                toy.wake()
                self._show_identity(toy)
            except BaseException:
                self._exit_toy(toy)
                raise
        finally:
            lock.release()
        self._toy = toy
        self._counts["connects"] += 1
        self._state = "up"
        self._connected_once.set()

    def _show_identity(self, toy) -> None:
        p = self._identity
        # Front and back LEDs in one command: mask bits 0..5 = front R, G, B, back R, G, B.
        toy.set_all_leds_with_8_bit_mask(0x3F, [*p.front, *p.back])
        toy.draw_compressed_frame_player_fill(0, 0, 7, 7, 0, 0, 0)
        x1, y1, x2, y2 = p.matrix_region
        toy.draw_compressed_frame_player_fill(x1, y1, x2, y2, p.matrix_level, p.matrix_level, p.matrix_level)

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
