"""``flock relay``: one Bluetooth adapter's robots behind spherov2's TCP relay protocol.

A host with a Bluetooth dongle runs ``flock relay --adapter hci1 --port 50005``; workers on
any host reach its robots with spherov2's own ``TCPAdapter`` (``link.transport = "tcp"``).
The protocol is spherov2's (``spherov2/adapter/tcp_consts.py``, ``tcp_server.py``): ``SCAN``,
``FIND``, ``INIT`` (connect an address), ``SET_CALLBACK``, ``WRITE``, ``END``; answers
``OK``/``ERROR`` with the request's sequence byte, notifications as ``ON_DATA``. spherov2's
own ``tcp_server`` cannot be used: with bleak 3 its teardown awaits ``is_connected`` (a
property now: ``TypeError``), it never drops the BLE link when its TCP client leaves (the
robot keeps rolling on its last command), serves only the default adapter and lets connects
run concurrently. This relay:

- serves one adapter (``bluez={"adapter": ...}`` for every scan and client) and up to
  ``max_links`` robots on it, one TCP connection per robot link;
- serialises every scan and connect on the adapter: an ``asyncio.Lock`` inside the relay and
  :class:`pyrobot.link.AdapterLock` (the file lock the workers of this host take) across
  processes; a connect is handed the ``BLEDevice`` its ``FIND``/``SCAN`` found (no second scan);
- when a TCP client is gone (``END``, end of stream, a broken connection, or TCP keepalive
  finding a dead peer after ``keepalive_s``) writes a stop to the robot (``drive_with_heading``
  at speed 0, best effort) and disconnects it; if bleak's disconnect fails or times out, the
  robot is disconnected at the BlueZ level (:class:`pyrobot.bluez.RobotDisconnect`);
- when the robot's link drops, fails every further request of that TCP connection (an
  ``ERROR`` answer: the client's robot link reconnects), never a request left unanswered;
- bounds every wait: scans by ``scan_timeout_s`` (whatever the client asks), connects by
  ``connect_timeout_s``, the adapter lock by ``lock_timeout_s``, each GATT operation and each
  disconnect by ``io_timeout_s``.

The bleak backend is a parameter (default bleak's own for the platform), so tests run bleak's
real ``BleakClient``/``BleakScanner`` on emulated BOLTs (:mod:`sim.world.bleak_backend`).
"""

from __future__ import annotations

import asyncio
import math
import os
import re
import signal
import socket
import struct
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import bleak

from pyrobot.bluez import BluezDisconnect, Robot, stop_packet
from pyrobot.link import AdapterLock
from shared.config import setting, validate
from shared.errors import ConfigError

OP_SCAN, OP_INIT, OP_SET_CALLBACK, OP_WRITE, OP_FIND, OP_END = 0x00, 0x01, 0x02, 0x03, 0x04, 0xFF
RESP_OK, RESP_ON_DATA, RESP_ERROR = b"\x00", b"\x01", b"\xff"
API_UUID = "00010002-574f-4f20-5370-6865726f2121"
MAX_ARG = 512  # a UUID or an address is far shorter; a longer one is not spherov2's protocol


@dataclass(frozen=True)
class RelayConfig:
    """``adapter``: the BlueZ adapter (``hciN``); ``bind``/``port``: where workers connect
    (port 0: any free one, reported when ready); the rest: see the module docstring."""

    adapter: str = "hci0"
    bind: str = "127.0.0.1"
    port: int = setting(50004, lo=0, hi=65535)
    max_links: int = setting(7, lo=1, hi=64, doc="robots on this adapter at once")
    max_clients: int = setting(64, lo=1, hi=4096, doc="TCP connections at once (scans and links)")
    scan_timeout_s: float = setting(5.0, lo=0.1, hi=60.0)
    connect_timeout_s: float = setting(10.0, lo=0.5, hi=120.0)
    lock_timeout_s: float = setting(30.0, lo=0.0, hi=600.0)
    io_timeout_s: float = setting(3.0, lo=0.05, hi=60.0)
    keepalive_s: float = setting(2.0, lo=0.5, hi=600.0, doc="idle TCP time before probing a silent client")

    def __post_init__(self) -> None:
        validate(self, "relay.")
        if not re.fullmatch(r"hci\d+", self.adapter):
            raise ConfigError(f"relay.adapter = {self.adapter!r}: expected a BlueZ adapter name (hciN)")


