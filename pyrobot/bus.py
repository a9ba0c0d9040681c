"""The worker's two sockets: a SUB for its own robot's panoramas, a DEALER for control.

Both apply :class:`shared.wire.SocketSettings` (linger, ZMTP heartbeats, reconnect, connect
timeout, message size limit) and never block: receives and sends use ``NOBLOCK``, the worker's
loop waits in one ``poll`` with a deadline.
"""

from __future__ import annotations

import zmq

from shared.wire import SocketSettings, encode_control, routing_id, topic


def apply_options(sock: zmq.Socket, pairs: list[tuple[str, int]]) -> None:
    for name, value in pairs:
        sock.setsockopt(getattr(zmq, name), value)


class PanoramaSubscriber:
    """One SUB per robot, ``CONFLATE=1``, subscribed to that robot's topic only, so a worker
    that falls behind reads the newest panorama, never a backlog."""

    def __init__(self, ctx: zmq.Context, endpoint: str, robot: int, sockets: SocketSettings) -> None:
        self.sock = ctx.socket(zmq.SUB)
        try:
            apply_options(self.sock, sockets.options("sub"))
            self.sock.setsockopt(zmq.SUBSCRIBE, topic(robot))
            self.sock.connect(endpoint)
        except BaseException:
            self.sock.close(0)
            raise

    def recv(self) -> bytes | None:
        try:
            return self.sock.recv(zmq.NOBLOCK)
        except zmq.Again:
            return None

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> "PanoramaSubscriber":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ControlClient:
    """The worker's DEALER (routing id ``robot-<id>``: the administrator checks that a worker
    speaks only for its own robot, and its ROUTER refuses a second live connection with the
    same id)."""

    def __init__(self, ctx: zmq.Context, endpoint: str, robot: int, sockets: SocketSettings) -> None:
        self.sock = ctx.socket(zmq.DEALER)
        self.send_failures = 0
        try:
            apply_options(self.sock, sockets.options("dealer"))
            self.sock.setsockopt(zmq.ROUTING_ID, routing_id(robot))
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
        try:
            return self.sock.recv(zmq.NOBLOCK)
        except zmq.Again:
            return None

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> "ControlClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
