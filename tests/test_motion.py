"""sim.motion: a moving anchor frame by frame (circle, path, guard dog), against values worked by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.config import AnchorScene
from sim.motion import AnchorMotion

A = 0.5  # metres per robot radius: lengths in the scene are radii, positions metres


def test_a_static_anchor_or_none_gives_no_position() -> None:
    assert AnchorMotion(AnchorScene(), (1.0, 2.0), A, 0.1).at(3.0) is None
    circle = AnchorMotion(AnchorScene(motion="circle"), None, A, 0.1)
    assert not circle.moving and circle.at(3.0) is None


def test_a_circling_anchor_turns_counter_clockwise_around_the_configured_one() -> None:
    m = AnchorMotion(AnchorScene(motion="circle", circle_radius_a=4.0, circle_period_tu=100.0), (1.0, 2.0), A, 0.1)
    # 4 radii of 0.5 m = 2 m from (1, 2): +x at t = 0, +y a quarter turn later, -x at half
    assert m.at(0.0) == pytest.approx((3.0, 2.0))
    assert m.at(25.0) == pytest.approx((1.0, 4.0))
    assert m.at(50.0) == pytest.approx((-1.0, 2.0))


def test_a_path_is_followed_between_waypoints_and_held_at_its_ends() -> None:
    scene = AnchorScene(motion="path", path=((0.0, 0.0, 0.0), (10.0, 2.0, -4.0)))
    m = AnchorMotion(scene, (1.0, 1.0), A, 0.1)
    assert m.at(-5.0) == pytest.approx((1.0, 1.0))
    assert m.at(5.0) == pytest.approx((1.5, 0.0))  # half way: (1, -2) radii
    assert m.at(99.0) == pytest.approx((2.0, -1.0))  # the last waypoint, held


def test_a_guard_dog_waits_at_the_anchor_then_runs_to_its_goal_at_its_speed() -> None:
    scene = AnchorScene(motion="guard", circle_radius_a=3.0, circle_period_tu=40.0, guard_speed_u=2.0)
    m = AnchorMotion(scene, (0.25, 0.5), A, 0.5)  # longest step: 2 x 0.5 = 1 radius per frame
    assert m.follows_flock
    assert m.at(0.0) == (0.25, 0.5)  # no flock seen yet
    m.saw(np.array([[10.0, 0.0], [12.0, 0.0]]))  # centre (11, 0) radii
    # the first step puts the dog on its goal: centre + 3 radii toward angle 2 pi t / 40
    assert m.at(10.0) == pytest.approx(((11.0 + 0.0) * A, (0.0 + 3.0) * A))  # t = 10: a quarter turn
    m.saw(np.array([[21.0, 3.0]]))  # the flock jumps: the goal is now (21, 3) + 3 (cos pi, sin pi)
    # from (11, 3) toward (18, 3): one radius per frame at most
    assert m.at(20.0) == pytest.approx((12.0 * A, 3.0 * A))
    m.saw(np.zeros((0, 2)))  # nothing seen: the dog stays
    assert m.at(21.0) == pytest.approx((12.0 * A, 3.0 * A))


def test_a_guard_dog_close_to_its_goal_lands_on_it() -> None:
    scene = AnchorScene(motion="guard", circle_radius_a=1.0, circle_period_tu=8.0, guard_speed_u=1.0)
    m = AnchorMotion(scene, (0.0, 0.0), 1.0, 1.0)
    m.saw(np.array([[0.0, 0.0]]))
    assert m.at(0.0) == pytest.approx((1.0, 0.0))
    m.saw(np.array([[0.0, 0.0]]))
    goal = (math.cos(math.pi / 4), math.sin(math.pi / 4))  # t = 1: an eighth of a turn, 0.77 radii away
    assert m.at(1.0) == pytest.approx(goal)
