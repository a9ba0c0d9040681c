"""The worker's data plane against frames an outsider can make: real wire bytes (the project's
own encoder, and hand-packed msgpack where the encoder refuses), the real ``Worker`` handlers,
a recording robot link and a made-up clock.

The harness here (:class:`Bench`) is shared with the stateful test (test_worker_stateful.py).
"""

from __future__ import annotations

import math
import os

import msgpack
import numpy as np
import pytest

import pyrobot.worker as worker_module
from deploy.processes import free_port
from pyrobot.link import LinkStats
from pyrobot.rules import NS
from pyrobot.worker import Worker, WorkerConfig
from shared.errors import ConfigError
from shared.loop_settings import LoopSettings
from shared.panorama import Panorama, compute_panoramas
from shared.wire import (
    MAX_DATA_BYTES,
    STATE_DRIVING,
    U63,
    WIRE_VERSION,
    Config,
    Enable,
    Heartbeat,
    Kind,
    PanoramaMsg,
    Stop,
    decode_control,
    encode_control,
    encode_panorama,
    topic,
)

MS = 1_000_000
ROBOT = 3
T0 = 10**12  # the fake clock's start (ns): far from 0 so that "long ago" is representable


class FakeClock:
    """Monotonic nanoseconds that move only when told (the worker takes ``clock=``)."""

    def __init__(self, start_ns: int = T0) -> None:
        self.now = start_ns

    def __call__(self) -> int:
        return self.now


class RecordingLink:
    """A :class:`pyrobot.link.RobotLink` that keeps every command, with the clock's time, in
    memory: what the robot was told and when (``state`` can be set to take the link down)."""

    def __init__(self, clock: FakeClock) -> None:
        self.clock = clock
        self.commands: list[tuple[int, int, int]] = []  # (time ns, heading deg, speed byte)
        self.state = "up"
        self.command_interval_s: float | None = None
        self.waits: list[float] = []  # the timeouts the worker waited for delivery with
        self.undeliverable = False  # the robot never acknowledges
        self.battery_state = ""  # "" (unread) or one of pyrobot.link.BATTERY_STATES

    def connect(self, timeout_s=None, abort=None) -> None:
        pass

    def set_identity(self, pattern) -> None:
        pass

    def drive(self, heading_deg: int, speed: int) -> int:
        if not (0 <= heading_deg <= 359 and 0 <= speed <= 255):
            raise AssertionError(f"the worker sent an impossible command {heading_deg}, {speed}")
        self.commands.append((self.clock(), heading_deg, speed))
        return len(self.commands)

    def stop(self) -> int:
        heading = self.commands[-1][1] if self.commands else 0
        self.commands.append((self.clock(), heading, 0))
        return len(self.commands)

    def wait_delivered(self, ticket: int, timeout_s: float) -> bool:
        self.waits.append(timeout_s)
        return ticket <= len(self.commands) and not self.undeliverable

    def set_command_interval(self, seconds: float) -> None:
        self.command_interval_s = seconds

    def close(self) -> None:
        self.state = "closed"

    def stats(self) -> LinkStats:
        last = self.commands[-1][0] if self.commands else 0
        n = len(self.commands)
        return LinkStats(self.state, n, n, 0, 0, 0, 1, last, battery_state=self.battery_state)

    def __enter__(self) -> RecordingLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def moving(self) -> bool:
        """The command in effect has speed > 0."""
        return bool(self.commands) and self.commands[-1][2] > 0


class ControlSink:
    """Stands where the administrator's ROUTER would: every message the worker sends must
    survive the wire (encoded, then decoded strictly)."""

    def __init__(self) -> None:
        self.sent: list = []

    def send(self, msg) -> bool:
        self.sent.append(decode_control(encode_control(msg)))
        return True


PANORAMAS = compute_panoramas([[0.0, 0.0], [3.0, 0.5], [-2.0, 2.5]], [0.2, 0.5, 1.0], anchor=(4.0, -3.0))


