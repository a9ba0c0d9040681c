"""A bleak platform backend whose peripherals are emulated BOLTs: bleak's real front end
(``bleak.BleakClient`` / ``bleak.BleakScanner``) and spherov2's real ``BleakAdapter`` and BOLT
toy run on top of it, with only the BlueZ backend replaced.

Interface (for tests and for the relay's tests)::

    radio = EmulatedRadio([EmulatedBolt(...), ...])            # the air around this "adapter"
    radio = WorldRadio("127.0.0.1", world_tcp_port)            # or the world's BOLTs, over TCP
    client = bleak.BleakClient(device_or_address, timeout=t, backend=radio.client_backend)
    device = await bleak.BleakScanner.find_device_by_name("SB-E000", 2.0, backend=radio.scanner_backend)
    radio.backends                                              # (client_backend, scanner_backend)

``radio.client_backend`` / ``radio.scanner_backend`` are classes bound to that radio (bleak
instantiates them itself). What the backend does, as the BlueZ backend does it
(bleak/backends/bluezdbus/client.py, scanner.py):

- A scan (``start``/``stop``) advertises every BOLT that is not connected (a connected BOLT
  does not advertise), the first time ``advertise_delay_s`` after the start, then every
  ``advertise_interval_s``. ``radio.scans`` counts scans, ``radio.scan_adapters`` records the
  ``bluez={"adapter": ...}`` of each.
- ``connect`` given an address string scans for it first (``find_device_by_address`` with the
  client's ``timeout``), given a ``BLEDevice`` from a scan it does not; the whole connect runs
  under ``timeout`` (``TimeoutError`` when ``connect_delay_s`` exceeds it). ``radio.connects``
  records ``(address, timeout_s, scanned)`` per connect attempt.
- ``write_gatt_char`` on the BOLT's API characteristic feeds the BOLT's firmware; its answers
  (and its unsolicited notifications, polled every ``tick_s`` through ``EmulatedBolt.tick``)
  reach the ``start_notify`` callback on the client's event loop, ``ack_latency_s`` later.
  ``BleakError("Not connected")`` when not connected, as BlueZ.
- ``disconnect``: with ``radio.disconnect_error`` set (an exception instance), it raises that,
  after dropping the BOLT's link unless ``radio.disconnect_keeps_link`` (BlueZ: "the device
  itself may still be connected"). A client whose event loop simply stops (its process died)
  leaves the BOLT connected: BlueZ does not disconnect a dead client's devices.
- ``radio.drop(address)`` drops a link from the robot's side (disconnected callback fires).

Thread safety: bleak clients on different threads/event loops may share one radio; every call
into an :class:`~sim.world.bolt.EmulatedBolt` holds ``radio.lock``. Times come from
``clock_ns`` (default ``time.monotonic_ns``), the emulated BOLT's ``now_ns``.

:class:`WorldRadio` reaches the BOLTs of a running world (:mod:`sim.world.server`) through the
world's spherov2-protocol TCP link instead (scan, connect = INIT, writes, notifications), so
its physics, faults and events apply; ``disconnect_error`` and ``disconnect_keeps_link`` work
the same (keeping the link = leaving the TCP session open). A world that cannot be reached
(killed, restarting) is every BOLT out of range: a scan goes on and reports nothing until the
world answers again (``radio.unreachable`` counts those polls), as BlueZ goes on discovering
while the robots are off; it does not fail.
"""

from __future__ import annotations

import asyncio
import struct
import threading
import time
from collections.abc import Callable
from typing import Any

from bleak import BleakScanner
from bleak.backends.characteristic import BleakGATTCharacteristic
from bleak.backends.client import BaseBleakClient, NotifyCallback
from bleak.backends.device import BLEDevice
from bleak.backends.scanner import AdvertisementData, BaseBleakScanner
from bleak.backends.service import BleakGATTService, BleakGATTServiceCollection
from bleak.exc import BleakDeviceNotFoundError, BleakError

from sim.world.bolt import EmulatedBolt

SERVICE_UUID = "00010001-574f-4f20-5370-6865726f2121"
API_UUID = "00010002-574f-4f20-5370-6865726f2121"  # write + notify: API v2 packets
SERVICE2_UUID = "00020001-574f-4f20-5370-6865726f2121"
HANDSHAKE_UUID = "00020005-574f-4f20-5370-6865726f2121"  # the "usetheforce...band" unlock
MTU = 23  # what the BlueZ backend reports

