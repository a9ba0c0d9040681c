"""The worker's stop rules and clock bookkeeping, as pure state machines (no I/O, no clock reads).

Every method takes the current time (``now_ns``, the worker's monotonic clock) from its caller,
so the rules are tested with made-up times and the worker loop stays a thin shell.

The one rule that matters: the robot may drive only while every condition below holds, and
:meth:`DriveGate.reason` names the first that does not. Stopping always wins.

1. ``shutdown``: the worker is exiting (SIGINT, SIGTERM, end of run).
2. ``stop``: the administrator sent STOP for this epoch (latched until a new epoch).
3. ``unconfigured``: no CONFIG received yet.
4. ``admin-silent``: nothing heard from the administrator for ``liveness`` heartbeats.
5. ``no-enable``: the newest enable lease has lapsed (leases run from the administrator's
   send time, so tokens that queued up while this process was frozen are already void).
6. ``stale``: the newest accepted panorama is older than the staleness budget.

A panorama is judged on the worker's own receive time as well as on its stamp: one stamped
later than it was received (beyond ``max_clock_skew_s``) is refused, and the one accepted
counts as captured no later than it was received, so no stamp can make the stale rule wait
longer than the budget after the last panorama that actually arrived.
"""

from __future__ import annotations

import math

from shared.loop_settings import LoopSettings

NS = 1_000_000_000


class ClockOffset:
    """Estimate of ``local - remote`` clock offset from messages stamped by the remote side.

    Each message gives ``recv_local - sent_remote = offset + transit``, an over-estimate, so
    the estimate is the smallest sample seen, allowed to creep up by ``drift`` (s/s) to follow
    slowly drifting clocks. A late message (queued while either process was frozen) can only
    raise a sample, so it never makes old data look fresh. On one host both sides use the same
    monotonic clock and the estimate is the smallest transit time, tens of microseconds.

    A sample below the estimate by more than ``jump_s`` is taken only once the next sample
    confirms it (lies within ``jump_s`` of it), and so is the first: one message with a stamp
    far in the future would otherwise set the estimate so low that every panorama looks
    stale and every lease lapsed for as long as the drift allowance takes to climb back (for
    ever, in practice). A genuine fall that large (the first sample was late) costs one more
    message. Until two samples agree the offset is not :attr:`known`.
    """

    def __init__(self, drift: float = 1e-4, jump_s: float = 0.05) -> None:
        self.drift = drift
        self.jump_ns = jump_s * 1e9
        self._offset: float | None = None
        self._pending: float | None = None
        self._at = 0

    @property
    def known(self) -> bool:
        return self._offset is not None

    def observe(self, sent_remote_ns: int, recv_local_ns: int) -> None:
        sample = float(recv_local_ns - sent_remote_ns)
        grown = math.inf if self._offset is None else self._offset + self.drift * max(0, recv_local_ns - self._at)
        if sample < grown - self.jump_ns:
            pending, self._pending = self._pending, sample
            if pending is None or abs(sample - pending) > self.jump_ns:
                return  # unconfirmed: the estimate (and its time) stays as it was
            sample = min(sample, pending)
        self._pending = None
        self._offset = min(grown, sample)
        self._at = recv_local_ns

    def to_local(self, remote_ns: int) -> int:
        """``remote_ns`` on the local clock (assumes zero transit before the first sample)."""
        return int(remote_ns + (self._offset or 0.0))


