"""The emulated BOLT and its world: packets against spherov2's own encoder, the firmware's
commands, the physics, and spherov2's real client (through the robot link) driving it."""

from __future__ import annotations

import math
import os
import signal
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from spherov2.controls.v2 import Packet as SpheroPacket

from pyrobot.link import AdapterLock, LinkConfig, SpheroLink
from shared.bolt import IdentityPattern, identity_pattern
from shared.errors import DeadlineError
from sim.world import packets as P
from sim.world.bolt import PRIMARY, SECONDARY, EmulatedBolt
from sim.world.physics import Bodies, advance, resolve_contacts

from loophelp import wait_for, world_process

pytestmark = pytest.mark.rig

# -- packets ----------------------------------------------------------------------------------

ids = st.integers(0, 255)


@settings(max_examples=300, deadline=None)
@given(
    did=ids,
    cid=ids,
    seq=ids,
    target=st.sampled_from([None, 0x11, 0x12]),
    data=st.binary(max_size=40)
    | st.lists(st.sampled_from([0x8D, 0xD8, 0xAB, 0x23, 0x05, 0x50]), max_size=12).map(bytes),
)
def test_decodes_what_spherov2_encodes(did, cid, seq, target, data) -> None:
    flags = SpheroPacket.Flags.requests_response | SpheroPacket.Flags.is_activity
    sid = None
    if target is not None:
        flags |= SpheroPacket.Flags.has_target_id | SpheroPacket.Flags.has_source_id
        sid = 0x01
    raw = bytes(SpheroPacket(flags, did, cid, seq, target, sid, bytearray(data)).build())
    got = P.decode(raw)
    assert (got.flags, got.did, got.cid, got.seq, got.tid, got.sid, got.data) == (
        flags,
        did,
        cid,
        seq,
        target,
        sid,
        data,
    )
    assert got.wants_response


@settings(max_examples=300, deadline=None)
@given(did=ids, cid=ids, seq=ids, err=st.integers(0, 10), target=st.booleans(), data=st.binary(max_size=40))
def test_spherov2_parses_what_the_emulator_answers(did, cid, seq, err, target, data) -> None:
    req = P.ApiPacket(
        P.FLAG_REQUESTS_RESPONSE | (P.FLAG_HAS_TARGET | P.FLAG_HAS_SOURCE if target else 0),
        did,
        cid,
        seq,
        0x12 if target else None,
        0x01 if target else None,
    )
    raw = P.encode(P.response_to(req, err, data))
    parsed = SpheroPacket.parse_response(list(raw))
    assert parsed.id == (did, cid, seq)
    assert int(parsed.err) == err and bytes(parsed.data) == data
    if target:
        assert (parsed.tid, parsed.sid) == (0x01, 0x12)  # ids swapped in the answer


@settings(max_examples=100, deadline=None)
@given(st.lists(st.binary(min_size=0, max_size=10), min_size=1, max_size=6), st.integers(1, 25))
def test_collector_reassembles_any_split(payloads, chunk) -> None:
    stream = b"\x00\x17" + b"".join(
        P.encode(P.ApiPacket(P.FLAG_REQUESTS_RESPONSE, 22, 7, i, data=d)) for i, d in enumerate(payloads)
    )
    c = P.Collector()
    out = []
    for i in range(0, len(stream), chunk):
        out += c.feed(stream[i : i + chunk])
    assert [p.data for p in out] == payloads
    assert c.garbage == 2


def test_bad_packets_are_rejected() -> None:
    good = bytearray(P.encode(P.ApiPacket(P.FLAG_REQUESTS_RESPONSE, 22, 7, 1, data=b"\x01\x02")))
    bad_chk = bytearray(good)
    bad_chk[-2] ^= 0x01
    for raw in (bytes(bad_chk), b"\x8d\xd8", b"\x8d\xab\x99\x00\x00\x00\x00\xd8", b"\x8d\x02\x16\xd8"):
        with pytest.raises(P.PacketError):
            P.decode(raw)


# -- the firmware side ------------------------------------------------------------------------


