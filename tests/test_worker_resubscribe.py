"""Issue 17, defect 4: one data frame above the SUB's ``MAXMSGSIZE`` made libzmq drop the
worker's data connection for good (no reconnect after a protocol error), leaving it alive,
heard and heartbeating, but deaf. The real worker loop (``Worker.run``, in a thread, with a
recording robot link) against a real ROUTER and XPUB played by the test: after one oversized
frame it must act on valid frames again, within a generous deadline.
"""

from __future__ import annotations

import gc
import threading
import time

import pytest
import zmq
from test_worker_data_plane import PANORAMAS, RecordingLink

import pyrobot.bus
from administrator.hub import PanoramaPublisher
from pyrobot.rules import NS
from pyrobot.worker import Worker, WorkerConfig
from shared.errors import ProtocolError
from shared.loop_settings import LoopSettings
from shared.wire import (
    MAX_CONTROL_BYTES,
    MAX_DATA_BYTES,
    STATE_DRIVING,
    Config,
    Enable,
    FrameAck,
    Heartbeat,
    Hello,
    PanoramaMsg,
    SocketSettings,
    Telemetry,
    decode_control,
    encode_control,
    encode_panorama,
    topic,
)

ROBOT = 5
EPOCH = 3


class Administrator:
    """The administrator's two sockets, bound on random loopback ports, served by the test."""

    def __init__(self, ctx: zmq.Context, settings: LoopSettings) -> None:
        self.settings = settings
        self.router = ctx.socket(zmq.ROUTER)
        self.router.linger = 0
        self.control = f"tcp://127.0.0.1:{self.router.bind_to_random_port('tcp://127.0.0.1')}"
        self.publisher = PanoramaPublisher(ctx, "tcp://127.0.0.1:*", SocketSettings(), robots=[ROBOT])
        self.data = self.publisher.endpoint
        self.worker_id: bytes | None = None
        self.seq = 0
        self.acks: list[FrameAck] = []
        self.telemetry: list[Telemetry] = []

    def close(self) -> None:
        self.router.close(0)
        self.publisher.close()

    def serve(self, timeout_ms: int = 5) -> None:
        """Read what the worker said, and let the publisher decide its subscriptions."""
        poller = zmq.Poller()
        poller.register(self.router, zmq.POLLIN)
        poller.register(self.publisher.sock, zmq.POLLIN)
        for sock, _ in poller.poll(timeout_ms):
            if sock is self.publisher.sock:
                self.publisher.service()
                continue
            while sock.poll(0):
                ident, raw = self.router.recv_multipart()
                try:
                    msg = decode_control(raw)
                except ProtocolError:
                    continue
                if isinstance(msg, Hello) and self.worker_id is None:
                    self.worker_id = ident
                    self.send(Config(EPOCH, self.settings, time.monotonic_ns()))
                elif isinstance(msg, FrameAck):
                    self.acks.append(msg)
                elif isinstance(msg, Telemetry):
                    self.telemetry.append(msg)

    def send(self, msg) -> None:
        self.router.send_multipart([self.worker_id, encode_control(msg)])

    def subscribed(self) -> bool:
        return self.publisher.gate.counts.applied >= 1

    def tick(self) -> None:
        """One frame period's worth of the administrator: heartbeat, lease, one panorama."""
        now = time.monotonic_ns()
        if self.worker_id is not None:
            self.send(Heartbeat(0, EPOCH, now, 0, ""))
            self.send(Enable(EPOCH, self.seq, now, int(self.settings.enable_lease_s * NS)))
        self.seq += 1
        self.publisher.send_frame(
            encode_panorama(PanoramaMsg(ROBOT, EPOCH, self.seq, now, self.seq * 25_000_000, 0.3, PANORAMAS[0]))
        )
        self.serve(20)

    def driving_after(self, seq: int) -> bool:
        return any(a.seq > seq and a.state == STATE_DRIVING and a.speed > 0 for a in self.acks)


def run_until(admin: Administrator, condition, timeout_s: float, what: str, tick: bool = True) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        admin.tick() if tick else admin.serve(20)


@pytest.fixture
def rig():
    ctx = zmq.Context()
    settings = LoopSettings(telemetry_ivl_s=0.1)
    admin = Administrator(ctx, settings)
    started: list[Worker] = []
    threads: list[threading.Thread] = []

    def start(**kw) -> Worker:
        link = RecordingLink(time.monotonic_ns)
        w = Worker(
            WorkerConfig(robot=ROBOT, control=admin.control, data=admin.data, yaw_offset_deg=10.0, **kw), link=link
        )
        t = threading.Thread(target=w.run, name="worker", daemon=True)
        t.start()
        started.append(w)
        threads.append(t)
        return w

    try:
        yield admin, start
    finally:
        for w in started:
            w.request_shutdown()
        for t in threads:
            t.join(10)
        alive = [t for t in threads if t.is_alive()]
        admin.close()
        if not alive:
            ctx.term()
        gc.unfreeze()  # Worker.run settles the heap of its process: here, the test's
        assert not alive, "the worker did not exit within 10 s of its shutdown request"


def _oversized_then_valid(admin: Administrator) -> None:
    run_until(
        admin, lambda: admin.worker_id is not None and admin.subscribed(), 20, "hello and subscription", tick=False
    )
    run_until(admin, lambda: admin.driving_after(0), 20, "the worker driving on valid frames")
    mark = admin.seq
    admin.publisher.send_frame(topic(ROBOT) + b"\x00" * (MAX_DATA_BYTES + 100))
    run_until(admin, lambda: admin.driving_after(mark), 15, "the worker driving on valid frames again")


def test_one_oversized_frame_does_not_deafen_the_worker(rig) -> None:
    admin, start = rig
    w = start()
    _oversized_then_valid(admin)
    run_until(
        admin,
        lambda: any(t.counters.get("data_rebuilds", 0) >= 1 for t in admin.telemetry),
        10,
        "telemetry counting the rebuild",
    )
    assert w.counts["data_drops"] >= 1  # the monitor saw it (not the silence fallback)


def test_the_silence_fallback_alone_rebuilds_the_socket(rig, monkeypatch) -> None:
    """With the socket's events not watched, data falling silent while the control plane
    lives is what rebuilds it."""
    monkeypatch.setattr(pyrobot.bus, "WATCHED_EVENTS", 0)
    admin, start = rig
    w = start(data_silence_s=0.3)
    _oversized_then_valid(admin)
    assert w.counts["data_rebuilds"] >= 1 and w.counts["data_drops"] == 0


def test_one_oversized_control_message_does_not_deafen_the_worker(rig) -> None:
    """The same on the control plane: a message above the DEALER's ``MAXMSGSIZE`` drops its
    connection for good (nothing the worker says arrives, nothing reaches it); the worker
    rebuilds the socket, is heard and hears again, and acts on frames again."""
    admin, start = rig
    w = start()
    run_until(
        admin, lambda: admin.worker_id is not None and admin.subscribed(), 20, "hello and subscription", tick=False
    )
    run_until(admin, lambda: admin.driving_after(0), 20, "the worker driving on valid frames")
    admin.router.send_multipart([admin.worker_id, b"\x00" * (MAX_CONTROL_BYTES + 100)])
    mark = admin.seq
    run_until(
        admin,
        lambda: admin.driving_after(mark) and w.counts["control_rebuilds"] >= 1,
        15,
        "the worker rebuilt its control socket and driving again",
    )
    assert w.counts["control_drops"] >= 1