class DriveGate:
    """Whether the robot may drive now, and when that can next change."""

    def __init__(self) -> None:
        self.settings: LoopSettings | None = None
        self.epoch: int | None = None
        self.offset = ClockOffset()
        self._shutdown = False
        self._stopped = False
        self._heard_ns: int | None = None
        self._lease_until_ns: int | None = None
        self._newest_capture_ns: int | None = None  # local clock

    # -- inputs -------------------------------------------------------------------------------

    def configure(self, settings: LoopSettings, epoch: int, now_ns: int) -> bool:
        """Adopt a CONFIG. A new epoch clears a latched stop, the lease, the panorama
        history and the clock offset (the next run's administrator may run on another host);
        the same epoch again (a repeated CONFIG) keeps them and adopts only its settings (the
        administrator sends a longer liveness it measured that way). Returns whether the
        epoch changed."""
        changed = epoch != self.epoch
        self.settings = settings
        if changed:
            self.epoch = epoch
            self.offset = ClockOffset()
            self._stopped = False
            self._lease_until_ns = None
            self._newest_capture_ns = None
        self._heard_ns = now_ns
        return changed

    def heard(self, sent_remote_ns: int, now_ns: int) -> None:
        """Any valid message from the administrator (``sent_remote_ns`` when it carries one)."""
        if sent_remote_ns:
            self.offset.observe(sent_remote_ns, now_ns)
        self._heard_ns = now_ns

    def enable(self, epoch: int, sent_remote_ns: int, lease_ns: int) -> None:
        """A lease for ``epoch``; ignored until the clock offset is known (its end is on the
        sender's clock)."""
        if epoch != self.epoch or not self.offset.known:
            return
        until = self.offset.to_local(sent_remote_ns) + lease_ns
        if self._lease_until_ns is None or until > self._lease_until_ns:
            self._lease_until_ns = until

    def stop(self, epoch: int) -> bool:
        """A STOP for ``epoch``; returns whether it applies (STOPs of other epochs do not)."""
        if epoch != self.epoch:
            return False
        self._stopped = True
        return True

    def shutdown(self) -> None:
        self._shutdown = True

    def panorama_age_ns(self, capture_remote_ns: int, now_ns: int) -> int:
        return now_ns - self.offset.to_local(capture_remote_ns)

    def timing(self, capture_remote_ns: int, recv_ns: int) -> str | None:
        """``None`` when a panorama captured at ``capture_remote_ns`` (remote clock) and
        received at ``recv_ns`` (local) may be acted on, else ``"stale"`` (older than the
        budget; also when unconfigured) or ``"future"`` (stamped later than it arrived by more
        than ``max_clock_skew_s``: a broken clock or a forged stamp). Before the clock offset
        is known every panorama counts as stale."""
        s = self.settings
        if s is None or not self.offset.known:
            return "stale"
        age = recv_ns - self.offset.to_local(capture_remote_ns)
        if age > s.stale_budget_s * NS:
            return "stale"
        if -age > s.max_clock_skew_s * NS:
            return "future"
        return None

    def expired(self, capture_remote_ns: int, recv_ns: int, now_ns: int) -> bool:
        """Whether a panorama that passed :meth:`timing` on its arrival at ``recv_ns`` is past
        its budget at ``now_ns``, counted as :meth:`accepted` counts it: from its capture, or
        from its arrival if the stamp says later."""
        s = self.settings
        if s is None or not self.offset.known:
            return True
        return now_ns - self._counted_capture_ns(capture_remote_ns, recv_ns) > s.stale_budget_s * NS

    def _counted_capture_ns(self, capture_remote_ns: int, recv_ns: int) -> int:
        """When a panorama counts as captured (local clock): its stamp, but no later than it
        arrived, whatever the stamp says."""
        return min(self.offset.to_local(capture_remote_ns), recv_ns)

    def accepted(self, capture_remote_ns: int, recv_ns: int) -> None:
        """A panorama received at ``recv_ns`` passed every check and was acted on. It counts
        as captured no later than it was received: the stale rule runs from there at the
        latest, whatever the stamp says."""
        local = self._counted_capture_ns(capture_remote_ns, recv_ns)
        if self._newest_capture_ns is None or local > self._newest_capture_ns:
            self._newest_capture_ns = local

    def forget_panoramas(self) -> None:
        self._newest_capture_ns = None

    # -- outputs ------------------------------------------------------------------------------

    @property
    def is_shutdown(self) -> bool:
        return self._shutdown

    @property
    def is_stopped(self) -> bool:
        """A STOP of the current epoch is latched."""
        return self._stopped

    def silent(self, now_ns: int) -> bool:
        """Whether the administrator has been silent longer than the settings tolerate (never
        heard counts as silent)."""
        s = self.settings
        return s is None or self._heard_ns is None or now_ns - self._heard_ns > s.silence_s * NS

    def reason(self, now_ns: int, need_panorama: bool = True) -> str | None:
        """``None`` when the robot may drive, else the first stop rule that holds.
        ``need_panorama=False`` skips the staleness rule (to judge a panorama being accepted)."""
        if self._shutdown:
            return "shutdown"
        if self._stopped:
            return "stop"
        s = self.settings
        if s is None:
            return "unconfigured"
        if self._heard_ns is None or now_ns - self._heard_ns > s.silence_s * NS:
            return "admin-silent"
        if self._lease_until_ns is None or now_ns > self._lease_until_ns:
            return "no-enable"
        if need_panorama and (
            self._newest_capture_ns is None or now_ns - self._newest_capture_ns > s.stale_budget_s * NS
        ):
            return "stale"
        return None

    def next_change_ns(self, now_ns: int) -> float:
        """The earliest time a rule that now holds-off could start holding (when the robot
        must be stopped without any new message); ``inf`` when nothing is pending. The
        rules hold once a limit is passed (``>``), so this is the limit plus 1 ns: a loop
        that wakes on the limit itself would otherwise find nothing pending and sleep its
        whole longest wait past it."""
        s = self.settings
        if s is None or self._shutdown or self._stopped:
            return math.inf
        times = []
        if self._heard_ns is not None:
            times.append(self._heard_ns + s.silence_s * NS + 1)
        if self._lease_until_ns is not None:
            times.append(self._lease_until_ns + 1)
        if self._newest_capture_ns is not None:
            times.append(self._newest_capture_ns + s.stale_budget_s * NS + 1)
        future = [t for t in times if t > now_ns]
        return min(future) if future else math.inf