def _request(did: int, cid: int, seq: int, data: list[int], tid: int | None) -> bytes:
    flags = SpheroPacket.Flags.requests_response | SpheroPacket.Flags.is_activity
    sid = None
    if tid is not None:
        flags |= SpheroPacket.Flags.has_target_id | SpheroPacket.Flags.has_source_id
        sid = 0x01
    return bytes(SpheroPacket(flags, did, cid, seq, tid, sid, bytearray(data)).build())


def test_emulated_bolt_executes_and_answers() -> None:
    bolt = EmulatedBolt(0, "SB-E000", "EM:00", actuation_latency_ns=30_000_000, min_command_interval_ns=75_000_000)
    bolt.link_up()
    assert bolt.write_api(_request(22, 7, 1, [50, 1, 14, 0], SECONDARY), 0) == []  # locked: no answer
    bolt.write_handshake(b"usetheforce...band")
    answers = bolt.write_api(_request(22, 7, 2, [50, 1, 14, 0], SECONDARY), 1000)  # heading 270
    (resp,) = [SpheroPacket.parse_response(list(a)) for a in answers]
    assert resp.id == (22, 7, 2) and int(resp.err) == 0
    assert bolt.apply_due(1000).speed == 0  # not yet: actuation latency
    assert bolt.apply_due(30_001_000).heading_deg == 270
    bolt.write_api(_request(26, 28, 3, [0x3F, 1, 2, 3, 4, 5, 6], PRIMARY), 2000)
    assert (bolt.front, bolt.back) == ((1, 2, 3), (4, 5, 6))
    bolt.write_api(_request(26, 62, 4, [0, 4, 7, 7, 128, 128, 128], SECONDARY), 3000)
    assert bolt.matrix[4:, :].tolist() == [[[128] * 3] * 8] * 4 and not bolt.matrix[:4].any()
    # drive at the wrong processor: refused
    (resp,) = [
        SpheroPacket.parse_response(list(a)) for a in bolt.write_api(_request(22, 7, 5, [9, 0, 0, 0], PRIMARY), 4000)
    ]
    assert int(resp.err) == P.ERR_BAD_TARGET
    # faster than the command interval: executed but counted
    bolt.write_api(_request(22, 7, 6, [9, 0, 10, 0], SECONDARY), 5000)
    assert bolt.counts["interval_violations"] == 1 and bolt.counts["wrong_target"] == 1
    bolt.link_down(6000, stop=True)
    assert bolt.drive.speed == 0 and bolt.apply_due(10**10).speed == 0


# -- spherov2's own BOLT commands, straight into the firmware -----------------------------------


class _DirectBolt:
    """spherov2's real BOLT toy whose ``_execute`` hands the packet spherov2 built to an
    emulated BOLT at world time ``now_ns`` and returns spherov2's parse of its answer (error
    codes checked as spherov2's ``check_error=True`` does)."""

    def __new__(cls, bolt: EmulatedBolt):
        from spherov2.toy.bolt import BOLT

        class DirectBOLT(BOLT):
            now_ns = 0

            def _execute(self, packet):
                answers = [
                    SpheroPacket.parse_response(list(a)) for a in bolt.write_api(bytes(packet.build()), self.now_ns)
                ]
                (answer,) = [a for a in answers if a.id == packet.id]
                answer.check_error()
                return answer

        return DirectBOLT(type("Dev", (), {"address": bolt.address, "name": bolt.name})(), None)


def _powered_bolt(**power) -> EmulatedBolt:
    from sim.world.config import BoltPower

    bolt = EmulatedBolt(0, "SB-E000", "EM:00", 0, 0, require_unlock=False, power=BoltPower(**power))
    bolt.link_up()
    return bolt


