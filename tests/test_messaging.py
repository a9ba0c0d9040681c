"""ZeroMQ planes on loopback: CONFLATE keeps a slow worker on the newest panorama, topics
isolate robots, and the control server's handshake, heartbeats and loss detection."""

from __future__ import annotations

import time

import pytest
import zmq

from administrator.hub import ControlServer, PanoramaPublisher
from pyrobot.bus import ControlClient, PanoramaSubscriber, apply_options
from shared.loop_settings import LoopSettings
from shared.panorama import compute_panoramas
from shared.wire import (
    Bye,
    Config,
    ConfigAck,
    Enable,
    Heartbeat,
    Hello,
    PanoramaMsg,
    SocketSettings,
    Stop,
    StopAck,
    decode_control,
    decode_panorama,
    encode_control,
    topic,
)

from loophelp import wait_for

SOCK = SocketSettings(data_linger_ms=0, control_linger_ms=0)
PAN = compute_panoramas([[0, 0], [3, 0], [0, 4]], [0.0, 0.0, 0.0], anchor=(0.0, 0.0))[0]


def msg(robot: int, seq: int) -> PanoramaMsg:
    return PanoramaMsg(robot, 1, seq, time.monotonic_ns(), seq, 0.0, PAN)


@pytest.fixture
def ctx():
    c = zmq.Context()
    yield c
    c.term()


def handshake(pub: PanoramaPublisher, sub_recv, robot: int) -> None:
    """Publish probes until the subscriber has one (the subscription has propagated)."""
    # pub.service() lets the subscription through the publisher's topic gate (XPUB_MANUAL).
    wait_for(
        lambda: sub_recv() is not None,
        5,
        "the subscription to propagate",
        between=lambda: (pub.service(), pub.publish(msg(robot, 0)), time.sleep(0.002)),
    )
    while sub_recv() is not None:
        pass


def burst_then_read(pub: PanoramaPublisher, recv, robot: int, n: int) -> list[int]:
    """The administrator publishes ``n`` frames while the worker is busy; the worker then
    reads whatever it is given until the newest frame arrives."""
    for seq in range(1, n + 1):
        pub.publish(msg(robot, seq))
    got: list[int] = []

    def newest_arrived() -> bool:
        while (raw := recv()) is not None:
            got.append(decode_panorama(raw, robot).seq)
        return bool(got) and got[-1] == n

    wait_for(newest_arrived, 10, "the newest frame")
    return got


def test_conflate_keeps_a_slow_worker_on_the_newest_panorama(ctx) -> None:
    # A deep publisher queue, so that nothing is dropped before it reaches the subscriber:
    # what is under test is what the subscriber keeps.
    with (
        PanoramaPublisher(ctx, "tcp://127.0.0.1:*", SocketSettings(sndhwm=100000, data_linger_ms=0)) as pub,
        PanoramaSubscriber(ctx, pub.endpoint, 4, SOCK) as sub,
    ):
        handshake(pub, sub.recv, 4)
        got = burst_then_read(pub, sub.recv, 4, 2000)
    assert got[-1] == 2000
    assert len(got) <= 3, got  # a backlog of 2000 became (almost) only the newest


def test_without_conflate_the_backlog_is_delivered(ctx) -> None:
    """The control case: the same burst to a plain SUB delivers every old frame in order."""
    with PanoramaPublisher(ctx, "tcp://127.0.0.1:*", SocketSettings(sndhwm=100000, data_linger_ms=0)) as pub:
        sub = ctx.socket(zmq.SUB)
        apply_options(sub, [("LINGER", 0)])
        sub.setsockopt(zmq.SUBSCRIBE, topic(4))
        sub.connect(pub.endpoint)

        def recv():
            try:
                return sub.recv(zmq.NOBLOCK)
            except zmq.Again:
                return None

        try:
            handshake(pub, recv, 4)
            got = burst_then_read(pub, recv, 4, 2000)
        finally:
            sub.close(0)
    assert len(got) > 1000


def test_a_worker_sees_only_its_own_robot(ctx) -> None:
    with (
        PanoramaPublisher(ctx, "tcp://127.0.0.1:*", SOCK) as pub,
        PanoramaSubscriber(ctx, pub.endpoint, 1, SOCK) as sub,
    ):
        handshake(pub, sub.recv, 1)
        # the subscriber keeps only the newest frame (CONFLATE), so a leaked frame published
        # before robot 1's would be hidden by it: the subscription's bytes must not be a prefix
        # of any other robot's topic (ZeroMQ filters by prefix)
        others = (10, 11, 100, 2, 0)
        assert not [r for r in others if topic(r).startswith(topic(1))]
        for r in others:
            pub.publish(msg(r, 5))
        pub.publish(msg(1, 6))

        def past_the_probes():
            # a probe of the handshake still in flight when it drained (seq 0) may land first;
            # it came before robot 1's frame on the same connection, so nothing comes after 6
            raw = sub.recv()
            return None if raw is None or decode_panorama(raw, 1).seq == 0 else raw

        raw = wait_for(past_the_probes, 5, "robot 1's frame")
        assert decode_panorama(raw, 1).seq == 6
        assert sub.recv() is None


class Dealer:
    """A scripted worker control socket (what pyrobot's ControlClient is, driven by hand)."""

    def __init__(self, ctx, endpoint: str, robot: int) -> None:
        self.client = ControlClient(ctx, endpoint, robot, SOCK)
        self.robot = robot

    def recv(self):
        raw = self.client.recv()
        return None if raw is None else decode_control(raw)

    def close(self) -> None:
        self.client.close()


