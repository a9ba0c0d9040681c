"""The pyrobot worker: one process per robot, from its panoramas to its BOLT.

The loop waits in one ``poll`` over the panorama SUB, the control DEALER and a wake-up pipe
(signals), with a timeout that never passes the next moment a stop rule could start to hold,
so a robot is stopped on time even when nothing arrives. Per wake-up, in this order:

1. control messages (STOP, CONFIG, ENABLE, heartbeats): a STOP that arrived with a frame is
   obeyed before the frame;
2. the newest panorama (``CONFLATE``: at most one is waiting): decoded strictly, dropped if
   invalid, of another epoch, out of sequence or stale; else the model runs
   (:class:`~pyrobot.controller.Controller`) and ONE ``drive_with_heading`` goes into the
   link's latest-wins mailbox, and a FRAME_ACK tells the administrator what and when; a
   frame stamped later than it arrived (beyond ``max_clock_skew_s``) is dropped too, and only
   a frame acted on moves any state (sequence, newest capture, the model's history); then
   a socket is rebuilt if its monitor reported its connection dropped and no reconnect
   (libzmq never reconnects after a protocol error, such as one frame above ``MAXMSGSIZE``),
   and the panorama SUB also if data fell silent while the control plane lives
   (:class:`~pyrobot.rules.SocketWatch`; counted as ``data_drops``, ``data_rebuilds``,
   ``control_drops``, ``control_rebuilds``);
3. heartbeats, hello (until configured, and again whenever the administrator falls silent)
   and telemetry, when due;
4. the stop rules (:class:`~pyrobot.rules.DriveGate`, plus ``link``: the robot link is not up
   or the robot stopped acknowledging): if any holds and the robot was last told to move, it
   is told to stop, and a heartbeat goes out at once so the administrator learns of it
   within a millisecond rather than at the next heartbeat.

Watchdog (``watchdog_fd``, given by the host agent): one byte per loop pass, written by the
loop itself, so a hung loop starves it even while ZeroMQ's I/O thread still answers ZMTP
heartbeats; the agent SIGKILLs a worker whose watchdog starves and releases its robot at the
Bluetooth stack (BlueZ keeps a dead client's link up).
If the agent is gone (the pipe is broken) the worker stops its robot and exits: a restarted
agent starts its own workers.

Clocks: ``realtime`` leaves command pacing to spherov2 (75 ms) behind the mailbox;
``lockstep`` sets spherov2's pause to 0 and paces commands in scene time instead (one per
``link.command_interval_s``), and waits for the robot's acknowledgement before acknowledging
the frame, so the world never steps before the command is in.

Exit (SIGINT, SIGTERM, or an error): stop, wait (bounded) for the robot's acknowledgement,
say BYE, close the link (which stops and disconnects), close the sockets.
"""

from __future__ import annotations

import logging
import math
import os
import socket as pysocket
import time
from dataclasses import dataclass, field

import zmq

from pyrobot.bus import ControlClient, PanoramaSubscriber
from pyrobot.controller import Command, Controller, warm_up_kernels
from pyrobot.link import BATTERY_STATES, LinkConfig, RobotLink, SpheroLink
from pyrobot.rules import NS, DriveGate, SequenceFilter, SocketWatch
from shared.config import setting, validate
from shared.curve import CurveClientConfig
from shared.errors import InputError, ProtocolError
from shared.heap import settle_heap
from shared.priority import FrameUrgency, enter_fifo
from shared.wire import (
    STATE_CALIBRATING,
    STATE_DRIVING,
    STATE_DROPPED,
    STATE_STOPPED,
    Bye,
    Config,
    ConfigAck,
    Enable,
    FrameAck,
    Heartbeat,
    Hello,
    SocketSettings,
    Stop,
    StopAck,
    Telemetry,
    decode_control,
    decode_panorama,
)

