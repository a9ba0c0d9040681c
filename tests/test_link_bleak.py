"""bleak's real front end (BleakClient / BleakScanner) on the emulated-BOLT backend
(sim.world.bleak_backend), with spherov2's own packets and parser; then spherov2's real
BleakAdapter and BOLT toy, and pyrobot.link's bleak transport, on top of it."""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time

import bleak
import pytest
from spherov2.controls.v2 import Packet as SpheroPacket

from pyrobot.link import LinkConfig, SpheroLink
from shared.bolt import identity_pattern
from sim.world.bleak_backend import API_UUID, HANDSHAKE_UUID, EmulatedRadio, WorldRadio
from sim.world.bolt import EmulatedBolt

from loophelp import wait_for, world_process

pytestmark = pytest.mark.rig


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
        answers, client = await _session(
            radio, "SB-E001", [m.new_packet(19, 3, None, None), m.new_packet(22, 7, 0x12, [40, 0, 90, 0])]
        )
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
        again = bleak.BleakClient(
            bleak.BLEDevice("EM:00:00:00:00:00", "SB-E000", {}), timeout=1.0, backend=radio.client_backend
        )
        await again.connect()
        await again.disconnect()

    asyncio.run(main())
    assert not bolts[0].connected and bolts[0].counts["connects"] == 1


def test_world_radio_reaches_the_world_s_bolts() -> None:
    with world_process(2, "realtime") as (_, info, world):
        radio = WorldRadio(info["tcp_host"], info["tcp_port"])
        m = SpheroPacket.Manager()

        async def main():
            answers, client = await _session(
                radio, info["names"][1], [m.new_packet(22, 7, 0x12, [33, 1, 0, 0])], settle_s=0.3
            )
            assert world.state()["robots"][1]["connected"]
            names = [d.name for d in await bleak.BleakScanner.discover(0.2, backend=radio.scanner_backend)]
            assert names == [info["names"][0]]  # the connected one does not advertise
            await client.disconnect()
            return answers

        answers = asyncio.run(main())
        assert [(a.id[:2], int(a.err)) for a in answers] == [((22, 7), 0)]
        robot = world.state()["robots"][1]
        assert robot["last_received"]["heading_deg"] == 256 and robot["last_received"]["speed"] == 33


# -- pyrobot.link's bleak transport on bleak's real front end ----------------------------------


def bleak_link(radio, name: str = "SB-E000", **kw) -> SpheroLink:
    cfg = dict(transport="bleak", name=name, bt_adapter="hci1", ack_timeout_s=1.0, backoff_initial_s=0.05)
    cfg.update(kw)
    return SpheroLink(LinkConfig(**cfg), bleak_backends=radio.backends)


@pytest.mark.filterwarnings("error::DeprecationWarning")  # bleak 3: adapter= is deprecated
def test_link_connects_with_the_scanned_device_and_its_own_timeout() -> None:
    bolts = make_bolts(2)
    radio = EmulatedRadio(bolts)
    with bleak_link(radio, "SB-E001", connect_timeout_s=7.0, identity=identity_pattern(3)) as link:
        link.connect(timeout_s=10)
        assert link.wait_delivered(link.drive(123, 45), 5)
        assert (bolts[1].last_received.heading_deg, bolts[1].last_received.speed) == (123, 45)
        pattern = identity_pattern(3)
        assert (bolts[1].front, bolts[1].back) == (pattern.front, pattern.back)
        assert bolts[1].matrix.tolist() == [[list(c) for c in row] for row in pattern.matrix()]
    # one scan (the link's); bleak connected with the BLEDevice it found and the link's timeout
    assert radio.scans == 1 and radio.scan_adapters == ["hci1"]
    assert radio.connects == [("EM:00:00:00:00:01", 7.0, False)]
    assert not bolts[1].connected and bolts[1].last_received.speed == 0


def test_a_sleeping_robot_is_woken_shown_and_driven_again() -> None:
    from sim.world.config import BoltPower

    (bolt,) = make_bolts(1, power=BoltPower(wake_ready_s=0.3))
    radio = EmulatedRadio([bolt])
    with bleak_link(radio) as link:
        link.connect(timeout_s=10)
        assert link.wait_delivered(link.drive(10, 20), 5)
        with radio.lock:  # the robot sleeps; its did-sleep notification reaches the link
            bolt.fall_asleep(radio.clock_ns())
        wait_for(
            lambda: (
                link.stats().wakes >= 1
                and bolt.last_received.received_ns > 0
                and bolt.awake
                and bolt.apply_due(radio.clock_ns()).speed == 20
            ),
            10,
            "the robot driving again",
        )
        st = link.stats()
        assert st.sleeps == 1 and bolt.front == link.config.identity.front
        assert dict(st.error_codes).get(0x0A, 0) >= 1  # "not ready" just after the wake, retried
        # a sleep whose notification was lost: the drive is refused, counted, and retried after a wake
        with radio.lock:
            bolt.fall_asleep(radio.clock_ns())
            bolt.tick(radio.clock_ns())  # swallow the did-sleep notification
        before = dict(link.stats().error_codes).get(0x0A, 0)
        ticket = link.drive(30, 25)
        assert link.wait_delivered(ticket, 10)
        assert (bolt.last_received.heading_deg, bolt.last_received.speed) == (30, 25) and bolt.awake
        st = link.stats()
        assert dict(st.error_codes)[0x0A] > before and st.robot_errors >= 2 and st.wakes == 2