class Bench:
    """One real :class:`Worker` (its ``_on_control`` / ``_on_panorama`` / ``_enforce``, called
    as its loop calls them) with a recording link and a fake clock, and an administrator's
    side that makes real wire bytes. Times are the fake clock's; the administrator shares it
    (one host), with ``transit_ns`` between send and receive."""

    def __init__(self, settings: LoopSettings | None = None, epoch: int = 7, transit_ns: int = 50_000) -> None:
        self.clock = FakeClock()
        self.link = RecordingLink(self.clock)
        self.settings = settings or LoopSettings()
        self.worker = Worker(WorkerConfig(robot=ROBOT, yaw_offset_deg=10.0), link=self.link, clock=self.clock)
        self.sink = ControlSink()
        self.epoch = epoch
        self.seq = 0
        self.transit_ns = transit_ns

    def close(self) -> None:
        os.close(self.worker._wake_r)
        os.close(self.worker._wake_w)

    def __enter__(self) -> Bench:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- time -----------------------------------------------------------------------------

    @property
    def budget_ns(self) -> int:
        return int(self.settings.stale_budget_s * NS)

    def advance(self, dt_ns: int) -> None:
        """Let ``dt_ns`` pass as the loop would: it wakes at the latest when a stop rule could
        start to hold (``gate.next_change_ns``), and at least every ``max_poll_s``, and
        enforces the rules each time."""
        end = self.clock.now + dt_ns
        max_poll = int(self.worker.cfg.max_poll_s * NS)
        while True:
            self.worker._enforce(self.clock.now)
            if self.clock.now >= end:
                return
            nxt = self.worker.gate.next_change_ns(self.clock.now)
            # the poll rounds its timeout up to whole milliseconds
            wake = self.clock.now + max_poll if nxt == math.inf else min(self.clock.now + max_poll, math.ceil(nxt))
            self.clock.now = min(end, max(wake, self.clock.now + 1))

    # -- the administrator's messages -------------------------------------------------------

    def control(self, msg) -> None:
        self.clock.now += self.transit_ns
        self.worker._on_control(encode_control(msg), self.sink)
        self.worker._enforce(self.clock.now)

    def sent_ns(self) -> int:
        return self.clock.now

    def configure(self, epoch: int | None = None) -> None:
        if epoch is not None:
            self.epoch = epoch
        self.control(Config(self.epoch, self.settings, self.sent_ns()))

    def heartbeat(self) -> None:
        self.control(Heartbeat(0, self.epoch, self.sent_ns(), 0, ""))

    def enable(self) -> None:
        self.control(Enable(self.epoch, 1, self.sent_ns(), int(self.settings.enable_lease_s * NS)))

    def stop(self, epoch: int | None = None) -> None:
        self.control(Stop(self.epoch if epoch is None else epoch, "test"))

    def frame_bytes(
        self,
        seq: int | None = None,
        capture_ns: int | None = None,
        epoch: int | None = None,
        has_anchor: bool = True,
        pan: int = 0,
        heading: float = 0.3,
    ) -> bytes:
        """A panorama for the worker's robot, as the encoder makes it (the next genuine frame
        unless told otherwise: the next sequence number, captured now)."""
        if seq is None:
            self.seq += 1
            seq = self.seq
        capture = self.clock.now if capture_ns is None else capture_ns
        p = PANORAMAS[pan]
        if not has_anchor:
            p = Panorama(p.edges, None)
        return encode_panorama(
            PanoramaMsg(
                ROBOT, self.epoch if epoch is None else epoch, seq, capture, max(0, capture - T0 + 5 * NS), heading, p
            )
        )

    def deliver(self, raw: bytes) -> None:
        self.clock.now += self.transit_ns
        self.worker._on_panorama(raw, self.sink)
        self.worker._enforce(self.clock.now)

    def frame(self, **kw) -> None:
        self.deliver(self.frame_bytes(**kw))

    def go(self, frames: int = 3) -> None:
        """Configured, enabled, heard, and ``frames`` genuine frames one period apart."""
        if self.worker.gate.epoch != self.epoch:
            self.configure()
        period = int(self.settings.frame_period_s * NS)
        for _ in range(frames):
            self.heartbeat()
            self.enable()
            self.frame()
            self.advance(period - 3 * self.transit_ns)

    def acted(self) -> int:
        return self.worker.counts["acted"]


def raw_panorama(fields: list, robot: int = ROBOT) -> bytes:
    """Hand-packed panorama bytes (for what the encoder would refuse to make)."""
    return topic(robot) + msgpack.packb(fields, use_bin_type=True)


@pytest.fixture
def bench():
    with Bench() as b:
        yield b


def test_bench_drives_and_stops_on_the_budget(bench: Bench) -> None:
    """The baseline the other tests depart from: genuine frames drive, and without frames the
    robot is stopped exactly when the budget of the newest one runs out."""
    bench.go(3)
    assert bench.link.moving and bench.worker._state == STATE_DRIVING
    last = bench.worker.gate._newest_capture_ns
    bench.advance(bench.budget_ns)
    assert not bench.link.moving
    assert bench.link.commands[-1][0] == last + bench.budget_ns + 1


# -- defect 3: a frame from the future ------------------------------------------------------


