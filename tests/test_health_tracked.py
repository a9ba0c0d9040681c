"""The tracked fraction judged the same way on the live page as in summary.json: one sentence
(shared.health.tracked_reason) for both."""

from __future__ import annotations

import math

from administrator.live import run_health
from shared.health import tracked_reason

RATE = {"designed_fps": 40.0, "achieved_fps": 40.0, "achieved_per": "scene second", "skipped_frames": 0}


def test_the_live_page_says_when_vision_tracked_too_few_robot_frames():
    low = run_health({**RATE, "skipped_fraction": 0.0, "tracked_fraction": 0.5}, [], 0.8, 0.05, 0, False, 0.9)
    assert low["degraded"] == ["vision tracked 50.0 % of the robot-frames (health.min_tracked_fraction 0.9)"]
    assert low["degraded"][0] == tracked_reason(0.5, 0.9)
    ok = run_health({**RATE, "skipped_fraction": 0.0, "tracked_fraction": 0.95}, [], 0.8, 0.05, 0, False, 0.9)
    assert ok["degraded"] == []
    # nothing seen yet (no robot-frame): nothing to judge; a NaN fraction is below any threshold
    assert run_health({**RATE, "skipped_fraction": 0.0, "tracked_fraction": None}, [], 0.8, 0.05, 0)["degraded"] == []
    assert tracked_reason(math.nan, 0.9) is not None and tracked_reason(1.0, 0.9) is None
