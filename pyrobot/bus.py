"""The worker's two sockets: a SUB for its own robot's panoramas, a DEALER for control.

Both apply :class:`shared.wire.SocketSettings` (linger, ZMTP heartbeats, reconnect, connect
timeout, message size limit) and never block: receives and sends use ``NOBLOCK``, the worker's
loop waits in one ``poll`` with a deadline.

Security: with :class:`~shared.curve.CurveClientConfig` keys both sockets are CURVE clients of
the administrator (its public key, this worker's own key pair); without keys the endpoint must
be loopback (:func:`shared.curve.require_loopback`), so plain ZeroMQ never leaves the machine.

The SUB is watched (a socket monitor) so the worker can rebuild it when libzmq dropped its
connection for good (see :class:`pyrobot.rules.DataWatch`).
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


# Monitor events after which libzmq may not reconnect by itself: a connection dropped (after a
# protocol error, such as a frame above MAXMSGSIZE, it never does) or a failed handshake.
LOST_EVENTS = (zmq.EVENT_DISCONNECTED | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL | zmq.EVENT_HANDSHAKE_FAILED_AUTH
               | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL)


class PanoramaSubscriber:
    """One SUB per robot, ``CONFLATE=1``, subscribed to that robot's topic only, so a worker
    that falls behind reads the newest panorama, never a backlog.

    ``monitor`` is a PAIR that receives the SUB's :data:`LOST_EVENTS`; :meth:`lost` drains it.
    :meth:`rebuild` replaces both sockets with new ones on the same endpoint (the caller
    re-registers ``sock`` and ``monitor`` in its poller)."""

    def __init__(self, ctx: zmq.Context, endpoint: str, robot: int, sockets: SocketSettings,
                 security: CurveClientConfig | None = None) -> None:
        self._ctx, self._endpoint, self._robot = ctx, endpoint, robot
        self._sockets, self._security = sockets, security
        self.sock, self.monitor = self._open()

    def _open(self) -> tuple[zmq.Socket, zmq.Socket]:
        sock = self._ctx.socket(zmq.SUB)
        monitor = None
        try:
            apply_options(sock, self._sockets.options("sub"))
            apply_security(sock, self._endpoint, self._security)
            sock.setsockopt(zmq.SUBSCRIBE, topic(self._robot))
            monitor = sock.get_monitor_socket(LOST_EVENTS)  # before connect: no event is missed
            sock.connect(self._endpoint)
        except BaseException:
            self._close(sock, monitor)
            raise
        return sock, monitor

    @staticmethod
    def _close(sock: zmq.Socket, monitor: zmq.Socket | None) -> None:
        if monitor is not None:
            try:
                sock.disable_monitor()
            except zmq.ZMQError:
                pass
            monitor.close(0)
        sock.close()

    def recv(self) -> bytes | None:
        return recv_ready(self.sock)

    def lost(self) -> bool:
        """Whether the monitor reported a lost connection since last asked (never blocks)."""
        lost = False
        while readable(self.monitor):
            try:
                self.monitor.recv_multipart(zmq.NOBLOCK)  # [event and value, endpoint]
            except zmq.Again:
                break
            lost = True  # only LOST_EVENTS are monitored
        return lost

    def rebuild(self) -> None:
        """Close the SUB and its monitor and open new ones on the same endpoint."""
        self._close(self.sock, self.monitor)
        self.sock, self.monitor = self._open()

    def close(self) -> None:
        self._close(self.sock, self.monitor)

    def __enter__(self) -> "PanoramaSubscriber":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ControlClient:
    """The worker's DEALER (routing id ``robot-<id>``: the administrator checks that a worker
    speaks only for its own robot, and its ROUTER refuses a second live connection with the
    same id)."""

    def __init__(self, ctx: zmq.Context, endpoint: str, robot: int, sockets: SocketSettings,
                 security: CurveClientConfig | None = None, identity: bytes | None = None) -> None:
        self.sock = ctx.socket(zmq.DEALER)
        self.send_failures = 0
        try:
            apply_options(self.sock, sockets.options("dealer"))
            apply_security(self.sock, endpoint, security)
            self.sock.setsockopt(zmq.ROUTING_ID, routing_id(robot) if identity is None else identity)
            self.sock.connect(endpoint)
        except BaseException:
            self.sock.close(0)
            raise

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

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> "ControlClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
