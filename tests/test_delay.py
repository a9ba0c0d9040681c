"""``flock calibrate delay --sim``: heading steps through spherov2 to emulated BOLTs, seen by the
simulated camera and vision; the measured delay must recover the rig's configured one."""

from __future__ import annotations

import math

import numpy as np
import pytest

from deploy.calibrate.delay import measure_delay_sim, onset_time
from shared.errors import InputError

pytestmark = [pytest.mark.rig, pytest.mark.alone]


def test_onset_is_where_the_slew_line_leaves_the_start() -> None:
    # a turn of -90 degrees starting 0.6 s after the command, at 360 deg/s, sampled at 10 Hz
    # with a phase that puts no sample at the onset itself, plus 1 degree of noise
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 2.0, 0.1) + 0.037
    seen = np.radians(np.clip(-(t - 0.6) * 360.0, -90.0, 0.0)) + np.radians(rng.normal(0, 1.0, t.size))
    got = onset_time(t, seen, 0.0, 0.0, -math.pi / 2)
    assert got == pytest.approx(0.6, abs=0.02)
    assert onset_time(t[:3], seen[:3], 0.0, 0.0, -math.pi / 2) is None  # never turned


def test_the_emulated_rigs_delay_is_recovered() -> None:
    # 8 steps as 4 robots x 2 (robot r steps at phase r / 4 of the period): the routine lasts
    # half as long as 2 robots x 4 steps
    report = measure_delay_sim(robots=4, steps=2, delay_s=0.6, period_s=1.6, seed=3)
    o = report["overall"]
    assert report["unmeasured"] == 0 and o["n"] == 8, report
    # 0.6 s = 562.5 ms actuation + on average half of spherov2's 75 ms command interval
    assert abs(o["median_s"] - 0.6) < 0.06, o
    assert 0.5 < o["min_s"] and o["max_s"] < 0.75, o


def test_bad_arguments_are_named() -> None:
    with pytest.raises(InputError, match="--robots 0"):
        measure_delay_sim(robots=0)
    with pytest.raises(InputError, match="--period"):
        measure_delay_sim(period_s=0.0)