def test_an_idle_link_keeps_its_robot_awake() -> None:
    from sim.world.config import BoltPower

    # keep-alive well under the sleep time; and on will-sleep at once (keep-alive too slow)
    # (margins of a second or more against a loaded machine's scheduling); both cases watched
    # in the same 3.5 s, each its own robot, radio and adapter
    cases = (
        (0.2, BoltPower(sleep_after_idle_s=1.5, will_sleep_notice_s=0.1)),
        (60.0, BoltPower(sleep_after_idle_s=1.5, will_sleep_notice_s=1.2)),
    )
    with contextlib.ExitStack() as stack:
        watched = []
        for i, (keepalive_s, power) in enumerate(cases):
            (bolt,) = make_bolts(1, power=power)
            link = stack.enter_context(
                bleak_link(EmulatedRadio([bolt]), keepalive_s=keepalive_s, bt_adapter=f"hci{i + 1}")
            )
            link.connect(timeout_s=10)
            assert link.wait_delivered(link.stop(), 5)
            watched.append((keepalive_s, bolt, link))
        t_end = time.monotonic() + 3.5
        while time.monotonic() < t_end:
            for keepalive_s, bolt, _ in watched:
                assert bolt.awake, f"slept with keepalive_s={keepalive_s}"
            time.sleep(0.05)
        for keepalive_s, bolt, link in watched:
            assert bolt.counts["sleeps"] == 0 and link.stats().keepalives >= 1, keepalive_s


def test_battery_is_read_at_connect_and_periodically() -> None:
    from sim.world.config import BoltPower

    (bolt,) = make_bolts(1, power=BoltPower(battery_start_v=3.7, battery_drain_v_h=3600 * 0.1))  # 0.1 V/s
    radio = EmulatedRadio([bolt])
    with bleak_link(radio, battery_period_s=0.5) as link:
        link.connect(timeout_s=10)
        st = link.stats()
        assert st.battery_state == "ok" and 3.6 <= st.battery_v <= 3.7
        wait_for(lambda: link.stats().battery_state == "low", 10, "battery low")
        wait_for(lambda: link.stats().battery_state == "critical", 10, "battery critical")
        assert link.stats().battery_v < 3.4


def test_failed_teardowns_leak_no_thread() -> None:
    (bolt,) = make_bolts(1)
    radio = EmulatedRadio([bolt])
    radio.disconnect_error = EOFError("org.bluez.Error.Failed")  # bleak's disconnect raises

    def cycle() -> None:
        with bleak_link(radio, address=bolt.address) as link:
            link.connect(timeout_s=10)
            assert link.wait_delivered(link.drive(0, 5), 5)

    cycle()
    base = threading.active_count()
    for _ in range(4):
        cycle()
    deadline = time.monotonic() + 5
    while threading.active_count() > base and time.monotonic() < deadline:
        time.sleep(0.02)  # spherov2's listener threads end on their own
    assert threading.active_count() <= base, [t.name for t in threading.enumerate()]
    assert bolt.counts["connects"] == 5 and not bolt.connected


# spherov2's own sender thread dies ("Service Discovery has not been performed yet") when its
# link drops: expected, the link notices the silence and reconnects.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_link_s_bleak_transport_drives_a_world_robot() -> None:
    with world_process(2, "realtime") as (_, info, world):
        radio = WorldRadio(info["tcp_host"], info["tcp_port"])
        with bleak_link(radio, info["names"][0], bt_adapter=f"test-{info['tcp_port']}") as link:
            link.connect(timeout_s=20)
            assert link.wait_delivered(link.drive(200, 30), 5)
            r = world.state()["robots"][0]
            assert r["connected"] and (r["last_received"]["heading_deg"], r["last_received"]["speed"]) == (200, 30)
            assert link.stats().battery_state == "ok"
            world.fault(0, "drop")  # the world drops the link: bleak's disconnected path, then a reconnect
            wait_for(lambda: link.wait_delivered(link.drive(210, 31), 0.2), 15, "a command after the drop")
            assert link.stats().connects == 2
        assert not world.state()["robots"][0]["connected"]
