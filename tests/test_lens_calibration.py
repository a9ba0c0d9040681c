"""The lens in the administrator's calibration and ``flock calibrate camera``: old calibration
files keep working, a lens is undone on detected points, and on the simulated camera with
0.6 % barrel distortion and a 0.4 degree roll the calibration from a ChArUco board and floor
markers puts robots within 3 mm (median) where the homography alone is off by centimetres."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from administrator.calibration import Calibration
from administrator.config import AdminConfig, CalibrationConfig, load_admin_config
from deploy.calibrate.camera import (
    arena_error,
    calibrate_camera,
    calibrate_camera_sim,
    calibration_toml,
    homography_only,
    load_markers,
    markers_toml,
    simulated_frames,
)
from shared.errors import ConfigError
from sim.camera.board import BoardSpec, default_floor_markers
from sim.camera.config import RenderConfig
from sim.camera.feed import CameraPlacement
from sim.camera.lens import LensConfig

from clihelp import flock

K = ((1022.0, 0.0, 961.5), (0.0, 1022.0, 597.0), (0.0, 0.0, 1.0))
# 0.6 % barrel at the default camera's image corner (k1 = -0.006 / r_c^2, r_c^2 = 1.232)
RIG = RenderConfig(lens=LensConfig(k1=-0.006 / 1.232, roll_deg=0.4))


def test_old_calibrations_map_as_before():
    """Without a lens nothing changes: scale and four-mark homography as they always were."""
    cal = Calibration(CalibrationConfig(metres_per_px=0.002, origin_px=(100.0, 50.0)))
    assert not cal.has_lens
    np.testing.assert_allclose(cal.px_to_arena([[110.0, 60.0]]), [[0.02, -0.02]], atol=1e-12)
    xy, th = cal.poses_px_to_arena([[110.0, 60.0]], [math.pi / 2])
    assert th[0] == pytest.approx(-math.pi / 2)
    np.testing.assert_allclose(xy, [[0.02, -0.02]], atol=1e-12)


def test_a_lens_of_no_distortion_is_no_lens():
    base = CalibrationConfig(metres_per_px=0.002, origin_px=(961.5, 597.0))
    flat = Calibration(dataclasses.replace(base, camera_matrix=K, distortion=(0.0,) * 5))
    plain = Calibration(base)
    p = np.random.default_rng(0).uniform([0, 0], [1920, 1200], (50, 2))
    th = np.random.default_rng(1).uniform(-math.pi, math.pi, 50)
    np.testing.assert_allclose(flat.px_to_arena(p), plain.px_to_arena(p), atol=1e-9)
    np.testing.assert_allclose(flat.heading_px_to_arena(p, th), plain.heading_px_to_arena(p, th), atol=1e-9)


@pytest.mark.parametrize("model,dist", [("pinhole", (-0.005, 0.001, 2e-4, -1e-4, 0.0)), ("fisheye", (-0.01, 0, 0, 0))])
def test_through_a_lens_points_and_headings_round_trip(model, dist):
    cal = Calibration(CalibrationConfig(camera_matrix=K, distortion=dist, lens_model=model))
    p = np.random.default_rng(2).uniform([50, 50], [1870, 1150], (40, 2))
    th = np.random.default_rng(3).uniform(-math.pi, math.pi, 40)
    m = cal.px_to_arena(p)
    np.testing.assert_allclose(cal.arena_to_px(m), p, atol=1e-6)
    xy, hm = cal.poses_px_to_arena(p, th)
    np.testing.assert_allclose(xy, m)
    back = cal.heading_arena_to_px(m, hm)
    np.testing.assert_allclose(np.angle(np.exp(1j * (back - th))), 0.0, atol=1e-3)
    # the scale is the undistorted one: near the corners a barrel lens packs more floor per pixel
    assert cal.metres_per_px_at((40.0, 40.0)) > 1.003 * cal.metres_per_px_at((961.5, 597.0))


def test_the_parallax_is_redone_in_undistorted_pixels():
    """Vision scales lights towards the principal point in the image as seen; through a
    perfect lens redoing it changes nothing, through a fisheye it moves corner robots by
    pixels (the lights' offset shrinks with the lens's magnification there)."""
    base = CalibrationConfig(metres_per_px=0.002, origin_px=(961.5, 597.0), camera_matrix=K)
    parallax = ((961.5, 597.0), (2.3 - 0.047) / 2.3)
    p = np.array([[40.0, 30.0], [961.5, 597.0], [1500.0, 1000.0]])
    th = np.array([0.3, -1.0, 2.0])
    flat = Calibration(base, parallax)
    xy, hm = flat.poses_px_to_arena(p, th)
    np.testing.assert_allclose(xy, flat.px_to_arena(p), atol=1e-9)
    np.testing.assert_allclose(hm, Calibration(base).heading_px_to_arena(p, th), atol=1e-6)
    fish = dataclasses.replace(base, lens_model="fisheye", distortion=(0.0,) * 4)
    moved = Calibration(fish, parallax).poses_px_to_arena(p, th)[0] - Calibration(fish).px_to_arena(p)
    assert np.hypot(*moved[0]) > 0.01 and np.hypot(*moved[1]) < 1e-9  # 1 cm in the corner, none on the axis
    with pytest.raises(ConfigError, match="parallax scale"):
        Calibration(base, ((0.0, 0.0), 1.5))


def test_calibration_keys_are_checked():
    with pytest.raises(ConfigError, match="3 x 3 homography"):
        CalibrationConfig(mode="plane")
    with pytest.raises(ConfigError, match="camera_matrix it was measured with"):
        CalibrationConfig(distortion=(0.1,))
    with pytest.raises(ConfigError, match="four coefficients"):
        CalibrationConfig(camera_matrix=K, distortion=(0.1,), lens_model="fisheye")
    with pytest.raises(ConfigError, match="positive focal"):
        Calibration(CalibrationConfig(camera_matrix=((0, 0, 0), (0, 0, 0), (0, 0, 1))))


def test_markers_file_round_trips_and_is_checked(tmp_path):
    path = tmp_path / "markers.toml"
    path.write_text(markers_toml("DICT_4X4_100", default_floor_markers()))
    dictionary, markers = load_markers(path)
    assert dictionary == "DICT_4X4_100" and markers == default_floor_markers()
    path.write_text("[[markers]]\nid = 1\nx_m = 0.0\n")
    with pytest.raises(ConfigError, match="needs id, x_m, y_m"):
        load_markers(path)


@pytest.fixture(scope="module")
def rig_frames():
    """Twelve board views and one floor frame of the simulated camera through the lens."""
    return simulated_frames(RIG, BoardSpec(), default_floor_markers(), CameraPlacement(), views=12, seed=0)


@pytest.fixture(scope="module")
def calibrated(rig_frames):
    boards, floor = rig_frames
    return calibrate_camera(boards, floor, BoardSpec(), default_floor_markers())


def test_goal_arena_error_within_3_mm_after_calibrate_camera(calibrated, rig_frames):
    """Issue 21's goal: <= 3 mm median on the simulated camera with 0.6 % barrel and 0.4 deg
    of roll; today's four-mark homography is off by 2-4 mm, the default scale by 5-18 mm."""
    admin, report = calibrated
    assert report["views"] >= 10 and report["reprojection_rms_px"] < 0.5
    assert report["markers_seen"] == [m.id for m in default_floor_markers()]
    assert report["camera_height_m"] == pytest.approx(2.3, abs=0.02)
    placement = CameraPlacement()
    lens = arena_error(RIG, admin, placement, frames=3)
    assert lens["found"] == lens["truth"]
    assert lens["median_mm"] <= 3.0 and lens["p95_mm"] <= 4.0, lens
    four = arena_error(
        RIG, homography_only(rig_frames[1], BoardSpec(), default_floor_markers(), four=True), placement, frames=3
    )
    assert four["median_mm"] > 2 * lens["median_mm"], (four, lens)
    scale = arena_error(RIG, AdminConfig(), placement, frames=3)  # the default calibration
    assert scale["median_mm"] > 5.0 and scale["p95_mm"] > 10.0, scale
    # the roll is in the plane: the image's rows run 0.4 degrees clockwise of the arena's x
    cal = Calibration(admin.calibration)
    a, b = cal.px_to_arena([[460.0, 597.0], [1460.0, 597.0]])
    assert math.degrees(math.atan2(b[1] - a[1], b[0] - a[0])) == pytest.approx(-0.4, abs=0.05)


