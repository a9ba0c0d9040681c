"""The simulated camera: deterministic, raw RG10 like the real one, and physically plausible
(noise follows the electrons, clipping, colour filters, vignetting, perspective)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from shared.errors import ConfigError, InputError
from shared.palette import PaletteConfig
from sim.camera.config import AppearanceConfig, ExposureConfig, OpticsConfig, RenderConfig, SceneConfig, SensorConfig
from sim.camera.render import (
    NOISE_CODES,
    Renderer,
    RobotPose,
    demosaic_bgr8,
    noise_codes,
    normal_quantiles,
    poses_from_json,
)


def small(**sensor) -> RenderConfig:
    s = {"width_px": 320, "height_px": 240, **sensor}
    return RenderConfig(
        sensor=SensorConfig(**s), scene=SceneConfig(principal_point_px=(160.0, 120.0), camera_height_px=1022.0)
    )


def test_same_seed_same_frame_other_seed_other_noise():
    r = Renderer(small())
    poses = [RobotPose(0, 100.0, 100.0, 0.3), RobotPose(1, 200.0, 150.0, -2.0)]
    a = r.render_raw(poses, np.random.default_rng(5))
    b = Renderer(small()).render_raw(poses, np.random.default_rng(5))
    c = r.render_raw(poses, np.random.default_rng(6))
    assert a.dtype == np.uint16 and a.shape == (240, 320)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.max() <= 1023


def test_rng_must_be_a_generator():
    with pytest.raises(InputError, match="Generator"):
        Renderer(small()).render_raw([], 5)


def test_bayer_sites_see_the_led_colour():
    # robot 0 shows red front and back LEDs: R sites (even, even) must outshine B sites there
    pal = PaletteConfig(robots=1)
    assert pal.pattern(0).front_rgb == (255, 0, 0)
    r = Renderer(small(noise_scale=0.0), pal)
    sig = r.render_signal([RobotPose(0, 160.0, 120.0, 0.0)])
    x, y = 2 * int(round((160 + 0.7 * 15.56) / 2)), 120  # the front LED, to the right (even: an R site)
    win = sig[y - 4 : y + 4, x - 4 : x + 4]
    red, blue = win[0::2, 0::2].max(), win[1::2, 1::2].max()
    assert red > 5 * blue


def test_shot_noise_grows_with_the_signal():
    cfg = small(prnu=0.0, hot_pixels=0)
    r = Renderer(dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, floor_texture=0.0)))
    frames = np.stack([r.render_raw([], np.random.default_rng(k)).astype(float) for k in range(8)])
    bright = Renderer(dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, floor_texture=0.0, floor_dn=400.0)))
    frames_b = np.stack([bright.render_raw([], np.random.default_rng(k)).astype(float) for k in range(8)])
    var_dim = frames[:, 100:140, 100:140].var(axis=0).mean()
    var_bright = frames_b[:, 100:140, 100:140].var(axis=0).mean()
    mean_ratio = (frames_b.mean() - 4) / (frames.mean() - 4)
    # Poisson: variance in DN grows linearly with the mean (read noise adds a little to both)
    assert var_bright / var_dim == pytest.approx(mean_ratio, rel=0.25)


def test_noise_codes_map_to_standard_normals():
    q = normal_quantiles()
    assert q.shape == (NOISE_CODES,) and q.dtype == np.float32
    assert np.all(np.diff(q) > 0) and np.allclose(q, -q[::-1], atol=1e-6)  # increasing, symmetric
    assert 4.3 < q[-1] < 4.35  # the table's tails stop at the middle of its last slice
    codes = noise_codes(np.random.default_rng(1), (600, 801))  # an odd size: codes come four per draw
    assert codes.shape == (600, 801) and codes.dtype == np.uint16
    assert np.array_equal(codes, noise_codes(np.random.default_rng(1), (600, 801)))
    z = q[codes].astype(np.float64)
    assert abs(z.mean()) < 5e-3 and abs(z.std() - 1.0) < 5e-3
    # the tails of a normal, not of a uniform or a truncated shape: P(|z| > 2) and P(|z| > 3)
    assert np.mean(np.abs(z) > 2.0) == pytest.approx(0.0455, rel=0.03)
    assert np.mean(np.abs(z) > 3.0) == pytest.approx(0.0027, rel=0.15)
    # successive codes are independent: no correlation between neighbours in a row
    assert abs(np.corrcoef(z[:, :-1].ravel(), z[:, 1:].ravel())[0, 1]) < 5e-3


def test_internal_lights_carry_their_power():
    # area-averaged LED discs: the patch holds each LED's colour times its area (the
    # supersampled edge costs at most a few per cent), the matrix's dots likewise
    from shared.compile import compiled

    k = compiled("sim.camera.kernels")
    leds = np.array([[6.0, 0.0, 100.0, 0.0, 0.0], [-6.0, 0.0, 0.0, 0.0, 50.0]], np.float32)
    out = np.empty((41, 41, 3), np.float32)
    r2 = 3.0**2
    k.internal_emission(
        -20,
        -20,
        4,
        0.3,
        -0.2,
        1.0,
        0.0,
        r2,
        leds,
        1.0,
        0.35,
        np.zeros((8, 8, 3), np.float32),
        np.ones(3, np.float32),
        out,
    )
    area = np.pi * r2
    assert out[:, :, 0].sum() == pytest.approx(100.0 * area, rel=0.03)
    assert out[:, :, 2].sum() == pytest.approx(50.0 * area, rel=0.03)
    assert out[:, :, 1].sum() == 0.0
    # the red LED sits in front (+x for heading 0), the blue one behind
    assert out[:, 26, 0].sum() > 0 and out[:, 26, 2].sum() == 0 and out[:, 14, 2].sum() > 0
    matrix = np.zeros((8, 8, 3), np.float32)
    matrix[4:] = 0.5  # the back half at half white
    # a pitch of 5 px puts 20 samples across each dot's pitch, so 0.7 of it is 14 samples
    k.internal_emission(
        -20, -20, 4, 0.0, 0.0, 1.0, 0.0, 0.0, leds, 5.0, 0.35, matrix, np.full(3, 10.0, np.float32), out
    )
    dot_area = (5.0 * 0.7) ** 2
    assert out[:, :, 1].sum() == pytest.approx(32 * dot_area * 0.5 * 10.0, rel=1e-5)
    assert out[:, 21:, 1].sum() == 0.0  # behind the centre only (row 0 is the front edge)


def test_overexposure_clips_at_the_top_of_the_range():
    cfg = small()
    hot = dataclasses.replace(cfg, exposure=ExposureConfig(shutter_s=0.2))
    raw = Renderer(hot).render_raw([RobotPose(0, 160.0, 120.0, 0.0)], np.random.default_rng(0))
    assert raw.max() == 1023
    assert (raw == 1023).sum() > 20


def test_vignetting_darkens_corners():
    cfg = small(noise_scale=0.0, prnu=0.0, hot_pixels=0)
    cfg = dataclasses.replace(
        cfg, scene=dataclasses.replace(cfg.scene, floor_texture=0.0), optics=OpticsConfig(vignetting=0.4)
    )
    sig = Renderer(cfg).render_signal([])
    assert sig[:8, :8].mean() / sig[116:124, 156:164].mean() == pytest.approx(0.6, abs=0.03)


def test_lights_image_further_from_the_axis_than_the_robot_stands():
    # parallax: a robot far from the optical axis shows its lights displaced outwards
    cfg = small(noise_scale=0.0)
    r = Renderer(cfg, PaletteConfig(robots=1))
    shell, _, lights, mag = r._geometry(RobotPose(0, 300.0, 120.0, 0.0))
    hcam, z = 1022.0, 1.35 * 15.56
    assert lights[0] - 300.0 == pytest.approx((300.0 - 160.0) * (hcam / (hcam - z) - 1.0))
    assert shell[0] > 300.0 and lights[0] > shell[0] and mag > 1.0


def test_demosaic_preview_is_8_bit_colour():
    raw = Renderer(small()).render_raw([RobotPose(0, 100.0, 100.0, 0.0)], np.random.default_rng(0))
    bgr = demosaic_bgr8(raw)
    assert bgr.shape == (240, 320, 3) and bgr.dtype == np.uint8


def test_poses_from_json_validates_and_names_the_entry():
    poses = poses_from_json([{"id": 1, "x_px": 5, "y_px": 6.5, "heading_rad": 0.1, "vx_px_s": 3}])
    assert poses[0] == RobotPose(1, 5.0, 6.5, 0.1, 3.0, 0.0, 0.0)
    for bad, match in [
        ({"id": 1, "x_px": 1, "y_px": 1}, "missing 'heading_rad'"),
        ({"id": -1, "x_px": 1, "y_px": 1, "heading_rad": 0}, r"poses\[0\]\.id"),
        ({"id": 1, "x_px": "a", "y_px": 1, "heading_rad": 0}, "finite number"),
        ({"id": 1, "x_px": 1, "y_px": 1, "heading_rad": 0, "z": 1}, "unknown key 'z'"),
        ({"id": 1, "x_px": float("nan"), "y_px": 1, "heading_rad": 0}, "finite"),
    ]:
        with pytest.raises(InputError, match=match):
            poses_from_json([bad])
    with pytest.raises(InputError, match="duplicate"):
        poses_from_json([{"id": 1, "x_px": 1, "y_px": 1, "heading_rad": 0}] * 2)


def test_config_errors_name_the_key():
    with pytest.raises(ConfigError, match="sensor.width_px"):
        SensorConfig(width_px=3)
    with pytest.raises(ConfigError, match="even dimensions"):
        SensorConfig(width_px=321)
    with pytest.raises(ConfigError, match=r"crosstalk\[0\]"):
        OpticsConfig(crosstalk=((0.5, 0.5, 0.5), (0.1, 0.8, 0.1), (0.0, 0.2, 0.8)))
    with pytest.raises(ConfigError, match="appearance.led_offset_r"):
        AppearanceConfig(led_offset_r=0.9, led_radius_r=0.2)


def test_importing_sim_and_shared_stays_headless_and_light():
    code = (
        "import sys, sim, sim.camera, sim.camera.render, sim.camera.config, sim.camera.scenes, "
        "sim.camera.commands, shared, shared.palette, administrator.pipeline, administrator.sources, "
        "administrator.frame_loop, administrator.commands; "
        "print(sorted(m for m in ('cv2', 'numba', 'matplotlib', 'zmq') if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        cwd=str(__import__("pathlib").Path(__file__).resolve().parents[1]),
    )
    assert out.stdout.strip() == "[]"


def test_vision_never_reads_the_renderer():
    # the administrator's vision must work from its own configuration, as with a real camera:
    # none of its modules imports the simulated camera
    code = (
        "import sys, administrator.pipeline, administrator.sources, administrator.frame_loop; "
        "print(sorted(m for m in sys.modules if m.startswith('sim')))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        cwd=str(__import__("pathlib").Path(__file__).resolve().parents[1]),
    )
    assert out.stdout.strip() == "[]"


def test_render_bench_reports_per_frame_times_and_refuses_bad_counts():
    from sim.camera.bench import render_bench

    out = render_bench(robots=2, frames=2)
    assert out["robots"] == 2 and out["frames"] == 2
    assert 0 < out["signal_ms"]["p50"] <= out["frame_ms"]["p99"] and out["fps"] > 0
    for robots, frames in ((0, 2), (2, 0)):
        with pytest.raises(InputError, match="--robots"):
            render_bench(robots=robots, frames=frames)
