"""A stateful property test of the robot link's mailbox and sender (:class:`pyrobot.link.SpheroLink`).

Hypothesis drives one real link, with spherov2's BOLT client on bleak's real front end (and,
in :class:`RelayLinkMachine`, on spherov2's TCP adapter through the project's relay), against
an emulated BOLT (:mod:`sim.world.bleak_backend`, packets as the firmware answers them) with
random sequences of drive commands, stops, the robot falling silent (it receives nothing and
answers nothing) and coming back, its side dropping the link, the robot going out of range
(dropped and not found; the link noticing it or not) and coming back, the robot falling asleep
(with its did-sleep notification, or with it lost), settling (a healthy robot, time for the
newest command to arrive), a close, and commands after it. Both kinds of BOLT: one that stops
when its link drops and one that rolls on. What the robot executed is recorded packet by packet
on the emulated BOLT. Invariants:

- **never backwards**: the commands the robot executed are, in order, commands the link was
  given, never an older one after a newer (a resent command repeats the newest executed, or
  one not yet superseded): a drive posted before a stop is never executed after it;
- **acknowledged means executed**: the link's delivered ticket is a command the robot executed;
- **latest wins and arrives**: once the robot answers again and nothing new is posted, the
  newest command is delivered (within a liveness deadline, not a timing test) and is the
  last the robot received, a stop included;
- **closing stops**: after ``close()`` with the robot in range (the link up, or down and
  reconnecting) the robot's last command is a stop and it stands still; nothing posted after
  the close reaches it.

Nothing here asserts on a duration: a loaded machine only adds resends, which the invariants
allow; so the module is not a ``rig`` module, and runs beside the others.
"""

from __future__ import annotations

import tempfile
import threading
import time

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import (
    RuleBasedStateMachine,
    initialize,
    invariant,
    precondition,
    rule,
    run_state_machine_as_test,
)
from test_relay import RunningRelay

from pyrobot.link import LinkConfig, SpheroLink
from sim.world.bleak_backend import EmulatedRadio
from sim.world.bolt import COMMANDS, EmulatedBolt
from sim.world.packets import ERR_SUCCESS

from loophelp import wait_for

DRIVE = next(key for key, (name, _) in COMMANDS.items() if name == "drive_with_heading")
LIVENESS_S = 20.0  # a deadline for what must happen, never a figure under test