class _Link:
    """One TCP client and the robot it connected (at most one)."""

    def __init__(self, writer: asyncio.StreamWriter) -> None:
        self.writer = writer
        self.client: Any = None  # bleak.BleakClient once connected
        self.address = ""
        self.name = ""
        self.dropped = False  # the robot's side dropped the link


class Relay:
    """See the module docstring. ``client_backend``/``scanner_backend``: bleak backends
    (default: the platform's); ``release``: a :class:`pyrobot.bluez.RobotDisconnect` for
    when bleak cannot disconnect (default: BlueZ over D-Bus; ``None`` for none);
    ``lock_dir``: where the adapter's file lock lives (default: :class:`AdapterLock`'s)."""

    def __init__(
        self,
        cfg: RelayConfig,
        client_backend: type | None = None,
        scanner_backend: type | None = None,
        release: Any = "bluez",
        lock_dir: str | None = None,
    ) -> None:
        self.cfg = cfg
        self._client_backend = client_backend
        self._scanner_backend = scanner_backend
        if release == "bluez":
            release = BluezDisconnect()
        self._release = release
        self._lock_dir = lock_dir
        self._adapter_lock: asyncio.Lock | None = None
        self._links: dict[str, _Link] = {}  # address -> the link that holds it
        self._devices: dict[str, Any] = {}  # address -> BLEDevice from the newest scan
        self._names: dict[str, str] = {}
        self._server: asyncio.base_events.Server | None = None
        self._tasks: set[asyncio.Task] = set()
        self.port = 0
        self.counts = dict(
            clients=0,
            refused=0,
            connects=0,
            connect_errors=0,
            stops=0,
            disconnects=0,
            released=0,
            release_errors=0,
            dropped=0,
        )

    # -- serving ------------------------------------------------------------------------------

    async def start(self) -> int:
        """Bind and serve (in the running loop); the port bound."""
        self._adapter_lock = asyncio.Lock()
        self._server = await asyncio.start_server(self._serve, self.cfg.bind, self.cfg.port)
        self.port = self._server.sockets[0].getsockname()[1]
        return self.port

    async def close(self) -> None:
        """Stop serving; stop and disconnect every robot (bounded)."""
        if self._server is not None:
            self._server.close()
        for t in list(self._tasks):
            t.cancel()
        if self._tasks:
            await asyncio.wait(self._tasks, timeout=2 * self.cfg.io_timeout_s + 1.0)
        if self._server is not None:
            try:
                await asyncio.wait_for(self._server.wait_closed(), self.cfg.io_timeout_s)
            except TimeoutError:
                pass

    def links(self) -> dict[str, str]:
        """``{address: name}`` of every robot connected through this relay now."""
        return {a: link.name for a, link in self._links.items()}

    # -- one TCP client -----------------------------------------------------------------------

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if len(self._tasks) >= self.cfg.max_clients:  # no client can exhaust the relay
            self.counts["refused"] += 1
            writer.close()
            return
        task = asyncio.current_task()
        self._tasks.add(task)
        self.counts["clients"] += 1
        _keepalive(writer, self.cfg.keepalive_s)
        link = _Link(writer)
        try:
            await self._requests(reader, writer, link)
        except (asyncio.IncompleteReadError, ConnectionError, OSError, asyncio.CancelledError):
            pass  # the client is gone (or the relay closes): release its robot below
        finally:
            try:
                await asyncio.shield(self._let_go(link))
            except asyncio.CancelledError:
                pass
            writer.close()
            self._tasks.discard(task)

    async def _requests(self, reader, writer, link: _Link) -> None:
        cfg = self.cfg

        def error(message: str, seq: int | None = None) -> None:
            err = message.encode("utf-8", "replace")[:0xFFFF]
            writer.write(RESP_ERROR + struct.pack("!H", len(err)) + err + (b"" if seq is None else bytes([seq])))

        while True:
            op = (await reader.readexactly(1))[0]
            if op == OP_END:
                return
            if op == OP_SCAN:
                timeout = _scan_timeout(await reader.readexactly(4), cfg.scan_timeout_s)
                try:
                    found = await self._scan(timeout)
                except Exception as exc:  # noqa: BLE001 (the client gets the reason)
                    error(f"scan: {exc}")
                else:
                    out = RESP_OK + struct.pack("!H", len(found))
                    for d in found:
                        n, a = (d.name or "").encode("utf-8")[:0xFFFF], d.address.encode("ascii", "replace")
                        out += struct.pack("!H", len(n)) + n + struct.pack("!H", len(a)) + a
                    writer.write(out)
            elif op == OP_FIND:
                size = struct.unpack("!H", await reader.readexactly(2))[0]
                if size > MAX_ARG:
                    return
                name = (await reader.readexactly(size)).decode("utf-8", "replace")
                timeout = _scan_timeout(await reader.readexactly(4), cfg.scan_timeout_s)
                try:
                    d = await self._find(name, timeout)
                except Exception as exc:  # noqa: BLE001
                    error(f"find {name}: {exc}")
                else:
                    if d is None:
                        writer.write(RESP_ERROR + b"\x00\x00")  # spherov2: not found
                    else:
                        n, a = (d.name or name).encode("utf-8"), d.address.encode("ascii", "replace")
                        writer.write(RESP_OK + struct.pack("!H", len(n)) + n + struct.pack("!H", len(a)) + a)
            elif op in (OP_INIT, OP_SET_CALLBACK, OP_WRITE):
                head = await reader.readexactly(3)
                seq, size = head[0], struct.unpack("!H", head[1:])[0]
                if size > MAX_ARG:
                    return
                arg = (await reader.readexactly(size)).decode("ascii", "replace")
                payload = b""
                if op == OP_WRITE:
                    payload = await reader.readexactly(struct.unpack("!H", await reader.readexactly(2))[0])
                try:
                    if op == OP_INIT:
                        await self._connect(link, arg)
                    elif link.dropped:
                        raise ConnectionError("the robot's link dropped")
                    elif link.client is None:
                        raise ConnectionError("not connected")
                    elif op == OP_SET_CALLBACK:
                        await asyncio.wait_for(link.client.start_notify(arg, self._notifier(link)), cfg.io_timeout_s)
                    else:
                        await asyncio.wait_for(link.client.write_gatt_char(arg, payload, True), cfg.io_timeout_s)
                except TimeoutError:
                    error(f"{arg}: no answer within {cfg.io_timeout_s:g} s", seq)
                except Exception as exc:  # noqa: BLE001 (bleak's and BlueZ's errors go to the client)
                    error(f"{arg}: {exc or type(exc).__name__}", seq)
                else:
                    writer.write(RESP_OK + bytes([seq]))
            else:
                return  # not spherov2's protocol
            await asyncio.wait_for(writer.drain(), cfg.io_timeout_s)

    def _notifier(self, link: _Link) -> Callable:
        def notify(char, data: bytearray) -> None:
            w = link.writer
            if w.is_closing():
                return
            uuid = char.uuid.encode("ascii")
            for i in range(0, len(data), 255):
                piece = bytes(data[i : i + 255])
                w.write(RESP_ON_DATA + struct.pack("!H", len(uuid)) + uuid + bytes([len(piece)]) + piece)

        return notify

    # -- the adapter: scans and connects one at a time -----------------------------------------

    async def _exclusive(self):
        """The adapter, for one scan or connect: this relay's lock, then the host's file lock."""
        lock = AdapterLock(self.cfg.adapter, self._lock_dir)
        await asyncio.wait_for(self._adapter_lock.acquire(), self.cfg.lock_timeout_s + 0.1)
        cancel = threading.Event()
        taken = asyncio.get_running_loop().run_in_executor(None, lock.acquire, self.cfg.lock_timeout_s, cancel)
        try:
            await asyncio.shield(taken)
        except BaseException:
            # cancelled while the thread waits for the file lock: stop it waiting, and release
            # the lock should it have been taken meanwhile (release is a no-op otherwise)
            cancel.set()
            taken.add_done_callback(lambda _: lock.release())
            self._adapter_lock.release()
            raise
        return _Held(self._adapter_lock, lock)

    def _bluez(self) -> dict:
        return {"adapter": self.cfg.adapter}

    def _scanner_kw(self) -> dict:
        return {} if self._scanner_backend is None else {"backend": self._scanner_backend}

    async def _scan(self, timeout_s: float) -> list:
        held = await self._exclusive()
        try:
            found = await bleak.BleakScanner.discover(timeout_s, bluez=self._bluez(), **self._scanner_kw())
        finally:
            held.release()
        for d in found:
            self._devices[d.address] = d
        return found

    async def _find(self, name: str, timeout_s: float):
        held = await self._exclusive()
        try:
            d = await bleak.BleakScanner.find_device_by_name(name, timeout_s, bluez=self._bluez(), **self._scanner_kw())
        finally:
            held.release()
        if d is not None:
            self._devices[d.address] = d
            self._names[d.address] = name
        return d

    async def _connect(self, link: _Link, address: str) -> None:
        if link.client is not None or link.dropped:
            raise ConnectionError(f"this connection held {link.address} already: open a new one")
        if address in self._links:
            raise ConnectionError(f"{address}: already connected through this relay")
        if len(self._links) >= self.cfg.max_links:
            self.counts["refused"] += 1
            raise ConnectionError(f"adapter {self.cfg.adapter}: {self.cfg.max_links} robots connected already")
        self._links[address] = link  # claimed: a second INIT of this address is refused
        link.address, link.name = address, self._names.get(address, "")

        def dropped(_client) -> None:
            # The robot's side went away. The TCP connection stays open and every further
            # request of it fails: spherov2's TCPAdapter never fails a request in flight when
            # its connection closes (its sender thread would wait for ever), but it raises on
            # an ERROR answer, and the robot link then reconnects.
            if link.dropped or link.client is None:
                return
            link.dropped = True
            self.counts["dropped"] += 1
            task = asyncio.get_running_loop().create_task(self._let_go(link))
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)

        kw = {} if self._client_backend is None else {"backend": self._client_backend}
        client = bleak.BleakClient(
            self._devices.get(address, address),
            timeout=self.cfg.connect_timeout_s,
            disconnected_callback=dropped,
            bluez=self._bluez(),
            **kw,
        )
        try:
            held = await self._exclusive()
            try:
                await asyncio.wait_for(client.connect(), self.cfg.connect_timeout_s + 1.0)
            finally:
                held.release()
        except BaseException:
            self.counts["connect_errors"] += 1
            del self._links[address]
            link.address = ""
            try:
                await asyncio.wait_for(client.disconnect(), self.cfg.io_timeout_s)  # cancels a half-made link
            except Exception:  # noqa: BLE001
                pass
            raise
        link.client = client
        self.counts["connects"] += 1

    # -- letting a robot go --------------------------------------------------------------------

    async def _let_go(self, link: _Link) -> None:
        """The TCP client is gone: stop its robot, disconnect it (bleak, else BlueZ)."""
        client, address = link.client, link.address
        if client is None:
            return
        link.client = None
        try:
            if client.is_connected and not link.dropped:
                try:
                    await asyncio.wait_for(client.write_gatt_char(API_UUID, stop_packet(), True), self.cfg.io_timeout_s)
                    self.counts["stops"] += 1
                except Exception:  # noqa: BLE001 (best effort: the disconnect below stops it too)
                    pass
            try:
                await asyncio.wait_for(client.disconnect(), self.cfg.io_timeout_s)
                self.counts["disconnects"] += 1
                return
            except Exception:  # noqa: BLE001 (bleak gave up: the device may still be connected)
                pass
            if self._release is not None:
                try:
                    await asyncio.to_thread(
                        self._release.disconnect, Robot(link.name, address, self.cfg.adapter), self.cfg.io_timeout_s
                    )
                    self.counts["released"] += 1
                except Exception:  # noqa: BLE001
                    self.counts["release_errors"] += 1
        finally:
            if self._links.get(address) is link:
                del self._links[address]


