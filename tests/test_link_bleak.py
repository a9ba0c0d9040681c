"""bleak's real front end (BleakClient / BleakScanner) on the emulated-BOLT backend
(sim.world.bleak_backend), with spherov2's own packets and parser; then spherov2's real
BleakAdapter and BOLT toy, and pyrobot.link's bleak transport, on top of it."""

from __future__ import annotations

import asyncio

import bleak
import pytest
from spherov2.controls.v2 import Packet as SpheroPacket

from loophelp import lock_dir, world_process  # noqa: F401 (lock_dir: autouse fixture)
from sim.world.bleak_backend import API_UUID, HANDSHAKE_UUID, EmulatedRadio, WorldRadio
from sim.world.bolt import EmulatedBolt


def make_bolts(n: int = 1, **kw) -> list[EmulatedBolt]:
    return [EmulatedBolt(i, f"SB-E{i:03d}", f"EM:00:00:00:00:{i:02X}", 0, 0, **kw) for i in range(n)]


async def _session(radio, name: str, packets: list[SpheroPacket], settle_s: float = 0.1):
    """Find ``name``, connect with the BLEDevice, unlock, send ``packets``; the answers
    (parsed by spherov2's Collector) and the client."""
    dev = await bleak.BleakScanner.find_device_by_name(name, 2.0, backend=radio.scanner_backend)
    assert dev is not None and dev.name == name
    answers: list[SpheroPacket] = []
    collector = SpheroPacket.Collector(answers.append)
    client = bleak.BleakClient(dev, timeout=3.0, backend=radio.client_backend)
    await client.connect()
    await client.write_gatt_char(HANDSHAKE_UUID, b"usetheforce...band", True)
    await client.start_notify(API_UUID, lambda _c, data: collector.add(data))
    for p in packets:
        await client.write_gatt_char(API_UUID, p.build(), True)
    await asyncio.sleep(settle_s)
    return answers, client


def test_bleak_front_end_scans_connects_and_talks_to_an_emulated_bolt() -> None:
    bolts = make_bolts(2)
    radio = EmulatedRadio(bolts)
    m = SpheroPacket.Manager()

    async def main():
        answers, client = await _session(radio, "SB-E001", [m.new_packet(19, 3, None, None),
                                                            m.new_packet(22, 7, 0x12, [40, 0, 90, 0])])
        assert client.is_connected and bolts[1].connected and not bolts[0].connected
        # a connected BOLT does not advertise
        assert await bleak.BleakScanner.find_device_by_name("SB-E001", 0.3, backend=radio.scanner_backend) is None
        await client.disconnect()
        return answers

    answers = asyncio.run(main())
    assert [a.id[:2] for a in answers] == [(19, 3), (22, 7)] and all(int(a.err) == 0 for a in answers)
    assert int.from_bytes(answers[0].data, "big") == 410  # 4.10 V, centivolts
    assert bolts[1].last_received.speed == 40 and bolts[1].last_received.heading_deg == 90
    assert not bolts[1].connected and radio.scans == 2
    assert radio.connects == [("EM:00:00:00:00:01", 3.0, False)]  # a BLEDevice: no second scan


def test_connecting_by_address_scans_inside_the_connect_timeout() -> None:
    radio = EmulatedRadio(make_bolts(1), advertise_delay_s=0.3)

    async def main():
        client = bleak.BleakClient("EM:00:00:00:00:00", timeout=0.2, backend=radio.client_backend)
        with pytest.raises(TimeoutError):  # the implicit scan does not find it within 0.2 s
            await client.connect()
        client = bleak.BleakClient("EM:00:00:00:00:00", timeout=2.0, backend=radio.client_backend)
        await client.connect()
        await client.disconnect()

    asyncio.run(main())
    assert radio.scans == 2 and [c[2] for c in radio.connects] == [True, True]


def test_a_raising_disconnect_can_keep_the_link_up() -> None:
    bolts = make_bolts(1)
    radio = EmulatedRadio(bolts)
    radio.disconnect_error = EOFError("D-Bus reply lost")
    radio.disconnect_keeps_link = True

    async def main():
        _, client = await _session(radio, "SB-E000", [])
        with pytest.raises(EOFError):
            await client.disconnect()
        assert not client.is_connected and bolts[0].connected  # BlueZ: the device may stay connected
        # a new client given the address takes the connection over (no scan finds a connected BOLT)
        radio.disconnect_error = None
        again = bleak.BleakClient(bleak.BLEDevice("EM:00:00:00:00:00", "SB-E000", {}), timeout=1.0,
                                  backend=radio.client_backend)
        await again.connect()
        await again.disconnect()

    asyncio.run(main())
    assert not bolts[0].connected and bolts[0].counts["connects"] == 1


def test_world_radio_reaches_the_world_s_bolts() -> None:
    with world_process(2, "realtime") as (_, info, world):
        radio = WorldRadio(info["tcp_host"], info["tcp_port"])
        m = SpheroPacket.Manager()

        async def main():
            answers, client = await _session(radio, info["names"][1],
                                             [m.new_packet(22, 7, 0x12, [33, 1, 0, 0])], settle_s=0.3)
            assert world.state()["robots"][1]["connected"]
            names = [d.name for d in await bleak.BleakScanner.discover(0.2, backend=radio.scanner_backend)]
            assert names == [info["names"][0]]  # the connected one does not advertise
            await client.disconnect()
            return answers

        answers = asyncio.run(main())
        assert [(a.id[:2], int(a.err)) for a in answers] == [((22, 7), 0)]
        robot = world.state()["robots"][1]
        assert robot["last_received"]["heading_deg"] == 256 and robot["last_received"]["speed"] == 33
