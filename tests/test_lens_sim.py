"""The simulated camera's lens (sim/camera/lens.py, shared/lens.py): a perfect lens leaves
frames alone; a real one moves what the camera draws where OpenCV's model says, with the roll's
sign as documented, through every Bayer plane alike."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.errors import ConfigError, InputError
from shared.lens import LensModel, distort_normalised, distort_px, undistort_px
from sim.camera.board import BoardSpec, FloorMarker, TargetRenderer
from sim.camera.config import RenderConfig
from sim.camera.feed import CameraPlacement
from sim.camera.lens import Lens, LensConfig, apply_lens
from sim.camera.render import Renderer, RobotPose

K = np.array([[1022.0, 0.0, 961.5], [0.0, 1022.0, 597.0], [0.0, 0.0, 1.0]])
BARREL = LensConfig(k1=-0.0049, roll_deg=0.4)


def test_a_perfect_lens_leaves_the_frame_untouched():
    assert not LensConfig().active
    m = np.random.default_rng(0).random((8, 8), dtype=np.float32)
    assert apply_lens(m, LensConfig(), (3.5, 3.5), 10.0) is m
    poses = [RobotPose(0, 400.0, 300.0, 0.3)]
    a = Renderer().render_raw(poses, np.random.default_rng(1))
    b = Renderer(RenderConfig(lens=LensConfig())).render_raw(poses, np.random.default_rng(1))
    assert np.array_equal(a, b)


@pytest.mark.parametrize(
    "model,coeffs", [("pinhole", (-0.005, 0.001, 2e-4, -1e-4, 3e-4)), ("fisheye", (-0.01, 2e-3, 0, 0))]
)
def test_distort_and_undistort_are_inverse(model, coeffs):
    p = np.random.default_rng(2).uniform([0, 0], [1920, 1200], (500, 2))
    d = distort_px(p, K, model, coeffs)
    np.testing.assert_allclose(undistort_px(d, K, model, coeffs), p, atol=1e-6)
    lens = LensModel(K, model, coeffs)
    np.testing.assert_allclose(lens.distort(lens.undistort(p)), p, atol=1e-6)


def test_barrel_pulls_the_corners_in_by_the_documented_amount():
    # k1 = -d / r_c^2: the corner moves inward by d of its radius
    corner = np.array([[0.0, 0.0]])
    r_c2 = ((K[0, 2] / K[0, 0]) ** 2) + ((K[1, 2] / K[1, 1]) ** 2)
    d = distort_px(corner, K, "pinhole", (-0.006 / r_c2,))
    shrink = 1 - np.hypot(*(d[0] - K[:2, 2])) / np.hypot(*(corner[0] - K[:2, 2]))
    assert shrink == pytest.approx(0.006, rel=0.05)
    assert distort_normalised([[0.0, 0.0]], "fisheye", (0, 0, 0, 0))[0].tolist() == [0.0, 0.0]


def test_lens_coefficients_are_checked():
    with pytest.raises(ConfigError, match="four coefficients"):
        LensModel(K, "fisheye", (0.1,))
    with pytest.raises(ConfigError, match="at most five"):
        LensModel(K, "pinhole", (0,) * 6)
    with pytest.raises(ConfigError, match="tangential"):
        LensConfig(model="fisheye", p1=0.01)
    with pytest.raises(ConfigError, match="lens.k1"):
        LensConfig(k1=2.0)


def test_a_positive_roll_turns_the_scene_counter_clockwise_on_screen():
    lens = Lens(LensConfig(roll_deg=1.0), (1200, 1920), (961.5, 597.0), 1022.0)
    right = lens.image_of([[961.5 + 500.0, 597.0]])[0]
    assert right[1] < 597.0 - 8.0  # a point to the right moves up (y down)
    assert math.degrees(math.atan2(597.0 - right[1], right[0] - 961.5)) == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(lens.ideal_of(lens.image_of([[100.0, 80.0]])), [[100.0, 80.0]], atol=1e-6)


def test_the_rendered_frame_goes_through_the_lens():
    """Floor markers drawn by the renderer are found where the lens images their corners: the
    remap's direction, the roll and the distortion all as the model says."""
    import cv2

    from administrator.frames import Frame
    from deploy.calibrate.camera import grey_of

    cfg = RenderConfig(lens=BARREL)
    renderer = TargetRenderer(cfg)
    placement = CameraPlacement()
    spec = BoardSpec()
    markers = [FloorMarker(50 + i, x, y, 0.2) for i, (x, y) in enumerate([(-1.9, 1.1), (1.9, -1.1), (0.3, 0.2)])]
    renderer.show_markers(markers, spec.aruco_dictionary(), placement)
    grey = grey_of(Frame(renderer.render_raw([], np.random.default_rng(3)), 0.0, 0))
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    corners, ids, _ = cv2.aruco.ArucoDetector(spec.aruco_dictionary(), params).detectMarkers(grey)
    assert sorted(ids.ravel().tolist()) == [50, 51, 52]
    lens = Lens(BARREL, renderer.shape, cfg.scene.principal_point_px, cfg.scene.camera_height_px)
    worst_ideal = 0.0
    for c, i in zip(corners, ids.ravel()):
        mk = next(m for m in markers if m.id == i)
        ideal, _ = placement.to_image(mk.corners_m(), np.zeros(4))
        seen = np.asarray(c, np.float64).reshape(4, 2)
        want = lens.image_of(ideal)
        # a corner is found to about half a pixel, a marker's centre (their mean) far better
        np.testing.assert_allclose(seen, want, atol=0.8)
        np.testing.assert_allclose(seen.mean(axis=0), want.mean(axis=0), atol=0.25)
        worst_ideal = max(worst_ideal, float(np.abs(seen - ideal).max()))
    assert worst_ideal > 5.0  # the corner markers really moved (distortion and roll)


def test_lens_rejects_a_wrong_frame():
    lens = Lens(BARREL, (1200, 1920), (961.5, 597.0), 1022.0)
    with pytest.raises(InputError, match="float32 mosaic"):
        lens.apply(np.zeros((10, 10), np.float32))