def test_battery_voltage_and_state_as_spherov2_reads_them() -> None:
    from spherov2.commands.power import BatteryVoltageStates, Power
    from spherov2.controls import CommandExecuteError

    bolt = _powered_bolt(battery_start_v=3.75, battery_drain_v_h=3600.0, battery_low_v=3.6, battery_critical_v=3.4)
    toy = _DirectBolt(bolt)
    assert toy.get_battery_voltage() == pytest.approx(3.75)
    assert toy.get_battery_voltage_state() == BatteryVoltageStates.OK
    toy.now_ns = 200_000_000  # 1 V/s: 3.55 V
    assert toy.get_battery_voltage() == pytest.approx(3.55)
    assert toy.get_battery_voltage_state() == BatteryVoltageStates.LOW
    toy.now_ns = 400_000_000
    assert toy.get_battery_voltage_state() == BatteryVoltageStates.CRITICAL
    # the percentage command spherov2's BOLT toy does not use: unknown, as on a BOLT
    with pytest.raises(CommandExecuteError) as exc:
        Power.get_battery_percentage(toy)
    assert exc.value.args[0] == SpheroPacket.Error.bad_command_id


def test_drive_leds_and_matrix_from_spherov2_s_own_commands() -> None:
    from spherov2.commands.drive import DriveFlags
    from spherov2.controls import CommandExecuteError

    bolt = _powered_bolt()
    toy = _DirectBolt(bolt)
    toy.drive_with_heading(77, 300, DriveFlags.FORWARD)
    assert (bolt.last_received.speed, bolt.last_received.heading_deg) == (77, 300)
    toy.set_all_leds_with_8_bit_mask(0x3F, [1, 2, 3, 4, 5, 6])
    toy.draw_compressed_frame_player_fill(0, 4, 7, 7, 9, 9, 9)
    assert (
        (bolt.front, bolt.back) == ((1, 2, 3), (4, 5, 6)) and bolt.matrix[4:].min() == 9 and not bolt.matrix[:4].any()
    )
    with pytest.raises(CommandExecuteError) as exc:
        toy.draw_compressed_frame_player_fill(0, 0, 8, 7, 1, 1, 1)
    assert exc.value.args[0] == SpheroPacket.Error.bad_parameter_value
    with pytest.raises(CommandExecuteError) as exc:
        toy.get_ambient_light_sensor_value()  # a command this firmware does not emulate
    assert exc.value.args[0] in (SpheroPacket.Error.bad_device_id, SpheroPacket.Error.bad_command_id)


def test_bolt_sleeps_when_idle_ignores_drive_and_is_not_ready_just_after_a_wake() -> None:
    from spherov2.commands.drive import DriveFlags
    from spherov2.controls import CommandExecuteError

    s = 1_000_000_000
    bolt = _powered_bolt(sleep_after_idle_s=2.0, will_sleep_notice_s=0.5, wake_ready_s=0.3)
    toy = _DirectBolt(bolt)
    toy.drive_with_heading(50, 10, DriveFlags.FORWARD)
    toy.set_all_leds_with_8_bit_mask(0x3F, [9] * 6)
    assert bolt.tick(int(1.4 * s)) == []
    (will,) = [SpheroPacket.parse_response(list(p)) for p in bolt.tick(int(1.6 * s))]
    assert will.id == (19, 25, 0xFF)  # spherov2's will-sleep listener key
    assert bolt.awake and bolt.apply_due(int(1.6 * s)).speed == 50
    (did,) = [SpheroPacket.parse_response(list(p)) for p in bolt.tick(2 * s)]
    assert did.id == (19, 26, 0xFF) and not bolt.awake
    assert bolt.apply_due(2 * s).speed == 0 and bolt.front == (0, 0, 0)
    toy.now_ns = int(2.5 * s)
    for command in (
        lambda: toy.drive_with_heading(60, 20, DriveFlags.FORWARD),
        lambda: toy.set_all_leds_with_8_bit_mask(0x3F, [1] * 6),
    ):
        with pytest.raises(CommandExecuteError) as exc:
            command()
        assert exc.value.args[0] == SpheroPacket.Error.target_unavailable
    assert bolt.last_received.speed == 50 and bolt.apply_due(3 * s).speed == 0  # ignored while asleep
    toy.get_battery_voltage_state()  # power commands are answered while asleep
    toy.wake()
    assert bolt.awake
    toy.set_all_leds_with_8_bit_mask(0x3F, [1] * 6)  # the primary processor is ready at once
    with pytest.raises(CommandExecuteError) as exc:  # the secondary (drive, matrix) not yet
        toy.drive_with_heading(60, 20, DriveFlags.FORWARD)
    assert exc.value.args[0] == SpheroPacket.Error.target_unavailable
    toy.now_ns = int(2.9 * s)
    toy.drive_with_heading(60, 20, DriveFlags.FORWARD)
    assert bolt.last_received.speed == 60 and bolt.counts["sleeps"] == 1 and bolt.counts["wakes"] == 1