ADMIN_KINDS = (Config, Enable, Heartbeat, Stop)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class WorkerConfig:
    """One worker: which robot, where the administrator is, how to reach the robot.

    ``yaw_offset_deg``: the robot's yaw offset when known (world heading of BOLT heading 0,
    degrees CCW); unset, the worker measures it at start by holding the robot at BOLT
    heading 0 until the camera sees it settle. ``compiled``: numba kernels (about 12 us per
    model step against 120 us, for 2 s more start-up). ``fifo_priority``: 1-99 runs the
    loop (every thread of the process) under Linux's SCHED_FIFO at that priority once the
    robot is connected (:mod:`shared.priority`; needs root, CAP_SYS_NICE or ``ulimit -r``);
    0, the ordinary policy. ``data_silence_s``: the panorama socket is rebuilt when no data
    frame came for this long while the administrator is heard (besides when its monitor
    reports the connection dropped for good; see :class:`~pyrobot.rules.SocketWatch`).
    """

    robot: int = setting(0, lo=0, hi=65535)
    control: str = "tcp://127.0.0.1:5560"
    data: str = "tcp://127.0.0.1:5561"
    yaw_offset_deg: float | None = None
    compiled: bool = False
    fifo_priority: int = setting(0, lo=0, hi=99)
    hello_ivl_s: float = setting(0.1, lo=0.005, hi=10.0)
    max_poll_s: float = setting(0.05, lo=0.001, hi=1.0)
    exit_stop_timeout_s: float = setting(1.0, lo=0.0, hi=30.0)
    data_silence_s: float = setting(1.0, lo=0.05, hi=600.0)
    link: LinkConfig = field(default_factory=LinkConfig)
    sockets: SocketSettings = field(default_factory=SocketSettings)
    security: CurveClientConfig = field(default_factory=CurveClientConfig)

    def __post_init__(self) -> None:
        validate(self, "worker.")


