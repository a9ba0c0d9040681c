"""Who may talk to the administrator: CurveZMQ, a ZAP authenticator, per-robot topics.

Three layers, each closing a hole the one before leaves open (see docs/reference/wire.md, "Security"):

1. **CURVE** on the PUB (an XPUB here) and the ROUTER: a plaintext peer cannot complete the
   handshake, so it gets nothing.
2. **ZAP** (:class:`Authenticator`): libzmq asks the handler bound at
   ``inproc://zeromq.zap.01`` *of the socket's context* about every CURVE handshake. With no
   handler bound, libzmq accepts any client that holds the server's public key, so the
   authenticator is bound before any server socket binds, and :func:`apply_curve_server`
   refuses to make a CURVE server without a running one. The handler knows each client's
   public key and gives it a user id (``robot-<id>``, ``host-<name>``); unknown keys are
   refused (and counted).
3. **Topics** (:class:`TopicGate`): ZAP authenticates connections, not subscriptions, so a
   known worker could subscribe to every robot's panoramas. The data socket is an XPUB with
   ``XPUB_MANUAL``: each subscription arrives as a message carrying its connection's ZAP user
   id (``User-Id``), and only the exact topic of that user's own robot is applied. The control
   plane checks the same way that a message's ``User-Id`` is the routing id it claims.
"""

from __future__ import annotations

import itertools
import threading
from dataclasses import dataclass, field

import zmq
from zmq.utils import z85

from shared.errors import ConfigError, DeadlineError
from shared.wire import MAX_ROBOT, TOPIC_PREFIX

ZAP_ENDPOINT = "inproc://zeromq.zap.01"
ZAP_DOMAIN = "visflock"
_ids = itertools.count()


@dataclass
class AuthCounts:
    accepted: int = 0
    unknown_key: int = 0
    wrong_mechanism: int = 0
    wrong_domain: int = 0
    malformed: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class Authenticator:
    """A ZAP handler thread for one context: CURVE clients whose public key is in ``users``
    (Z85 public key -> user id) are accepted with that user id; everything else is refused.

    The REP socket is bound here, in the caller's thread, before this returns: once the
    constructor returns, every handshake on that context is checked. The thread then owns the
    socket (a ZeroMQ socket may move between threads across a memory barrier: thread start).
    """

    def __init__(self, ctx: zmq.Context, users: dict[bytes, str], domain: str = ZAP_DOMAIN) -> None:
        self.ctx = ctx
        self.domain = domain.encode()
        self.counts = AuthCounts()
        self._users: dict[bytes, bytes] = {}
        for z85_key, user in users.items():
            key = z85.decode(z85_key)
            if len(key) != 32:
                raise ConfigError(f"public key of {user!r}: expected 40 Z85 characters")
            self._users[key] = user.encode()
        self.sock = ctx.socket(zmq.REP)
        self.sock.setsockopt(zmq.LINGER, 0)
        try:
            self.sock.bind(ZAP_ENDPOINT)  # fails (EADDRINUSE) if this context already has one
        except zmq.ZMQError as exc:
            self.sock.close(0)
            raise ConfigError(f"ZAP authenticator: cannot bind {ZAP_ENDPOINT} ({exc})") from None
        self._stop_ep = f"inproc://visflock-zap-stop-{next(_ids)}"
        self._stop = ctx.socket(zmq.PAIR)
        self._stop.setsockopt(zmq.LINGER, 0)
        self._stop.bind(self._stop_ep)
        self._started = threading.Event()
        self._thread = threading.Thread(target=self._run, name="zap", daemon=True)
        self._thread.start()
        if not self._started.wait(5.0):
            raise DeadlineError("ZAP authenticator: thread did not start within 5 s")

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def _run(self) -> None:
        stop = self.ctx.socket(zmq.PAIR)
        stop.setsockopt(zmq.LINGER, 0)
        stop.connect(self._stop_ep)
        poller = zmq.Poller()
        poller.register(self.sock, zmq.POLLIN)
        poller.register(stop, zmq.POLLIN)
        self._started.set()
        try:
            while True:
                events = dict(poller.poll(1000))
                if stop in events:
                    return
                if self.sock in events:
                    self._answer(self.sock.recv_multipart())
        finally:
            stop.close(0)
            self.sock.close(0)

    def _answer(self, frames: list[bytes]) -> None:
        # ZAP request: version, request id, domain, address, routing id, mechanism, credentials.
        if len(frames) < 6 or frames[0] != b"1.0":
            self.counts.malformed += 1
            rid = frames[1] if len(frames) > 1 else b""
            self.sock.send_multipart([b"1.0", rid, b"500", b"malformed request", b"", b""])
            return
        _version, rid, domain, _address, _identity, mechanism, *creds = frames
        status, text, user = b"400", b"refused", b""
        if mechanism != b"CURVE" or len(creds) != 1 or len(creds[0]) != 32:
            self.counts.wrong_mechanism += 1
        elif domain != self.domain:
            self.counts.wrong_domain += 1
        elif creds[0] not in self._users:
            self.counts.unknown_key += 1
            text = b"unknown key"
        else:
            self.counts.accepted += 1
            status, text, user = b"200", b"OK", self._users[creds[0]]
        self.sock.send_multipart([b"1.0", rid, status, text, user, b""])

    def close(self, timeout_s: float = 2.0) -> None:
        if self._thread.is_alive():
            try:
                self._stop.send(b"stop", zmq.NOBLOCK)
            except zmq.ZMQError:
                pass
            self._thread.join(timeout_s)
        self._stop.close(0)

    def __enter__(self) -> Authenticator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class ServerKeys:
    """The administrator's CURVE identity and the clients it knows: ``public``/``secret``
    (Z85) and ``users`` (client public key, Z85 -> user id)."""

    public: bytes
    secret: bytes
    users: dict[bytes, str] = field(default_factory=dict)