def test_power_settings_are_checked() -> None:
    from shared.errors import ConfigError
    from sim.world.config import BoltPower

    with pytest.raises(ConfigError, match="battery_critical_v"):
        BoltPower(battery_low_v=3.3, battery_critical_v=3.4)
    with pytest.raises(ConfigError, match="will_sleep_notice_s"):
        BoltPower(sleep_after_idle_s=5.0, will_sleep_notice_s=5.0)
    with pytest.raises(ConfigError, match="sleep_after_idle_s"):
        BoltPower(sleep_after_idle_s=-1.0)


# -- physics ----------------------------------------------------------------------------------


def test_heading_slews_and_speed_lags() -> None:
    b = Bodies(np.zeros((1, 2)), np.array([0.0]), np.array([0.0]))
    advance(b, np.array([math.pi / 2]), np.array([1.0]), 0.01, math.radians(360), 0.25, 0.035, 10.0)
    assert b.heading[0] == pytest.approx(math.radians(3.6))
    assert b.speed[0] == pytest.approx(1 - math.exp(-0.01 / 0.25))
    for _ in range(100):
        advance(b, np.array([math.pi / 2]), np.array([1.0]), 0.01, math.radians(360), 0.25, 0.035, 10.0)
    assert b.heading[0] == pytest.approx(math.pi / 2)


def test_discs_do_not_overlap_and_stay_in_the_arena() -> None:
    rng = np.random.default_rng(0)
    pos = rng.uniform(-0.1, 0.1, (12, 2))
    n0 = resolve_contacts(pos, 0.035, passes=200)
    assert n0 > 0
    d = np.hypot(*(pos[:, None, :] - pos[None, :, :]).transpose(2, 0, 1))
    assert d[np.triu_indices(12, 1)].min() > 2 * 0.035 - 1e-6
    b = Bodies(np.array([[0.9, 0.0]]), np.array([0.0]), np.array([0.5]))
    _, walls = advance(b, np.array([0.0]), np.array([0.5]), 0.5, 1.0, 0.0, 0.035, 1.0)
    assert walls == 1 and b.pos[0, 0] == pytest.approx(1.0 - 0.035)


# -- spherov2's client against the world --------------------------------------------------------


def link_to(info: dict, robot: int, **kw) -> SpheroLink:
    cfg = LinkConfig(
        transport="tcp",
        name=info["names"][robot],
        tcp_host=info["tcp_host"],
        tcp_port=info["tcp_port"],
        bt_adapter=f"test-{info['tcp_port']}",
        **kw,
    )
    return SpheroLink(cfg)


def test_world_decodes_what_every_link_sends() -> None:
    with world_process(3, "realtime") as (_, info, world):
        links = [link_to(info, r, identity=identity_pattern(r + 5)) for r in range(3)]
        try:
            for link in links:  # one at a time, as on a Bluetooth adapter
                link.connect(timeout_s=20)
            tickets = [link.drive(90 * (r + 1), 20 + r) for r, link in enumerate(links)]
            for link, t in zip(links, tickets):
                assert link.wait_delivered(t, 5)
            state = world.state()["robots"]
            for r, robot in enumerate(state):
                pattern = identity_pattern(r + 5)
                assert robot["connected"] and robot["awake"]
                assert robot["last_received"]["heading_deg"] == 90 * (r + 1)
                assert robot["last_received"]["speed"] == 20 + r
                assert tuple(robot["front"]) == pattern.front and tuple(robot["back"]) == pattern.back
                assert robot["matrix"] == [[list(c) for c in row] for row in pattern.matrix()]
                assert robot["counts"]["bad_packets"] == 0 and robot["counts"]["wrong_target"] == 0
        finally:
            for link in links:
                link.close()
        for robot in world.state()["robots"]:  # close stopped and disconnected every robot
            assert robot["last_received"]["speed"] == 0 and not robot["connected"]