_OP_SCAN, _OP_INIT, _OP_SET_CALLBACK, _OP_WRITE, _OP_END = 0x00, 0x01, 0x02, 0x03, 0xFF
_RESP_OK, _RESP_ON_DATA, _RESP_ERROR = 0x00, 0x01, 0xFF


def _services() -> BleakGATTServiceCollection:
    coll = BleakGATTServiceCollection()
    handle = 1
    for suuid, chars in (
        (SERVICE_UUID, [(API_UUID, ["write", "write-without-response", "notify"])]),
        (SERVICE2_UUID, [(HANDSHAKE_UUID, ["write", "write-without-response"])]),
    ):
        service = BleakGATTService(None, handle, suuid)
        coll.add_service(service)
        for cuuid, props in chars:
            handle += 2
            # the collection adds it to its service too
            coll.add_characteristic(BleakGATTCharacteristic(None, handle, cuuid, props, lambda: MTU - 3, service))
        handle += 1
    return coll


class _Session:
    """One connection to one peripheral: ``write`` bytes to a characteristic (answers and
    notifications go to ``on_notify`` on the client's loop), ``close`` it."""

    on_notify: Callable[[bytes], None] | None = None
    client: EmulatedBleakClient | None = None
    closed = False

    async def write(self, uuid: str, data: bytes) -> None:
        raise NotImplementedError

    async def close(self, drop: bool) -> None:
        raise NotImplementedError


class _Radio:
    """What both radios share: fault knobs, records, and the two bound backend classes."""

    def __init__(
        self, *, advertise_delay_s: float, advertise_interval_s: float, connect_delay_s: float, ack_latency_s: float
    ) -> None:
        self.advertise_delay_s = advertise_delay_s
        self.advertise_interval_s = advertise_interval_s
        self.connect_delay_s = connect_delay_s
        self.ack_latency_s = ack_latency_s
        self.disconnect_error: BaseException | None = None
        self.disconnect_keeps_link = False
        self.lock = threading.RLock()
        self.scans = 0
        self.scan_adapters: list[str | None] = []
        self.connects: list[tuple[str, float, bool]] = []
        self.client_backend = type("EmulatedBleakClient", (EmulatedBleakClient,), {"radio": self})
        self.scanner_backend = type("EmulatedBleakScanner", (EmulatedBleakScanner,), {"radio": self})

    @property
    def backends(self) -> tuple[type[BaseBleakClient], type[BaseBleakScanner]]:
        return self.client_backend, self.scanner_backend

    async def advertising(self) -> list[tuple[str, str]]:
        """``(name, address)`` of every peripheral advertising now."""
        raise NotImplementedError

    async def open(self, address: str) -> _Session:
        raise NotImplementedError


class _LocalSession(_Session):
    def __init__(self, radio: EmulatedRadio, bolt: EmulatedBolt) -> None:
        self.radio, self.bolt = radio, bolt
        self.loop = asyncio.get_running_loop()
        self.closed = False
        self._ticker = self.loop.create_task(self._tick())

    def _deliver(self, packets: list[bytes]) -> None:
        if not packets:
            return

        def send() -> None:
            if self.closed or self.on_notify is None:
                return
            for pkt in packets:
                for i in range(0, len(pkt), MTU - 3):  # notifications of at most MTU - 3 bytes
                    self.on_notify(pkt[i : i + MTU - 3])

        if self.radio.ack_latency_s > 0:
            self.loop.call_later(self.radio.ack_latency_s, send)
        else:
            self.loop.call_soon(send)

    async def _tick(self) -> None:
        while not self.closed:
            with self.radio.lock:
                out = self.bolt.tick(self.radio.clock_ns()) if self.bolt.connected else []
            self._deliver(out)
            await asyncio.sleep(self.radio.tick_s)

    async def write(self, uuid: str, data: bytes) -> None:
        if self.closed or not self.bolt.connected:
            raise BleakError("Not connected")
        with self.radio.lock:
            if uuid == HANDSHAKE_UUID:
                self.bolt.write_handshake(bytes(data))
                return
            if uuid != API_UUID:
                raise BleakError(f"characteristic {uuid} is not writable")
            out = self.bolt.write_api(bytes(data), self.radio.clock_ns())
        self._deliver(out)

    async def close(self, drop: bool) -> None:
        self.closed = True
        self._ticker.cancel()
        if drop:
            with self.radio.lock:
                if self.bolt.connected:
                    self.bolt.link_down(self.radio.clock_ns(), self.radio.stop_on_disconnect)
                self.radio.sessions.pop(self.bolt.address, None)


