"""The worker's two sockets: a SUB for its own robot's panoramas, a DEALER for control.

Both apply :class:`shared.wire.SocketSettings` (linger, ZMTP heartbeats, reconnect, connect
timeout, message size limit) and never block: receives and sends use ``NOBLOCK``, the worker's
loop waits in one ``poll`` with a deadline.

Security: with :class:`~shared.curve.CurveClientConfig` keys both sockets are CURVE clients of
the administrator (its public key, this worker's own key pair); without keys the endpoint must
be loopback (:func:`shared.curve.require_loopback`), so plain ZeroMQ never leaves the machine.

Both can be watched (a socket monitor) so the worker can rebuild one whose connection libzmq
dropped for good (see :class:`Watched` and :class:`pyrobot.rules.SocketWatch`).
"""

from __future__ import annotations

import zmq

from shared.curve import CurveClientConfig, load_public, load_secret, require_loopback
from shared.sockets import readable, recv_ready
from shared.wire import SocketSettings, encode_control, routing_id, topic


def apply_options(sock: zmq.Socket, pairs: list[tuple[str, int]]) -> None:
    for name, value in pairs:
        sock.setsockopt(getattr(zmq, name), value)


def apply_security(sock: zmq.Socket, endpoint: str, security: CurveClientConfig | None) -> None:
    """CURVE client keys on ``sock`` before it connects, or the loopback check for plain."""
    if security is None or not security.enabled:
        require_loopback([endpoint], "worker without CURVE keys")
        return
    public, secret = load_secret(security.key)
    sock.setsockopt(zmq.CURVE_SERVERKEY, load_public(security.server_key))
    sock.setsockopt(zmq.CURVE_PUBLICKEY, public)
    sock.setsockopt(zmq.CURVE_SECRETKEY, secret)


# Socket monitor events: a connection dropped or a handshake failed, and libzmq at work on it
# (reconnecting, connected). A drop that no reconnect follows is one libzmq gave up on: after
# a protocol error (a frame above MAXMSGSIZE) it never reconnects.
DROP_EVENTS = (
    zmq.EVENT_DISCONNECTED
    | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
    | zmq.EVENT_HANDSHAKE_FAILED_AUTH
    | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
)
BACK_EVENTS = zmq.EVENT_CONNECT_RETRIED | zmq.EVENT_CONNECTED | zmq.EVENT_HANDSHAKE_SUCCEEDED
WATCHED_EVENTS = DROP_EVENTS | BACK_EVENTS


class Watched:
    """A socket with a monitor (a PAIR receiving its :data:`WATCHED_EVENTS`) that can be
    rebuilt on the same endpoint. Subclasses set up the socket in ``_setup`` (options,
    security, subscription, connect); the caller re-registers ``sock`` and ``monitor`` in
    its poller after :meth:`rebuild`."""

    sock: zmq.Socket
    monitor: zmq.Socket | None

    def _open(self, ctx: zmq.Context, kind: int, watch: bool) -> None:
        sock = ctx.socket(kind)
        monitor = None
        try:
            if watch:
                monitor = sock.get_monitor_socket(WATCHED_EVENTS)  # before connect: no event is missed
            self._setup(sock)  # the subclass's options, security, subscription, connect
        except BaseException:
            self._close(sock, monitor, 0)
            raise
        self._kind = kind
        self.sock, self.monitor = sock, monitor

    @staticmethod
    def _close(sock: zmq.Socket, monitor: zmq.Socket | None, linger: int | None = None) -> None:
        if monitor is not None:
            try:
                sock.disable_monitor()
            except zmq.ZMQError:
                pass
            monitor.close(0)
        sock.close(linger)

    def news(self) -> tuple[int, bool | None]:
        """Drain the monitor (never blocks): how many drops it reported, and whether the last
        event was a drop (``True``), libzmq reconnecting or connected (``False``), or there
        was none (``None``)."""
        drops, last = 0, None
        while self.monitor is not None and readable(self.monitor):
            try:
                frames = self.monitor.recv_multipart(zmq.NOBLOCK)  # [event (u16) + value (u32), endpoint]
            except zmq.Again:
                break
            event = int.from_bytes(frames[0][:2], "little")
            last = bool(event & DROP_EVENTS)
            drops += last
        return drops, last

    def rebuild(self) -> None:
        """Close the socket and its monitor and open new ones on the same endpoint."""
        watch = self.monitor is not None
        self._close(self.sock, self.monitor)
        self._open(self._ctx, self._kind, watch)

    def close(self) -> None:
        self._close(self.sock, self.monitor)


class PanoramaSubscriber(Watched):
    """One SUB per robot, ``CONFLATE=1``, subscribed to that robot's topic only, so a worker
    that falls behind reads the newest panorama, never a backlog. Watched (see
    :class:`Watched`)."""

    def __init__(
        self,
        ctx: zmq.Context,
        endpoint: str,
        robot: int,
        sockets: SocketSettings,
        security: CurveClientConfig | None = None,
    ) -> None:
        self._ctx, self._endpoint, self._robot = ctx, endpoint, robot
        self._sockets, self._security = sockets, security
        self._open(ctx, zmq.SUB, True)

    def _setup(self, sock: zmq.Socket) -> None:
        apply_options(sock, self._sockets.options("sub"))
        apply_security(sock, self._endpoint, self._security)
        sock.setsockopt(zmq.SUBSCRIBE, topic(self._robot))
        sock.connect(self._endpoint)

    def recv(self) -> bytes | None:
        return recv_ready(self.sock)

    def __enter__(self) -> PanoramaSubscriber:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ControlClient(Watched):
    """The worker's DEALER (routing id ``robot-<id>``: the administrator checks that a worker
    speaks only for its own robot, and its ROUTER refuses a second live connection with the
    same id). ``watch``: with a monitor, so the worker can rebuild it (see :class:`Watched`)."""

    def __init__(
        self,
        ctx: zmq.Context,
        endpoint: str,
        robot: int,
        sockets: SocketSettings,
        security: CurveClientConfig | None = None,
        identity: bytes | None = None,
        watch: bool = False,
    ) -> None:
        self._ctx, self._endpoint, self._sockets, self._security = ctx, endpoint, sockets, security
        self._identity = routing_id(robot) if identity is None else identity
        self.send_failures = 0
        self._open(ctx, zmq.DEALER, watch)

    def _setup(self, sock: zmq.Socket) -> None:
        apply_options(sock, self._sockets.options("dealer"))
        apply_security(sock, self._endpoint, self._security)
        sock.setsockopt(zmq.ROUTING_ID, self._identity)
        sock.connect(self._endpoint)

    def send(self, msg) -> bool:
        """Send a control message; ``False`` (counted) when it cannot leave now."""
        try:
            self.sock.send(encode_control(msg), zmq.NOBLOCK)
            return True
        except zmq.Again:
            self.send_failures += 1
            return False

    def recv(self) -> bytes | None:
        return recv_ready(self.sock)

    def __enter__(self) -> ControlClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