def test_mailbox_is_latest_wins_and_never_blocks() -> None:
    with world_process(1, "realtime") as (child, info, world):
        with link_to(info, 0, ack_timeout_s=2.0) as link:
            link.connect(timeout_s=20)
            assert link.wait_delivered(link.drive(0, 0), 5)
            drives_before = world.state()["robots"][0]["counts"]["drives"]
            before = link.stats()
            # The robot falls silent (its world frozen): once spherov2 has the first command it
            # waits for an answer that cannot come, and a drive() that waited for spherov2 would
            # wait out that answer's timeout (ack_timeout_s, 2 s here: 400 times the
            # interpreter's switch interval, where a loaded machine's scheduling is milliseconds).
            os.kill(child.pid, signal.SIGSTOP)
            try:
                first = link.drive(1, 10)
                wait_for(lambda: link.stats().sent > before.sent, 5, "the first command handed to spherov2")
                worst, bound_s = 0.0, link.config.ack_timeout_s / 2
                tickets = []
                for k in range(2, 202):
                    t0 = time.perf_counter()
                    tickets.append(link.drive(k % 360, 10))
                    worst = max(worst, time.perf_counter() - t0)
                    if worst >= bound_s:
                        break  # it waited: fail once, below, not 200 times over
                frozen = link.stats()
                assert not link.wait_delivered(first, 0)  # still unanswered: every call above ran meanwhile
            finally:
                os.kill(child.pid, signal.SIGCONT)
            assert worst < bound_s, worst
            assert frozen.sent == before.sent + 1 and frozen.ack_timeouts == before.ack_timeouts
            assert frozen.posted - before.posted == 201 and frozen.coalesced - before.coalesced == 199
            assert link.wait_delivered(tickets[-1], 10)
            r = world.state()["robots"][0]
            assert r["last_received"]["heading_deg"] == 201  # the newest won
            assert r["counts"]["drives"] - drives_before <= 3  # the rest were replaced unsent
            # spherov2 kept its 75 ms between packets
            assert r["counts"]["interval_violations"] == 0 and r["min_interval_s"] >= 0.07


# spherov2's own sender thread dies with "Connection is lost" when its link drops: expected.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_link_reconnects_after_a_drop_and_a_hang() -> None:
    with world_process(1, "realtime") as (_, info, world):
        with link_to(info, 0, ack_timeout_s=0.2, max_ack_timeouts=2, backoff_initial_s=0.05) as link:
            link.connect(timeout_s=20)
            assert link.wait_delivered(link.drive(10, 5), 5)
            world.fault(0, "drop")
            wait_for(lambda: link.wait_delivered(link.drive(20, 5), 0.1), 10, "a command after the drop")
            assert link.stats().connects == 2
            r = world.state()["robots"][0]
            assert r["counts"]["connects"] == 2 and r["last_received"]["heading_deg"] == 20
            assert r["counts"]["led_commands"] == 2  # the identity pattern was shown again
            world.fault(0, "mute")  # the robot stops answering: timeouts, then a new link
            ticket = link.drive(30, 5)
            assert not link.wait_delivered(ticket, 0.3)
            world.fault(0, "ok")
            assert link.wait_delivered(ticket, 10)
            assert link.stats().ack_timeouts >= 2 and link.stats().connects == 3
            assert world.state()["robots"][0]["last_received"]["heading_deg"] == 30