class RecordingBolt(EmulatedBolt):
    """An emulated BOLT that keeps every drive command it executed, in order."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.executed: list[tuple[int, int]] = []

    def _execute(self, pkt, now_ns):
        err, payload = super()._execute(pkt, now_ns)
        if (pkt.did, pkt.cid) == DRIVE and err == ERR_SUCCESS:
            self.executed.append((self.last_received.heading_deg, self.last_received.speed))
        return err, payload


class LinkMachine(RuleBasedStateMachine):
    """The robot link on bleak (the worker's own adapter)."""

    # a stop the link was not given (the relay's, when a client is gone) is allowed: a stop
    # is always safe; the direct link sends only what it is given
    foreign_stops = False

    def __init__(self, close_timeout_s: float = LIVENESS_S) -> None:
        super().__init__()
        self.bolt = RecordingBolt(0, "SB-E000", "EM:00:00:00:00:00", 0, 0)
        self.radio = EmulatedRadio([self.bolt])
        timing = dict(
            name="SB-E000",
            ack_timeout_s=0.2,
            max_ack_timeouts=2,
            backoff_initial_s=0.02,
            backoff_max_s=0.1,
            connect_timeout_s=5.0,
            scan_timeout_s=2.0,
            command_interval_s=0.0,
            close_timeout_s=close_timeout_s,
        )
        self.link = self.open_link(timing)
        self.link.connect(timeout_s=LIVENESS_S)
        # what the link was given, ticket -> (heading, speed); ticket 0: nothing yet
        self.posted: dict[int, tuple[int, int]] = {}
        self.newest = 0
        self.drives = 0
        self.heading = 0  # the link's last heading: a stop keeps it
        self.muted = False
        self.in_range = True
        self.closed = False

    @initialize(stop_on_disconnect=st.booleans())
    def robot_kind(self, stop_on_disconnect: bool) -> None:
        # whether a BOLT stops when its link drops is not known: both kinds
        self.radio.stop_on_disconnect = stop_on_disconnect

    def open_link(self, timing: dict) -> SpheroLink:
        config = LinkConfig(transport="bleak", bt_adapter=f"hci-stateful-{id(self)}", **timing)
        return SpheroLink(config, bleak_backends=self.radio.backends)

    def teardown(self) -> None:
        if not self.closed:
            if not self.in_range:
                self.back_in_range()
            self.unmute()
            self.link.close()

    # -- what the robot did, read under the radio's lock -------------------------------------------

    def executed(self) -> list[tuple[int, int]]:
        with self.radio.lock:
            return list(self.bolt.executed)

    def tickets_of(self, executed: list[tuple[int, int]]) -> list[int]:
        """The earliest non-decreasing tickets whose commands are ``executed``; raises if none."""
        tickets, floor = [], 1
        by_command: dict[tuple[int, int], list[int]] = {}
        for t in sorted(self.posted):
            by_command.setdefault(self.posted[t], []).append(t)
        for command in executed:
            later = [t for t in by_command.get(command, []) if t >= floor]
            if not later and self.foreign_stops and command[1] == 0:
                continue
            assert later, f"executed {command} after ticket {floor}: posted {self.posted}, executed {executed}"
            floor = later[0]
            tickets.append(floor)
        return tickets

    # -- what the worker does ----------------------------------------------------------------------

    @precondition(lambda self: not self.closed and self.drives < 300)
    @rule(speed=st.integers(1, 255))
    def drive(self, speed: int) -> None:
        self.drives += 1
        heading = self.drives  # every drive its own heading: the robot's log names the ticket
        ticket = self.link.drive(heading, speed)
        assert ticket == self.newest + 1
        self.newest = ticket
        self.posted[ticket] = (heading, speed)
        self.heading = heading

    @precondition(lambda self: not self.closed)
    @rule()
    def stop(self) -> None:
        ticket = self.link.stop()
        assert ticket == self.newest + 1
        self.newest = ticket
        self.posted[ticket] = (self.heading, 0)

    # -- what the robot and the radio do ---------------------------------------------------------

    @precondition(lambda self: not self.closed and not self.muted)
    @rule()
    def mute(self) -> None:
        with self.radio.lock:
            self.bolt.muted = True
        self.muted = True

    @precondition(lambda self: self.muted)
    @rule()
    def unmute(self) -> None:
        with self.radio.lock:
            self.bolt.muted = False
        self.muted = False

    @precondition(lambda self: not self.closed and self.in_range)
    @rule()
    def drop(self) -> None:
        self.radio.drop(self.bolt.address)

    @precondition(lambda self: self.in_range)
    @rule(noticed=st.booleans())
    def out_of_range(self, noticed: bool) -> None:
        """The robot's link drops and it cannot be found or reached; with ``noticed``, a
        command makes the link find out before anything else happens."""
        with self.radio.lock:
            self.radio.drop(self.bolt.address)
            del self.radio.bolts[self.bolt.address]
        self.in_range = False
        if noticed and not self.closed:
            self.drive(7)
            wait_for(lambda: self.link.stats().state != "up", LIVENESS_S, "the link to notice the drop")

    @precondition(lambda self: not self.in_range)
    @rule()
    def back_in_range(self) -> None:
        with self.radio.lock:
            self.radio.bolts[self.bolt.address] = self.bolt
        self.in_range = True

    @precondition(lambda self: not self.closed)
    @rule(notified=st.booleans())
    def fall_asleep(self, notified: bool) -> None:
        with self.radio.lock:
            if self.bolt.connected and self.bolt.awake:
                self.bolt.fall_asleep(self.radio.clock_ns())
                if not notified:
                    self.bolt.tick(self.radio.clock_ns())  # the did-sleep notification lost

    @precondition(lambda self: not self.closed and self.newest > 0 and self.in_range)
    @rule()
    def settle(self) -> None:
        """A healthy robot and nothing new: the newest command arrives and is the last received."""
        self.unmute()
        assert self.link.wait_delivered(self.newest, LIVENESS_S), (self.newest, self.link.stats())
        assert self.executed()[-1] == self.posted[self.newest]
        with self.radio.lock:
            holding = self.bolt.last_received
        assert (holding.heading_deg, holding.speed) == self.posted[self.newest]

    @precondition(lambda self: not self.closed and self.in_range)
    @rule()
    def close(self) -> None:
        """Closing a robot in range stops it (out of range, a close can only give up after
        its timeout: :func:`test_a_close_out_of_range_gives_up_and_sends_nothing_later`)."""
        self.unmute()
        self.link.close()
        self.closed = True
        after = self.executed()
        self.posted[self.newest + 1] = (self.heading, 0)
        self.newest += 1
        self.tickets_of(after)
        self.at_close = after
        # the close posted its stop and waited for it, through a reconnect if need be: the
        # robot's last command is a stop, and it stands still
        assert after and after[-1][1] == 0, (after, self.link.stats())
        with self.radio.lock:
            standing = self.bolt.apply_due(self.radio.clock_ns()).speed
        assert standing == 0

    @precondition(lambda self: self.closed)
    @rule(speed=st.integers(1, 255), stop=st.booleans())
    def after_close(self, speed: int, stop: bool) -> None:
        """Nothing posted after the close reaches the robot."""
        if stop:
            self.link.stop()
        else:
            self.link.drive(self.heading, speed)
        assert self.link.wait_delivered(self.newest + 1, 0.0) is False
        self.nothing_since_close()

    def nothing_since_close(self) -> None:
        later = self.executed()[len(self.at_close) :]
        assert self.executed()[: len(self.at_close)] == self.at_close
        assert all(self.foreign_stops and speed == 0 for _, speed in later), later

    # -- invariants --------------------------------------------------------------------------------

    @invariant()
    def never_backwards(self) -> None:
        self.tickets_of(self.executed())

    @invariant()
    def acknowledged_means_executed(self) -> None:
        delivered = self.link.delivered_ticket
        if delivered > 0:
            assert self.posted.get(delivered) in self.executed(), (delivered, self.posted, self.executed())


MACHINE_SETTINGS = dict(deadline=None, stateful_step_count=20, suppress_health_check=[HealthCheck.too_slow])


class RelayLinkMachine(LinkMachine):
    """The same link over TCP to the project's relay (``flock relay``, :mod:`pyrobot.relay`)
    in front of the emulated BOLT: spherov2's ``TCPAdapter`` on the worker's side, bleak's
    front end on the relay's. The relay stops a robot whose client is gone (a dropped or
    closed link), so a stop the link was not given may appear."""

    foreign_stops = True

    def open_link(self, timing: dict) -> SpheroLink:
        self.lock_dir = tempfile.TemporaryDirectory()
        self.relay = RunningRelay(self.radio, self.lock_dir.name).__enter__()
        config = LinkConfig(
            transport="tcp", tcp_host="127.0.0.1", tcp_port=self.relay.port, bt_adapter=f"client-{id(self)}", **timing
        )
        return SpheroLink(config)

    def teardown(self) -> None:
        try:
            super().teardown()
        finally:
            self.relay.__exit__(None, None, None)
            self.lock_dir.cleanup()


def test_link_state_machine() -> None:
    run_state_machine_as_test(LinkMachine, settings=settings(max_examples=25, **MACHINE_SETTINGS))


# spherov2's TCPAdapter's reading thread dies with its connection when the relay drops it: expected
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_link_state_machine_through_the_relay() -> None:
    run_state_machine_as_test(RelayLinkMachine, settings=settings(max_examples=15, **MACHINE_SETTINGS))


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
@pytest.mark.parametrize("machine", [LinkMachine, RelayLinkMachine], ids=["bleak", "relay"])
def test_link_state_machine_long(machine) -> None:
    run_state_machine_as_test(machine, settings=settings(max_examples=400, **MACHINE_SETTINGS))


def test_the_recorder_sees_what_spherov2_sends() -> None:
    """The recorder itself: a drive and a stop through the real client, in order (so the
    invariants above are not vacuous)."""
    machine = LinkMachine()
    try:
        machine.drive(40)
        machine.settle()
        machine.stop()
        machine.settle()
        assert machine.executed()[-2:] == [(1, 40), (1, 0)]
        machine.posted[1] = (1, 41)  # as if the robot had executed a command it was never given
        with pytest.raises(AssertionError, match="executed"):
            machine.never_backwards()
    finally:
        machine.teardown()


def test_a_close_while_the_link_reconnects_still_stops_the_robot() -> None:
    """Found by the machine above: the link dropped, noticed it and was reconnecting when it was
    closed; the robot was back in range. The close must still deliver its stop, for a BOLT that
    keeps rolling its last command when its link drops."""
    machine = LinkMachine()
    try:
        machine.robot_kind(stop_on_disconnect=False)
        machine.drive(50)
        machine.settle()
        machine.out_of_range(noticed=True)
        assert machine.link.stats().state != "up"
        machine.back_in_range()
        machine.close()  # asserts the robot's last command is a stop and it stands still
        assert machine.executed()[-1] == (2, 0)
    finally:
        machine.teardown()


def test_a_close_out_of_range_gives_up_and_sends_nothing_later() -> None:
    """A robot that cannot be reached when its link closes: the close gives up after its
    timeout (nothing else can stop that robot), and when the robot comes back nothing reaches it."""
    machine = LinkMachine(close_timeout_s=0.3)
    try:
        machine.robot_kind(stop_on_disconnect=True)
        machine.drive(30)
        machine.settle()
        machine.out_of_range(noticed=True)
        machine.link.close()
        machine.closed = True
        executed = machine.executed()
        assert executed[-1] == (1, 30)  # the stop never arrived: the robot dropped out while driving
        machine.back_in_range()
        machine.link.drive(5, 40)
        machine.link.stop()
        deadline = time.monotonic() + 1.0
        machine.at_close = executed
        while time.monotonic() < deadline:  # a second in which a live sender would have sent
            machine.nothing_since_close()
            time.sleep(0.05)
        with machine.radio.lock:
            assert not machine.bolt.connected
    finally:
        machine.teardown()


def test_a_link_that_starts_closing_during_a_long_backoff_retries_at_once() -> None:
    """The other half of the close through a reconnect: a backoff grown long (here 600 s) is
    cut to ``backoff_initial_s`` once the link is closing, also when the close comes while it
    waits, so the stop is not held behind it (the deadline is far below the grown backoff)."""
    config = LinkConfig(transport="bleak", name="SB-E000", backoff_initial_s=0.01, backoff_max_s=600.0)
    link = SpheroLink(config, bleak_backends=EmulatedRadio([]).backends)
    results: list[bool] = []
    waiter = threading.Thread(target=lambda: results.append(link._back_off(time.monotonic(), 600.0, OSError("down"))))
    waiter.start()
    with link._cond:
        link._closing = True  # what close() sets first
    waiter.join(LIVENESS_S)
    assert results == [False]  # not cancelled: try to connect again, the stop is owed
    link._cancel.set()
    assert link._back_off(time.monotonic(), 600.0, OSError("down")) is True  # cancelled: give up
