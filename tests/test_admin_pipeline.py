"""The whole frame: bad input is a counted drop (or a clear error), panoramas match the truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from administrator.config import AdminConfig, PanoramaConfig, VisionConfig, load_admin_config
from administrator.frames import Frame
from administrator.pipeline import Administrator
from shared.errors import ConfigError, InputError
from shared.palette import PaletteConfig
from shared.panorama import compute_panoramas
from sim.camera.render import Renderer, RobotPose


@pytest.fixture(scope="module")
def frame_and_poses():
    pal = PaletteConfig(robots=6)
    poses = [RobotPose(k, 700.0 + 90 * k, 560.0 + 25 * (k % 2), 0.7 * k) for k in range(6)]
    raw = Renderer(None, pal).render_raw(poses, np.random.default_rng(1))
    return pal, poses, raw


@pytest.mark.parametrize(
    "bad, reason",
    [
        (None, "empty"),
        (Frame(np.zeros((0, 0), np.uint16), 0.0, 1), "empty"),
        (Frame(np.zeros((1200, 1920), np.float32), 0.0, 1), "wrong_type"),
        (Frame(np.zeros((1200, 1920, 3), np.uint8), 0.0, 1, "BayerRG10"), "wrong_type"),
        (Frame(np.zeros((600, 960), np.uint16), 0.0, 1), "wrong_size"),
        (Frame(np.full((1200, 1920), 4000, np.uint16), 0.0, 1), "corrupt"),
    ],
)
def test_bad_frames_are_counted_drops(bad, reason):
    admin = Administrator()
    res = admin.process(bad)
    assert res.dropped == reason and res.state is None and res.panoramas == {}
    assert admin.stats.drops[reason] == 1 and admin.stats.processed == 0
    # and the next good frame is processed as usual
    ok = admin.process(Frame(np.full((1200, 1920), 40, np.uint16), 0.1, 2))
    assert ok.dropped is None and admin.stats.processed == 1


def test_corruption_inside_a_crop_is_caught(frame_and_poses):
    pal, poses, raw = frame_and_poses
    bad = raw.copy()
    bad[561, 701] = 60000  # an odd row: the coarse pass does not read it, the crop does
    res = Administrator(AdminConfig(palette=pal)).process(Frame(bad, 0.0, 0))
    assert res.dropped == "corrupt"


def test_strict_mode_raises_a_clear_error():
    admin = Administrator(AdminConfig(vision=VisionConfig(strict=True)))
    with pytest.raises(InputError, match="wrong size"):
        admin.process(Frame(np.zeros((10, 10), np.uint16), 0.0, 0))


def test_panoramas_match_the_model_core_on_the_true_poses(frame_and_poses):
    pal, poses, raw = frame_and_poses
    admin = Administrator(AdminConfig(palette=pal))
    res = admin.process(Frame(raw, 0.0, 0))
    assert sorted(res.panoramas) == list(range(6))
    truth_px = np.array([[p.x_px, p.y_px] for p in poses])
    truth_h = np.array([p.heading_rad for p in poses])
    xy_m = admin.calibration.px_to_arena(truth_px)
    th_m = admin.calibration.heading_px_to_arena(truth_px, truth_h)
    ref = compute_panoramas(xy_m, th_m, radius=0.035, anchor=admin.anchor_m, anchor_radius=0.035)
    for k in range(6):
        got = res.panoramas[k]
        assert got.count == ref[k].count
        # measured poses are off by a fraction of a pixel and a degree or two of heading
        np.testing.assert_allclose(got.edges, ref[k].edges, atol=math.radians(3))
        np.testing.assert_allclose(got.anchor, ref[k].anchor, atol=math.radians(3))
        tuples = res.edge_tuples(k)
        assert tuples[-1] == tuple(got.anchor)  # the anchor travels last, as in the paper
        assert len(tuples) == got.count + 1


def test_virtual_agents_and_no_anchor(frame_and_poses):
    pal, poses, raw = frame_and_poses
    admin = Administrator(AdminConfig(palette=pal, panorama=PanoramaConfig(anchor_px=None)))
    plain = admin.process(Frame(raw, 0.0, 0))
    assert all(p.anchor is None for p in plain.panoramas.values())
    # a virtual agent right behind robot 0 (nobody else is there) appears in its panorama
    x0, y0 = plain.xy_m[0]
    h0 = plain.heading_m[0]
    agent = [[x0 - 0.3 * math.cos(h0), y0 - 0.3 * math.sin(h0)]]
    mixed = Administrator(AdminConfig(palette=pal, panorama=PanoramaConfig(anchor_px=None)))
    res = mixed.process(Frame(raw, 0.0, 0), virtual_agents_m=agent)
    pan = res.panoramas[0]
    assert pan.count == plain.panoramas[0].count + 1
    behind = np.abs((pan.centres - math.pi + math.pi) % (2 * math.pi) - math.pi)
    assert behind.min() < 1e-9  # exactly behind: the agent was placed from the measured pose


def test_robot_reports_have_both_frames(frame_and_poses):
    pal, poses, raw = frame_and_poses
    res = Administrator(AdminConfig(palette=pal)).process(Frame(raw, 0.0, 0))
    robots = res.robots()
    assert [r["id"] for r in robots] == list(range(6))
    r0 = robots[0]
    assert r0["status"] == "tracked" and 0.5 < r0["confidence"] <= 1.0
    assert r0["x_m"] == pytest.approx((r0["x_px"] - 959.5) * 2.7 / 1200)
    assert r0["y_m"] == pytest.approx(-(r0["y_px"] - 599.5) * 2.7 / 1200)
    assert r0["heading_arena_rad"] == pytest.approx(-r0["heading_rad"])


def test_config_from_toml_names_bad_keys(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text("[admin.vision]\ncoarse_stride = 8\n[admin.palette]\nrobots = 20\n", encoding="utf-8")
    cfg = load_admin_config(good)
    assert cfg.vision.coarse_stride == 8 and cfg.palette.robots == 20
    bad = tmp_path / "bad.toml"
    bad.write_text("[admin.vision]\ncoarse_strid = 8\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="unknown key admin.vision.coarse_strid"):
        load_admin_config(bad)
    bad.write_text("[admin.vision]\ncoarse_stride = 3\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"^admin\.vision\.coarse_stride = 3: must be one of"):
        load_admin_config(bad)
