"""CurveZMQ, ZAP and per-robot topics on loopback: a plaintext peer, an unknown key and a known
worker asking for another robot's topic all get nothing; a known worker gets its own.

Each refusal is shown against a control: the same client, allowed, does receive (so "nothing
arrived" is not a test that cannot fail), and the measured pitfall (a CURVE server with no
authenticator accepts any client holding its public key) is reproduced, then shown closed.
"""

from __future__ import annotations

import os
import stat
import time

import pytest
import zmq

from administrator.auth import Authenticator, ServerKeys, apply_curve_server
from administrator.hub import LoopHub
from pyrobot.bus import ControlClient, PanoramaSubscriber
from shared.curve import CurveClientConfig, load_secret, write_keypair
from shared.errors import ConfigError
from shared.loop_settings import LoopSettings
from shared.panorama import compute_panoramas
from shared.wire import Hello, PanoramaMsg, SocketSettings, decode_panorama, encode_panorama, topic

from loophelp import wait_for

SOCK = SocketSettings(data_linger_ms=0, control_linger_ms=0)
PAN = compute_panoramas([[0, 0], [3, 0]], [0.0, 0.0])[0]


@pytest.fixture
def keys(tmp_path):
    for name in ("admin", "robot-1", "robot-2", "stranger"):
        write_keypair(tmp_path, name)
    pub, sec = load_secret(tmp_path / "admin.key_secret")
    users = {load_secret(tmp_path / f"robot-{r}.key_secret")[0]: f"robot-{r}" for r in (1, 2)}
    return tmp_path, ServerKeys(pub, sec, users)


def client(d, name) -> CurveClientConfig:
    return CurveClientConfig(server_key=str(d / "admin.key"), key=str(d / f"{name}.key_secret"))


def publish_until(hub: LoopHub, robot: int, recv, timeout_s: float) -> bytes | None:
    """Publish robot ``robot``'s panorama (serving the hub, which lets allowed subscriptions
    through) until ``recv`` gets something or the deadline passes."""
    deadline = time.monotonic() + timeout_s
    seq = 0
    while time.monotonic() < deadline:
        seq += 1
        hub.service(0.0)
        hub.publisher.send_frame(
            encode_panorama(PanoramaMsg(robot, hub.epoch, seq, time.monotonic_ns(), seq, 0.0, PAN))
        )
        got = recv()
        if got is not None:
            return got
        time.sleep(0.005)
    return None


def test_secret_files_are_owner_only_and_world_readable_secrets_are_refused(tmp_path) -> None:
    pub, sec, made = write_keypair(tmp_path, "robot-9")
    assert made and stat.S_IMODE(sec.stat().st_mode) == 0o600
    assert "secret" not in pub.read_text()
    assert write_keypair(tmp_path, "robot-9")[2] is False  # kept, not silently rotated
    os.chmod(sec, 0o644)
    with pytest.raises(ConfigError, match="0644"):
        load_secret(sec)


def test_plain_zeromq_is_refused_off_loopback() -> None:
    with pytest.raises(ConfigError, match="not loopback"):
        LoopHub(LoopSettings(), control="tcp://0.0.0.0:*", data="tcp://127.0.0.1:*")
    ctx = zmq.Context()
    try:
        with pytest.raises(ConfigError, match="not loopback"):
            PanoramaSubscriber(ctx, "tcp://192.0.2.1:5561", 1, SOCK)
    finally:
        ctx.term()


def test_curve_server_without_authenticator_is_refused_and_the_pitfall_is_real(keys) -> None:
    d, sk = keys
    ctx = zmq.Context()
    try:
        s = ctx.socket(zmq.PUB)
        with pytest.raises(ConfigError, match="ZAP"):
            apply_curve_server(s, sk, None)
        s.close(0)
        # The pitfall, by hand: CURVE server, no ZAP handler in this context. A client with a
        # key the server has never heard of, holding only the server's public key, gets data.
        pub = ctx.socket(zmq.PUB)
        pub.setsockopt(zmq.LINGER, 0)
        pub.setsockopt(zmq.CURVE_SERVER, 1)
        pub.setsockopt(zmq.CURVE_SECRETKEY, sk.secret)
        port = pub.bind_to_random_port("tcp://127.0.0.1")
        sub = ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        spub, ssec = zmq.curve_keypair()
        sub.setsockopt(zmq.CURVE_SERVERKEY, sk.public)
        sub.setsockopt(zmq.CURVE_PUBLICKEY, spub)
        sub.setsockopt(zmq.CURVE_SECRETKEY, ssec)
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        sub.connect(f"tcp://127.0.0.1:{port}")

        def got():
            pub.send(b"pano/1/x")
            return sub.poll(10)

        wait_for(got, 5, "the unauthenticated stranger to receive (the pitfall)")
        pub.close(0)
        sub.close(0)
    finally:
        ctx.term()