class SequenceFilter:
    """Drops data-plane messages that are out of sequence within an epoch.

    ``check(epoch, seq)`` returns ``"new"`` (may be acted on), ``"duplicate"`` (the last one
    acted on again: re-acknowledge, do not act), ``"old"`` (older than that: drop) or
    ``"epoch"`` (not the configured epoch: drop). It changes nothing: only :meth:`commit`,
    called once a frame has passed every other check too and was acted on, moves the
    sequence, so a frame that is refused for any reason (stale, from the future, unusable)
    cannot make the genuine ones after it look old.
    """

    def __init__(self) -> None:
        self.epoch: int | None = None
        self.last: int | None = None

    def reset(self, epoch: int) -> None:
        self.epoch, self.last = epoch, None

    def check(self, epoch: int, seq: int) -> str:
        if epoch != self.epoch:
            return "epoch"
        if self.last is not None:
            if seq == self.last:
                return "duplicate"
            if seq < self.last:
                return "old"
        return "new"

    def commit(self, seq: int) -> None:
        """The frame ``seq`` of the current epoch (``check`` said ``"new"``) was acted on."""
        self.last = seq


class SocketWatch:
    """When the worker must rebuild one of its sockets (the panorama SUB, the control DEALER).

    libzmq reconnects a dropped connection by itself (its monitor reports ``CONNECT_RETRIED``
    right after ``DISCONNECTED``), except after a protocol error: one frame above the
    socket's ``MAXMSGSIZE`` is one, and so is a failed handshake. That connection is gone for
    good, and the worker, alive and heartbeating, would be deaf on that socket. Signs that
    call for a rebuild (close, open, connect, subscribe again):

    - the monitor reported the connection dropped (:meth:`dropped`) and, within ``grace_ns``,
      nothing saying that libzmq reconnects or reconnected (:meth:`retrying`);
    - with ``silence_ns`` (the data plane): no frame for ``silence_ns`` while the other
      plane lives (the worker is configured and heard from), whatever the monitor said.

    Rebuilds are spaced: at least ``min_ivl_ns`` apart, doubling up to ``max_ivl_ns`` while
    no traffic arrives in between (a peer that refuses every handshake is not hammered);
    traffic resets the spacing. Pure: times come from the caller.
    """

    def __init__(self, silence_ns: int | None, min_ivl_ns: int, max_ivl_ns: int, grace_ns: int) -> None:
        self.silence_ns = math.inf if silence_ns is None else silence_ns
        self.min_ivl_ns = min_ivl_ns
        self.max_ivl_ns = max(min_ivl_ns, max_ivl_ns)
        self.grace_ns = grace_ns
        self._ivl_ns = min_ivl_ns
        self._traffic_ns: int | None = None
        self._next_ok_ns = 0
        self._dropped_ns: int | None = None
        # the earliest time due() can be true: the loop compares with it on every pass and
        # asks due() (and the gate whether the other plane lives) only from then on
        self.check_at_ns: float = math.inf

    def _update(self) -> None:
        at = math.inf if self._traffic_ns is None else self._traffic_ns + self.silence_ns + 1
        if self._dropped_ns is not None:
            at = min(at, self._dropped_ns + self.grace_ns + 1)
        self.check_at_ns = max(self._next_ok_ns, at)

    def started(self, now_ns: int) -> None:
        self._traffic_ns = now_ns
        self._update()

    def traffic(self, now_ns: int) -> None:
        """A message arrived on the socket (valid or not: the connection works)."""
        self._traffic_ns = now_ns
        self._ivl_ns = self.min_ivl_ns
        if self._dropped_ns is None:
            self.check_at_ns = max(self._next_ok_ns, now_ns + self.silence_ns + 1)
        else:
            self._update()

    def dropped(self, now_ns: int) -> None:
        """The monitor reported the connection dropped or a handshake failed."""
        if self._dropped_ns is None:
            self._dropped_ns = now_ns
            self._update()

    def retrying(self) -> None:
        """The monitor reported libzmq reconnecting or reconnected: nothing to rebuild."""
        if self._dropped_ns is not None:
            self._dropped_ns = None
            self._update()

    def due(self, now_ns: int, other_alive: bool) -> bool:
        if now_ns < self._next_ok_ns:
            return False
        if self._dropped_ns is not None and now_ns - self._dropped_ns > self.grace_ns:
            return True
        return other_alive and self._traffic_ns is not None and now_ns - self._traffic_ns > self.silence_ns

    def rebuilt(self, now_ns: int) -> None:
        self._dropped_ns = None
        self._traffic_ns = now_ns  # the fallback's silence runs from the new socket
        self._next_ok_ns = now_ns + self._ivl_ns
        self._ivl_ns = min(2 * self._ivl_ns, self.max_ivl_ns)
        self._update()