# spherov2's own sender thread dies with "Connection is lost" when its link drops: expected.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_new_lights_are_shown_on_the_live_link_between_a_stream_of_commands() -> None:
    before, after = identity_pattern(2), identity_pattern(7)
    with world_process(1, "realtime") as (_, info, world):
        with link_to(info, 0, identity=before) as link:
            link.connect(timeout_s=20)
            # a command every 10 ms, as a calibration's link process posts one every frame:
            # one is always waiting, and the lights must not wait behind them for ever
            streaming = threading.Event()
            streaming.set()

            def stream() -> None:
                k = 0
                while streaming.is_set():
                    link.drive(k % 360, 0)
                    k += 1
                    time.sleep(0.01)

            sender = threading.Thread(target=stream, daemon=True)
            sender.start()
            try:
                assert link.show_identity(after, 5)
                r = world.state()["robots"][0]
                assert tuple(r["front"]) == after.front and tuple(r["back"]) == after.back
                assert r["matrix"] == [[list(c) for c in row] for row in after.matrix()]
                assert r["counts"]["connects"] == 1 and link.stats().connects == 1  # no reconnect
                drives = r["counts"]["drives"]
                wait_for(lambda: world.state()["robots"][0]["counts"]["drives"] > drives, 5, "commands after")
            finally:
                streaming.clear()
                sender.join(5)
            assert world.state()["robots"][0]["counts"]["interval_violations"] == 0
            # and the new lights from now on: a reconnect shows them, not the first ones
            world.fault(0, "drop")
            wait_for(lambda: link.wait_delivered(link.drive(20, 0), 0.1), 10, "a command after the drop")
            r = world.state()["robots"][0]
            assert r["counts"]["connects"] == 2 and tuple(r["front"]) == after.front
        assert not link.show_identity(before, 1)  # closed: nothing more is sent


def test_a_stop_goes_before_new_lights_waiting() -> None:
    with world_process(1, "realtime") as (child, info, world):
        with link_to(info, 0, ack_timeout_s=2.0) as link:
            link.connect(timeout_s=20)
            assert link.wait_delivered(link.drive(10, 30), 5)
            sent = link.stats().sent
            # the world frozen with a command in flight: the lights and a stop both wait
            os.kill(child.pid, signal.SIGSTOP)
            try:
                link.drive(20, 30)
                wait_for(lambda: link.stats().sent > sent, 5, "the command in flight")
                at_show: list = []

                def show() -> None:
                    shown = link.show_identity(identity_pattern(7), 10)
                    at_show.append((shown, link.delivered_ticket))

                shower = threading.Thread(target=show, daemon=True)
                shower.start()
                # the link's own count of lights asked for (private: only it knows)
                wait_for(lambda: link._show_wanted == 1, 5, "the lights asked for")
                stop_ticket = link.stop()
            finally:
                os.kill(child.pid, signal.SIGCONT)
            shower.join(15)
            # when the robot acknowledged its lights, it had acknowledged the stop already
            assert at_show == [(True, at_show[0][1])] and at_show[0][1] >= stop_ticket, (at_show, stop_ticket)
            assert world.state()["robots"][0]["last_received"]["speed"] == 0


def test_a_robot_put_to_sleep_in_the_world_is_woken_shown_and_driven_again() -> None:
    with world_process(1, "realtime") as (_, info, world):
        with link_to(info, 0, identity=identity_pattern(2)) as link:
            link.connect(timeout_s=20)
            assert link.wait_delivered(link.drive(40, 10), 5)
            world.fault(0, "sleep")
            r = world.state()["robots"][0]
            assert r["asleep"] and r["front"] == [0, 0, 0] and r["drive"]["speed"] == 0
            ticket = link.drive(50, 12)  # refused (asleep), then re-sent after the wake
            assert link.wait_delivered(ticket, 10)
            r = world.state()["robots"][0]
            assert not r["asleep"] and tuple(r["front"]) == identity_pattern(2).front
            assert (r["last_received"]["heading_deg"], r["last_received"]["speed"]) == (50, 12)
            st = link.stats()
            assert dict(st.error_codes).get(0x0A, 0) >= 1 and st.wakes >= 1
            assert st.battery_state == "ok" and 3.5 < st.battery_v <= 4.1


def test_adapter_lock_is_exclusive_and_has_a_deadline(tmp_path) -> None:
    a = AdapterLock("hci9", tmp_path)
    b = AdapterLock("hci9", tmp_path)
    a.acquire(1.0)
    with pytest.raises(DeadlineError):
        b.acquire(0.1)
    a.release()
    b.acquire(0.1)
    b.release()


def test_identity_pattern_checks_its_values() -> None:
    from shared.errors import ConfigError

    with pytest.raises(ConfigError):
        IdentityPattern(front=(256, 0, 0))
    with pytest.raises(ConfigError):
        IdentityPattern(matrix_region=(0, 4, 8, 7))