class EmulatedRadio(_Radio):
    """In-process BOLTs (see the module docstring). ``stop_on_disconnect``: what the BOLT does
    when its link drops; ``tick_s``: how often a connected BOLT's notifications are polled."""

    def __init__(
        self,
        bolts: list[EmulatedBolt],
        *,
        advertise_delay_s: float = 0.02,
        advertise_interval_s: float = 0.05,
        connect_delay_s: float = 0.0,
        ack_latency_s: float = 0.0,
        tick_s: float = 0.02,
        stop_on_disconnect: bool = True,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        super().__init__(
            advertise_delay_s=advertise_delay_s,
            advertise_interval_s=advertise_interval_s,
            connect_delay_s=connect_delay_s,
            ack_latency_s=ack_latency_s,
        )
        self.bolts = {b.address: b for b in bolts}
        self.tick_s = tick_s
        self.stop_on_disconnect = stop_on_disconnect
        self.clock_ns = clock_ns
        self.sessions: dict[str, _LocalSession] = {}

    async def advertising(self) -> list[tuple[str, str]]:
        with self.lock:
            return [(b.name, b.address) for b in self.bolts.values() if not b.connected]

    async def open(self, address: str) -> _Session:
        with self.lock:
            bolt = self.bolts.get(address)
            if bolt is None:
                raise BleakDeviceNotFoundError(address, f"Device with address {address} was not found.")
            old = self.sessions.get(address)
            if bolt.connected and old is not None:
                # BlueZ: the device is still connected (a dead or failed client): the new client
                # takes the connection over instead of calling Connect
                old.closed = True
            else:
                bolt.link_up()
            session = _LocalSession(self, bolt)
            self.sessions[address] = session
            return session

    def drop(self, address: str) -> None:
        """The robot's side drops the link (out of range, power): the client sees a disconnect."""
        with self.lock:
            session = self.sessions.pop(address, None)
            bolt = self.bolts[address]
            if bolt.connected:
                bolt.link_down(self.clock_ns(), self.stop_on_disconnect)
        if session is not None:
            session.closed = True
            if session.client is not None:
                try:
                    session.loop.call_soon_threadsafe(session.client._lost)
                except RuntimeError:
                    pass  # that client's event loop is closed: nobody to tell


class _WorldSession(_Session):
    def __init__(
        self, radio: WorldRadio, address: str, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        self.radio, self.address = radio, address
        self.reader, self.writer = reader, writer
        self.seq = 0
        self.waiting: dict[int, asyncio.Future] = {}
        self.closed = False
        self.client: EmulatedBleakClient | None = None
        self._reader_task = asyncio.get_running_loop().create_task(self._read())

    async def _read(self) -> None:
        try:
            while True:
                code = (await self.reader.readexactly(1))[0]
                if code == _RESP_OK:
                    fut = self.waiting.pop((await self.reader.readexactly(1))[0], None)
                    if fut is not None and not fut.done():
                        fut.set_result(None)
                    continue
                size = struct.unpack("!H", await self.reader.readexactly(2))[0]
                data = await self.reader.readexactly(size)
                if code == _RESP_ON_DATA:
                    n = (await self.reader.readexactly(1))[0]
                    payload = await self.reader.readexactly(n)
                    if data.decode("ascii", "replace").lower() == API_UUID and self.on_notify is not None:
                        self.on_notify(payload)
                elif code == _RESP_ERROR:
                    fut = self.waiting.pop((await self.reader.readexactly(1))[0], None)
                    if fut is not None and not fut.done():
                        fut.set_exception(BleakError(data.decode("utf-8", "replace")))
                else:
                    break
        except (asyncio.IncompleteReadError, ConnectionError, OSError):
            pass
        finally:
            for fut in self.waiting.values():
                if not fut.done():
                    fut.set_exception(BleakError("Not connected"))
            self.waiting.clear()
            with self.radio.lock:
                self.radio.connected.discard(self.address)
            if not self.closed:
                self.closed = True
                if self.client is not None:
                    self.client._lost()

    async def request(self, op: int, arg: str, payload: bytes | None = None) -> None:
        if self.closed:
            raise BleakError("Not connected")
        seq = self.seq
        self.seq = (self.seq + 1) % 256
        fut = self.waiting[seq] = asyncio.get_running_loop().create_future()
        a = arg.encode("ascii")
        msg = bytes([op, seq]) + struct.pack("!H", len(a)) + a
        if payload is not None:
            msg += struct.pack("!H", len(payload)) + payload
        self.writer.write(msg)
        await self.writer.drain()
        await fut

    async def write(self, uuid: str, data: bytes) -> None:
        await self.request(_OP_WRITE, uuid, bytes(data))

    async def close(self, drop: bool) -> None:
        if not drop:
            return  # the TCP session (the world's link) stays up
        self.closed = True
        try:
            self.writer.write(bytes([_OP_END]))
            await self.writer.drain()
        except (ConnectionError, OSError):
            pass
        self.writer.close()
        self._reader_task.cancel()


class WorldRadio(_Radio):
    """The BOLTs of a running world, through its TCP link at ``host:port`` (module docstring).
    A BOLT counts as advertising while the world reports it not connected; while the world
    cannot be reached none advertises (a scan goes on and finds them when it is back)."""

    def __init__(
        self,
        host: str,
        port: int,
        *,
        advertise_delay_s: float = 0.02,
        advertise_interval_s: float = 0.05,
        connect_delay_s: float = 0.0,
        io_timeout_s: float = 5.0,
    ) -> None:
        super().__init__(
            advertise_delay_s=advertise_delay_s,
            advertise_interval_s=advertise_interval_s,
            connect_delay_s=connect_delay_s,
            ack_latency_s=0.0,
        )
        self.host, self.port, self.io_timeout_s = host, port, io_timeout_s
        self.connected: set[str] = set()  # addresses with a session open through this radio
        self.unreachable = 0  # scan polls that found the world unreachable (nothing advertised)

    async def advertising(self) -> list[tuple[str, str]]:
        # A world that cannot be reached (killed, restarting) is every BOLT out of range: BlueZ
        # keeps discovering and reports a device as soon as it advertises again; the scan does
        # not fail, so neither may this poll (it would end the scan's advertising task, and a
        # find started during the outage would wait out its whole timeout).
        try:
            return await self._advertising()
        except (OSError, asyncio.IncompleteReadError, TimeoutError):
            with self.lock:
                self.unreachable += 1
            return []

    async def _advertising(self) -> list[tuple[str, str]]:
        async with asyncio.timeout(self.io_timeout_s):
            reader, writer = await asyncio.open_connection(self.host, self.port)
            try:
                writer.write(bytes([_OP_SCAN]) + struct.pack("!f", 0.0))
                await writer.drain()
                if (await reader.readexactly(1))[0] != _RESP_OK:
                    raise BleakError("world: scan refused")
                out = []
                for _ in range(struct.unpack("!H", await reader.readexactly(2))[0]):
                    name = (await reader.readexactly(struct.unpack("!H", await reader.readexactly(2))[0])).decode()
                    addr = (await reader.readexactly(struct.unpack("!H", await reader.readexactly(2))[0])).decode()
                    out.append((name, addr))
                writer.write(bytes([_OP_END]))
                await writer.drain()
            finally:
                writer.close()
        with self.lock:
            return [d for d in out if d[1] not in self.connected]

    async def open(self, address: str) -> _Session:
        reader, writer = await asyncio.open_connection(self.host, self.port)
        session = _WorldSession(self, address, reader, writer)
        try:
            await session.request(_OP_INIT, address)
            await session.request(_OP_SET_CALLBACK, API_UUID)
        except BaseException:
            await session.close(True)
            raise
        with self.lock:
            self.connected.add(address)
        return session


class EmulatedBleakScanner(BaseBleakScanner):
    """bleak's scanner backend on a radio (bound subclasses: ``radio.scanner_backend``)."""

    radio: _Radio

    def __init__(
        self, detection_callback, service_uuids, scanning_mode="active", *, bluez: dict | None = None, **kwargs: Any
    ) -> None:
        super().__init__(detection_callback, service_uuids)
        self.adapter = (bluez or {}).get("adapter")
        self._task: asyncio.Task | None = None

    async def start(self) -> None:
        self.seen_devices = {}
        with self.radio.lock:
            self.radio.scans += 1
            self.radio.scan_adapters.append(self.adapter)
        self._task = asyncio.get_running_loop().create_task(self._advertise())

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None

    async def _advertise(self) -> None:
        await asyncio.sleep(self.radio.advertise_delay_s)
        while True:
            for name, address in await self.radio.advertising():
                adv = AdvertisementData(
                    local_name=name,
                    manufacturer_data={},
                    service_data={},
                    service_uuids=[SERVICE_UUID],
                    tx_power=None,
                    rssi=-60,
                    platform_data=(),
                )
                device = self.create_or_update_device(address, address, name, {"radio": id(self.radio)}, adv)
                self.call_detection_callbacks(device, adv)
            await asyncio.sleep(self.radio.advertise_interval_s)


class EmulatedBleakClient(BaseBleakClient):
    """bleak's client backend on a radio (bound subclasses: ``radio.client_backend``)."""

    radio: _Radio

    def __init__(
        self,
        address_or_ble_device: BLEDevice | str,
        services=None,
        *,
        disconnected_callback=None,
        timeout: float = 10.0,
        bluez: dict | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(address_or_ble_device, disconnected_callback=disconnected_callback, timeout=timeout)
        self._device = address_or_ble_device if isinstance(address_or_ble_device, BLEDevice) else None
        self.adapter = (bluez or {}).get("adapter")
        self._session: _Session | None = None
        self._callbacks: dict[str, NotifyCallback] = {}

    @property
    def name(self) -> str:
        if self._session is None:
            raise BleakError("Not connected")
        return self._device.name if self._device is not None else self.address.replace(":", "-")

    @property
    def mtu_size(self) -> int:
        return MTU

    @property
    def is_connected(self) -> bool:
        return self._session is not None and not getattr(self._session, "closed", False)

    async def connect(self, pair: bool, **kwargs: Any) -> None:
        if self.is_connected:
            raise BleakError("Client is already connected")
        timeout = kwargs.get("timeout", self._timeout)
        scanned = self._device is None
        with self.radio.lock:
            self.radio.connects.append((self.address, float(timeout), scanned))
        async with asyncio.timeout(timeout):
            if self._device is None:
                found = await BleakScanner.find_device_by_address(
                    self.address,
                    timeout=timeout,
                    bluez={} if self.adapter is None else {"adapter": self.adapter},
                    backend=self.radio.scanner_backend,
                )
                if found is None:
                    raise BleakDeviceNotFoundError(self.address, f"Device with address {self.address} was not found.")
                self._device = found
            await asyncio.sleep(self.radio.connect_delay_s)
            session = await self.radio.open(self.address)
        session.client = self
        session.on_notify = self._notified
        self._session = session
        self.services = _services()

    def _notified(self, data: bytes) -> None:
        cb = self._callbacks.get(API_UUID)
        if cb is not None:
            cb(bytearray(data))

    def _lost(self) -> None:
        """The link dropped from the other side."""
        if self._session is None:
            return
        self._session = None
        self.services = None
        if self._disconnected_callback is not None:
            self._disconnected_callback()

    async def disconnect(self) -> None:
        session, self._session = self._session, None
        self._callbacks.clear()
        self.services = None
        if session is None:
            return
        err = self.radio.disconnect_error
        await session.close(drop=err is None or not self.radio.disconnect_keeps_link)
        if err is not None:
            raise err

    async def pair(self, *args: Any, **kwargs: Any) -> None:
        raise NotImplementedError("an emulated BOLT needs no pairing")

    async def unpair(self) -> None:
        raise NotImplementedError("an emulated BOLT needs no pairing")

    async def read_gatt_char(self, characteristic, *, use_cached: bool = False, **kwargs: Any) -> bytearray:
        raise BleakError(f"characteristic {characteristic.uuid} is not readable")

    async def read_gatt_descriptor(self, descriptor, *, use_cached: bool = False, **kwargs: Any) -> bytearray:
        raise BleakError("no descriptors")

    async def write_gatt_char(self, characteristic, data, response: bool) -> None:
        if self._session is None:
            raise BleakError("Not connected")
        await self._session.write(characteristic.uuid, bytes(data))

    async def write_gatt_descriptor(self, descriptor, data) -> None:
        raise BleakError("no descriptors")

    async def start_notify(self, characteristic, callback: NotifyCallback, **kwargs: Any) -> None:
        if self._session is None:
            raise BleakError("Not connected")
        if "notify" not in characteristic.properties:
            raise BleakError(f"characteristic {characteristic.uuid} does not notify")
        self._callbacks[characteristic.uuid] = callback

    async def stop_notify(self, characteristic) -> None:
        self._callbacks.pop(characteristic.uuid, None)
