"""The worker's pure parts: stop rules, sequence filter, clock offset, and the controller,
which must run the very model loop of :mod:`sim.reference` for one agent."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pyrobot.controller import Controller, YawCalibrator
from pyrobot.rules import NS, ClockOffset, DriveGate, SequenceFilter, SocketWatch
from shared.bolt import TIME_UNIT_S, bolt_deg_to_world, world_to_bolt_deg, wrap_rad
from shared.loop_settings import LoopSettings
from shared.model.params import interpretation, with_variant
from shared.panorama import compute_panoramas
from shared.wire import STATE_CALIBRATING, STATE_DRIVING, PanoramaMsg
from sim.reference import run_reference

MS = 1_000_000


def configured_gate(now: int = 0, **kw) -> tuple[DriveGate, LoopSettings]:
    s = LoopSettings(**kw)
    g = DriveGate()
    g.configure(s, epoch=5, now_ns=now)
    g.heard(1, 1)
    g.heard(1, 1)  # two samples that agree: the clock offset (0) is known
    g.heard(0, now)  # (no stamp: heard, no sample)
    return g, s


def test_gate_rules_in_order() -> None:
    g = DriveGate()
    assert g.reason(0) == "unconfigured"
    g, s = configured_gate(0)
    assert g.reason(1) == "no-enable"
    g.enable(5, sent_remote_ns=0, lease_ns=int(s.enable_lease_s * NS))
    assert g.reason(1) == "stale"
    g.accepted(capture_remote_ns=0, recv_ns=0)
    assert g.reason(1) is None
    # stale: the newest panorama older than the budget (4 frames of 25 ms)
    assert g.reason(int(s.stale_budget_s * NS)) is None
    assert g.reason(int(s.stale_budget_s * NS) + 1) == "stale"
    # the administrator falls silent
    g.accepted(int(0.15 * NS), int(0.15 * NS))
    assert g.reason(int(0.19 * NS)) is None
    assert g.reason(int(s.silence_s * NS) + 1) == "admin-silent"
    # the lease lapses (heard recently, fresh panorama)
    g.heard(int(0.39 * NS), int(0.39 * NS))
    g.accepted(int(0.39 * NS), int(0.39 * NS))
    assert g.reason(int(0.40 * NS) + 1) == "no-enable"
    # STOP latches for the epoch; a STOP of another epoch is ignored
    assert not g.stop(epoch=4)
    assert g.stop(epoch=5)
    g.enable(5, int(0.40 * NS), int(s.enable_lease_s * NS))
    assert g.reason(int(0.41 * NS)) == "stop"
    g.configure(s, epoch=6, now_ns=int(0.5 * NS))
    assert g.reason(int(0.5 * NS)) == "no-enable"  # a new epoch clears the stop, not the need for a lease
    g.shutdown()
    assert g.reason(int(0.5 * NS)) == "shutdown"


def test_lease_runs_from_the_send_time() -> None:
    """Tokens that queued while a process was frozen are void on arrival."""
    g, s = configured_gate(0)
    g.heard(0, 10 * MS)  # offset: local = remote + 10 ms (transit)
    lease = int(s.enable_lease_s * NS)
    # a token sent at remote time 0, received 5 s later (we were SIGSTOPped)
    g.heard(0, 5 * NS)
    g.enable(5, sent_remote_ns=0, lease_ns=lease)
    g.accepted(5 * NS - 10 * MS, 5 * NS)
    assert g.reason(5 * NS) == "no-enable"


def test_next_change_bounds_the_wait() -> None:
    g, s = configured_gate(0)
    g.enable(5, 0, int(s.enable_lease_s * NS))
    g.accepted(0, 0)
    t = g.next_change_ns(1)
    assert t == pytest.approx(s.stale_budget_s * NS)  # the earliest rule to start holding
    assert g.reason(int(t) - 1) is None and g.reason(int(t)) == "stale"
    # woken on the limit itself, the loop still has the rule pending (it holds 1 ns later)
    assert g.next_change_ns(int(t) - 1) == t


def test_clock_offset_ignores_late_samples() -> None:
    c = ClockOffset(drift=0.0)
    c.observe(1000, 1500)  # offset + transit = 500
    c.observe(2000, 2400)  # 400: better
    c.observe(3000, 9_000_000)  # a message that waited: ignored
    assert c.to_local(10_000) == 10_400


def test_sequence_filter() -> None:
    f = SequenceFilter()
    assert f.check(1, 1) == "epoch"
    f.reset(1)

    def acted(seq: int) -> str:
        verdict = f.check(1, seq)
        if verdict == "new":
            f.commit(seq)
        return verdict

    assert [acted(s) for s in (1, 2, 2, 1, 5, 4, 6)] == ["new", "new", "duplicate", "old", "new", "old", "new"]
    assert f.check(2, 7) == "epoch"
    # a frame checked but not acted on (refused by a later check) moves nothing
    assert f.check(1, 400) == "new"
    assert f.check(1, 7) == "new" and f.last == 6


def test_gate_refuses_stamps_from_the_future_and_runs_from_arrival() -> None:
    g, s = configured_gate(0, max_clock_skew_s=0.01)
    g.enable(5, 0, int(s.enable_lease_s * NS))
    now = 50 * MS
    assert g.timing(now - int(s.stale_budget_s * NS), now) is None
    assert g.timing(now - int(s.stale_budget_s * NS) - 1, now) == "stale"
    assert g.timing(now + 10 * MS, now) is None
    assert g.timing(now + 10 * MS + 1, now) == "future"
    g.accepted(now + 10 * MS, now)  # within the skew: counts from its arrival, not its stamp
    assert g.next_change_ns(now) == now + s.stale_budget_s * NS + 1
    assert g.reason(now + int(s.stale_budget_s * NS) + 1) == "stale"


def test_clock_offset_takes_a_large_fall_only_when_confirmed() -> None:
    c = ClockOffset(drift=0.0, jump_s=0.05)
    c.observe(0, 2 * NS)  # a late first sample: offset 2 s, not yet known
    assert not c.known
    c.observe(NS, 3 * NS)  # as late: confirmed
    assert c.known and c.to_local(0) == 2 * NS
    c.observe(10 * NS, 10 * NS + 1000)  # the true offset (1 us): a fall of 2 s, unconfirmed
    assert c.to_local(0) == 2 * NS
    c.observe(11 * NS, 11 * NS + 2000)  # confirmed
    assert c.to_local(0) == 1000
    c.observe(2**63 - 1, 12 * NS)  # one stamp from the far future: ignored
    c.observe(13 * NS, 13 * NS + 1500)
    c.observe(2**63 - 1, 14 * NS)  # and again, not twice in a row: still ignored
    assert c.to_local(0) == 1000
    # a forged stamp as the very first sample is not adopted either
    c = ClockOffset(drift=0.0, jump_s=0.05)
    c.observe(2**63 - 1, NS)
    c.observe(NS, NS + 1000)
    assert not c.known
    c.observe(2 * NS, 2 * NS + 1200)
    assert c.to_local(0) == 1000


def test_no_lease_and_no_fresh_panorama_before_the_offset_is_known() -> None:
    s = LoopSettings()
    g = DriveGate()
    g.configure(s, epoch=5, now_ns=0)
    g.heard(1, 1)
    g.enable(5, 1, int(s.enable_lease_s * NS))
    assert g.timing(1, 1) == "stale" and g.reason(1) == "no-enable"
    g.heard(2, 2)
    g.enable(5, 2, int(s.enable_lease_s * NS))
    assert g.timing(2, 2) is None and g.reason(2) == "stale"


def test_bolt_heading_conversions() -> None:
    for offset in (-3.0, -1.0, 0.0, 0.7, 3.1):
        for world in np.linspace(-math.pi, math.pi, 37, endpoint=False):
            deg = world_to_bolt_deg(world, offset)
            assert 0 <= deg <= 359
            assert abs(wrap_rad(bolt_deg_to_world(deg, offset) - world)) <= math.radians(0.5) + 1e-12
    # clockwise BOLT degrees: +90 turns the robot clockwise, i.e. -pi/2 in the world frame
    assert bolt_deg_to_world(90, 0.0) == pytest.approx(-math.pi / 2)


def test_yaw_calibrator_settles_on_the_mean() -> None:
    cal = YawCalibrator(window=4, tolerance_rad=math.radians(1), min_s=0.1)
    got = None
    t = 0
    for h in [0.0, 0.5, 1.0, 1.2, 1.2, 1.2005, 1.1995, 1.2, 1.2]:
        got = cal.feed(t, h)
        t += 25 * MS
        if got is not None:
            break
    assert got == pytest.approx(1.2, abs=1e-3)


def _reference_case(delay_tu: float, delay_frame: str = "past"):
    params = with_variant(interpretation(), "anchor").replace(k_noise=0.0, delay_tu=delay_tu, delay_frame=delay_frame)
    dt = 0.1
    rng = np.random.default_rng(4)
    n, steps = 5, 80
    pos = rng.uniform(-5, 5, (n, 2))
    th = rng.uniform(-math.pi, math.pi, n)
    traj = run_reference(pos, th, params, dt, steps, np.zeros((steps, n)), sample_every=1)
    return params, dt, traj


@pytest.mark.parametrize("delay_tu, delay_frame", [(0.0, "past"), (0.5, "past"), (0.0, "current"), (0.5, "current")])
def test_controller_runs_the_reference_loop(delay_tu: float, delay_frame: str) -> None:
    """Fed the reference run's own panoramas, the controller's desired heading is the
    reference's next heading, step after step: the worker runs the simulator's model
    (with ``delay_frame = "current"`` it delays what it saw and turns it into the frame of
    the heading it last commanded)."""
    params, dt, traj = _reference_case(delay_tu, delay_frame)
    settings = LoopSettings(frame_period_s=dt * TIME_UNIT_S, model=params, stale_budget_frames=4.0)
    observer = 2
    ctl = Controller(settings, observer, max_speed_m_s=2.0, yaw_offset_rad=0.3)
    for step in range(traj.t.size - 1):
        pans = compute_panoramas(
            traj.positions[step], traj.headings[step], anchor=(0.0, 0.0), anchor_radius=params.anchor_radius_a
        )
        msg = PanoramaMsg(
            observer,
            1,
            step + 1,
            0,
            int(round(step * dt * TIME_UNIT_S * 1e9)),
            wrap_rad(traj.headings[step, observer]),
            pans[observer],
        )
        cmd = ctl.step(msg)
        assert cmd.state == STATE_DRIVING
        want = traj.headings[step + 1, observer]
        assert abs(wrap_rad(cmd.desired_rad - want)) < 1e-6, step
        assert cmd.heading_deg == world_to_bolt_deg(cmd.desired_rad, 0.3)
        assert cmd.speed == 18  # 0.14 m/s of 2 m/s at byte 255


def test_controller_calibrates_then_drives() -> None:
    settings = LoopSettings(model=with_variant(interpretation(), "anchor").replace(k_noise=0.0))
    ctl = Controller(settings, 0, 2.0, yaw_offset_rad=None, calibrator=YawCalibrator(window=3, min_s=0.05))
    pans = compute_panoramas([[0, 0], [4, 0]], [0.0, 1.0], anchor=(0.0, 0.0))
    states = []
    for k in range(12):
        msg = PanoramaMsg(0, 1, k + 1, 0, k * 25 * MS, 0.8, pans[0])
        cmd = ctl.step(msg)
        states.append(cmd.state)
        if cmd.state == STATE_CALIBRATING:
            assert (cmd.heading_deg, cmd.speed) == (0, 0)  # held still at BOLT heading 0
    assert states[0] == STATE_CALIBRATING and states[-1] == STATE_DRIVING
    assert ctl.yaw_offset == pytest.approx(0.8)


def test_controller_noise_comes_from_its_generator() -> None:
    params = with_variant(interpretation(), "anchor").replace(k_noise=0.05)
    pans = compute_panoramas([[0, 0], [4, 0]], [0.0, 1.0], anchor=(0.0, 0.0))

    def run(seed: int) -> list[float]:
        ctl = Controller(LoopSettings(model=params, seed=seed), 0, 2.0, yaw_offset_rad=0.0)
        return [ctl.step(PanoramaMsg(0, 1, k + 1, 0, k * 25 * MS, 0.0, pans[0])).desired_rad for k in range(5)]

    assert run(1) == run(1)
    assert run(1) != run(2)


def test_a_stopped_gate_still_notices_the_administrator_fall_silent() -> None:
    """After a STOP the reason stays ``stop``, but the worker must still learn that its
    administrator went away: it says hello to the next one (a campaign's next run)."""
    g, s = configured_gate(0)
    assert not g.silent(0)
    assert g.stop(epoch=5)
    after = int(s.silence_s * NS) + 1
    assert g.reason(after) == "stop" and g.silent(after)
    g.heard(after, after)
    assert not g.silent(after)
    assert DriveGate().silent(0)  # never heard: silent


def test_socket_watch_rebuilds_on_a_drop_without_reconnect_and_on_silence() -> None:
    w = SocketWatch(silence_ns=1000 * MS, min_ivl_ns=100 * MS, max_ivl_ns=400 * MS, grace_ns=50 * MS)
    assert not w.due(0, other_alive=True)  # not started: no silence to judge
    w.started(0)
    assert not w.due(1000 * MS, True) and w.due(1000 * MS + 1, True)
    assert not w.due(5000 * MS, other_alive=False)  # the administrator is silent too: not ours to fix
    # a drop that libzmq follows with a reconnect: nothing to do
    w.traffic(5000 * MS)
    w.dropped(5000 * MS)
    w.retrying()
    assert not w.due(5100 * MS, True)
    # a drop without one: rebuilt once the grace has passed, whatever the other plane does
    w.dropped(5200 * MS)
    assert not w.due(5250 * MS, False) and w.due(5250 * MS + 1, False)
    t = 5300 * MS
    gaps = []
    for _ in range(4):  # a peer that drops every connection: rebuilds back off
        w.rebuilt(t)
        w.dropped(t)
        nxt = next(x for x in range(t, t + 10**10, MS) if w.due(x, True))
        gaps.append((nxt - t) // MS)
        t = nxt
    assert gaps == [100, 200, 400, 400]
    w.rebuilt(t)
    w.traffic(t + 10 * MS)  # traffic: the spacing starts again from the minimum
    w.dropped(t + 10 * MS)
    assert not w.due(t + 99 * MS, True) and w.due(t + 400 * MS, True)
    w.rebuilt(t + 400 * MS)
    w.dropped(t + 400 * MS)
    assert w.due(t + 500 * MS, True)
    # without a silence budget (the control plane) only drops count
    c = SocketWatch(None, 100 * MS, 400 * MS, 50 * MS)
    c.started(0)
    assert not c.due(10**12, True)


def test_socket_watch_says_when_to_ask() -> None:
    """``check_at_ns`` is never later than the first time ``due`` is true (the loop asks only
    from then on)."""
    rng = np.random.default_rng(17)
    for silence in (300, None):
        w = SocketWatch(silence_ns=silence, min_ivl_ns=20, max_ivl_ns=160, grace_ns=15)
        w.started(0)
        t = 0
        for _ in range(3000):
            t += int(rng.integers(1, 40))
            event = rng.integers(0, 5)
            if event == 0:
                w.traffic(t)
            elif event == 1:
                w.dropped(t)
            elif event == 2:
                w.retrying()
            alive = bool(rng.integers(0, 2))
            if w.due(t, alive):
                assert t >= w.check_at_ns
                w.rebuilt(t)
            elif t < w.check_at_ns:
                assert not w.due(t, True)
