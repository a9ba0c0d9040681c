"""The administrator's control plane judged on its own time, with a fake clock: a process that
was itself stalled does not blame its peers, the budget follows the silences the machine
shows, a peer that keeps flapping is reported early, and host events carry no worker.

The transport is ``inproc`` so that a message sent by a test client is in the ROUTER's queue
when ``send`` returns (no I/O thread in between): with a fake clock nothing here depends on
real timing.
"""

from __future__ import annotations

import itertools

import pytest
import zmq

from administrator.hub import NS, ControlServer
from shared.loop_settings import LoopSettings
from shared.wire import (
    Config,
    ConfigAck,
    Enable,
    Heartbeat,
    Hello,
    HostStatus,
    SocketSettings,
    decode_control,
    encode_control,
    host_routing_id,
    routing_id,
)

SOCK = SocketSettings(data_linger_ms=0, control_linger_ms=0)
SETTINGS = LoopSettings(clock="realtime", frame_period_s=0.05)  # silence budget 4 x 50 ms
MS = 1_000_000
_eps = itertools.count()


class Clock:
    def __init__(self) -> None:
        self.ns = 10 * NS

    def __call__(self) -> int:
        return self.ns

    def advance(self, s: float) -> None:
        self.ns += int(s * NS)


class Peer:
    """A worker's control DEALER speaking for ``robot``, on the fake clock's time."""

    def __init__(self, ctx: zmq.Context, endpoint: str, robot: int, clock: Clock) -> None:
        self.robot, self.clock = robot, clock
        self.sock = ctx.socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.ROUTING_ID, routing_id(robot))
        self.sock.connect(endpoint)
        self.session = 1000 + robot

    def send(self, msg) -> None:
        self.sock.send(encode_control(msg))

    def hello(self) -> None:
        self.send(Hello(self.robot, 4_000_000 + self.robot, "fake-host", self.session, self.clock()))

    def heartbeat(self, epoch: int, reason: str = "ok") -> None:
        self.send(Heartbeat(self.robot, epoch, self.clock(), 2, reason))

    def inbox(self) -> list:
        out = []
        while self.sock.poll(0):
            out.append(decode_control(self.sock.recv(), (Config, Enable, Heartbeat)))
        return out


@pytest.fixture
def plane():
    ctx = zmq.Context()
    clock = Clock()
    made = []

    def make(robots=(0, 1), ack=True, **kw):
        server = ControlServer(
            ctx, f"inproc://control-{next(_eps)}", SETTINGS, SOCK, epoch=7, robots=robots, clock=clock, **kw
        )
        peers = {r: Peer(ctx, server.endpoint, r, clock) for r in robots}
        made.append((server, peers))
        for p in peers.values():
            p.hello()
        server.service(0.0)
        if not ack:
            return server, peers, clock
        for p in peers.values():
            assert any(isinstance(m, Config) for m in p.inbox())
            p.send(ConfigAck(p.robot, 7, p.session))
        events = server.service(0.0)
        assert {e.robot for e in events if e.kind == "joined"} == set(robots)
        return server, peers, clock

    yield make
    for server, peers in made:
        for p in peers.values():
            p.sock.close(0)
        server.close()
    ctx.term()


def serve_for(
    server: ControlServer, peers: dict, clock: Clock, seconds: float, step_s: float = 0.05, talking=None
) -> list:
    """``seconds`` of fake time in ``step_s`` steps: the ``talking`` peers (default all) send a
    heartbeat each step, and the server is served once per step."""
    events = []
    talking = peers.keys() if talking is None else talking
    for _ in range(round(seconds / step_s)):
        clock.advance(step_s)
        for r in talking:
            peers[r].heartbeat(7)
        events += server.service(0.0)
    return events


def test_a_stalled_administrator_does_not_blame_its_peers(plane) -> None:
    server, peers, clock = plane()
    assert serve_for(server, peers, clock, 1.0) == []
    assert all(w.state == "ready" for w in server.workers.values())
    # The administrator is stopped for 2 s; its workers go on talking into its queue.
    for _ in range(40):
        clock.advance(0.05)
        for p in peers.values():
            p.heartbeat(7)
    events = server.service(0.0)
    assert [e for e in events if e.kind == "lost"] == []
    assert server.stalls == 1
    assert all(w.state == "ready" for w in server.workers.values())
    # at once after the wake: heartbeats and fresh leases, so the robots drive again
    for p in peers.values():
        kinds = {type(m) for m in p.inbox()}
        assert Enable in kinds and Heartbeat in kinds
    # and the stall did not lengthen anyone's budget: it was a fault, not the machine's pace
    assert server.silence_ns == int(SETTINGS.silence_s * NS)


