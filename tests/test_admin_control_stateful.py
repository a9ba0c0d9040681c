"""A stateful property test of the administrator's control server (:class:`administrator.hub.ControlServer`):
who it lets drive.

Hypothesis drives one real server (its ROUTER on ``inproc``, a made-up clock) and two scripted
workers (pyrobot's :class:`~pyrobot.bus.ControlClient` sockets sending real wire messages) with
random sequences of HELLOs (a new worker process, or the same one again), CONFIG
acknowledgements (of this epoch or another), heartbeats, goodbyes, the robot withheld and
granted again (``set_enabled``), STOPs of one robot or of all, and time passing. A small model
says what the server was told. Invariants, checked on every message a worker receives:

- an ENABLE (a lease to drive) goes only to a worker process that acknowledged this epoch's
  CONFIG, was heard within the silence budget, has not said goodbye, and whose robot is not
  withheld;
- a worker that said HELLO and has not acknowledged is sent CONFIG again every heartbeat
  interval while it is heard (so a lost acknowledgement is never a worker stuck unconfigured);
- every STOP reaches every worker the server knows, and a worker process that says HELLO
  after it (one restarted, or one that joins late) gets it with its CONFIG;
- a robot withheld stays withheld whichever worker process speaks for it.
"""

from __future__ import annotations

import itertools

import pytest
import zmq
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule, run_state_machine_as_test
from test_admin_control import Clock

from administrator.hub import ControlServer
from pyrobot.bus import ControlClient
from shared.loop_settings import LoopSettings
from shared.wire import Bye, Config, ConfigAck, Enable, Heartbeat, Hello, SocketSettings, Stop, decode_control

from loophelp import wait_for

NS = 1_000_000_000
MS = 1_000_000
EPOCH = 7
ROBOTS = (0, 1)
SOCK = SocketSettings(data_linger_ms=0, control_linger_ms=0)
SETTINGS = LoopSettings(heartbeat_ivl_s=0.1, liveness=5, enable_ivl_s=0.05, enable_lease_s=0.2)
DEADLINE_S = 10.0  # for a message to cross an inproc pipe: never a figure under test
_endpoints = itertools.count()