class Worker:
    """The loop of one robot's worker (see the module docstring). ``link`` defaults to a
    :class:`SpheroLink` on ``cfg.link``; ``clock`` returns monotonic nanoseconds."""

    def __init__(
        self, cfg: WorkerConfig, link: RobotLink | None = None, clock=time.monotonic_ns, watchdog_fd: int | None = None
    ) -> None:
        self.cfg = cfg
        self.watchdog_fd = watchdog_fd
        self._report_now = False
        self.robot = cfg.robot
        self.link = link if link is not None else SpheroLink(cfg.link)
        self.clock = clock
        self.gate = DriveGate()
        self.seq = SequenceFilter()
        sk = cfg.sockets
        ivl, ivl_max = sk.reconnect_ivl_ms * 1_000_000, max(sk.reconnect_ivl_ms, sk.reconnect_ivl_max_ms) * 1_000_000
        # libzmq reports a reconnect right after the drop it follows: 100 ms is generous
        self.data_watch = SocketWatch(int(cfg.data_silence_s * NS), ivl, ivl_max, grace_ns=100_000_000)
        self.control_watch = SocketWatch(None, ivl, ivl_max, grace_ns=100_000_000)
        self.controller: Controller | None = None
        self._yaw = None if cfg.yaw_offset_deg is None else math.radians(cfg.yaw_offset_deg)
        self.session = time.monotonic_ns()
        self.host = pysocket.gethostname()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._shutdown = False
        self._moving = False  # the last command posted had speed > 0
        self._last_ack: FrameAck | None = None
        self._last_sent_scene_ns: int | None = None
        self._urgency: FrameUrgency | None = None  # under SCHED_FIFO (see _loop)
        self._state = STATE_STOPPED
        self._why = "unconfigured"
        self._reasons_seen = {"unconfigured"}
        self.counts = dict(
            received=0,
            acted=0,
            invalid_dropped=0,
            stale_dropped=0,
            out_of_sequence=0,
            duplicates=0,
            epoch_dropped=0,
            unconfigured_dropped=0,
            control_invalid=0,
            stops=0,
            paced_out=0,
            undelivered=0,
            link_blocked=0,
            future_dropped=0,
            unusable_dropped=0,
            model_errors=0,
            data_drops=0,
            data_rebuilds=0,
            control_drops=0,
            control_rebuilds=0,
        )

    @property
    def _reason(self) -> str:
        """Why the robot holds (or ``ok``, ``calibrating``): what the last answer said."""
        return self._why

    @_reason.setter
    def _reason(self, reason: str) -> None:
        # a reason seen for the first time at info, every change after at debug: a realtime
        # run's frames can go stale and fresh again each frame
        if reason != self._why:
            first = reason not in self._reasons_seen
            self._reasons_seen.add(reason)
            log.log(logging.INFO if first else logging.DEBUG, "robot %d: %s -> %s", self.robot, self._why, reason)
            self._why = reason

    # -- public -------------------------------------------------------------------------------

    def request_shutdown(self) -> None:
        """Safe from a signal handler: set a flag and wake the loop."""
        self._shutdown = True
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def feed_watchdog(self, byte: bytes = b"+") -> None:
        """One byte to the host agent's watchdog pipe (never blocks): ``.`` while connecting
        the robot, ``+`` from the loop. A broken pipe means the agent is gone: stop the robot
        and exit."""
        if self.watchdog_fd is None:
            return
        try:
            os.write(self.watchdog_fd, byte)
        except BlockingIOError:
            pass  # the agent has not read the last ones yet: it is fed
        except OSError:
            self.watchdog_fd = None
            self.request_shutdown()

    def _connect_abort(self) -> bool:
        self.feed_watchdog(b".")  # connecting is progress: the connect loop polls every 50 ms
        return self._shutdown

    def run(self) -> int:
        if self.cfg.compiled:  # before anyone waits on this process (see warm_up_kernels)
            warm_up_kernels()
        # The full collection now, before the connect's first watchdog byte: later, a walk of the
        # heap (26 ms quiet, far longer on a loaded machine) is silence the host agent counts.
        settle_heap()
        ctx = zmq.Context()
        sec = self.cfg.security
        try:
            with self.link:
                t_link = time.monotonic()
                self.link.connect(abort=self._connect_abort)
                if self._shutdown:
                    log.info("robot %d: shut down while connecting", self.robot)
                    return 0
                log.info(
                    "robot %d: link up after %.1f s; control %s, data %s",
                    self.robot,
                    time.monotonic() - t_link,
                    self.cfg.control,
                    self.cfg.data,
                )
                with (
                    ControlClient(ctx, self.cfg.control, self.robot, self.cfg.sockets, sec, watch=True) as ctl,
                    PanoramaSubscriber(ctx, self.cfg.data, self.robot, self.cfg.sockets, sec) as sub,
                ):
                    self.feed_watchdog(b".")
                    settle_heap(collect=False)
                    if self.cfg.fifo_priority:
                        enter_fifo(self.cfg.fifo_priority)
                        self._urgency = FrameUrgency(self.cfg.fifo_priority)
                    try:
                        self._loop(ctl, sub)
                    finally:
                        self._exit(ctl)
            return 0
        finally:
            ctx.term()
            os.close(self._wake_r)
            os.close(self._wake_w)

    # -- loop ---------------------------------------------------------------------------------

    def _loop(self, ctl: ControlClient, sub: PanoramaSubscriber) -> None:
        poller = zmq.Poller()
        for sock in (sub.sock, sub.monitor, ctl.sock, ctl.monitor, self._wake_r):
            poller.register(sock, zmq.POLLIN)
        now = self.clock()
        self.data_watch.started(now)
        self.control_watch.started(now)
        next_hb = next_hello = next_tele = now
        while not self._shutdown:
            self.feed_watchdog()
            now = self.clock()
            due = [next_hb, next_tele, self.gate.next_change_ns(now)]
            if self._needs_hello(now):
                due.append(next_hello)
            wait_ms = max(0.0, min(min(due) - now, self.cfg.max_poll_s * NS) / 1e6)
            if self._urgency is not None:
                # Under SCHED_FIFO the loop waits at its priority (what wakes it may be a
                # frame) and _on_panorama lowers it one level once the frame's command is in
                # the link: the rest of that pass (the frame's answer, the stop rules, the
                # heartbeat, the watchdog) then waits for the other workers of the frame
                # instead of holding a CPU against them. A no-op when already at that level.
                self._urgency.urgent()
            events = dict(poller.poll(math.ceil(wait_ms)))
            if self._wake_r in events:
                try:
                    os.read(self._wake_r, 4096)
                except BlockingIOError:
                    pass
            if self._shutdown:
                break
            # Each socket is read only when the poll saw a message on it: asking an empty
            # socket costs a getsockopt (in a loaded frame, 10-20 us of a worker's 0.3 ms).
            # Control first, so a STOP that came with a frame is obeyed before the frame; one
            # that comes after the poll returned is read by the next poll, which returns at once.
            heard = False
            if ctl.sock in events:
                for _ in range(256):  # bounded: a flood of control messages cannot starve the data
                    raw = ctl.recv()
                    if raw is None:
                        break
                    heard = True
                    self._on_control(raw, ctl)
            raw = sub.recv() if sub.sock in events else None
            if raw is not None:
                self._on_panorama(raw, ctl)
            now = self.clock()
            if heard:
                self.control_watch.traffic(now)
            if raw is not None:
                self.data_watch.traffic(now)
            if sub.monitor in events or ctl.monitor in events:  # rare: connection events only
                self._watch_news(events, ctl, sub, now)
            if now >= self.data_watch.check_at_ns and self.data_watch.due(now, not self.gate.silent(now)):
                self._rebuild(sub, self.data_watch, poller, now, "data")
            if now >= self.control_watch.check_at_ns and self.control_watch.due(now, False):
                self._rebuild(ctl, self.control_watch, poller, now, "control")
            s = self.gate.settings
            self._enforce(now)
            if now >= next_hb or self._report_now:
                self._report_now = False
                ctl.send(Heartbeat(self.robot, self.gate.epoch or 0, now, self._state, self._hold_reason(now) or "ok"))
                next_hb = now + int((s.heartbeat_ivl_s if s else self.cfg.hello_ivl_s) * NS)
            if self._needs_hello(now) and now >= next_hello:
                ctl.send(Hello(self.robot, os.getpid(), self.host[:256], self.session, now))
                next_hello = now + int(self.cfg.hello_ivl_s * NS)
            if s is not None and now >= next_tele:
                ctl.send(self._telemetry())
                next_tele = now + int(s.telemetry_ivl_s * NS)
            self._enforce(self.clock())

    def _watch_news(self, events: dict, ctl: ControlClient, sub: PanoramaSubscriber, now: int) -> None:
        for client, watch, plane in ((sub, self.data_watch, "data"), (ctl, self.control_watch, "control")):
            if client.monitor in events:
                drops, last = client.news()
                self.counts[plane + "_drops"] += drops
                if last is True:
                    watch.dropped(now)
                elif last is False:
                    watch.retrying()

    def _rebuild(
        self, client: PanoramaSubscriber | ControlClient, watch: SocketWatch, poller: zmq.Poller, now: int, plane: str
    ) -> None:
        """A new socket (and monitor) in place of one libzmq gave up on (or, for the data,
        that fell silent while the control plane lives)."""
        poller.unregister(client.sock)
        poller.unregister(client.monitor)
        client.rebuild()
        poller.register(client.sock, zmq.POLLIN)
        poller.register(client.monitor, zmq.POLLIN)
        watch.rebuilt(now)
        self.counts[plane + "_rebuilds"] += 1

    def _needs_hello(self, now: int) -> bool:
        # A stopped worker whose administrator fell silent says hello again too: the next
        # administrator (a new epoch: the next run of a campaign) may configure it; the stop
        # stays latched until a new epoch's CONFIG clears it.
        return self.gate.reason(now) in ("unconfigured", "admin-silent") or self.gate.silent(now)

    def _hold_reason(self, now: int, need_panorama: bool = True) -> str | None:
        """The first stop rule that holds: the gate's, then the robot link's, then its battery's."""
        reason = self.gate.reason(now, need_panorama)
        if reason is None:
            link = self.link.stats()  # one snapshot per judgement: it is built on every call
            if link.state != "up":
                reason = "link"
            elif link.battery_state == "critical":
                reason = "battery"  # a BOLT at critical voltage soon shuts down wherever it is
        return reason

    def _enforce(self, now: int) -> None:
        """Stopping wins: if a rule holds and the robot was told to move, tell it to stop."""
        reason = self._hold_reason(now)
        if reason is None:
            return
        self._reason = reason
        if self._state == STATE_DRIVING:
            self._state = STATE_STOPPED
        if self._moving:
            self._stop_robot()
            self.counts["stops"] += 1

    def _stop_robot(self) -> int:
        ticket = self.link.stop()
        self._report_now = True  # tell the administrator now, not at the next heartbeat
        self._moving = False
        self._state = STATE_STOPPED
        self._last_sent_scene_ns = None
        if self.controller is not None:
            self.controller.reset()  # no optic flow across a stop; re-read the heading on resume
        return ticket

    # -- control plane ------------------------------------------------------------------------

    def _on_control(self, raw: bytes, ctl: ControlClient) -> None:
        now = self.clock()
        try:
            msg = decode_control(raw, ADMIN_KINDS)
        except ProtocolError:
            self.counts["control_invalid"] += 1
            return
        if isinstance(msg, Stop):
            self.gate.heard(0, now)
            again = self.gate.is_stopped
            if self.gate.stop(msg.epoch):
                ticket = self._stop_robot()
                self.counts["stops"] += 1
                # A repeated STOP stops again but does not wait again: a run of them (256 are
                # read per pass) must not hold the loop for ack_timeout_s apiece.
                delivered = self.link.wait_delivered(ticket, 0.0 if again else self.cfg.link.ack_timeout_s)
                ctl.send(StopAck(self.robot, msg.epoch, delivered))
            return
        if isinstance(msg, Config):
            controller = None
            if msg.epoch != self.gate.epoch:
                if self.controller is not None and self.controller.yaw_offset is not None:
                    self._yaw = self.controller.yaw_offset  # the yaw offset belongs to the robot
                try:
                    controller = Controller(
                        msg.settings, self.robot, self.cfg.link.max_speed_m_s, self._yaw, self.cfg.compiled
                    )
                except (InputError, ArithmeticError):
                    # settings that decode but that this worker cannot run: refused, unanswered
                    self.counts["control_invalid"] += 1
                    return
            changed = self.gate.configure(msg.settings, msg.epoch, now)
            self.gate.heard(msg.sent_ns, now)
            if changed:
                self.seq.reset(msg.epoch)
                self.controller = controller
                lockstep = msg.settings.clock == "lockstep"
                self.link.set_command_interval(0.0 if lockstep else self.cfg.link.command_interval_s)
                self._last_ack = None
                self._last_sent_scene_ns = None
            ctl.send(ConfigAck(self.robot, msg.epoch, self.session))
            return
        if isinstance(msg, Enable):
            self.gate.heard(msg.sent_ns, now)
            self.gate.enable(msg.epoch, msg.sent_ns, msg.lease_ns)
            return
        if isinstance(msg, Heartbeat):
            self.gate.heard(msg.sent_ns, now)

    def _telemetry(self) -> Telemetry:
        st = self.link.stats()
        counters = dict(self.counts)
        counters.update(
            link_sent=st.sent,
            link_coalesced=st.coalesced,
            link_ack_timeouts=st.ack_timeouts,
            link_errors=st.errors,
            link_connects=st.connects,
            link_robot_errors=st.robot_errors,
            link_wakes=st.wakes,
            link_sleeps=st.sleeps,
            # battery: millivolts, state 0 unread/unknown, 1 ok, 2 low, 3 critical
            battery_mv=int(round(max(0.0, st.battery_v) * 1000)),
            battery_state=BATTERY_STATES.index(st.battery_state) if st.battery_state in BATTERY_STATES else 0,
        )
        yaw = self.controller.yaw_offset if self.controller is not None else self._yaw
        if yaw is not None:
            # the administrator may store it in the fleet file (counters are non-negative
            # integers: millidegrees in [0, 360 000))
            counters["yaw_offset_mdeg"] = int(round(math.degrees(yaw) * 1000.0)) % 360_000
        return Telemetry(self.robot, self.gate.epoch or 0, counters, st.state)

    # -- data plane ---------------------------------------------------------------------------

    def _on_panorama(self, raw: bytes, ctl: ControlClient) -> None:
        """One data frame. Every check comes before any state moves (the sequence, the
        newest capture, the controller's history, the acknowledgement a duplicate gets): a
        frame refused for any reason leaves the worker as it found it, except that a late
        frame (stale or from the future) stops a moving robot, since stopping always wins."""
        recv_ns = self.clock()
        self.counts["received"] += 1
        try:
            msg = decode_panorama(raw, self.robot)
        except ProtocolError:
            self.counts["invalid_dropped"] += 1
            return
        if self.gate.settings is None or self.controller is None:
            self.counts["unconfigured_dropped"] += 1
            return
        verdict = self.seq.check(msg.epoch, msg.seq)
        if verdict == "duplicate":
            # The administrator re-sent a frame it has no answer for: answer again, do not act.
            self.counts["duplicates"] += 1
            if self._last_ack is not None:
                ctl.send(self._last_ack)
            return
        if verdict != "new":
            self.counts["epoch_dropped" if verdict == "epoch" else "out_of_sequence"] += 1
            return
        late = self.gate.timing(msg.capture_ns, recv_ns)
        if late is not None:
            self.counts["stale_dropped" if late == "stale" else "future_dropped"] += 1
            if self._moving:
                self._stop_robot()
                self.counts["stops"] += 1
            self._ack(ctl, msg, recv_ns, 0, 0, self.controller.hold(), STATE_DROPPED, late, remember=False)
            return
        if self.controller.params.anchor and msg.panorama.anchor is None:
            # wire-valid, but this model cannot use it (perceive would raise)
            self.counts["unusable_dropped"] += 1
            self._ack(ctl, msg, recv_ns, 0, 0, self.controller.hold(), STATE_DROPPED, "unusable", remember=False)
            return
        blocked = self._hold_reason(recv_ns, need_panorama=False)
        if blocked is not None:
            if blocked == "link":
                self.counts["link_blocked"] += 1
            if self._moving:
                self._stop_robot()
                self.counts["stops"] += 1
            self._reason = blocked
            self._ack(ctl, msg, recv_ns, 0, 0, self.controller.hold(), STATE_STOPPED, blocked, remember=False)
            return
        sent_deg = self.controller.last_bolt_deg
        try:
            cmd = self.controller.step(msg)
        except (InputError, ArithmeticError):
            # A wire-valid frame the model cannot digest (the decoder is strict, so none is
            # known): drop and count it, never end the worker. The step may have pushed into
            # the controller's history before failing; start that afresh.
            self.counts["model_errors"] += 1
            self.controller.reset()
            self._ack(ctl, msg, recv_ns, 0, 0, self.controller.hold(), STATE_DROPPED, "unusable", remember=False)
            return
        self.seq.commit(msg.seq)
        # Every rule was checked on arrival; a preempted step (a loaded host) can outlast
        # what was left of the frame's budget, the lease or the silence allowance, and a
        # command is not acted on if a rule holds by the time it would reach the link. The
        # frame is consumed (a re-send of it is a duplicate and gets this answer), but it
        # never counts as the newest panorama, and the controller forgets the step.
        done_ns = self.clock()
        if self.gate.expired(msg.capture_ns, recv_ns, done_ns):
            blocked, state = "stale", STATE_DROPPED
            self.counts["stale_dropped"] += 1
        else:
            blocked, state = self._hold_reason(done_ns, need_panorama=False), STATE_STOPPED
        if blocked is not None:
            self.controller.unsent(sent_deg)
            if self._moving:
                self._stop_robot()
                self.counts["stops"] += 1
            if state == STATE_STOPPED:
                self._reason = blocked
            self._ack(ctl, msg, recv_ns, 0, 0, self.controller.hold(), state, blocked)
            return
        self.gate.accepted(msg.capture_ns, recv_ns)
        self.counts["acted"] += 1
        queued = delivered = 0
        lockstep = self.gate.settings.clock == "lockstep"
        interval_ns = self.cfg.link.command_interval_s * NS
        paced_out = (
            lockstep
            and self._last_sent_scene_ns is not None
            and msg.scene_ns - self._last_sent_scene_ns < interval_ns - 1000
        )
        if paced_out:
            # Lockstep: the BOLT takes one command per interval of world time; this one would
            # have been replaced in the mailbox before the link was free.
            self.counts["paced_out"] += 1
        else:
            ticket = self.link.drive(cmd.heading_deg, cmd.speed)
            queued = self.clock()
            if self._urgency is not None:
                self._urgency.yielding()  # the command is in: the rest of the pass can wait
            self._moving = cmd.speed > 0
            self._last_sent_scene_ns = msg.scene_ns
            if lockstep:
                if self.link.wait_delivered(ticket, 2 * self.cfg.link.ack_timeout_s):
                    delivered = self.clock()
                else:
                    self.counts["undelivered"] += 1
        self._state = cmd.state
        self._reason = "calibrating" if cmd.state == STATE_CALIBRATING else "ok"
        self._ack(ctl, msg, recv_ns, queued, delivered, cmd, cmd.state, self._reason)

    def _ack(
        self,
        ctl: ControlClient,
        msg,
        recv_ns: int,
        queued: int,
        delivered: int,
        cmd: Command,
        state: int,
        reason: str,
        remember: bool = True,
    ) -> None:
        """Answer frame ``msg``; ``remember``: it was acted on, and is the answer a duplicate
        of it gets (the answer of a refused frame is not the answer of the sequence's last)."""
        ack = FrameAck(
            self.robot,
            msg.epoch,
            msg.seq,
            msg.capture_ns,
            recv_ns,
            queued,
            delivered,
            cmd.heading_deg,
            cmd.speed if state in (STATE_DRIVING, STATE_CALIBRATING) else 0,
            state,
            reason[:64],
        )
        if remember:
            self._last_ack = ack
        ctl.send(ack)

    # -- exit ---------------------------------------------------------------------------------

    def _exit(self, ctl: ControlClient) -> None:
        """Stop first, then say goodbye; the link's close stops again and disconnects."""
        self.gate.shutdown()
        ticket = self._stop_robot()
        delivered = self.link.wait_delivered(ticket, self.cfg.exit_stop_timeout_s)
        if self.gate.epoch is not None:
            ctl.send(StopAck(self.robot, self.gate.epoch, delivered))
        ctl.send(Bye(self.robot, "shutdown" if self._shutdown else "error"))
        log.log(
            logging.INFO if delivered else logging.WARNING,
            "robot %d: %s; final stop %s; %s",
            self.robot,
            "shutting down" if self._shutdown else "leaving on an error",
            "delivered" if delivered else "NOT confirmed delivered",
            ", ".join(f"{k} {v}" for k, v in self.counts.items() if v),
        )
