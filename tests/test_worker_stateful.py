"""A stateful property test of the worker's frame acceptance and stop rules (issue 17).

Hypothesis drives one real :class:`~pyrobot.worker.Worker` (its control and data handlers and
its stop rules, called as its loop calls them; a recording robot link and a made-up clock,
see :class:`test_worker_data_plane.Bench`) with random sequences of genuine, stale,
future-stamped, replayed, wrong-epoch, anchorless, mutated, truncated and oversized frames
(real wire bytes from the project's encoder), a model step that takes long, heartbeats, enable leases, STOPs, CONFIGs of the
same or a new epoch, control stamps from the future, the robot link going down and up, its
battery going critical, and time passing.

A small model of the administrator's side says which frames are ACCEPTABLE: they decode, are
for the configured epoch, newer than the last acceptable one, no older than the staleness
budget and not stamped later than their arrival beyond the skew, carry the anchor the model
needs, and arrive while the robot may drive (configured, not stopped, heard from within the
silence budget, under a live lease, link up, battery not critical). An acceptable frame still
within its budget, its lease and the silence allowance when the model's step ends is acted on;
one that went stale during the step is consumed (its sequence number is used) but never moves
the robot. Invariants:

- the robot is never commanded to move by a frame that is not acceptable;
- while it is told to move, the newest acceptable frame is within its budget (counted from
  its arrival at the latest), the lease is live, the administrator was heard within the
  silence budget, no STOP holds and the link is up; when one of those runs out while nothing
  arrives, the stop is issued at once (within 2 ns of the limit on the made-up clock);
- after a run of genuine frames with live leases and heartbeats (and a new epoch if a STOP
  holds) it always drives again.
"""

from __future__ import annotations

import math

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule
from test_worker_data_plane import MS, ROBOT, Bench

from pyrobot.rules import NS
from shared.errors import ProtocolError
from shared.wire import MAX_DATA_BYTES, STATE_DRIVING, U63, Heartbeat, decode_panorama, topic

NEVER = -math.inf


