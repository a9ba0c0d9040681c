"""Wire messages: round trips, and strict rejection of anything malformed (as ProtocolError)."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shared.config import to_mapping
from shared.errors import ProtocolError
from shared.loop_settings import LoopSettings
from shared.panorama import Panorama, compute_panoramas
from shared.wire import (
    CONTROL_TYPES,
    MAX_CONTROL_BYTES,
    MAX_DATA_BYTES,
    WIRE_VERSION,
    Bye,
    Config,
    ConfigAck,
    Enable,
    FrameAck,
    Heartbeat,
    Hello,
    HostStatus,
    Kind,
    PanoramaMsg,
    SocketSettings,
    Stop,
    StopAck,
    Telemetry,
    decode_control,
    decode_panorama,
    encode_control,
    encode_panorama,
    routing_id,
    topic,
)

U63 = 2**63 - 1


@st.composite
def panoramas(draw) -> Panorama:
    n = draw(st.integers(1, 12))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-8, 8, (n, 2))
    th = rng.uniform(-math.pi, math.pi, n)
    anchor = draw(st.sampled_from([None, (0.0, 0.0), (3.0, -2.0)]))
    return compute_panoramas(pos, th, anchor=anchor)[draw(st.integers(0, n - 1))]


@st.composite
def panorama_msgs(draw) -> PanoramaMsg:
    return PanoramaMsg(
        robot=draw(st.integers(0, 65535)),
        epoch=draw(st.integers(0, U63)),
        seq=draw(st.integers(0, U63)),
        capture_ns=draw(st.integers(0, U63)),
        scene_ns=draw(st.integers(0, U63)),
        heading_rad=draw(st.floats(-math.pi, math.pi - 1e-9)),
        panorama=draw(panoramas()),
    )


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(panorama_msgs())
def test_panorama_round_trip(msg: PanoramaMsg) -> None:
    frame = encode_panorama(msg)
    assert frame.startswith(topic(msg.robot))
    assert len(frame) <= MAX_DATA_BYTES
    got = decode_panorama(frame, msg.robot)
    assert (got.robot, got.epoch, got.seq, got.capture_ns, got.scene_ns) == (
        msg.robot,
        msg.epoch,
        msg.seq,
        msg.capture_ns,
        msg.scene_ns,
    )
    assert got.heading_rad == pytest.approx(msg.heading_rad, abs=1e-12)
    np.testing.assert_array_equal(got.panorama.edges, msg.panorama.edges)
    if msg.panorama.anchor is None:
        assert got.panorama.anchor is None
    else:
        np.testing.assert_array_equal(got.panorama.anchor, msg.panorama.anchor)


def _payload(msg: PanoramaMsg) -> list:
    frame = encode_panorama(msg)
    return msgpack.unpackb(frame[len(topic(msg.robot)) :], raw=False)


def _frame(robot: int, fields: list) -> bytes:
    return topic(robot) + msgpack.packb(fields, use_bin_type=True)


@pytest.fixture
def sample() -> PanoramaMsg:
    pans = compute_panoramas([[0, 0], [3, 0], [0, 4], [-5, -1]], [0.1, 0.2, 0.3, 0.4], anchor=(1.0, 1.0))
    return PanoramaMsg(7, 3, 10, 1000, 2000, 0.5, pans[0])


def test_anchor_travels_last(sample: PanoramaMsg) -> None:
    fields = _payload(sample)
    rows = np.frombuffer(fields[-1], dtype="<f8").reshape(-1, 2)
    np.testing.assert_array_equal(rows[-1], sample.panorama.anchor)
    np.testing.assert_array_equal(rows[:-1], sample.panorama.edges)


@pytest.mark.parametrize(
    "index, value",
    [
        (0, 2),  # version
        (1, int(Kind.HELLO)),  # kind
        (2, 8),  # robot disagrees with the topic
        (3, -1),  # epoch
        (4, 1.0),  # seq as float
        (5, True),  # capture_ns as bool
        (7, float("nan")),  # heading
        (7, 4.0),  # heading out of range
        (7, 1),  # heading as int
        (8, 1),  # has_anchor as int
        (9, b"\x00" * 15),  # edges not whole pairs
        (9, [[0.0, 1.0]]),  # edges as a list
    ],
)
def test_field_rejections(sample: PanoramaMsg, index: int, value) -> None:
    fields = _payload(sample)
    fields[index] = value
    with pytest.raises(ProtocolError):
        decode_panorama(_frame(sample.robot, fields), sample.robot)


def _with_edges(sample: PanoramaMsg, rows: np.ndarray, has_anchor: bool) -> bytes:
    fields = _payload(sample)
    fields[8] = has_anchor
    fields[9] = np.asarray(rows, "<f8").tobytes()
    return _frame(sample.robot, fields)


@pytest.mark.parametrize(
    "rows, has_anchor",
    [
        ([[0.0, float("inf")]], False),  # not finite
        ([[0.5, 0.2]], False),  # negative width
        ([[3.5, 3.6]], False),  # rise outside [-pi, pi)
        ([[0.0, 1.0], [0.5, 1.5]], False),  # overlapping objects
        ([[1.0, 2.0], [0.0, 0.5]], False),  # not sorted
        (np.zeros((0, 2)), True),  # anchor flag without an anchor
        ([[0.0, 7.0]], True),  # anchor wider than 2 pi
    ],
)
def test_edge_rejections(sample: PanoramaMsg, rows, has_anchor: bool) -> None:
    with pytest.raises(ProtocolError):
        decode_panorama(_with_edges(sample, np.asarray(rows, float).reshape(-1, 2), has_anchor), sample.robot)


def test_empty_panorama_is_valid(sample: PanoramaMsg) -> None:
    got = decode_panorama(_with_edges(sample, np.array([[0.0, 0.3]]), True), sample.robot)
    assert got.panorama.count == 0 and got.panorama.anchor is not None


def test_topics_do_not_prefix_each_other() -> None:
    # ZeroMQ matches subscriptions as byte prefixes: robot 1 must not receive robot 10's data.
    for a in range(0, 120):
        for b in range(0, 120):
            if a != b:
                assert not topic(b).startswith(topic(a))


def test_wrong_robot_and_malformed_topics(sample: PanoramaMsg) -> None:
    frame = encode_panorama(sample)
    with pytest.raises(ProtocolError):
        decode_panorama(frame, robot=8)
    body = frame[len(topic(sample.robot)) :]
    for bad_topic in (b"pano/", b"pano/x/", b"pano/07/", b"pano/99999999/", b"pan/7/", b""):
        with pytest.raises(ProtocolError):
            decode_panorama(bad_topic + body)
    with pytest.raises(ProtocolError):
        decode_panorama(frame + b"\x00")  # trailing bytes after the msgpack payload
    with pytest.raises(ProtocolError):
        decode_panorama(topic(7) + b"\x00" * (MAX_DATA_BYTES))  # over the size limit


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_never_crash_the_decoders(data: bytes) -> None:
    for decode in (lambda d: decode_panorama(d), lambda d: decode_panorama(b"pano/3/" + d), decode_control):
        try:
            decode(data)
        except ProtocolError:
            pass


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_mutated_messages_decode_or_are_rejected(data) -> None:
    """Flipping bytes of a valid message gives a valid message or a ProtocolError, nothing else."""
    pans = compute_panoramas([[0, 0], [3, 0], [0, 4]], [0.1, 0.2, 0.3], anchor=(0.0, 0.0))
    frame = bytearray(encode_panorama(PanoramaMsg(2, 1, 5, 10, 20, 0.3, pans[0])))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(frame) - 1))
        frame[i] = data.draw(st.integers(0, 255))
    try:
        got = decode_panorama(bytes(frame))
    except ProtocolError:
        return
    Panorama.from_edges(got.panorama.edges, got.panorama.anchor)  # whatever decodes is valid


def control_examples() -> list:
    s = LoopSettings(clock="lockstep", frame_period_s=0.05, seed=3)
    return [
        Hello(3, 1234, "host-a", 99, 5),
        Config(7, s, 11),
        ConfigAck(3, 7, 99),
        FrameAck(3, 7, 12, 100, 110, 120, 130, 359, 18, 0, "ok"),
        Heartbeat(3, 7, 555, 1, "stale"),
        Telemetry(3, 7, {"received": 10, "stale_dropped": 2}, "up"),
        Stop(7, "end of run"),
        StopAck(3, 7, True),
        Enable(7, 4, 1000, 400_000_000),
        Bye(3, "shutdown"),
        HostStatus("h1", 77, {"3": 0, "4": 2}, {"3": 0, "4": 1}),
    ]


@pytest.mark.parametrize("msg", control_examples(), ids=lambda m: type(m).__name__)
def test_control_round_trip(msg) -> None:
    data = encode_control(msg)
    assert len(data) <= MAX_CONTROL_BYTES
    assert decode_control(data) == msg


def test_every_control_kind_has_an_example() -> None:
    assert {type(m) for m in control_examples()} == set(CONTROL_TYPES.values())


@pytest.mark.parametrize("msg", control_examples(), ids=lambda m: type(m).__name__)
def test_control_field_types_are_strict(msg) -> None:
    fields = msgpack.unpackb(encode_control(msg), raw=False)

    def rejected(i: int, bad) -> bool:
        mutated = list(fields)
        mutated[i] = bad
        try:
            decode_control(msgpack.packb(mutated, use_bin_type=True))
        except ProtocolError:
            return True
        return False

    for i in range(2, len(fields)):
        orig = fields[i]
        for bad in (None, 1.5, True, [1], b"x", "x"):
            if type(bad) is not type(orig):
                assert rejected(i, bad), (type(msg).__name__, i, bad)
        if type(orig) is int:
            assert rejected(i, -1) and rejected(i, 2**64 - 1), (type(msg).__name__, i)
        if type(orig) is str:
            assert rejected(i, "x" * 300), (type(msg).__name__, i)
    with pytest.raises(ProtocolError):
        decode_control(msgpack.packb(fields + [1]))  # an extra field
    with pytest.raises(ProtocolError):
        decode_control(msgpack.packb(fields[:-1]))  # a missing field
    with pytest.raises(ProtocolError):
        decode_control(msgpack.packb([WIRE_VERSION + 1, *fields[1:]]))


def test_config_settings_are_validated() -> None:
    fields = msgpack.unpackb(encode_control(control_examples()[1]), raw=False)
    for change in (
        {"clock": "sometimes"},
        {"frame_period_s": -1.0},
        {"bogus": 1},
        {"model": {"k_att": "high"}},
        {"enable_lease_s": 0.01},
    ):
        mutated = list(fields)
        mutated[3] = {**to_mapping(LoopSettings()), **change}
        with pytest.raises(ProtocolError):
            decode_control(msgpack.packb(mutated, use_bin_type=True))


def test_kinds_can_be_restricted() -> None:
    with pytest.raises(ProtocolError):
        decode_control(encode_control(Stop(1, "x")), allowed=(Hello,))


def test_socket_options_per_role() -> None:
    s = SocketSettings()
    sub = dict(s.options("sub"))
    assert sub["CONFLATE"] == 1 and sub["LINGER"] == 0 and sub["MAXMSGSIZE"] == MAX_DATA_BYTES
    router = dict(s.options("router"))
    assert router["ROUTER_MANDATORY"] == 1 and router["LINGER"] >= 0
    assert dict(s.options("dealer"))["IMMEDIATE"] == 1
    for role in ("pub", "sub", "router", "dealer"):
        names = dict(s.options(role))
        assert {"LINGER", "HEARTBEAT_IVL", "RECONNECT_IVL", "CONNECT_TIMEOUT"} <= names.keys()
    assert routing_id(12) == b"robot-12"