def apply_curve_server(sock: zmq.Socket, keys: ServerKeys, auth: Authenticator | None) -> None:
    """Make ``sock`` a CURVE server checked by ``auth``. Refuses without a running
    authenticator on the socket's own context: libzmq would accept any client holding the
    public key."""
    if auth is None or not auth.running or auth.ctx is not sock.context:
        raise ConfigError(
            "CURVE server without a running ZAP authenticator on its context: it would accept "
            "any client holding its public key"
        )
    sock.setsockopt(zmq.ZAP_DOMAIN, auth.domain)
    sock.setsockopt(zmq.CURVE_SERVER, 1)
    sock.setsockopt(zmq.CURVE_SECRETKEY, keys.secret)
    sock.setsockopt(zmq.CURVE_PUBLICKEY, keys.public)


def user_id(frame: zmq.Frame) -> str:
    """The ZAP user id of the connection a frame came from ("" on plain connections)."""
    try:
        return frame.get("User-Id") or ""
    except zmq.ZMQError:
        return ""


def topic_robot(t: bytes) -> int | None:
    """The robot of an exact panorama topic ``pano/<id>/``, else ``None`` (a prefix such as
    ``pano/`` or ``pano/1`` would match other robots' messages)."""
    if not t.startswith(TOPIC_PREFIX) or not t.endswith(b"/"):
        return None
    digits = t[len(TOPIC_PREFIX) : -1]
    if not digits.isdigit() or (len(digits) > 1 and digits.startswith(b"0")) or len(digits) > 5:
        return None
    robot = int(digits)
    return robot if robot <= MAX_ROBOT else None


@dataclass
class TopicCounts:
    applied: int = 0
    unsubscribed: int = 0
    refused_topic: int = 0  # not one exact robot topic, or a robot not in the run
    refused_user: int = 0  # a known client asking for a robot that is not its own
    malformed: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class TopicGate:
    """Decides each subscription an XPUB_MANUAL socket receives (see the module docstring).

    ``curve``: the user id must be ``robot-<id>`` of the topic's robot; plain (loopback):
    any exact robot topic. ``robots``: the run's robots (``None``: any)."""

    def __init__(self, sock: zmq.Socket, curve: bool, robots: set[int] | None) -> None:
        self.sock, self.curve, self.robots = sock, curve, robots
        self.counts = TopicCounts()

    def service(self, limit: int = 256) -> int:
        """Handle the subscriptions waiting (one at a time: XPUB_MANUAL applies a SUBSCRIBE
        to the connection whose subscription was received last)."""
        n = 0
        for _ in range(limit):
            try:
                frame = self.sock.recv(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                break
            n += 1
            data = frame.bytes
            if not data or data[0] not in (0, 1):
                self.counts.malformed += 1
                continue
            t = data[1:]
            if data[0] == 0:
                # Removing a subscription can only take data away: always honoured.
                self.sock.setsockopt(zmq.UNSUBSCRIBE, t)
                self.counts.unsubscribed += 1
                continue
            robot = topic_robot(t)
            if robot is None or (self.robots is not None and robot not in self.robots):
                self.counts.refused_topic += 1
                continue
            if self.curve and user_id(frame) != f"robot-{robot}":
                self.counts.refused_user += 1
                continue
            self.sock.setsockopt(zmq.SUBSCRIBE, t)
            self.counts.applied += 1
        return n
