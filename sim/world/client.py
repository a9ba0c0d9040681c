"""Talking to the world process: its control requests and its stream of poses.

:class:`WorldClient` is what the administrator (or a test) uses to drive the lockstep clock
and read the true poses; :class:`PoseSubscriber` is how a simulated camera follows the
realtime world. Every wait has a deadline; every socket lingers 0 (a request the world did not
take before close is not worth keeping).
"""

from __future__ import annotations

import itertools
import time

import zmq

from shared.errors import DeadlineError, HardwareError, ProtocolError, VisflockError
from sim.world import protocol as W


class WorldError(VisflockError):
    """The world refused a request (the message says why)."""


class WorldClient:
    """Requests to the world's control endpoint (a DEALER; replies matched by request id)."""

    def __init__(self, endpoint: str, ctx: zmq.Context | None = None, timeout_s: float = 10.0) -> None:
        self._own_ctx = ctx is None
        self.ctx = ctx or zmq.Context()
        self.sock = self.ctx.socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.connect(endpoint)
        self.timeout_s = timeout_s
        self._ids = itertools.count(1)
        self.invalid = 0

    def request(self, op: str, args: dict | None = None, timeout_s: float | None = None) -> object:
        rid = next(self._ids)
        self.sock.send(W.encode_request(op, rid, args))
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DeadlineError(f"world: no answer to {op!r} within the deadline")
            if not self.sock.poll(max(1, int(remaining * 1000)), zmq.POLLIN):
                continue
            try:
                got, ok, payload = W.decode_reply(self.sock.recv(zmq.NOBLOCK))
            except ProtocolError:
                self.invalid += 1
                continue
            if got != rid:
                continue  # the answer to an earlier request that timed out
            if not ok:
                raise WorldError(f"world: {op}: {payload}")
            return payload

    def info(self) -> dict:
        return self.request("info")  # type: ignore[return-value]

    def snapshot(self) -> W.WorldSnapshot:
        return W.WorldSnapshot.from_wire(self.request("snapshot"))

    def step(self, frames: int = 1, timeout_s: float | None = None) -> W.WorldSnapshot:
        """Lockstep: advance ``frames`` frame periods; the snapshot at the end."""
        return W.WorldSnapshot.from_wire(self.request("step", {"frames": frames}, timeout_s))

    def state(self) -> dict:
        return self.request("state")  # type: ignore[return-value]

    def fault(self, robot: int, mode: str) -> dict:
        """Fault injection: ``drop`` the BOLT's link, ``mute`` it (no effect, no answer), ``ok``."""
        return self.request("fault", {"robot": robot, "mode": mode})  # type: ignore[return-value]

    def disconnect(self, robot: int | None = None, address: str | None = None, timeout_s: float | None = None) -> dict:
        """BlueZ's ``Device1.Disconnect`` on one emulated BOLT, named by index or address:
        ``{robot, address, was, connected}`` (``was``: ``connected``, ``held`` or ``idle``)."""
        if (robot is None) == (address is None):
            raise ValueError("disconnect: give exactly one of robot and address")
        args = {"robot": robot} if robot is not None else {"address": address}
        return self.request("disconnect", args, timeout_s)  # type: ignore[return-value]

    def place(self, seed: int) -> dict:
        """Reposition every robot (new start positions and headings from ``seed``, at rest)."""
        return self.request("place", {"seed": seed})  # type: ignore[return-value]

    def shutdown(self, timeout_s: float = 5.0) -> None:
        self.request("shutdown", timeout_s=timeout_s)

    def close(self) -> None:
        self.sock.close(0)
        if self._own_ctx:
            self.ctx.term()

    def __enter__(self) -> WorldClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class PoseSubscriber:
    """The world's snapshots as published (``CONFLATE``: only ever the newest)."""

    def __init__(self, endpoint: str, ctx: zmq.Context | None = None) -> None:
        self._own_ctx = ctx is None
        self.ctx = ctx or zmq.Context()
        self.sock = self.ctx.socket(zmq.SUB)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.CONFLATE, 1)
        self.sock.setsockopt(zmq.SUBSCRIBE, W.POSES_TOPIC)
        self.sock.connect(endpoint)
        self.invalid = 0

    def recv(self, timeout_s: float) -> W.WorldSnapshot | None:
        """The newest snapshot, waiting at most ``timeout_s``; ``None`` if none came."""
        if not self.sock.poll(int(timeout_s * 1000), zmq.POLLIN):
            return None
        try:
            return W.decode_poses(self.sock.recv(zmq.NOBLOCK))
        except ProtocolError:
            self.invalid += 1
            return None

    def close(self) -> None:
        self.sock.close(0)
        if self._own_ctx:
            self.ctx.term()

    def __enter__(self) -> PoseSubscriber:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class WorldDisconnect:
    """:class:`pyrobot.bluez.RobotDisconnect` on the emulated world: its ``disconnect``
    control request, the world's ``org.bluez.Device1.Disconnect``. ``robot``: anything with
    the ``name`` and ``address`` of :class:`pyrobot.bluez.Robot`. Safe from several threads:
    one short-lived socket per call."""

    def __init__(self, control: str) -> None:
        self.control = control

    def disconnect(self, robot, timeout_s: float) -> str:
        args = {"address": robot.address} if robot.address else {"name": robot.name}
        ctx = zmq.Context()
        try:
            with WorldClient(self.control, ctx, timeout_s=timeout_s) as world:
                out = world.request("disconnect", args)
        except WorldError as exc:
            if "no device" in str(exc):
                return "unknown"
            raise HardwareError(str(exc)) from None
        finally:
            ctx.term()
        return str(out["was"])  # type: ignore[index]
