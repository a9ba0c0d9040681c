"""The administrator's side of the closed loop: publishing panoramas, supervising workers.

- :class:`PanoramaPublisher`: the data plane's PUB; one frame per message, topic inside.
- :class:`ControlServer`: the control plane's ROUTER: answers HELLO with CONFIG, sends
  heartbeats and enable leases, collects frame acknowledgements and telemetry, notices a
  silent worker (dead, hung or cut off) after ``liveness`` heartbeats, stops robots on request.
- :class:`LoopHub`: both, plus the frame bookkeeping a loop needs: ``publish_frame`` and, for
  the lockstep clock, ``wait_acks`` (re-publishing to the workers that have not answered, which
  answer a repeated frame again without acting on it twice).

Nothing here starts a thread except the ZAP authenticator under CURVE (libzmq asks it
synchronously during handshakes; see :mod:`administrator.auth`): the caller's loop calls :meth:`ControlServer.service` (or the
hub's methods, which do) often enough to keep heartbeats and leases on time; every wait takes
a deadline. What to do about a lost worker is the caller's decision (:func:`kill_if_local`,
for the pids the caller started itself, is the supervisor's usual answer on one host: a hung
worker cannot stop its robot; once it is killed its supervisor releases the robot at the
Bluetooth stack, which keeps a dead client's link).

Liveness is judged on this process's own time (see :class:`ControlServer`): a process that
was itself stalled (SIGSTOP, swapped out, a compiler holding the loop) cannot have heard
anyone meanwhile, so when the gap between two of its services exceeds the silence budget its
peers get a fresh grace period counted from the wake, and what queued up during the stall is
read before anyone is judged. The budget itself follows what the machine schedules: it never
falls below a multiple of the longest scheduling gap this process saw, nor of the longest
silence after which a peer turned out to be alive (capped at ``silence_cap_s``); a budget
larger than the configured one goes to the workers in a repeated CONFIG (same epoch, so they
only adopt the longer liveness). A peer that keeps being lost and coming back is reported
once (a ``flapping`` event, with the silences seen), early, so a run that cannot get going
says why.
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import socket as pysocket
import time
from collections import deque
from collections.abc import Callable, Collection, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import zmq

from administrator.auth import Authenticator, ServerKeys, TopicGate, apply_curve_server, user_id
from shared.curve import require_loopback
from shared.errors import DeadlineError, InputError, ProtocolError
from shared.loop_settings import LoopSettings
from shared.panorama import Panorama
from shared.sockets import readable
from shared.wire import (
    Bye,
    Config,
    ConfigAck,
    Enable,
    FrameAck,
    Heartbeat,
    Hello,
    HostStatus,
    PanoramaMsg,
    SocketSettings,
    Stop,
    StopAck,
    Telemetry,
    decode_control,
    encode_control,
    encode_panorama,
    host_routing_id,
    routing_id,
)

NS = 1_000_000_000
WORKER_KINDS = (Hello, ConfigAck, FrameAck, Heartbeat, Telemetry, StopAck, Bye, HostStatus)
MAX_HOSTS = 256  # host agents remembered when any name is accepted (the records are kept)
FLAP_REPORT = 3  # lost -> returned cycles of one peer before it is reported as flapping
SCHED_MARGIN = 2.0  # the silence budget is at least this many times the longest scheduling gap seen
RETURN_MARGIN = 1.5  # ... and this many times the longest silence of a peer that came back


def apply_options(sock: zmq.Socket, pairs: list[tuple[str, int]]) -> None:
    for name, value in pairs:
        sock.setsockopt(getattr(zmq, name), value)


class PanoramaPublisher:
    """The data plane's publisher, bound to ``endpoint`` (``tcp://127.0.0.1:*`` picks a port:
    read :attr:`endpoint`).

    An XPUB with ``XPUB_MANUAL``: a subscription takes effect only once :meth:`service` has
    let it through the :class:`~administrator.auth.TopicGate` (one exact robot topic; under
    CURVE only the subscriber's own robot). Until then the subscriber receives nothing, which
    is the safe side: the lockstep hub re-sends unanswered frames, and a realtime worker waits
    for the next frame. ``keys``/``auth``: CURVE server identity and the running ZAP handler.
    """

    def __init__(
        self,
        ctx: zmq.Context,
        endpoint: str,
        sockets: SocketSettings,
        keys: ServerKeys | None = None,
        auth: Authenticator | None = None,
        robots: Iterable[int] | None = None,
    ) -> None:
        self.sock = ctx.socket(zmq.XPUB)
        try:
            apply_options(self.sock, sockets.options("pub"))
            self.sock.setsockopt(zmq.XPUB_MANUAL, 1)
            if keys is not None:
                apply_curve_server(self.sock, keys, auth)
            self.sock.bind(endpoint)
        except BaseException:
            self.sock.close(0)
            raise
        self.endpoint = self.sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self.gate = TopicGate(self.sock, keys is not None, None if robots is None else set(robots))
        self.sent = 0
        self.dropped = 0

    def service(self) -> int:
        """Decide the subscriptions that arrived (never blocks)."""
        return self.gate.service()

    def send_frame(self, frame: bytes) -> bool:
        try:
            self.sock.send(frame, zmq.NOBLOCK)
            self.sent += 1
            return True
        except zmq.Again:
            self.dropped += 1
            return False

    def publish(self, msg: PanoramaMsg) -> bytes:
        frame = encode_panorama(msg)
        self.send_frame(frame)
        return frame

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> PanoramaPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class WorkerRecord:
    """What the administrator knows of one robot's worker."""

    robot: int
    identity: bytes
    pid: int
    host: str
    session: int
    state: str = "hello"  # hello -> ready -> gone, and hello or ready -> lost -> back to it
    last_heard_ns: int = 0
    worker_state: int = 1  # the STATE_* code it last reported
    reason: str = "unconfigured"  # the stop rule it last reported holding ("ok": none)
    enabled: bool = True
    last_ack: FrameAck | None = None
    acks: dict[int, FrameAck] = field(default_factory=dict)
    telemetry: Telemetry | None = None
    stop_acked: bool = False
    lost_count: int = 0
    lost_from: str = "ready"  # the state it was lost from, which it returns to when heard again
    silences_ms: list[float] = field(default_factory=list)  # the silences after which it came back
    admin_silent_count: int = 0  # how often it reported that it could not hear the administrator


@dataclass
class HostRecord:
    """What the administrator knows of one host agent (its newest health report)."""

    name: str
    state: str = "up"  # up -> lost (silent for host_silence_s) -> up
    last_heard_ns: int = 0
    status: HostStatus | None = None


@dataclass(frozen=True)
class Event:
    """Something the caller may want to act on: ``kind`` is ``joined``, ``lost``, ``returned``,
    ``bye``, ``stop-ack`` or ``flapping`` (``worker`` the record at that moment), or ``host-up``
    / ``host-lost`` (``host`` names the agent, ``robot`` is -1 and ``worker`` is None: check
    before reading it). ``flapping``: ``detail`` says what was seen."""

    kind: str
    robot: int
    worker: WorkerRecord | None
    at_ns: int
    host: str = ""
    detail: str = ""

    @property
    def pid(self) -> int | None:
        """The worker's pid as it claimed it (None for host events)."""
        return None if self.worker is None else self.worker.pid


class ControlServer:
    """The control plane's ROUTER (see the module docstring).

    ``robots``: the robots this run expects (others are refused, counted in ``refused``), or
    ``None`` for any. ``hosts``: the host agents it expects (``()`` for none: a run without
    agents refuses every health report), ``None`` for any (at most ``MAX_HOSTS`` remembered).
    ``epoch``: this run's epoch; default the wall clock in milliseconds, which grows across
    restarts, so workers never mistake an old run's data for the new one's.

    Liveness (see the module docstring): a worker is lost when nothing came from it for
    :attr:`silence_ns`, and this process has been awake that long plus the time a peer takes
    to reconnect (``sockets.reconnect_ivl_max_ms`` + ``heartbeat_ivl_ms``: during a stall
    both ends' ZMTP heartbeats time out and the connections are rebuilt) since its last stall
    (a gap of more than the budget between two services). The budget is
    ``settings.silence_s`` raised, up to ``silence_cap_s``, to follow the scheduling gaps
    and the peers' silences measured here (:attr:`settings_sent` carries it to the workers).
    """

    def __init__(
        self,
        ctx: zmq.Context,
        endpoint: str,
        settings: LoopSettings,
        sockets: SocketSettings,
        epoch: int | None = None,
        robots: Iterable[int] | None = None,
        clock=time.monotonic_ns,
        keys: ServerKeys | None = None,
        auth: Authenticator | None = None,
        host_silence_s: float = 2.0,
        hosts: Iterable[str] | None = None,
        silence_cap_s: float = 1.0,
    ) -> None:
        if not (isinstance(silence_cap_s, (int, float)) and math.isfinite(silence_cap_s) and silence_cap_s > 0):
            raise InputError(f"silence_cap_s = {silence_cap_s!r}: expected a positive number of seconds")
        self.settings = settings
        self.settings_sent = settings  # what CONFIG carries: the settings with the budget in force
        self.silence_cap_ns = int(max(silence_cap_s, settings.silence_s) * NS)
        self.expected_hosts = None if hosts is None else set(hosts)
        self.epoch = int(time.time() * 1000) if epoch is None else int(epoch)
        self.robots = None if robots is None else set(robots)
        self.clock = clock
        self.curve = keys is not None
        self._ctx, self._sockets, self._keys, self._auth = ctx, sockets, keys, auth
        self.sock = self._bound(endpoint)
        self.endpoint = self.sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self.workers: dict[int, WorkerRecord] = {}
        # Host agents' health reports (deploy.fleet.host): name -> record; lost after host_silence_s.
        self.hosts: dict[str, HostRecord] = {}
        self.host_silence_ns = int(host_silence_s * NS)
        self.unauthorised = 0  # under CURVE: a message whose ZAP user id is not the id it claims
        # Called with every valid FRAME_ACK of this epoch (a run log records them all; the
        # records keep only the newest few dozen per worker).
        self.on_ack: Callable[[FrameAck], None] | None = None
        self.invalid = 0
        self.refused = 0
        self.send_failures = 0
        self.stalls = 0  # services after a gap longer than the silence budget
        self.rebinds = 0  # fresh ROUTERs after this process was frozen (see _rebind)
        self._unbound = False
        self._rebind_due = False
        self._cpu_ns = time.process_time_ns()
        self.longest_gap_ns = 0  # the longest gap between two services beyond a requested wait
        self._floor_ns = 0  # the budget's floor from measurements (see silence_ns)
        self._token = 0
        now = clock()
        self._next_hb = now
        self._next_enable = now
        # What this epoch's administrator decided per robot, kept beyond any one worker process
        # (a restarted worker is a new record): robots withheld from driving, and STOPs latched
        # (robot -> reason; None: every robot, with _stop_all_reason).
        self._withheld: set[int] = set()
        self._stops: dict[int, str] = {}
        self._stop_all_reason: str | None = None
        self._last_tick_ns = now  # the end of this process's last look at the clock in service()
        self._wake_ns = -(1 << 62)  # the last wake from a stall (none yet: a worker is judged from its HELLO)
        self._last_stall_ns = -(1 << 62)
        # After a stall of this process both ends' ZMTP heartbeats have timed out, so every
        # peer reconnects (within its reconnect backoff's maximum) before it is heard again.
        self._rejoin_ns = int((sockets.reconnect_ivl_max_ms + sockets.heartbeat_ivl_ms) * 1_000_000)

    def _bound(self, endpoint: str) -> zmq.Socket:
        sock = self._ctx.socket(zmq.ROUTER)
        try:
            apply_options(sock, self._sockets.options("router"))
            if self._keys is not None:
                apply_curve_server(sock, self._keys, self._auth)
            sock.bind(endpoint)
        except BaseException:
            sock.close(0)
            raise
        return sock

    def _rebind(self, timeout_s: float = 2.0) -> bool:
        """A fresh ROUTER on the same endpoint, every connection dropped (the workers
        reconnect within their reconnect interval). Why: after this whole process was frozen,
        a worker whose connection timed out meanwhile reconnects while the old connection's
        pipe may still hold its routing id here; libzmq then refuses the new one for good
        (``ROUTER_HANDOVER`` stays 0, so another key holder cannot take a worker's place) and
        that worker, alive and connected, is never heard again. Whether it worked; on failure
        (the port not free again within ``timeout_s``) a new bind is tried at the next stall."""
        self.sock.close(0)
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.sock = self._bound(self.endpoint)
                self.rebinds += 1
                return True
            except zmq.ZMQError:
                if time.monotonic() >= deadline:
                    break
                time.sleep(0.005)  # the I/O thread closes the old listener asynchronously
        # no socket: a closed placeholder keeps every call failing softly until the next try
        self.sock = self._ctx.socket(zmq.ROUTER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self._unbound = True
        return False

    # -- sending ------------------------------------------------------------------------------

    def _send(self, identity: bytes, msg) -> bool:
        try:
            self.sock.send_multipart([identity, encode_control(msg)], zmq.NOBLOCK)
            return True
        except zmq.ZMQError:  # EAGAIN (its queue is full: hung) or EHOSTUNREACH (gone)
            self.send_failures += 1
            return False

    def _config(self, rec: WorkerRecord) -> None:
        self._send(rec.identity, Config(self.epoch, self.settings_sent, self.clock()))
        # a STOP of this epoch goes with every CONFIG: a worker process that started (or lost
        # its CONFIG) after the STOP was sent holds it too
        reason = self._stops.get(rec.robot, self._stop_all_reason)
        if reason is not None:
            self._send(rec.identity, Stop(self.epoch, reason[:64]))

    # -- liveness -----------------------------------------------------------------------------

    @property
    def silence_ns(self) -> int:
        """The silence budget in force (ns): the configured one, or the measured floor."""
        return max(int(self.settings.silence_s * NS), self._floor_ns)

    def _raise_floor(self, ns: float) -> None:
        """Raise the measured floor (never above the cap); a longer budget than the one the
        workers hold goes to them in a repeated CONFIG of this epoch."""
        ns = int(min(ns, self.silence_cap_ns))
        if ns <= self._floor_ns:
            return
        self._floor_ns = ns
        s = self.settings
        liveness = max(s.liveness, min(100, math.ceil(self.silence_ns / (s.heartbeat_ivl_s * NS))))
        if liveness > self.settings_sent.liveness:
            self.settings_sent = dataclasses.replace(s, liveness=liveness)
            for rec in self.workers.values():
                if rec.state in ("hello", "ready", "lost"):
                    self._config(rec)

    def _tick(self, now: int, allowed_ns: int, scheduling: bool) -> bool:
        """This process looked at the clock at ``now``, having asked to wait ``allowed_ns``
        since the last look: a gap beyond the silence budget is a stall, after which every
        peer is judged from ``now``. ``scheduling``: the gap is the kernel's (a wait that
        overran), not the caller's own work between two services (a compiler, a slow frame),
        so it measures what the machine schedules and feeds the budget's floor; gaps above the
        cap are faults (a SIGSTOP), not scheduling. Returns whether it was a stall."""
        late = now - self._last_tick_ns - allowed_ns
        gap = now - self._last_tick_ns
        self._last_tick_ns = now
        cpu = time.process_time_ns()
        cpu_ns, self._cpu_ns = cpu - self._cpu_ns, cpu
        if scheduling and late > self.longest_gap_ns and late <= self.silence_cap_ns:
            self.longest_gap_ns = late
            self._raise_floor(SCHED_MARGIN * late)
        if late > self.silence_ns:
            self.stalls += 1
            # only a stall after a spell without one opens a grace: else a loop slower than
            # the budget every time would never judge anyone
            if now - self._last_stall_ns > self.silence_ns + self._rejoin_ns:
                self._wake_ns = now
                # frozen (SIGSTOP, swapped out): no thread of this process ran, libzmq's I/O
                # thread included; a busy caller (a compiler, a slow frame) burns CPU instead
                if cpu_ns < gap // 2 and self.endpoint.startswith(("tcp://", "ipc://")):
                    self._rebind_due = True  # once what is queued has been read (service)
            self._last_stall_ns = now
            return True
        return False

    def set_enabled(self, robot: int, enabled: bool) -> None:
        """Withhold (or grant again) one robot's permission to drive; it stops when its lease
        lapses, within ``enable_lease_s``. Kept for the robot, not its worker process: a worker
        that joins or restarts later is withheld too."""
        if enabled:
            self._withheld.discard(robot)
        else:
            self._withheld.add(robot)
        if robot in self.workers:
            self.workers[robot].enabled = enabled

    def stop(self, robots: Iterable[int] | None = None, reason: str = "stop") -> None:
        """Send STOP (latched for this epoch) to ``robots`` (default all, known or not yet);
        a worker process that says HELLO later, a restarted one included, gets it with its CONFIG."""
        if robots is None:
            self._stop_all_reason = reason
            targets = list(self.workers)
        else:
            targets = list(robots)
            for r in targets:
                self._stops[r] = reason
        for r in targets:
            rec = self.workers.get(r)
            if rec is not None:
                rec.stop_acked = False
                self._send(rec.identity, Stop(self.epoch, reason[:64]))

    # -- receiving ----------------------------------------------------------------------------

    def service(self, timeout_s: float = 0.0) -> list[Event]:
        """Wait at most ``timeout_s`` for messages, handle all that arrived, and return as
        soon as some were handled; heartbeats and leases go out when due (also while
        waiting) and silent workers are noticed. Whatever is already queued is read before
        anyone is judged silent."""
        events: list[Event] = []
        if self._unbound:  # the last rebind found the port busy: try again
            self._unbound = not self._rebind(0.0)
        start = self.clock()
        self._tick(start, 0, scheduling=False)
        deadline = start + int(timeout_s * NS)
        handled = self._drain(events)
        handled += self._thawed(events)
        while True:
            now = self.clock()
            self._periodic(now, events)
            wait_ns = max(0, min(deadline, self._next_hb, self._next_enable) - now)
            if not handled and self.sock.poll(-(-wait_ns // 1_000_000), zmq.POLLIN):
                # a stall during the wait (this process stopped in poll) counts like one between calls
                self._tick(self.clock(), wait_ns + 1_000_000, scheduling=True)
                handled += self._drain(events)
            else:
                self._tick(self.clock(), wait_ns + 1_000_000, scheduling=True)
            handled += self._thawed(events)
            if handled or self.clock() >= deadline:
                self._periodic(self.clock(), events)
                self._last_tick_ns = self.clock()
                return events

    def _thawed(self, events: list[Event]) -> int:
        """After a freeze (see :meth:`_rebind`): read everything queued, then rebind."""
        if not self._rebind_due:
            return 0
        self._rebind_due = False
        handled = 0
        for _ in range(64):
            n = self._drain(events)
            handled += n
            if n < 1024:
                break
        self._unbound = not self._rebind()
        return handled

    def _drain(self, events: list[Event], limit: int = 1024) -> int:
        """Handle the messages waiting (at most ``limit``, never blocks); how many."""
        handled = 0
        for _ in range(limit):
            if not readable(self.sock):  # no zmq.Again to build when drained
                break
            try:
                frames = self.sock.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                break
            self._handle(frames, events)
            handled += 1
        return handled

    def _handle(self, frames: list[zmq.Frame], events: list[Event]) -> None:
        now = self.clock()
        if len(frames) != 2:
            self.invalid += 1
            return
        identity, raw = frames[0].bytes, frames[1].bytes
        try:
            msg = decode_control(raw, WORKER_KINDS)
        except ProtocolError:
            self.invalid += 1
            return
        # The routing id is the client's own choice; under CURVE the ZAP user id is the
        # administrator's (from the key), and the two must agree.
        if self.curve and user_id(frames[1]).encode() != identity:
            self.unauthorised += 1
            return
        if isinstance(msg, HostStatus):
            self._host_status(identity, msg, now, events)
            return
        robot = msg.robot
        if identity != routing_id(robot):
            self.invalid += 1  # a worker speaking for a robot that is not its own
            return
        if self.robots is not None and robot not in self.robots:
            self.refused += 1
            return
        rec = self.workers.get(robot)
        if isinstance(msg, Hello):
            if rec is None or rec.session != msg.session or rec.state == "gone":
                rec = WorkerRecord(
                    robot,
                    identity,
                    msg.pid,
                    msg.host,
                    msg.session,
                    last_heard_ns=now,
                    enabled=robot not in self._withheld,
                )
                self.workers[robot] = rec
            rec.last_heard_ns = now
            if rec.state == "lost":
                rec.state = "hello"
            self._config(rec)
            return
        if rec is None or rec.state == "gone":
            # Not introduced (an administrator restart): ask it to say hello by configuring it
            # once it does; until then it hears nothing from us and keeps its robot still.
            return
        silent_ns = now - rec.last_heard_ns
        rec.last_heard_ns = now
        if rec.state == "lost" and not isinstance(msg, Bye):
            # back where it was: one lost before it acknowledged this epoch's CONFIG is still
            # owed it (and gets no lease) until it does
            rec.state = rec.lost_from
            events.append(Event("returned", robot, rec, now))
            self._returned(rec, silent_ns, now, events)
        if isinstance(msg, ConfigAck):
            if msg.epoch == self.epoch and msg.session == rec.session and rec.state == "hello":
                rec.state = "ready"
                events.append(Event("joined", robot, rec, now))
        elif isinstance(msg, FrameAck):
            if msg.epoch == self.epoch:
                rec.last_ack = msg
                rec.acks[msg.seq] = msg
                if self.on_ack is not None:
                    self.on_ack(msg)
                rec.worker_state = msg.state
                if len(rec.acks) > 64:
                    for seq in sorted(rec.acks)[:-32]:
                        del rec.acks[seq]
        elif isinstance(msg, Heartbeat):
            if msg.epoch == self.epoch:
                if msg.reason == "admin-silent" and rec.reason != "admin-silent":
                    rec.admin_silent_count += 1
                rec.worker_state = msg.state
                rec.reason = msg.reason
        elif isinstance(msg, Telemetry):
            rec.telemetry = msg
        elif isinstance(msg, StopAck):
            if msg.epoch == self.epoch:
                rec.stop_acked = True
                events.append(Event("stop-ack", robot, rec, now))
        elif isinstance(msg, Bye):
            rec.state = "gone"
            events.append(Event("bye", robot, rec, now))

    def _returned(self, rec: WorkerRecord, silent_ns: int, now: int, events: list[Event]) -> None:
        """A lost worker spoke again after ``silent_ns``: it was alive, so the budget was too
        short for what this machine (or that host) schedules; a peer that keeps doing it is
        reported, with the silences seen."""
        rec.silences_ms.append(round(silent_ns / 1e6, 1))
        del rec.silences_ms[:-16]
        if silent_ns <= self.silence_cap_ns:  # longer: a fault it recovered from, not scheduling
            self._raise_floor(RETURN_MARGIN * silent_ns)
        cycles = rec.lost_count
        if cycles == FLAP_REPORT or (cycles > FLAP_REPORT and cycles % (4 * FLAP_REPORT) == 0):
            detail = (
                f"robot {rec.robot} (pid {rec.pid} on {rec.host!r}) lost and back {cycles} times; "
                f"silences {rec.silences_ms[-FLAP_REPORT:]} ms against a budget of "
                f"{self.silence_ns / 1e6:.0f} ms; this process's longest scheduling gap "
                f"{self.longest_gap_ns / 1e6:.0f} ms, {self.stalls} stalls; the worker reported "
                f"admin-silent {rec.admin_silent_count} times"
            )
            events.append(Event("flapping", rec.robot, rec, now, detail=detail))

    def _host_status(self, identity: bytes, msg: HostStatus, now: int, events: list[Event]) -> None:
        try:
            ok = identity == host_routing_id(msg.host)
        except InputError:
            ok = False
        if not ok:
            self.invalid += 1
            return
        rec = self.hosts.get(msg.host)
        if rec is None and (
            len(self.hosts) >= MAX_HOSTS if self.expected_hosts is None else msg.host not in self.expected_hosts
        ):
            self.refused += 1  # not one of this run's agents (or too many names): not remembered
            return
        if rec is None or rec.state == "lost":
            rec = self.hosts.setdefault(msg.host, HostRecord(msg.host))
            rec.state = "up"
            events.append(Event("host-up", -1, None, now, msg.host))
        rec.last_heard_ns = now
        rec.status = msg

    def _periodic(self, now: int, events: list[Event]) -> None:
        # A look at the clock first: this process may have been frozen since the last one
        # (SIGSTOP while it read its queue), and nobody is judged on a silence it slept through.
        self._tick(now, 0, scheduling=False)
        s = self.settings
        awake = now - self._wake_ns - self._rejoin_ns  # how long the peers have had to rejoin
        for h in self.hosts.values():
            if h.state == "up" and now - h.last_heard_ns > self.host_silence_ns and awake > self.host_silence_ns:
                h.state = "lost"
                events.append(Event("host-lost", -1, None, now, h.name))
        silence = self.silence_ns
        for rec in self.workers.values():
            if rec.state in ("hello", "ready") and now - rec.last_heard_ns > silence and awake > silence:
                rec.lost_from = rec.state
                rec.state = "lost"
                rec.lost_count += 1
                events.append(Event("lost", rec.robot, rec, now))
        if now >= self._next_hb:
            for rec in self.workers.values():
                if rec.state == "hello":
                    # CONFIG again until it is acknowledged: a worker whose ConfigAck was lost
                    # (a rebind dropped the connection it was queued on) holds this epoch's
                    # settings, never says HELLO again and would wait for a lease for ever; it
                    # acknowledges a repeated CONFIG of its epoch, which changes nothing else
                    self._config(rec)
                elif rec.state == "ready":
                    self._send(rec.identity, Heartbeat(0, self.epoch, now, 0, ""))
            self._next_hb = now + int(s.heartbeat_ivl_s * NS)
        if now >= self._next_enable:
            self._token += 1
            lease = int(s.enable_lease_s * NS)
            for rec in self.workers.values():
                if rec.state == "ready" and rec.enabled:
                    self._send(rec.identity, Enable(self.epoch, self._token, now, lease))
            self._next_enable = now + int(s.enable_ivl_s * NS)

    def ready(self, enabled: bool = False) -> set[int]:
        """Robots whose workers acknowledged this run's CONFIG; with ``enabled``, only those
        whose latest heartbeat says they hold a live enable lease (their remaining stop rule,
        if any, is the missing panorama), so a first frame will be acted on."""
        waiting = ("unconfigured", "admin-silent", "no-enable", "stop")
        return {r for r, w in self.workers.items() if w.state == "ready" and not (enabled and w.reason in waiting)}

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> ControlServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class PanoramaFrame:
    """One frame's worth of panoramas: ``robots`` ``(N,)`` ids, ``headings`` ``(N,)`` rad
    (world frame, each robot's own), ``panoramas`` N panoramas (model units), ``capture_ns``
    (administrator's monotonic clock) and ``scene_ns`` (the scene's clock)."""

    capture_ns: int
    scene_ns: int
    robots: Sequence[int]
    headings: Sequence[float]
    panoramas: Sequence[Panorama]


class LoopHub:
    """Data and control planes of one run, with frame numbering and acknowledgements."""

    def __init__(
        self,
        settings: LoopSettings,
        control: str = "tcp://127.0.0.1:*",
        data: str = "tcp://127.0.0.1:*",
        sockets: SocketSettings | None = None,
        epoch: int | None = None,
        robots: Iterable[int] | None = None,
        ctx: zmq.Context | None = None,
        keys: ServerKeys | None = None,
        hosts: Iterable[str] | None = None,
    ) -> None:
        """``keys``: CURVE on both planes, with a ZAP authenticator started (and bound) in the
        hub's context before either socket binds. Without keys both endpoints must be
        loopback (plain ZeroMQ never leaves this machine). ``hosts``: the host agents whose
        health reports are taken (see :class:`ControlServer`)."""
        if keys is None:
            require_loopback([control, data], "administrator without CURVE keys")
        robots = None if robots is None else list(robots)
        self._own_ctx = ctx is None
        self.ctx = ctx or zmq.Context()
        sockets = sockets or SocketSettings()
        self.settings = settings
        self.auth = Authenticator(self.ctx, keys.users) if keys is not None else None
        try:
            self.publisher = PanoramaPublisher(self.ctx, data, sockets, keys, self.auth, robots)
            try:
                self.control = ControlServer(
                    self.ctx, control, settings, sockets, epoch, robots, keys=keys, auth=self.auth, hosts=hosts
                )
            except BaseException:
                self.publisher.close()
                raise
        except BaseException:
            if self.auth is not None:
                self.auth.close()
            if self._own_ctx:
                self.ctx.term()
            raise
        self.seq = 0
        self._frames: dict[int, dict[int, bytes]] = {}
        self.events: deque[Event] = deque(maxlen=10000)

    @property
    def epoch(self) -> int:
        return self.control.epoch

    @property
    def endpoints(self) -> dict[str, str]:
        return {"control": self.control.endpoint, "data": self.publisher.endpoint}

    def service(self, timeout_s: float = 0.0) -> list[Event]:
        self.publisher.service()
        ev = self.control.service(timeout_s)
        self.publisher.service()
        self.events.extend(ev)
        return ev

    def wait_ready(self, robots: Iterable[int], timeout_s: float, enabled: bool = True) -> set[int]:
        """Serve until every robot in ``robots`` has joined (and, with ``enabled``, reports a
        live enable lease: what the lockstep clock needs for its first frame to be acted on
        by all); raises DeadlineError naming the missing ones."""
        want = set(robots)
        deadline = time.monotonic() + timeout_s
        while not want <= self.control.ready(enabled):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DeadlineError(
                    f"workers not ready within {timeout_s:g} s: robots {sorted(want - self.control.ready(enabled))}"
                )
            self.service(min(0.05, remaining))
        return self.control.ready(enabled)

    def publish_frame(self, frame: PanoramaFrame) -> int:
        """Publish one panorama per robot; returns the frame's sequence number."""
        if not (len(frame.robots) == len(frame.headings) == len(frame.panoramas)):
            raise InputError("frame: robots, headings and panoramas differ in length")
        self.seq += 1
        seq = self.seq
        # every message encoded before the first goes out: a send wakes that robot's worker,
        # which on a small machine takes the CPU the remaining encodings would need
        encoded = {
            int(robot): encode_panorama(
                PanoramaMsg(
                    int(robot), self.epoch, seq, int(frame.capture_ns), int(frame.scene_ns), float(heading), pan
                )
            )
            for robot, heading, pan in zip(frame.robots, frame.headings, frame.panoramas)
        }
        for data in encoded.values():
            self.publisher.send_frame(data)
        self._frames[seq] = encoded
        for old in [s for s in self._frames if s < seq - 4]:
            del self._frames[old]
        return seq

    def acks(self, seq: int) -> dict[int, FrameAck]:
        return {r: w.acks[seq] for r, w in self.control.workers.items() if seq in w.acks}

    def wait_acks(
        self, seq: int, robots: Iterable[int], timeout_s: float, resend_s: float = 0.05
    ) -> dict[int, FrameAck]:
        """Serve until every robot in ``robots`` acknowledged frame ``seq`` or ``timeout_s``
        passed; re-publishes the frame to the silent ones every ``resend_s`` (a subscriber that
        connected late missed it). Returns the acknowledgements received."""
        want = set(robots)
        deadline = time.monotonic() + timeout_s
        next_resend = time.monotonic() + resend_s
        while True:
            got = self.acks(seq)
            if want <= got.keys():
                return got
            now = time.monotonic()
            if now >= deadline:
                return got
            if now >= next_resend:
                for r in want - got.keys():
                    frame = self._frames.get(seq, {}).get(r)
                    if frame is not None:
                        self.publisher.send_frame(frame)
                next_resend = now + resend_s
            self.service(max(0.0, min(deadline, next_resend) - now))

    def stop_all(self, timeout_s: float = 1.0, reason: str = "stop") -> set[int]:
        """STOP every known worker; returns the robots that acknowledged within ``timeout_s``."""
        self.control.stop(reason=reason)
        deadline = time.monotonic() + timeout_s
        targets = {r for r, w in self.control.workers.items() if w.state in ("hello", "ready")}
        while True:
            acked = {r for r in targets if self.control.workers[r].stop_acked}
            remaining = deadline - time.monotonic()
            if acked >= targets or remaining <= 0:
                return acked
            self.service(min(0.02, remaining))

    def latencies_ms(self, seqs: Iterable[int] | None = None) -> np.ndarray:
        """Capture -> command handed to the robot link (ms), over the stored acknowledgements
        that carry a command (same-host clocks)."""
        out = []
        for w in self.control.workers.values():
            for s, a in w.acks.items():
                if a.queued_ns and (seqs is None or s in seqs):
                    out.append((a.queued_ns - a.capture_ns) / 1e6)
        return np.array(out)

    def close(self) -> None:
        self.control.close()
        self.publisher.close()
        if self.auth is not None:
            self.auth.close()
        if self._own_ctx:
            self.ctx.term()

    def __enter__(self) -> LoopHub:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def kill_if_local(event: Event, started: Collection[int]) -> bool:
    """A supervisor's answer to a ``lost`` worker on this host: SIGKILL it (a hung process
    cannot stop its robot; its death closes its robot link). Returns whether it was killed.

    The pid is the worker's own claim (its HELLO), so it is killed only if it is one of
    ``started``, the pids this caller started itself (and not this process): a message can
    never make a supervisor kill a process it did not start."""
    w = event.worker
    if w is None or w.host != pysocket.gethostname() or w.pid in (0, os.getpid()) or w.pid not in started:
        return False
    try:
        os.kill(w.pid, signal.SIGKILL)
        return True
    except (ProcessLookupError, PermissionError, OverflowError):
        return False