def test_a_frame_from_the_future_is_refused_and_the_stale_rule_holds(bench: Bench) -> None:
    bench.go(3)
    good_at = bench.clock.now
    moving_commands = sum(1 for c in bench.link.commands if c[2] > 0)
    bench.frame(capture_ns=bench.clock.now + 30 * NS)
    assert sum(1 for c in bench.link.commands if c[2] > 0) == moving_commands  # not acted on
    # heartbeats and leases keep coming, frames do not: the stop comes on the budget of the
    # last genuine frame, not 30 s later
    for _ in range(10):
        bench.heartbeat()
        bench.enable()
        bench.advance(20 * MS)
    assert not bench.link.moving
    stopped_at = next(t for t, _, s in reversed(bench.link.commands) if s == 0)
    assert stopped_at - good_at <= bench.budget_ns
    assert bench.worker.counts["future_dropped"] == 1


def test_a_frame_stamped_ahead_within_the_skew_counts_from_its_arrival() -> None:
    """Within the allowed skew a frame is acted on, but the stale rule runs from when it
    arrived, never from its stamp."""
    with Bench(LoopSettings(max_clock_skew_s=1.0)) as b:
        b.go(2)
        b.frame(capture_ns=b.clock.now + int(0.9 * NS))
        arrived = b.clock.now
        assert b.worker.counts["future_dropped"] == 0 and b.link.moving
        for _ in range(20):
            b.heartbeat()
            b.enable()
            b.advance(20 * MS)
        assert not b.link.moving
        stopped_at = next(t for t, _, s in reversed(b.link.commands) if s == 0)
        assert stopped_at - arrived <= b.budget_ns + 1


def test_max_clock_skew_is_a_checked_setting() -> None:
    with pytest.raises(ConfigError, match="max_clock_skew_s"):
        LoopSettings(max_clock_skew_s=-0.001)
    with pytest.raises(ConfigError, match="max_clock_skew_s"):
        LoopSettings(max_clock_skew_s=float("nan"))
    assert LoopSettings().max_clock_skew_s * NS < LoopSettings().stale_budget_s * NS


# -- defect 5: only a frame that passes every check moves any state ---------------------------


@pytest.mark.parametrize("kind", ["stale", "future", "no-anchor"])
def test_a_refused_frame_far_ahead_does_not_move_the_sequence(bench: Bench, kind: str) -> None:
    bench.go(2)
    ahead = bench.seq + 400
    if kind == "stale":
        bench.frame(seq=ahead, capture_ns=bench.clock.now - 2 * bench.budget_ns)
    elif kind == "future":
        bench.frame(seq=ahead, capture_ns=bench.clock.now + 30 * NS)
    else:
        bench.frame(seq=ahead, has_anchor=False)
    acted = bench.acted()
    bench.go(3)  # genuine frames, sequence numbers just after the last genuine one
    assert bench.worker.counts["out_of_sequence"] == 0
    assert bench.acted() == acted + 3 and bench.link.moving


def test_a_refused_frame_does_not_become_the_duplicates_answer(bench: Bench) -> None:
    bench.go(2)
    bench.frame(seq=bench.seq + 1, capture_ns=bench.clock.now - 2 * bench.budget_ns)  # stale
    bench.sink.sent.clear()
    bench.frame(seq=bench.seq)  # the last acted-on frame again
    acks = [m for m in bench.sink.sent if type(m).__name__ == "FrameAck"]
    assert [a.seq for a in acks] == [bench.seq] and acks[0].state == STATE_DRIVING


# -- defect 6: a wire-valid frame is dropped and counted, never fatal ----------------------------


def test_a_panorama_without_its_anchor_is_dropped_not_fatal(bench: Bench) -> None:
    bench.go(2)
    bench.frame(has_anchor=False)
    assert bench.worker.counts["unusable_dropped"] == 1
    acted = bench.acted()
    bench.go(2)
    assert bench.acted() == acted + 2 and bench.link.moving


def _pano_fields(seq, capture_ns, scene_ns=0, epoch=7, heading=0.0, has_anchor=True, rows=None):
    if rows is None:
        rows = [[-0.5, 0.2], [1.0, 1.5], [2.0, 2.5]]
    blob = np.asarray(rows, dtype="<f8").tobytes()
    return [WIRE_VERSION, int(Kind.PANORAMA), ROBOT, epoch, seq, capture_ns, scene_ns, heading, has_anchor, blob]


