"""Stopping a robot at the Bluetooth stack's level, whoever connected it.

BlueZ does not disconnect a device when the process that connected it dies (bleak's BlueZ
backend says so: ``bleak/backends/bluezdbus/client.py``). A worker killed with SIGKILL leaves
its BOLT connected, rolling on its last drive command, and not advertising, so its restarted
worker cannot find it by name. Whoever restarts a worker (the host agent) therefore first
disconnects its robot here: a BOLT whose link drops stops.

:class:`RobotDisconnect` is that one operation; it is passed in, so the same agent code runs on

- :class:`BluezDisconnect`: BlueZ over D-Bus (``dbus-fast``, which bleak already uses): find
  the device object under ``/org/bluez/<adapter>`` by address (else by name), write a stop
  (``drive_with_heading`` speed 0, built by spherov2's own packet encoder) to its API
  characteristic while the link is still up (best effort), then
  ``org.bluez.Device1.Disconnect`` and wait for ``Connected`` to turn false;
- :class:`sim.world.client.WorldDisconnect`: the emulated world's ``disconnect`` request,
  which emulates ``Device1.Disconnect`` on its BOLTs (it lives with the world's client, so
  this package never imports the simulator).

Every call has a deadline (``timeout_s``: :class:`~shared.errors.DeadlineError` past it) and
raises :class:`~shared.errors.HardwareError` when the robot could not be disconnected.
"""

from __future__ import annotations

import asyncio
import re
import time
from typing import NamedTuple, Protocol

from spherov2.controls.v2 import Packet

from shared.errors import DeadlineError, HardwareError

BLUEZ = "org.bluez"
DEVICE1 = "org.bluez.Device1"
GATT_CHAR1 = "org.bluez.GattCharacteristic1"
PROPERTIES = "org.freedesktop.DBus.Properties"
OBJECT_MANAGER = "org.freedesktop.DBus.ObjectManager"
API_UUID = "00010002-574f-4f20-5370-6865726f2121"  # the BOLT's API characteristic

# What a disconnect found: the link was up (``connected``), held for a client that is gone
# (``held``: only the emulated world can tell), down already (``idle``), or the stack does not
# know the device (``unknown``: never seen since the stack started, so not connected either).
OUTCOMES = ("connected", "held", "idle", "unknown")


class Robot(NamedTuple):
    """Which robot: its Bluetooth ``name`` and ``address`` (either may be empty, not both)
    and the ``adapter`` (``hci0``, ...) its link is on."""

    name: str
    address: str
    adapter: str = "hci0"


class RobotDisconnect(Protocol):
    def disconnect(self, robot: Robot, timeout_s: float) -> str:
        """Drop ``robot``'s link (its BOLT stops); one of :data:`OUTCOMES`. Raises
        HardwareError when it could not, DeadlineError when ``timeout_s`` passed first."""
        ...


def stop_packet(heading_deg: int = 0) -> bytes:
    """A BOLT ``drive_with_heading`` at speed 0, as spherov2 encodes it (to the secondary
    processor, asking for no answer: nobody listens for one)."""
    flags = Packet.Flags.is_activity | Packet.Flags.has_target_id | Packet.Flags.has_source_id
    h = int(heading_deg) % 360
    return bytes(Packet(flags, 0x16, 0x07, 0, 0x12, 0x01, bytearray([0, h >> 8, h & 0xFF, 0])).build())


class BluezDisconnect:
    """:class:`RobotDisconnect` on BlueZ over D-Bus. ``bus_address``: a D-Bus address
    (default: the system bus, where BlueZ lives)."""

    def __init__(self, bus_address: str | None = None, write_stop: bool = True) -> None:
        self.bus_address = bus_address
        self.write_stop = write_stop

    def disconnect(self, robot: Robot, timeout_s: float) -> str:
        if not robot.name and not robot.address:
            raise HardwareError("disconnect: a robot needs a name or an address")
        if not re.fullmatch(r"hci\d+", robot.adapter):
            raise HardwareError(
                f"disconnect {robot.name or robot.address}: adapter {robot.adapter!r} is not a BlueZ adapter (hciN)"
            )

        async def bounded() -> str:
            try:
                return await asyncio.wait_for(self._disconnect(robot, timeout_s), timeout_s)
            except TimeoutError:
                raise DeadlineError(
                    f"disconnect {robot.name or robot.address} on {robot.adapter}: not done within {timeout_s:g} s"
                ) from None

        return asyncio.run(bounded())

    async def _disconnect(self, robot: Robot, timeout_s: float) -> str:
        from dbus_fast import BusType, Message, MessageType, Variant
        from dbus_fast.aio import MessageBus

        deadline = time.monotonic() + timeout_s
        try:
            if self.bus_address:
                bus = await MessageBus(bus_address=self.bus_address).connect()
            else:
                bus = await MessageBus(bus_type=BusType.SYSTEM).connect()
        except Exception as exc:  # no bus, no permission: one message, whatever the cause
            raise HardwareError(f"disconnect {robot.name or robot.address}: D-Bus: {exc}") from None

        async def call(path: str, interface: str, member: str, signature: str = "", body: list | None = None):
            reply = await bus.call(
                Message(
                    destination=BLUEZ,
                    path=path,
                    interface=interface,
                    member=member,
                    signature=signature,
                    body=body or [],
                )
            )
            if reply.message_type == MessageType.ERROR:
                raise HardwareError(
                    f"{interface}.{member} on {path}: {reply.error_name}: {reply.body[0] if reply.body else ''}"
                )
            return reply.body

        try:
            (objects,) = await call("/", OBJECT_MANAGER, "GetManagedObjects")
            path = _find_device(objects, robot)
            if path is None:
                return "unknown"
            connected = await call(path, PROPERTIES, "Get", "ss", [DEVICE1, "Connected"])
            if not connected[0].value:
                return "idle"
            if self.write_stop:
                char = _find_characteristic(objects, path, API_UUID)
                if char is not None:
                    try:  # best effort: the disconnect below stops a BOLT anyway
                        await call(
                            char,
                            GATT_CHAR1,
                            "WriteValue",
                            "aya{sv}",
                            [stop_packet(), {"type": Variant("s", "command")}],
                        )
                    except HardwareError:
                        pass
            await call(path, DEVICE1, "Disconnect")
            while True:  # Disconnect returns once BlueZ asked; Connected says when it is down
                (state,) = await call(path, PROPERTIES, "Get", "ss", [DEVICE1, "Connected"])
                if not state.value:
                    return "connected"
                if time.monotonic() >= deadline:
                    raise DeadlineError(f"disconnect {path}: still connected after {timeout_s:g} s")
                await asyncio.sleep(0.02)
        finally:
            bus.disconnect()


def _find_device(objects: dict, robot: Robot) -> str | None:
    prefix = f"/org/bluez/{robot.adapter}/"
    by_name = None
    for path, interfaces in objects.items():
        dev = interfaces.get(DEVICE1)
        if dev is None or not path.startswith(prefix):
            continue
        address = dev["Address"].value if "Address" in dev else ""
        if robot.address and address.upper() == robot.address.upper():
            return path
        names = {dev[k].value for k in ("Name", "Alias") if k in dev}
        if robot.name and robot.name in names and by_name is None:
            by_name = path
    return by_name


def _find_characteristic(objects: dict, device_path: str, uuid: str) -> str | None:
    for path, interfaces in objects.items():
        char = interfaces.get(GATT_CHAR1)
        if char is not None and path.startswith(device_path + "/") and char["UUID"].value.lower() == uuid:
            return path
    return None
