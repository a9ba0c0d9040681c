"""pyrobot.bluez: the BlueZ-level disconnect, over a real D-Bus daemon (issue 17, defect 7).

BlueZ itself needs a Bluetooth controller and the system bus, neither of which a test host
has. So a private ``dbus-daemon`` runs here, and on it a stand-in for BlueZ's objects (the
``org.bluez`` name, ``Device1`` with ``Address``/``Name``/``Connected`` and ``Disconnect``,
the BOLT's API ``GattCharacteristic1`` with ``WriteValue``: tests/bluezhelp.py), exported
with dbus-fast's own service machinery; dbus-fast's ``GetManagedObjects`` and
``Properties`` handlers answer as BlueZ's would. Behind the characteristic sits an emulated BOLT's firmware
(:class:`sim.world.bolt.EmulatedBolt`), so what :class:`BluezDisconnect` writes is decoded
by the emulator, and ``Disconnect`` drops the BOLT's link (it stops), answering before the
``Connected`` property turns false, as BlueZ does.
"""

from __future__ import annotations

import pytest

from pyrobot.bluez import BluezDisconnect, Robot, stop_packet
from shared.errors import DeadlineError, HardwareError
from sim.world import packets as P

from bluezhelp import ADDRESS, StandInBluez, connected_bolt, needs_dbus

pytestmark = needs_dbus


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
