"""Pixel <-> arena calibration: round trips, headings, homographies, degenerate input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from administrator.calibration import Calibration, homography_from_points
from administrator.config import CalibrationConfig
from shared.errors import ConfigError


def test_scale_mode_maps_origin_and_flips_y():
    cal = Calibration(CalibrationConfig(metres_per_px=0.002, origin_px=(100.0, 50.0)))
    out = cal.px_to_arena([[100.0, 50.0], [110.0, 50.0], [100.0, 60.0]])
    np.testing.assert_allclose(out, [[0, 0], [0.02, 0], [0, -0.02]], atol=1e-12)
    # y down in the image is clockwise; the arena is counter-clockwise positive
    h = cal.heading_px_to_arena([[100.0, 50.0]], [math.pi / 2])
    assert h[0] == pytest.approx(-math.pi / 2)
    assert cal.mirrored


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.tuples(st.floats(0, 1920), st.floats(0, 1200)), min_size=1, max_size=20),
    st.lists(st.floats(-math.pi, math.pi), min_size=20, max_size=20),
)
def test_homography_round_trip(points, headings):
    cfg = CalibrationConfig(
        mode="homography",
        image_points=((100.0, 80.0), (1800.0, 120.0), (1750.0, 1150.0), (150.0, 1100.0)),
        arena_points=((-1.3, 1.3), (1.3, 1.3), (1.3, -1.3), (-1.3, -1.3)),
    )
    cal = Calibration(cfg)
    pts = np.array(points)
    back = cal.arena_to_px(cal.px_to_arena(pts))
    np.testing.assert_allclose(back, pts, atol=1e-6)
    th = np.array(headings[: len(points)])
    th_back = cal.heading_arena_to_px(cal.px_to_arena(pts), cal.heading_px_to_arena(pts, th))
    np.testing.assert_allclose(np.angle(np.exp(1j * (th_back - th))), 0.0, atol=1e-9)


def test_homography_reproduces_its_four_points_and_a_known_rotation():
    src = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0]])
    ang = 0.3
    rot = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    dst = src @ rot.T * 0.01 + [1.0, 2.0]
    h = homography_from_points(src, dst)
    cal = Calibration(
        CalibrationConfig(mode="homography", image_points=tuple(map(tuple, src)), arena_points=tuple(map(tuple, dst)))
    )
    np.testing.assert_allclose(cal.px_to_arena(src), dst, atol=1e-9)
    np.testing.assert_allclose(h[2, :2], 0.0, atol=1e-12)  # a similarity has no perspective part
    assert cal.heading_px_to_arena([[50.0, 50.0]], [0.0])[0] == pytest.approx(ang)
    assert cal.metres_per_px_at((50.0, 50.0)) == pytest.approx(0.01)


def test_degenerate_calibrations_raise_config_error():
    with pytest.raises(ConfigError, match="collinear"):
        homography_from_points([[0, 0], [1, 1], [2, 2], [0, 5]], [[0, 0], [1, 0], [1, 1], [0, 1]])
    with pytest.raises(ConfigError, match="four image_points"):
        CalibrationConfig(mode="homography", image_points=((0.0, 0.0),), arena_points=())
    with pytest.raises(ConfigError, match="metres_per_px"):
        CalibrationConfig(metres_per_px=0.0)
