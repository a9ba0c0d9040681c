"""pyrobot.bluez: the BlueZ-level disconnect, over a real D-Bus daemon (issue 17, defect 7).

BlueZ itself needs a Bluetooth controller and the system bus, neither of which a test host
has. So a private ``dbus-daemon`` runs here, and on it a stand-in for BlueZ's objects (the
``org.bluez`` name, ``Device1`` with ``Address``/``Name``/``Connected`` and ``Disconnect``,
the BOLT's API ``GattCharacteristic1`` with ``WriteValue``), exported with dbus-fast's own
service machinery; dbus-fast's ``GetManagedObjects`` and ``Properties`` handlers answer as
BlueZ's would. Behind the characteristic sits an emulated BOLT's firmware
(:class:`sim.world.bolt.EmulatedBolt`), so what :class:`BluezDisconnect` writes is decoded
by the emulator, and ``Disconnect`` drops the BOLT's link (it stops), answering before the
``Connected`` property turns false, as BlueZ does.
"""

# No ``from __future__ import annotations``: dbus-fast reads the D-Bus signatures from the
# annotations of the stand-in's methods.
import asyncio
import shutil
import subprocess
import threading

import pytest
from spherov2.controls.v2 import Packet as SpheroPacket

from pyrobot.bluez import BluezDisconnect, Robot, stop_packet
from shared.errors import DeadlineError, HardwareError
from sim.world.bolt import EmulatedBolt
from sim.world import packets as P

pytestmark = pytest.mark.skipif(shutil.which("dbus-daemon") is None, reason="needs dbus-daemon")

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
    proc = subprocess.Popen(["dbus-daemon", f"--config-file={conf}", "--nofork", "--print-address=1"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        address = proc.stdout.readline().strip()  # EOF (empty) if the daemon died
        assert address.startswith("unix:"), address
        yield address
    finally:
        proc.kill()
        proc.wait(5)


class StandInBluez:
    """BlueZ's device and characteristic objects for one emulated BOLT, on its own loop."""

    def __init__(self, bus_address: str, bolt: EmulatedBolt, adapter: str = "hci0",
                 disconnect_delay_s: float = 0.05, disconnect_works: bool = True) -> None:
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
            def Name(self) -> "s":  # noqa: F821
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
            def WriteValue(self, value: "ay", options: "a{sv}"):  # noqa: F821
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


def test_stop_packet_is_a_speed_zero_drive_the_emulator_decodes() -> None:
    pkt = P.decode(stop_packet(123))
    assert (pkt.did, pkt.cid, pkt.tid, pkt.data) == (22, 7, 0x12, bytes([0, 0, 123, 0]))


def test_disconnect_stops_and_drops_a_held_link(bus_address) -> None:
    bolt = connected_bolt()
    with StandInBluez(bus_address, bolt) as bluez:
        out = BluezDisconnect(bus_address).disconnect(Robot("SB-E007", ADDRESS.lower(), "hci0"), 5.0)
        assert out == "connected"
        assert not bolt.connected and bolt.counts["disconnects"] == 1  # waited for Connected = false
        assert bluez.disconnect_calls == 1
        # the stop went through the characteristic first, decoded by the BOLT's firmware
        assert len(bluez.writes) == 1 and bolt.last_received.speed == 0 and bolt.counts["drives"] == 2
        assert bolt.apply_due(2000).speed == 0
        # again: down already, nothing is called
        assert BluezDisconnect(bus_address).disconnect(Robot("", ADDRESS, "hci0"), 5.0) == "idle"
        assert bluez.disconnect_calls == 1


def test_a_robot_is_found_by_name_and_only_on_its_adapter(bus_address) -> None:
    bolt = connected_bolt()
    with StandInBluez(bus_address, bolt, adapter="hci1") as bluez:
        d = BluezDisconnect(bus_address, write_stop=False)
        assert d.disconnect(Robot("SB-E007", "", "hci0"), 5.0) == "unknown"  # not on hci0
        assert d.disconnect(Robot("SB-XXXX", "", "hci1"), 5.0) == "unknown"
        assert bolt.connected
        assert d.disconnect(Robot("SB-E007", "", "hci1"), 5.0) == "connected"
        assert not bolt.connected and bluez.writes == []
        with pytest.raises(HardwareError):
            d.disconnect(Robot("SB-E007", "", "relay-host:hci1"), 1.0)


def test_a_disconnect_that_does_not_happen_meets_its_deadline(bus_address) -> None:
    import time

    bolt = connected_bolt()
    with StandInBluez(bus_address, bolt, disconnect_works=False):
        t0 = time.monotonic()
        with pytest.raises(DeadlineError):
            BluezDisconnect(bus_address).disconnect(Robot("SB-E007", ADDRESS, "hci0"), 0.5)
        assert time.monotonic() - t0 < 3.0
        assert bolt.connected


def test_no_bus_is_a_hardware_error(tmp_path) -> None:
    with pytest.raises(HardwareError, match="D-Bus"):
        BluezDisconnect(f"unix:path={tmp_path}/none").disconnect(Robot("SB-E007", ADDRESS, "hci0"), 2.0)