class ControlMachine(RuleBasedStateMachine):
    def __init__(self) -> None:
        super().__init__()
        self.ctx = zmq.Context()
        self.clock = Clock()
        self.server = ControlServer(
            self.ctx,
            f"inproc://control-stateful-{next(_endpoints)}",
            SETTINGS,
            SOCK,
            epoch=EPOCH,
            robots=set(ROBOTS),
            clock=self.clock,
        )
        self.clients = {r: ControlClient(self.ctx, self.server.endpoint, r, SOCK) for r in ROBOTS}
        self.sessions = itertools.count(100)
        # the model: per robot, what the server was told
        self.session = {r: None for r in ROBOTS}  # the worker process that said HELLO last
        self.acked = {r: False for r in ROBOTS}  # that process acknowledged this epoch's CONFIG
        self.heard_ns = {r: None for r in ROBOTS}  # when the server last handled one of its messages
        self.said_bye = {r: False for r in ROBOTS}
        self.withheld = {r: False for r in ROBOTS}
        self.config_ns = {r: None for r in ROBOTS}  # when it was last sent CONFIG
        self.stopped: set[int] = set()  # robots STOPped this epoch
        self.stops_got = {r: 0 for r in ROBOTS}

    def teardown(self) -> None:
        for c in self.clients.values():
            c.close()
        self.server.close()
        self.ctx.term()

    # -- plumbing ----------------------------------------------------------------------------------

    def handled(self, robot: int, condition) -> None:
        """Serve until the server has handled what ``robot`` just sent (``condition()``)."""
        self.serve()
        wait_for(condition, DEADLINE_S, f"robot {robot}'s message to be handled", between=self.serve)

    def serve(self) -> None:
        """One service at the current time, then every message the workers got, judged."""
        self.server.service(0.0)
        self.drain()

    def drain(self) -> None:
        """Judge what the workers got. Called before the model changes: a message is judged by
        what the server had been told when it sent it (a change that allows more is made to
        the model before the message that makes it is handled, one that allows less after)."""
        now = self.clock.ns
        for r, client in self.clients.items():
            while (raw := client.recv()) is not None:
                self.judge(r, decode_control(raw), now)

    def judge(self, robot: int, msg, now: int) -> None:
        if isinstance(msg, Enable):
            assert msg.epoch == EPOCH
            assert self.session[robot] is not None and self.acked[robot], f"a lease to robot {robot}, not configured"
            assert not self.said_bye[robot], f"a lease to robot {robot} after its goodbye"
            assert not self.withheld[robot], f"a lease to robot {robot}, withheld"
            silent = now - self.heard_ns[robot]
            assert silent <= self.server.silence_ns, f"a lease to robot {robot}, silent {silent / MS:.0f} ms"
        elif isinstance(msg, Config):
            assert msg.epoch == EPOCH
            self.config_ns[robot] = now
        elif isinstance(msg, Stop):
            self.stops_got[robot] += 1

    def record(self, robot: int):
        return self.server.workers.get(robot)

    # -- what the workers do -----------------------------------------------------------------------

    @rule(robot=st.sampled_from(ROBOTS), new_process=st.booleans())
    def hello(self, robot: int, new_process: bool) -> None:
        self.drain()
        fresh = new_process or self.session[robot] is None or self.said_bye[robot]
        session = next(self.sessions) if fresh else self.session[robot]
        now = self.clock.ns
        self.heard_ns[robot] = now
        stops = self.stops_got[robot]
        self.clients[robot].send(Hello(robot, 4000 + robot, "host", session, now))
        self.handled(robot, lambda: (rec := self.record(robot)) is not None and rec.last_heard_ns == now)
        if robot in self.stopped:  # a STOP of this epoch with the CONFIG, whenever the process started
            assert self.stops_got[robot] > stops, f"robot {robot} was STOPped; its worker's HELLO got no STOP"
        if fresh:  # a new process: it has acknowledged nothing (a change that allows less: after)
            self.session[robot] = session
            self.acked[robot] = False
            self.said_bye[robot] = False

    @precondition(lambda self: any(s is not None for s in self.session.values()))
    @rule(robot=st.sampled_from(ROBOTS), this_epoch=st.booleans())
    def config_ack(self, robot: int, this_epoch: bool) -> None:
        if self.session[robot] is None or self.said_bye[robot]:
            return
        rec = self.record(robot)
        if rec.state not in ("hello", "ready", "lost"):
            return
        self.drain()
        if this_epoch:  # allows more: the model knows before the server handles it
            self.acked[robot] = True
        self.send_heard(robot, ConfigAck(robot, EPOCH if this_epoch else EPOCH - 1, self.session[robot]))

    @precondition(lambda self: any(s is not None for s in self.session.values()))
    @rule(robot=st.sampled_from(ROBOTS), this_epoch=st.booleans())
    def heartbeat(self, robot: int, this_epoch: bool) -> None:
        if self.session[robot] is None or self.said_bye[robot]:
            return
        epoch = EPOCH if this_epoch else EPOCH - 1
        self.send_heard(robot, Heartbeat(robot, epoch, self.clock.ns, 1, "ok" if this_epoch else "unconfigured"))

    @precondition(lambda self: any(s is not None for s in self.session.values()))
    @rule(robot=st.sampled_from(ROBOTS))
    def bye(self, robot: int) -> None:
        if self.session[robot] is None or self.said_bye[robot]:
            return
        self.send_heard(robot, Bye(robot, "shutdown"))
        self.said_bye[robot] = True  # allows less: after the server handled it

    def send_heard(self, robot: int, msg) -> None:
        self.drain()
        now = self.clock.ns
        self.clients[robot].send(msg)
        self.heard_ns[robot] = now
        self.handled(robot, lambda: self.record(robot).last_heard_ns == now)

    # -- what the administrator and time do ----------------------------------------------------------

    @rule(robot=st.sampled_from(ROBOTS), enabled=st.booleans())
    def set_enabled(self, robot: int, enabled: bool) -> None:
        self.drain()
        self.server.set_enabled(robot, enabled)
        self.withheld[robot] = not enabled  # for the robot, known to the server yet or not

    @rule(only=st.sampled_from([None, *ROBOTS]))
    def stop(self, only: int | None) -> None:
        targets = ROBOTS if only is None else (only,)
        known = [r for r in targets if r in self.server.workers]
        before = dict(self.stops_got)
        self.drain()
        self.server.stop(None if only is None else [only])
        self.stopped.update(targets)
        wait_for(
            lambda: all(self.stops_got[r] > before[r] for r in known),
            DEADLINE_S,
            f"STOP to reach {known}",
            between=self.serve,
        )

    @rule(ms=st.integers(1, 150))
    def advance(self, ms: int) -> None:
        # steps under the silence budget: a longer gap is the server's own stall, another machine
        self.clock.ns += ms * MS
        self.serve()

    # -- invariants ----------------------------------------------------------------------------------

    @invariant()
    def an_unacknowledged_worker_keeps_being_configured(self) -> None:
        now = self.clock.ns
        for r in ROBOTS:
            if self.session[r] is None or self.acked[r] or self.said_bye[r]:
                continue
            if now - self.heard_ns[r] > self.server.silence_ns:
                continue  # silent: it is not owed anything until it speaks again
            last = self.config_ns[r]
            assert last is not None and now - last <= int(SETTINGS.heartbeat_ivl_s * NS) + 150 * MS, (
                f"robot {r} said HELLO, has not acknowledged, is heard, and was last sent CONFIG at {last} "
                f"(now {now}; server state {self.record(r).state})"
            )