def test_a_freeze_while_the_queue_is_read_blames_nobody(plane) -> None:
    """The administrator is stopped for 2 s half-way through a service, while it reads its
    queue (a full suite's frozen-administrator test: a worker whose connection dropped during
    the freeze was lost at the wake): the silence it slept through is its own."""
    server, peers, clock = plane()
    serve_for(server, peers, clock, 0.5)
    handle = server._handle

    def frozen_once(frames, events):
        server._handle = handle
        clock.advance(2.0)  # SIGSTOP, then SIGCONT, inside the drain
        handle(frames, events)

    server._handle = frozen_once
    peers[0].heartbeat(7)  # robot 1's connection went with the freeze: nothing of it queued
    events = server.service(0.0)
    assert [e for e in events if e.kind == "lost"] == []
    assert server.stalls == 1
    # the grace counts from the wake, as after any stall
    grace_s = SETTINGS.silence_s + (SOCK.reconnect_ivl_max_ms + SOCK.heartbeat_ivl_ms) / 1000
    assert [e for e in serve_for(server, peers, clock, grace_s - 0.05, talking=[0]) if e.kind == "lost"] == []
    late = serve_for(server, peers, clock, 0.2, talking=[0])
    assert [(e.kind, e.robot) for e in late if e.kind == "lost"] == [("lost", 1)]


def test_after_a_stall_a_silent_peer_gets_a_grace_counted_from_the_wake(plane) -> None:
    server, peers, clock = plane()
    serve_for(server, peers, clock, 0.5)
    # robot 1 died just before the administrator stalled; robot 0 keeps talking
    for _ in range(40):
        clock.advance(0.05)
        peers[0].heartbeat(7)
    assert [e for e in server.service(0.0) if e.kind == "lost"] == []
    # its grace: the budget, plus the time a peer takes to reconnect (both ends' ZMTP
    # heartbeats timed out during the stall)
    grace_s = SETTINGS.silence_s + (SOCK.reconnect_ivl_max_ms + SOCK.heartbeat_ivl_ms) / 1000
    early = serve_for(server, peers, clock, grace_s - 0.05, talking=[0])
    assert [e for e in early if e.kind == "lost"] == []
    late = serve_for(server, peers, clock, 0.2, talking=[0])
    assert [(e.kind, e.robot) for e in late if e.kind == "lost"] == [("lost", 1)]
    assert server.workers[0].state == "ready"


def test_a_peer_that_came_back_lengthens_the_budget_and_the_workers_are_told(plane) -> None:
    server, peers, clock = plane()
    serve_for(server, peers, clock, 0.5)
    # robot 1 is starved for 300 ms (a loaded machine): lost, then back
    events = serve_for(server, peers, clock, 0.3, talking=[0])
    assert [(e.kind, e.robot) for e in events] == [("lost", 1)]
    events = serve_for(server, peers, clock, 0.05)
    assert [(e.kind, e.robot) for e in events] == [("returned", 1)]
    assert server.silence_ns >= int(1.5 * 0.3 * NS)
    assert server.settings_sent.silence_s * NS >= server.silence_ns
    configs = [m for m in peers[0].inbox() if isinstance(m, Config)]
    assert configs and configs[-1].epoch == 7 and configs[-1].settings.liveness > SETTINGS.liveness
    # the same starvation again is now within the budget
    events = serve_for(server, peers, clock, 0.3, talking=[0])
    assert [e for e in events if e.kind == "lost"] == []


def test_a_flapping_peer_is_reported_early_with_its_silences(plane) -> None:
    # a cap at the configured budget: nothing may lengthen it, so the flapping goes on
    server, peers, clock = plane(silence_cap_s=SETTINGS.silence_s)
    serve_for(server, peers, clock, 0.5)
    reports = []
    for _cycle in range(3):
        serve_for(server, peers, clock, 0.3, talking=[0])
        peers[1].heartbeat(7, "admin-silent")
        reports += [e for e in serve_for(server, peers, clock, 0.1) if e.kind == "flapping"]
    assert len(reports) == 1 and reports[0].robot == 1
    detail = reports[0].detail
    assert "robot 1" in detail and "3 times" in detail and "budget of 200 ms" in detail
    assert "admin-silent" in detail