def test_the_calibration_file_loads_back(calibrated, tmp_path):
    admin, _ = calibrated
    path = tmp_path / "camera.toml"
    path.write_text(calibration_toml(admin))
    loaded = load_admin_config(path)
    assert loaded.calibration == admin.calibration
    assert loaded.vision.principal_point_px == admin.vision.principal_point_px
    p = np.array([[100.0, 100.0], [1800.0, 1100.0]])
    np.testing.assert_allclose(
        Calibration(loaded.calibration).px_to_arena(p), Calibration(admin.calibration).px_to_arena(p)
    )


def test_flock_calibrate_camera_on_image_files(rig_frames, tmp_path):
    """The real rig's path: frames as image files (16-bit Bayer PNGs), a markers file."""
    boards, floor = rig_frames
    names = []
    for k, f in enumerate(boards[:8]):
        names.append(str(tmp_path / f"board{k}.png"))
        cv2.imwrite(names[-1], f.image)
    cv2.imwrite(str(tmp_path / "floor.png"), floor[0].image)
    (tmp_path / "markers.toml").write_text(markers_toml("DICT_4X4_100", default_floor_markers()))
    out = tmp_path / "cal.toml"
    res = flock(
        "calibrate", "camera", "--board", *names, "--floor", str(tmp_path / "floor.png"),
        "--markers", str(tmp_path / "markers.toml"), "--out", str(out),
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "8 board views of 8" in res.stdout and "15 floor markers" in res.stdout
    cal = load_admin_config(out).calibration
    assert cal.mode == "plane" and cal.lens_model == "pinhole" and len(cal.distortion) == 5
    res = flock("calibrate", "camera", "--board", *names, "--out", str(out))
    assert res.returncode == 2 and "--markers FILE" in res.stderr


def test_a_fisheye_lens_calibrates_too():
    """``--model fisheye`` (cv2.fisheye) on a simulated equidistant lens, where a homography
    alone is off by decimetres (fewer views and frames than the goal's test: a smoke check
    with a wide margin)."""
    rig = RenderConfig(lens=LensConfig(model="fisheye", k1=-0.02, k2=0.001, roll_deg=0.4))
    admin, report = calibrate_camera_sim(rig, views=8, seed=2, model="fisheye", evaluate_frames=0)
    assert admin.calibration.lens_model == "fisheye" and len(admin.calibration.distortion) == 4
    err = arena_error(rig, admin, CameraPlacement(), frames=2)
    assert err["median_mm"] <= 3.0 and err["found"] >= 0.9 * err["truth"], err


def test_flock_calibrate_camera_prints_its_targets(tmp_path):
    """``--print DIR``: a board and markers the calibration then finds, and the markers file."""
    res = flock("calibrate", "camera", "--print", str(tmp_path), "--dpi", "60")
    assert res.returncode == 0, res.stderr
    board = cv2.imread(str(tmp_path / "board.png"), cv2.IMREAD_GRAYSCALE)
    _, ids, _, _ = cv2.aruco.CharucoDetector(BoardSpec().board()).detectBoard(board)
    assert len(ids) == 9 * 6  # every inner corner of the 10 x 7 board
    dictionary, markers = load_markers(tmp_path / "markers.toml")
    assert markers == default_floor_markers()
    mark = cv2.imread(str(tmp_path / f"marker-{markers[0].id}.png"), cv2.IMREAD_GRAYSCALE)
    found = cv2.aruco.ArucoDetector(BoardSpec(dictionary=dictionary).aruco_dictionary()).detectMarkers(mark)[1]
    assert found.ravel().tolist() == [markers[0].id]


def test_flock_calibrate_camera_from_a_source(rig_frames, tmp_path):
    """``--source``: frames as a camera gives them while the board moves (here a recording:
    the floor, then every board view twice); each distinct view is kept once, the floor frame
    is the one showing the markers."""
    from administrator.frames import Frame
    from administrator.sources import FrameRecorder

    boards, floor = rig_frames
    seq = [floor[0]] + [f for f in boards[:6] for _ in range(2)]
    with FrameRecorder(tmp_path / "rec") as rec:
        for k, f in enumerate(seq):
            rec.write(Frame(f.image, k / 168.0, k, "BayerRG10"))
    (tmp_path / "markers.toml").write_text(markers_toml("DICT_4X4_100", default_floor_markers()))
    out = tmp_path / "cal.toml"
    res = flock(
        "calibrate", "camera", "--source", f"replay:{tmp_path / 'rec'}", "--markers", str(tmp_path / "markers.toml"),
        "--seconds", "30", "--out", str(out),
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "6 board views of 6" in res.stdout and "15 floor markers" in res.stdout
    assert load_admin_config(out).calibration.mode == "plane"


def test_the_plane_from_the_board_lying_on_the_floor(rig_frames):
    """``floor_board``: the board face up at a measured arena place instead of markers: the
    arena within 3 mm (median) over the whole view, from a 1 m board in the middle."""
    at = (-0.3, 0.5, 10.0)
    _, floor = simulated_frames(RIG, BoardSpec(), [], CameraPlacement(), views=1, seed=5, floor_board=at)
    admin, report = calibrate_camera(rig_frames[0], floor[1:], BoardSpec(), [], floor_board=at)
    assert report["floor_board_corners"] == 54 and report["markers_seen"] == []
    err = arena_error(RIG, admin, CameraPlacement(), frames=2)
    assert err["median_mm"] <= 3.0, err
