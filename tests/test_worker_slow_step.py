"""A frame that goes stale while the worker's model computes it is not acted on.

The staleness rule is checked when a frame arrives; on a loaded host the model's step can be
preempted for longer than the frame's remaining budget (the fleet adversary test saw
``stale_acted`` > 0 under a 2 500 messages/s flood). The real :class:`~pyrobot.worker.Worker`
(through :class:`test_worker_data_plane.Bench`: its handlers, a recording link, a made-up clock)
with a controller whose step lets time pass: the command must not reach the link, a moving robot
is stopped, the frame is answered as dropped ``stale``, and a re-send of it gets that answer
without a second model step.
"""

from __future__ import annotations

import pytest
from test_worker_data_plane import MS, Bench

from shared.wire import STATE_DRIVING, STATE_DROPPED, FrameAck


def slow_steps(bench: Bench, took_ns: int) -> list[int]:
    """Make every model step of ``bench``'s worker take ``took_ns`` of the made-up clock;
    returns the list the step appends its start times to."""
    controller = bench.worker.controller
    real_step = controller.step
    started: list[int] = []

    def step(msg):
        started.append(bench.clock.now)
        cmd = real_step(msg)
        bench.clock.now += took_ns
        return cmd

    controller.step = step
    return started


def last_ack(bench: Bench) -> FrameAck:
    return [m for m in bench.sink.sent if isinstance(m, FrameAck)][-1]


@pytest.fixture
def bench():
    with Bench() as b:
        yield b


def test_a_frame_stale_by_the_end_of_its_step_stops_the_robot_instead_of_driving_it(bench: Bench) -> None:
    bench.go(3)
    assert bench.link.moving and bench.worker._state == STATE_DRIVING
    commands_before = len(bench.link.commands)
    acted_before = bench.worker.counts["acted"]
    started = slow_steps(bench, bench.budget_ns + MS)  # arrives fresh, leaves past its budget
    bench.heartbeat()
    bench.enable()
    raw = bench.frame_bytes()
    bench.deliver(raw)
    assert len(started) == 1
    new = bench.link.commands[commands_before:]
    assert new and all(speed == 0 for _, _, speed in new), new  # stopped, never driven
    assert not bench.link.moving
    ack = last_ack(bench)
    assert (ack.state, ack.reason, ack.queued_ns) == (STATE_DROPPED, "stale", 0), ack
    assert bench.worker.counts["stale_dropped"] == 1
    assert bench.worker.counts["acted"] == acted_before
    # the administrator re-sends a frame it has no answer for: the same answer, no second step
    answers = len(bench.sink.sent)
    bench.deliver(raw)
    assert len(started) == 1
    assert bench.sink.sent[answers:] == [ack]


def test_a_step_that_ends_within_the_budget_still_drives(bench: Bench) -> None:
    """The re-check costs nothing to a frame that stays fresh: a step just under the budget
    drives, and the command's hand-over time is after the step."""
    bench.go(1)
    slow_steps(bench, bench.budget_ns // 2)
    bench.heartbeat()
    bench.enable()
    bench.frame()
    ack = last_ack(bench)
    assert ack.state == STATE_DRIVING and bench.link.moving, ack
    assert ack.queued_ns - ack.capture_ns <= bench.budget_ns
    assert ack.queued_ns >= ack.recv_ns + bench.budget_ns // 2


def test_a_stale_step_while_stopped_sends_no_command(bench: Bench) -> None:
    """A robot that is not moving gets no redundant stop from a frame gone stale."""
    bench.go(1)
    bench.link.stop()
    bench.worker._moving = False
    n = len(bench.link.commands)
    slow_steps(bench, 2 * bench.budget_ns)
    bench.heartbeat()
    bench.enable()
    bench.frame()
    assert len(bench.link.commands) == n
    assert last_ack(bench).reason == "stale"