class _Held:
    def __init__(self, alock: asyncio.Lock, flock) -> None:
        self._alock, self._flock = alock, flock

    def release(self) -> None:
        try:
            self._flock.release()
        finally:
            self._alock.release()


def _scan_timeout(raw: bytes, cap_s: float) -> float:
    """The client's scan timeout (a big-endian float), within (0, cap_s]."""
    (t,) = struct.unpack("!f", raw)
    return cap_s if not math.isfinite(t) or t <= 0 else min(t, cap_s)


def _keepalive(writer: asyncio.StreamWriter, idle_s: float) -> None:
    """TCP keepalive: a client host that died without closing is found in ~``idle_s`` + 3 s."""
    sock = writer.get_extra_info("socket")
    if sock is None:
        return
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_KEEPIDLE, max(1, int(idle_s)))
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_KEEPINTVL, 1)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_KEEPCNT, 3)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    except (OSError, AttributeError):
        pass


def run_relay(cfg: RelayConfig, on_ready: Callable[[dict], None], **kw: Any) -> int:
    """Serve until SIGINT/SIGTERM, then stop and disconnect every robot; an exit status."""

    async def main() -> None:
        relay = Relay(cfg, **kw)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        try:
            port = await relay.start()
            on_ready({"event": "ready", "pid": os.getpid(), "adapter": cfg.adapter, "bind": cfg.bind, "port": port})
            await stop.wait()
        finally:
            await relay.close()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
            on_ready({"event": "stopped", "counts": relay.counts})

    asyncio.run(main())
    return 0
