"""One palette for every part: what the workers set, what the emulated BOLT records, what the
simulated camera renders (from the BOLT's recorded lights) and what vision identifies."""

from __future__ import annotations

import math

import numpy as np
import pytest

from administrator.config import AdminConfig
from administrator.frames import Frame
from administrator.pipeline import Administrator
from shared.bolt import default_identity, identity_pattern
from shared.errors import InputError
from shared.palette import PaletteConfig, evenly_spaced
from sim.camera.config import RenderConfig, SensorConfig
from sim.camera.feed import CameraPlacement, snapshot_poses
from sim.camera.render import Lights, Renderer, RobotPose
from sim.world.protocol import WorldSnapshot


def bolt_lights(pattern) -> Lights:
    """What an emulated BOLT records after a worker set ``pattern`` (matrix ``[y][x]``)."""
    return Lights(pattern.front, pattern.back, np.array(pattern.matrix(), np.uint8))


def test_worker_identity_is_the_palette_pattern():
    pal = PaletteConfig(robots=36)
    for k in range(36):
        ident, pat = identity_pattern(k, pal), pal.pattern(k)
        assert ident.front == pat.front_rgb and ident.back == pat.back_rgb
        assert ident.matrix_level == 128  # the palette's 0.5, as the BOLT's byte
        m = np.array(ident.matrix())
        assert (m[4:] == 128).all() and (m[:4] == 0).all()  # the back half, rows 4..7
    assert default_identity(7) == identity_pattern(7, PaletteConfig())
    other = evenly_spaced(7, 40)
    assert identity_pattern(39, other).front == other.pattern(39).front_rgb
    with pytest.raises(InputError):
        identity_pattern(36)  # beyond the default palette's 36 patterns


def test_a_robot_drawn_from_its_bolt_state_is_the_palette_robot():
    # The renderer draws what the BOLT shows; for a correctly configured robot that is the
    # palette pattern, pixel for pixel.
    cfg = RenderConfig(sensor=SensorConfig(width_px=320, height_px=240))
    r = Renderer(cfg, PaletteConfig(robots=4))
    plain = [RobotPose(k, 60.0 + 70 * k, 110.0 + 8 * k, 0.9 * k - 1.0) for k in range(4)]
    lit = [RobotPose(p.id, p.x_px, p.y_px, p.heading_rad, lights=bolt_lights(identity_pattern(p.id))) for p in plain]
    a = r.render_raw(plain, np.random.default_rng(3))
    b = r.render_raw(lit, np.random.default_rng(3))
    assert np.array_equal(a, b)


def test_vision_reads_what_the_robot_shows_not_who_it_was_meant_to_be():
    pal = PaletteConfig(robots=6)
    r = Renderer(None, pal)
    admin = Administrator(AdminConfig(palette=pal))
    # robot 0 stands there but its BOLT was told robot 4's pattern; robot 1's never got one
    poses = [
        RobotPose(0, 800.0, 600.0, 0.3, lights=bolt_lights(identity_pattern(4, pal))),
        RobotPose(1, 1000.0, 500.0, -1.0, lights=Lights((0, 0, 0), (0, 0, 0), np.zeros((8, 8, 3), np.uint8))),
    ]
    res = admin.process(Frame(r.render_raw(poses, np.random.default_rng(5)), 0.0, 0))
    seen = {d["id"] for d in res.robots() if d["status"] == "tracked"}
    assert seen == {4}


def test_world_snapshot_to_image_poses_with_recorded_lights():
    placement = CameraPlacement()
    n = 2
    matrix = np.zeros((n, 8, 8, 3), np.uint8)
    matrix[1, 4:] = 128
    snap = WorldSnapshot(
        3,
        75_000_000,
        1,
        np.array([[0.0, 0.0], [0.45, -0.27]]),
        np.array([0.0, math.pi / 2]),
        np.array([0.0, 0.14]),
        np.array([[255, 0, 0], [0, 255, 0]], np.uint8),
        np.array([[0, 0, 255], [255, 0, 255]], np.uint8),
        matrix,
        0,
        0,
    )
    poses = snapshot_poses(snap, [0, 1], placement)
    assert (poses[0].x_px, poses[0].y_px) == placement.origin_px
    # 0.45 m right, 0.27 m down (the arena's y is up the image), 2.25 mm per pixel
    assert poses[1].x_px == pytest.approx(959.5 + 200.0) and poses[1].y_px == pytest.approx(599.5 + 120.0)
    assert poses[1].heading_rad == pytest.approx(-math.pi / 2)  # north in the arena is up the image
    assert poses[1].vy_px_s == pytest.approx(-0.14 / placement.metres_per_px)
    assert poses[1].lights.front_rgb == (0, 255, 0) and poses[1].lights.back_rgb == (255, 0, 255)
    assert np.array_equal(poses[1].lights.matrix, matrix[1])
    with pytest.raises(InputError):
        snapshot_poses(snap, [0], placement)