def test_only_a_known_worker_gets_its_own_topic(keys) -> None:
    d, sk = keys
    with LoopHub(LoopSettings(), robots=[1, 2], keys=sk, sockets=SOCK) as hub:
        ctx = hub.ctx
        ep = hub.endpoints["data"]
        own = PanoramaSubscriber(ctx, ep, 1, SOCK, client(d, "robot-1"))
        # A known worker (robot 2's key) subscribing to robot 1's topic.
        other = ctx.socket(zmq.SUB)
        stranger = ctx.socket(zmq.SUB)
        plain = ctx.socket(zmq.SUB)
        try:
            for s, name in ((other, "robot-2"), (stranger, "stranger")):
                pub, sec = load_secret(d / f"{name}.key_secret")
                s.setsockopt(zmq.LINGER, 0)
                s.setsockopt(zmq.CURVE_SERVERKEY, sk.public)
                s.setsockopt(zmq.CURVE_PUBLICKEY, pub)
                s.setsockopt(zmq.CURVE_SECRETKEY, sec)
            plain.setsockopt(zmq.LINGER, 0)
            for s in (other, stranger, plain):
                s.setsockopt(zmq.SUBSCRIBE, topic(1))
                s.setsockopt(zmq.SUBSCRIBE, b"")  # and everything, while at it
                s.connect(ep)

            def nb(s):
                try:
                    return s.recv(zmq.NOBLOCK)
                except zmq.Again:
                    return None

            assert publish_until(hub, 1, own.recv, 5) is not None  # the control: its own robot arrives
            for s in (stranger, plain):
                assert publish_until(hub, 1, lambda: nb(s), 0.5) is None  # noqa: B023
            assert hub.auth.counts.unknown_key >= 1  # the stranger's key was refused by ZAP
            assert hub.publisher.gate.counts.refused_user >= 1  # robot 2 asked for robot 1's topic
            # robot 2, asking for its own topic, is let through: the refusal above was the topic
            own2 = PanoramaSubscriber(ctx, ep, 2, SOCK, client(d, "robot-2"))
            try:
                assert publish_until(hub, 2, own2.recv, 5) is not None
            finally:
                own2.close()
            # The socket with robot 2's key that asked for robot 1's topic (and everything) asks
            # for its own too. Robot 1's frame goes out before robot 2's each time, and one
            # connection keeps the order, so had any of robot 1's got through (here or above),
            # the first frame to arrive would be robot 1's.
            other.setsockopt(zmq.SUBSCRIBE, topic(2))

            def robot_1_then_2() -> bytes | None:
                hub.service(0.0)
                for robot in (1, 2):
                    hub.publisher.send_frame(
                        encode_panorama(PanoramaMsg(robot, hub.epoch, 1, time.monotonic_ns(), 1, 0.0, PAN))
                    )
                return nb(other)

            first = wait_for(robot_1_then_2, 5, "robot 2's frame on the socket with robot 2's key")
            assert decode_panorama(first).robot == 2
        finally:
            own.close()
            for s in (other, stranger, plain):
                s.close(0)


def test_control_plane_checks_keys_and_routing_ids(keys) -> None:
    d, sk = keys
    with LoopHub(LoopSettings(), robots=[1, 2], keys=sk, sockets=SOCK, epoch=5) as hub:
        ctx = hub.ctx
        ep = hub.endpoints["control"]
        # robot 2's key, claiming robot 1's routing id and robot 1's hello
        liar = ControlClient(ctx, ep, 1, SOCK, client(d, "robot-2"))
        good = ControlClient(ctx, ep, 2, SOCK, client(d, "robot-2"))
        try:

            def tried():
                liar.send(Hello(1, 1, "h", 1, time.monotonic_ns()))
                good.send(Hello(2, 1, "h", 1, time.monotonic_ns()))
                hub.service(0.02)
                return hub.control.unauthorised >= 1 and 2 in hub.control.workers

            wait_for(tried, 5, "the liar refused and the honest worker heard")
            assert 1 not in hub.control.workers
        finally:
            liar.close()
            good.close()


def test_authenticator_counts_refusals(keys) -> None:
    d, sk = keys
    ctx = zmq.Context()
    try:
        with Authenticator(ctx, sk.users) as auth:
            assert auth.running
            with pytest.raises(ConfigError, match="ZAP"):
                Authenticator(ctx, sk.users)  # one handler per context
        assert not auth.running
    finally:
        ctx.term()
