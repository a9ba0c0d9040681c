"""A stand-in for BlueZ on a private D-Bus daemon, for the tests of :mod:`pyrobot.bluez` and
of the host agent's release (test_bluez, test_bluez_agent).

BlueZ itself needs a Bluetooth controller and the system bus, neither of which a test host
has. So the ``bus_address`` fixture (registered for every test by conftest's
``pytest_plugins``) runs a private ``dbus-daemon``, and :class:`StandInBluez` exports on it
BlueZ's objects for one emulated BOLT (the ``org.bluez`` name, ``Device1`` with
``Address``/``Name``/``Connected`` and ``Disconnect``, the BOLT's API
``GattCharacteristic1`` with ``WriteValue``) with dbus-fast's own service machinery.
``needs_dbus`` skips a test module where no ``dbus-daemon`` is installed.
"""

# No ``from __future__ import annotations``: dbus-fast reads the D-Bus signatures from the
# annotations of the stand-in's methods.
import asyncio
import shutil
import subprocess
import threading

import pytest
from spherov2.controls.v2 import Packet as SpheroPacket

from sim.world.bolt import EmulatedBolt

needs_dbus = pytest.mark.skipif(shutil.which("dbus-daemon") is None, reason="needs dbus-daemon")

BUS_CONF = """<!DOCTYPE busconfig PUBLIC "-//freedesktop//DTD D-Bus Bus Configuration 1.0//EN"
 "http://www.freedesktop.org/standards/dbus/1.0/busconfig.dtd">
<busconfig>
  <type>session</type>
  <listen>unix:dir={dir}</listen>
  <auth>EXTERNAL</auth>
  <policy context="default">
    <allow send_destination="*" eavesdrop="true"/><allow eavesdrop="true"/><allow own="*"/>
  </policy>
</busconfig>
"""
ADDRESS = "EE:00:00:00:00:07"
API_UUID = "00010002-574f-4f20-5370-6865726f2121"


@pytest.fixture
def bus_address(tmp_path):
    conf = tmp_path / "bus.conf"
    conf.write_text(BUS_CONF.format(dir=tmp_path), encoding="utf-8")
    proc = subprocess.Popen(
        ["dbus-daemon", f"--config-file={conf}", "--nofork", "--print-address=1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        address = proc.stdout.readline().strip()  # EOF (empty) if the daemon died
        assert address.startswith("unix:"), address
        yield address
    finally:
        proc.kill()
        proc.wait(5)


class StandInBluez:
    """BlueZ's device and characteristic objects for one emulated BOLT, on its own loop."""

    def __init__(
        self,
        bus_address: str,
        bolt: EmulatedBolt,
        adapter: str = "hci0",
        disconnect_delay_s: float = 0.05,
        disconnect_works: bool = True,
    ) -> None:
        self.bus_address, self.bolt, self.adapter = bus_address, bolt, adapter
        self.delay_s, self.works = disconnect_delay_s, disconnect_works
        self.writes: list[bytes] = []
        self.disconnect_calls = 0
        self.loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self.loop.run_forever, daemon=True)

    def __enter__(self) -> "StandInBluez":
        self._thread.start()
        asyncio.run_coroutine_threadsafe(self._export(), self.loop).result(10)
        return self

    def __exit__(self, *exc) -> None:
        asyncio.run_coroutine_threadsafe(self._close(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(5)
        self.loop.close()

    async def _close(self) -> None:
        self.bus.disconnect()

    async def _export(self) -> None:
        from dbus_fast.aio import MessageBus
        from dbus_fast.service import PropertyAccess, ServiceInterface, dbus_method, dbus_property

        outer = self

        class Device1(ServiceInterface):
            def __init__(self) -> None:
                super().__init__("org.bluez.Device1")

            @dbus_property(PropertyAccess.READ)
            def Address(self) -> "s":  # noqa: F821 (dbus-fast reads the signature annotations)
                return outer.bolt.address

            @dbus_property(PropertyAccess.READ)
            def Name(self) -> "s":  # noqa: F821, F722
                return outer.bolt.name

            @dbus_property(PropertyAccess.READ)
            def Connected(self) -> "b":  # noqa: F821
                return outer.bolt.connected

            @dbus_method()
            def Disconnect(self):
                outer.disconnect_calls += 1
                if outer.works:  # the link goes down a moment after the call returns
                    outer.loop.call_later(outer.delay_s, outer.bolt.link_down, 0, True)

        class Characteristic1(ServiceInterface):
            def __init__(self) -> None:
                super().__init__("org.bluez.GattCharacteristic1")

            @dbus_property(PropertyAccess.READ)
            def UUID(self) -> "s":  # noqa: F821
                return API_UUID

            @dbus_method()
            def WriteValue(self, value: "ay", options: "a{sv}"):  # noqa: F821, F722
                outer.writes.append(bytes(value))
                outer.bolt.write_api(bytes(value), 1000)

        self.bus = await MessageBus(bus_address=self.bus_address).connect()
        dev = f"/org/bluez/{self.adapter}/dev_{self.bolt.address.replace(':', '_')}"
        self.bus.export(dev, Device1())
        self.bus.export(dev + "/service0010/char0011", Characteristic1())
        await self.bus.request_name("org.bluez")


def connected_bolt() -> EmulatedBolt:
    """A BOLT connected, unlocked and rolling (what a worker killed with SIGKILL leaves)."""
    bolt = EmulatedBolt(7, "SB-E007", ADDRESS, 0, 0, require_unlock=True)
    bolt.link_up()
    bolt.write_handshake(b"usetheforce...band")
    flags = SpheroPacket.Flags.is_activity | SpheroPacket.Flags.has_target_id | SpheroPacket.Flags.has_source_id
    go = SpheroPacket(flags, 22, 7, 1, 0x12, 0x01, bytearray([90, 0, 45, 0]))  # spherov2's encoder
    bolt.write_api(bytes(go.build()), 0)
    assert bolt.apply_due(10).speed == 90
    return bolt