def serve_until(server: ControlServer, condition, timeout_s: float, what: str, events: list):
    def step():
        events.extend(server.service(0.01))

    return wait_for(condition, timeout_s, what, between=step)


def test_control_server_handshake_heartbeats_and_loss(ctx) -> None:
    settings = LoopSettings(heartbeat_ivl_s=0.02, liveness=3, enable_ivl_s=0.02, enable_lease_s=0.1)
    with ControlServer(ctx, "tcp://127.0.0.1:*", settings, SOCK, epoch=42, robots={3}) as server:
        events: list = []
        w = Dealer(ctx, server.endpoint, 3)
        try:
            got: list = []

            def hello_answered():
                w.client.send(Hello(3, 111, "host", 9, time.monotonic_ns()))
                while (m := w.recv()) is not None:
                    got.append(m)
                return any(isinstance(m, Config) for m in got)

            serve_until(server, hello_answered, 5, "CONFIG in answer to HELLO", events)
            config = next(m for m in got if isinstance(m, Config))
            assert config.epoch == 42 and config.settings == settings
            w.client.send(ConfigAck(3, 42, 9))
            serve_until(server, lambda: server.ready() == {3}, 5, "the worker to be ready", events)
            assert [e.kind for e in events] == ["joined"]
            # The server now sends heartbeats and enable leases; the worker answers with heartbeats.
            kinds = set()

            def leases_flow():
                w.client.send(Heartbeat(3, 42, time.monotonic_ns(), 0, "ok"))
                while (m := w.recv()) is not None:
                    kinds.add(type(m))
                return {Heartbeat, Enable} <= kinds

            serve_until(server, leases_flow, 5, "heartbeats and leases", events)
            # Silence (a hung worker): noticed after liveness x interval.
            t0 = time.monotonic()
            serve_until(server, lambda: any(e.kind == "lost" for e in events), 5, "the loss", events)
            noticed = time.monotonic() - t0
            assert settings.silence_s * 0.8 <= noticed <= settings.silence_s + 0.15
            assert server.ready() == set()
            # It speaks again: back.
            w.client.send(Heartbeat(3, 42, time.monotonic_ns(), 0, "ok"))
            serve_until(server, lambda: any(e.kind == "returned" for e in events), 5, "its return", events)
            # Stop with acknowledgement.
            server.stop()
            stop = wait_for(
                lambda: next((m for m in iter(w.recv, None) if isinstance(m, Stop)), None),
                5,
                "STOP",
                between=lambda: events.extend(server.service(0.005)),
            )
            assert stop.epoch == 42
            w.client.send(StopAck(3, 42, True))
            serve_until(server, lambda: server.workers[3].stop_acked, 5, "the stop acknowledgement", events)
            w.client.send(Bye(3, "shutdown"))
            serve_until(server, lambda: server.workers[3].state == "gone", 5, "goodbye", events)
        finally:
            w.close()


def test_control_server_refuses_impostors_and_garbage(ctx) -> None:
    settings = LoopSettings()
    with ControlServer(ctx, "tcp://127.0.0.1:*", settings, SOCK, epoch=1, robots={3}) as server:
        events: list = []
        impostor = Dealer(ctx, server.endpoint, 4)  # routing id robot-4, claims to be robot 3
        stranger = Dealer(ctx, server.endpoint, 5)  # not in this run
        raw = ctx.socket(zmq.DEALER)
        raw.setsockopt(zmq.LINGER, 0)
        raw.connect(server.endpoint)
        try:

            def tried():
                impostor.client.send(Hello(3, 1, "h", 1, 1))
                stranger.client.send(Hello(5, 1, "h", 1, 1))
                raw.send(b"\xc1garbage")
                raw.send_multipart([b"a", b"b"])
                return server.invalid >= 3 and server.refused >= 1

            serve_until(server, tried, 5, "the rejections to be counted", events)
            assert server.workers == {} and events == []
            assert impostor.recv() is None and stranger.recv() is None
        finally:
            impostor.close()
            stranger.close()
            raw.close(0)


def test_send_failures_never_block(ctx) -> None:
    """A DEALER with no administrator behind it (IMMEDIATE) refuses at once and counts it."""
    c = ControlClient(ctx, "tcp://127.0.0.1:1", 0, SOCK)
    try:
        t0 = time.perf_counter()
        assert not c.send(Heartbeat(0, 0, 0, 0, "ok"))
        assert time.perf_counter() - t0 < 0.05 and c.send_failures == 1
        assert encode_control(Heartbeat(0, 0, 0, 0, "ok"))
    finally:
        c.close()


def test_recv_ready_reads_what_waits_and_never_blocks(ctx) -> None:
    from shared.sockets import readable, recv_ready

    a, b = ctx.socket(zmq.PAIR), ctx.socket(zmq.PAIR)
    try:
        a.bind("inproc://recv-ready")
        b.connect("inproc://recv-ready")
        assert recv_ready(b) is None and not readable(b)
        a.send(b"one")
        a.send(b"two")
        wait_for(lambda: readable(b), 5.0, "the first message")
        assert [recv_ready(b), recv_ready(b), recv_ready(b)] == [b"one", b"two", None]
    finally:
        a.close(0)
        b.close(0)