def test_host_reports_carry_no_worker_and_strangers_are_not_remembered(plane) -> None:
    server, peers, clock = plane(hosts=["cam"])
    ctx = server.sock.context  # inproc: the server's own context
    agents = {}
    for name in ("cam", "x"):
        s = ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.ROUTING_ID, host_routing_id(name))
        s.connect(server.endpoint)
        s.send(encode_control(HostStatus(name, clock(), {"0": 0}, {"0": 0})))
        agents[name] = s
    try:
        events = server.service(0.0)
        ups = [e for e in events if e.kind == "host-up"]
        assert [e.host for e in ups] == ["cam"] and ups[0].worker is None and ups[0].pid is None
        assert set(server.hosts) == {"cam"} and server.refused == 1
    finally:
        for s in agents.values():
            s.close(0)


def test_a_caller_slower_than_the_budget_every_time_still_judges_its_peers(plane) -> None:
    server, peers, clock = plane()
    serve_for(server, peers, clock, 0.5)
    # every service comes 250 ms after the last (a budget of 200 ms): each gap is a stall,
    # but only the first opens a grace; robot 1 has died, robot 0 talks
    events = serve_for(server, peers, clock, 3.0, step_s=0.25, talking=[0])
    assert [(e.kind, e.robot) for e in events if e.kind == "lost"] == [("lost", 1)]
    assert server.stalls >= 10


def test_after_a_freeze_a_worker_that_reconnected_is_heard_again(plane) -> None:
    """Over TCP: a worker whose connection timed out while this process was frozen
    reconnects with its routing id while the old connection's pipe may still hold it here;
    libzmq refuses the new connection for good (shown first, as the control). A thawed
    server (the fake clock jumped 2 s while hardly any CPU time passed) rebinds, so the
    worker's next connection is a fresh one."""
    import time

    ctx = zmq.Context()
    clock = Clock()
    server = ControlServer(ctx, "tcp://127.0.0.1:*", SETTINGS, SOCK, epoch=7, robots=[1], clock=clock)
    socks = []

    def dealer() -> zmq.Socket:
        s = ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.ROUTING_ID, routing_id(1))
        s.setsockopt(zmq.RECONNECT_IVL, 20)
        s.connect(server.endpoint)
        socks.append(s)
        return s

    def answered(s: zmq.Socket, seconds: float) -> bool:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            s.send(encode_control(Hello(1, 1, "h", 5, clock())), zmq.NOBLOCK)
            server.service(0.0)
            if s.poll(20):
                return True
        return False

    try:
        old = dealer()
        assert answered(old, 10)
        new = dealer()  # the worker's new connection, the old one still up here
        assert not answered(new, 0.5)  # refused: the routing id is taken
        old.close(0)
        assert not answered(new, 0.5)  # and still, for good, once the old one is gone
        clock.advance(2.0)  # frozen: 2 s of wall time, no CPU time
        server.service(0.0)
        assert server.stalls == 1 and server.rebinds == 1
        assert answered(new, 10)  # it reconnected to the fresh socket and is heard
    finally:
        for s in socks:
            s.close(0)
        server.close()
        ctx.term()


def test_a_lost_config_ack_is_answered_with_config_until_one_arrives(plane) -> None:
    # The worker took CONFIG, but its ConfigAck never arrived (a rebind dropped the connection
    # it was queued on): it holds this epoch's settings, says HELLO no more, and heartbeats
    # "no-enable". The administrator configures it again at every heartbeat until it answers.
    server, peers, clock = plane(robots=(0,), ack=False)
    peer = peers[0]
    first = peer.inbox()
    assert first and all(isinstance(m, Config) for m in first)
    for _ in range(3):
        serve_for(server, peers, clock, SETTINGS.heartbeat_ivl_s)
        got = peer.inbox()
        assert any(isinstance(m, Config) and m.epoch == 7 for m in got), got
        assert not any(isinstance(m, Enable) for m in got)  # no lease to a worker not yet joined
        assert server.workers[0].state == "hello"
    peer.send(ConfigAck(0, 7, peer.session))
    assert [e.kind for e in server.service(0.0)] == ["joined"]
    peer.inbox()
    serve_for(server, peers, clock, max(SETTINGS.heartbeat_ivl_s, SETTINGS.enable_ivl_s) + 0.05)
    got = peer.inbox()
    assert any(isinstance(m, Enable) for m in got) and not any(isinstance(m, Config) for m in got)