def extreme_frames(b: Bench) -> list[tuple[str, bytes]]:
    """Frames the decoder lets through (checked here) with the values at its edges."""
    now = b.clock.now
    tiny = math.ulp(1.0)
    out = [
        ("capture 0", raw_panorama(_pano_fields(b.seq + 1, 0))),
        ("capture max", raw_panorama(_pano_fields(b.seq + 1, U63))),
        ("seq max, stale", raw_panorama(_pano_fields(U63, 0))),
        ("epoch max", raw_panorama(_pano_fields(b.seq + 1, now, epoch=U63))),
        ("scene max", raw_panorama(_pano_fields(b.seq + 1, now, scene_ns=U63))),
        ("heading -pi", raw_panorama(_pano_fields(b.seq + 1, now, heading=-math.pi))),
        ("heading pi", raw_panorama(_pano_fields(b.seq + 2, now, heading=math.pi))),
        ("no objects, anchor only", raw_panorama(_pano_fields(b.seq + 3, now, rows=[[0.0, 0.3]]))),
        ("no anchor, no objects", raw_panorama(_pano_fields(b.seq + 3, now, has_anchor=False, rows=[]))),
        (
            "tiny widths",
            raw_panorama(
                _pano_fields(
                    b.seq + 4, now, rows=[[-math.pi, -math.pi + math.ulp(math.pi)], [0.0, tiny], [1.0, 1.0 + tiny]]
                )
            ),
        ),
        ("a full circle", raw_panorama(_pano_fields(b.seq + 5, now, rows=[[-math.pi, math.pi], [-math.pi, math.pi]]))),
        ("scene back to 0", raw_panorama(_pano_fields(b.seq + 6, now, scene_ns=0))),
    ]
    from shared.wire import decode_panorama

    for _name, raw in out:
        decode_panorama(raw, ROBOT)  # wire-valid: the worker must cope with it past the decoder
    return out


def test_wire_valid_extremes_never_end_the_worker(bench: Bench) -> None:
    """Every handler of a frame or control message that decodes survives it, and the worker
    drives again on genuine frames afterwards."""
    bench.go(2)
    for _name, raw in extreme_frames(bench):
        bench.deliver(raw)
        bench.advance(5 * MS)
    bench.seq += 10  # past the sequence numbers the extremes used
    for msg in (
        Enable(bench.epoch, U63, 0, 600 * NS),
        Enable(U63, 0, U63, 1),
        Stop(U63, ""),
        Heartbeat(65535, U63, 0, 3, "x" * 64),
        Config(U63 - 1, LoopSettings(seed=2**63 - 1, frame_period_s=1e-4, stale_budget_frames=1e4), 0),
    ):
        bench.control(msg)
    bench.configure(bench.epoch + 1)
    bench.seq = 0
    bench.go(3)
    assert bench.link.moving and bench.worker._state == STATE_DRIVING


def test_oversized_and_garbage_frames_are_counted(bench: Bench) -> None:
    bench.go(1)
    bench.deliver(topic(ROBOT) + b"\x00" * (MAX_DATA_BYTES + 1))
    bench.deliver(b"")
    bench.deliver(bench.frame_bytes()[:-3])
    assert bench.worker.counts["invalid_dropped"] == 3


def test_repeated_stops_do_not_hold_the_loop(bench: Bench) -> None:
    """A STOP waits (bounded) for the robot's acknowledgement; the same STOP again, or 255
    more in one pass, stop again without waiting again."""
    bench.go(2)
    bench.link.undeliverable = True
    for _ in range(256):
        bench.stop()
    assert not bench.link.moving
    assert bench.link.waits[0] == bench.worker.cfg.link.ack_timeout_s
    assert sum(bench.link.waits) == bench.link.waits[0]
    acks = [m for m in bench.sink.sent if type(m).__name__ == "StopAck"]
    assert len(acks) == 256 and not any(a.delivered for a in acks)


class ConnectingLink(RecordingLink):
    """A link whose connect reports progress once, as SpheroLink's connect loop does."""

    def connect(self, timeout_s=None, abort=None) -> None:
        if abort is not None:
            abort()


def test_the_worker_walks_its_heap_before_its_watchdog_counts(monkeypatch) -> None:
    """The host agent counts a worker's silence from its first watchdog byte (the connect's),
    and a full collection is silence: a loaded machine once stretched one past the agent's
    250 ms and a starting worker was killed. The worker collects before it connects, and after
    its set-up only freezes (no walk of the heap), feeding the watchdog first."""
    read_end, write_end = os.pipe()
    os.set_blocking(read_end, False)
    fed = bytearray()
    calls = []

    def drain() -> None:
        try:
            fed.extend(os.read(read_end, 65536))
        except BlockingIOError:
            pass

    cfg = WorkerConfig(robot=ROBOT, control=f"tcp://127.0.0.1:{free_port()}", data=f"tcp://127.0.0.1:{free_port()}")
    worker = Worker(cfg, link=ConnectingLink(FakeClock()), watchdog_fd=write_end)

    def settle(collect: bool = True) -> int:
        drain()
        calls.append((collect, bytes(fed)))
        if fed:
            worker.request_shutdown()  # connected and set up: the loop need not run
        return 0

    monkeypatch.setattr(worker_module, "settle_heap", settle)
    try:
        assert worker.run() == 0
    finally:
        os.close(read_end)
        os.close(write_end)
    assert calls == [(True, b""), (False, b"..")]  # the connect's byte, then set-up's