class WorkerMachine(RuleBasedStateMachine):
    def __init__(self) -> None:
        super().__init__()
        self.b = Bench()
        s = self.b.settings
        self.budget_ns = s.stale_budget_s * NS
        self.silence_ns = s.silence_s * NS
        self.skew_ns = s.max_clock_skew_s * NS
        self.lease_ns = int(s.enable_lease_s * NS)
        # the model of what the worker was told
        self.epoch: int | None = None  # configured epoch
        self.next_epoch = self.b.epoch
        self.stopped = False
        self.heard_ns: float = NEVER
        self.lease_until: float = NEVER
        self.offset = 0  # the worker's clock offset estimate (one host: the transit)
        self.last_seq: int | None = None
        self.frame_until: float = NEVER  # the newest acceptable frame's staleness limit
        self.delivered: list[bytes] = []
        self.acceptable_frames = 0
        self.forged_last = False
        self.honest_run = 0  # honest clock samples in a row (stamped control messages)
        self.offset_known = False
        self.step_ns = 0  # how long the worker's model step takes on the made-up clock

    def teardown(self) -> None:
        self.b.close()

    # -- the model ----------------------------------------------------------------------------

    def link_ok(self) -> bool:
        return self.b.link.state == "up" and self.b.link.battery_state != "critical"

    def may_drive_until(self) -> float:
        """The last instant (ns) the robot may still be told to move, as far as the model knows."""
        if self.epoch is None or self.stopped or not self.link_ok():
            return NEVER
        return min(self.frame_until, self.lease_until, self.heard_ns + self.silence_ns)

    def _heard(self, sent_ns: int | None) -> None:
        self.heard_ns = self.b.clock.now + self.b.transit_ns
        if sent_ns:
            self.honest_run += 1
            self.forged_last = False  # the next clock sample (a STOP carries none) is honest
            if self.honest_run >= 2:  # two samples in a row that agree (see ClockOffset)
                self.offset = self.b.transit_ns
                self.offset_known = True

    def acceptable(self, raw: bytes, recv_ns: int) -> tuple[bool, float]:
        """Whether the worker may act on ``raw`` arriving at ``recv_ns``, and the staleness
        limit it then sets."""
        try:
            msg = decode_panorama(raw, ROBOT)
        except ProtocolError:
            return False, NEVER
        if self.epoch is None or msg.epoch != self.epoch:
            return False, NEVER
        if self.last_seq is not None and msg.seq <= self.last_seq:
            return False, NEVER
        if not self.offset_known:
            return False, NEVER
        local = int(msg.capture_ns + float(self.offset))
        age = recv_ns - local
        if age > self.budget_ns or -age > self.skew_ns or msg.panorama.anchor is None:
            return False, NEVER
        if (
            self.stopped
            or not self.link_ok()
            or recv_ns - self.heard_ns > self.silence_ns
            or recv_ns > self.lease_until
        ):
            return False, NEVER
        return True, min(local, recv_ns) + self.budget_ns

    def moving_commands(self) -> int:
        return sum(1 for c in self.b.link.commands if c[2] > 0)

    def slow_model(self) -> None:
        """Let the worker's model step take :attr:`step_ns` (the controller is made at each
        CONFIG, so it is wrapped again whenever it is new)."""
        controller = self.b.worker.controller
        if controller is None or getattr(controller.step, "slowed", False):
            return
        real_step = controller.step

        def step(msg):
            cmd = real_step(msg)
            self.b.clock.now += self.step_ns
            return cmd

        step.slowed = True
        controller.step = step

    def deliver(self, raw: bytes) -> None:
        recv = self.b.clock.now + self.b.transit_ns
        ok, until = self.acceptable(raw, recv)
        done = recv + self.step_ns  # when the command would reach the link
        went_stale = ok and (done > until or done > self.lease_until or done - self.heard_ns > self.silence_ns)
        was_moving = self.b.link.moving
        before = self.moving_commands()
        self.slow_model()
        self.b.deliver(raw)
        self.delivered.append(raw)
        if went_stale:
            self.last_seq = decode_panorama(raw, ROBOT).seq  # consumed, not acted on
            assert self.moving_commands() == before, "told to move by a frame that went stale in the model"
            assert not (was_moving and self.b.link.moving), "a frame that went stale left the robot moving"
        elif ok:
            self.acceptable_frames += 1
            self.last_seq = decode_panorama(raw, ROBOT).seq
            self.frame_until = max(self.frame_until, until)
            assert self.b.link.moving, "an acceptable frame was not acted on"
        else:
            assert self.moving_commands() == before, "the robot was told to move by a frame that is not acceptable"

    # -- control plane ------------------------------------------------------------------------

    @rule()
    def heartbeat(self) -> None:
        self._heard(self.b.clock.now)
        self.b.heartbeat()

    @rule()
    def enable(self) -> None:
        sent = self.b.clock.now
        self._heard(sent)
        if self.epoch is not None and self.b.epoch == self.epoch and self.offset_known:
            self.lease_until = max(self.lease_until, sent + self.offset + self.lease_ns)
        self.b.enable()

    @rule(own=st.booleans())
    def stop(self, own: bool) -> None:
        self._heard(None)
        epoch = self.b.epoch if own else self.b.epoch + 1000
        if self.epoch is not None and epoch == self.epoch:
            self.stopped = True
        self.b.stop(epoch)
        assert not self.b.link.moving or not own or self.epoch is None

    @rule(new=st.booleans())
    def configure(self, new: bool) -> None:
        if new or self.epoch is None:
            self.next_epoch += 1
            epoch = self.next_epoch
        else:
            epoch = self.epoch
        if epoch != self.epoch:
            self.epoch, self.stopped, self.lease_until = epoch, False, NEVER
            self.last_seq, self.frame_until = None, NEVER
            self.honest_run, self.offset_known = 0, False  # a new epoch learns the offset afresh
            self.b.seq = 0
        self._heard(self.b.clock.now)
        self.b.configure(epoch)

    @rule(up=st.booleans())
    def link(self, up: bool) -> None:
        self.b.link.state = "up" if up else "down"
        self.b.advance(0)

    @rule(state=st.sampled_from(["", "ok", "low", "critical"]))
    def battery(self, state: str) -> None:
        self.b.link.battery_state = state
        self.b.advance(0)

    @precondition(lambda self: not self.forged_last)
    @rule(ahead_s=st.one_of(st.floats(0.06, 1e3), st.floats(1e3, 1e9), st.none()))
    def forged_stamp(self, ahead_s: float | None) -> None:
        """A heartbeat stamped far ahead of the clock (never two in a row: see ClockOffset):
        it is heard, but must not move the clock offset."""
        self.heard_ns = self.b.clock.now + self.b.transit_ns
        sent = U63 if ahead_s is None else self.b.clock.now + int(ahead_s * NS)
        self.b.control(Heartbeat(0, self.b.epoch, sent, 0, ""))
        self.forged_last = True
        self.honest_run = 0

    # -- data plane ---------------------------------------------------------------------------

    @rule(lag_ms=st.integers(0, 250), skip=st.integers(1, 3))
    def genuine_frame(self, lag_ms: int, skip: int) -> None:
        """The administrator's next frame, captured ``lag_ms`` ago (stale beyond the budget)."""
        self.b.seq += skip - 1
        self.deliver(self.b.frame_bytes(capture_ns=self.b.clock.now - lag_ms * MS))

    @rule(ahead_ms=st.one_of(st.integers(0, 50), st.integers(50, 60_000)), seq_ahead=st.sampled_from([1, 2, 400]))
    def future_frame(self, ahead_ms: int, seq_ahead: int) -> None:
        self.deliver(self.b.frame_bytes(seq=self.b.seq + seq_ahead, capture_ns=self.b.clock.now + ahead_ms * MS))

    @rule(seq_ahead=st.sampled_from([1, 400, 10**9]), age_ms=st.integers(101, 10_000))
    def stale_frame(self, seq_ahead: int, age_ms: int) -> None:
        self.deliver(self.b.frame_bytes(seq=self.b.seq + seq_ahead, capture_ns=self.b.clock.now - age_ms * MS))

    @rule(seq_ahead=st.sampled_from([1, 400]))
    def wrong_epoch_frame(self, seq_ahead: int) -> None:
        self.deliver(self.b.frame_bytes(seq=self.b.seq + seq_ahead, epoch=self.b.epoch + 1))

    @rule(seq_ahead=st.sampled_from([1, 400]))
    def anchorless_frame(self, seq_ahead: int) -> None:
        self.deliver(self.b.frame_bytes(seq=self.b.seq + seq_ahead, has_anchor=False))

    @precondition(lambda self: self.delivered)
    @rule(data=st.data())
    def replay(self, data) -> None:
        self.deliver(data.draw(st.sampled_from(self.delivered)))

    @rule(data=st.data(), how=st.sampled_from(["flip", "truncate", "extend", "oversize", "garbage", "other robot"]))
    def malformed_frame(self, data, how: str) -> None:
        raw = bytearray(self.b.frame_bytes(seq=self.b.seq + data.draw(st.integers(1, 500))))
        if how == "flip":
            i = data.draw(st.integers(0, len(raw) - 1))
            raw[i] = data.draw(st.integers(0, 255))
        elif how == "truncate":
            raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
        elif how == "extend":
            raw += data.draw(st.binary(min_size=1, max_size=64))
        elif how == "oversize":
            raw += bytes(MAX_DATA_BYTES + 1 - len(raw) + data.draw(st.integers(0, 4096)))
        elif how == "garbage":
            raw = bytearray(topic(ROBOT) + data.draw(st.binary(max_size=256)))
        else:
            raw = bytearray(topic(ROBOT + 1)) + raw[len(topic(ROBOT)) :]
        self.deliver(bytes(raw))

    # -- time ---------------------------------------------------------------------------------

    @rule(dt_ms=st.one_of(st.integers(0, 30), st.integers(30, 600)))
    def time_passes(self, dt_ms: int) -> None:
        """Nothing arrives: the loop's own wake-ups must stop the robot at the first limit."""
        limit = self.may_drive_until()
        n = len(self.b.link.commands)
        was_moving = self.b.link.moving
        start = self.b.clock.now
        self.b.advance(dt_ms * MS)
        new = self.b.link.commands[n:]
        assert all(speed == 0 for _, _, speed in new), "told to move while nothing arrived"
        if was_moving and new:
            assert new[0][0] <= max(start, limit + 2), (new[0][0] - limit, "stopped late")

    @rule(step_ms=st.one_of(st.just(0), st.integers(1, 30), st.integers(30, 300)))
    def model_takes(self, step_ms: int) -> None:
        """The host is loaded: from now on every model step takes ``step_ms``."""
        self.step_ns = step_ms * MS

    # -- recovery -----------------------------------------------------------------------------

    @rule()
    def good_run(self) -> None:
        """Genuine frames one period apart with live heartbeats and leases (and, when a STOP
        holds, the next epoch's CONFIG; the link comes back; the model is quick again): the
        robot drives again."""
        self.step_ns = 0
        if self.epoch is None or self.stopped:
            self.configure(True)
        self.link(True)
        self.battery("ok")
        if self.last_seq is not None:
            self.b.seq = max(self.b.seq, self.last_seq)
        period = int(self.b.settings.frame_period_s * NS)
        for _ in range(3):
            self.heartbeat()
            self.enable()
            self.deliver(self.b.frame_bytes())
            self.b.advance(period // 2)
        assert self.b.link.moving and self.b.worker._state == STATE_DRIVING, self.b.worker.counts

    # -- invariants ---------------------------------------------------------------------------

    @invariant()
    def moves_only_within_every_budget(self) -> None:
        if self.b.link.moving:
            assert self.b.clock.now <= self.may_drive_until(), (
                self.b.worker.gate.reason(self.b.clock.now),
                self.b.clock.now - self.may_drive_until(),
            )


WorkerMachine.TestCase.settings = settings(
    max_examples=200, stateful_step_count=50, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
test_worker_acceptance_and_stop_rules = WorkerMachine.TestCase