MACHINE_SETTINGS = dict(deadline=None, stateful_step_count=40, suppress_health_check=[HealthCheck.too_slow])


def test_control_server_state_machine() -> None:
    run_state_machine_as_test(ControlMachine, settings=settings(max_examples=60, **MACHINE_SETTINGS))


@pytest.mark.slow
def test_control_server_state_machine_long() -> None:
    run_state_machine_as_test(ControlMachine, settings=settings(max_examples=2000, **MACHINE_SETTINGS))


def run_steps(*steps) -> None:
    """One of the sequences the machine found, replayed (each step a method name and its arguments),
    with the invariants checked after every step as the machine does."""
    machine = ControlMachine()
    try:
        for name, kw in steps:
            getattr(machine, name)(**kw)
            machine.an_unacknowledged_worker_keeps_being_configured()
    finally:
        machine.teardown()


def test_a_withheld_robot_stays_withheld_when_its_worker_restarts() -> None:
    run_steps(
        ("hello", dict(robot=0, new_process=False)),
        ("config_ack", dict(robot=0, this_epoch=True)),
        ("set_enabled", dict(robot=0, enabled=False)),
        ("hello", dict(robot=0, new_process=True)),  # a new worker process: a new record
        ("config_ack", dict(robot=0, this_epoch=True)),
        ("advance", dict(ms=60)),  # an enable interval: no lease may go to robot 0
        ("advance", dict(ms=60)),
    )


def test_a_worker_lost_before_it_acknowledged_is_still_configured_and_gets_no_lease() -> None:
    run_steps(
        ("hello", dict(robot=0, new_process=False)),
        *[("advance", dict(ms=150))] * 4,  # silent past the 0.5 s budget: lost
        ("config_ack", dict(robot=0, this_epoch=False)),  # heard again, still not configured
        ("advance", dict(ms=50)),
        ("heartbeat", dict(robot=0, this_epoch=False)),
        ("advance", dict(ms=150)),
        ("heartbeat", dict(robot=0, this_epoch=False)),
        ("advance", dict(ms=150)),
    )


def test_a_worker_that_says_hello_after_a_stop_gets_the_stop() -> None:
    run_steps(
        ("hello", dict(robot=0, new_process=False)),
        ("stop", dict(only=None)),
        ("hello", dict(robot=1, new_process=False)),  # joins late
        ("hello", dict(robot=0, new_process=True)),  # restarted
        ("stop", dict(only=1)),
        ("hello", dict(robot=1, new_process=True)),
    )
