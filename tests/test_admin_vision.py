"""Vision on rendered frames with known truth: accuracy, contacts, identity, formats, exposure."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from administrator.config import AdminConfig, VisionConfig
from administrator.evaluate import Score, in_contact, truth_arrays
from administrator.frames import Frame
from administrator.vision import Vision, hue_deg
from shared.palette import PaletteConfig
from sim.camera.config import ExposureConfig, RenderConfig
from sim.camera.render import Renderer, RobotPose, demosaic_bgr8
from sim.camera.scenes import random_scene

R = 15.56


@pytest.fixture(scope="module")
def scenes():
    """Three frames of 12 robots, a third of them touching, rolling at the paper's speed."""
    rng = np.random.default_rng(11)
    pal = PaletteConfig(robots=12)
    renderer = Renderer(None, pal)
    out = []
    for _ in range(3):
        poses = random_scene(12, rng, contact_fraction=0.35, speed_px_s=62.0)
        out.append((poses, renderer.render_raw(poses, rng)))
    return pal, out


def score(pal, frames, fmt="BayerRG10", convert=None) -> dict:
    vision = Vision(AdminConfig(palette=pal))
    sc = Score()
    for k, (poses, raw) in enumerate(frames):
        img = raw if convert is None else convert(raw)
        sc.add_detections(vision.detect(Frame(img, 0.0, k, fmt)), poses, R)
    return sc.summary()


def test_accuracy_on_noisy_blurred_frames_with_contacts(scenes):
    pal, frames = scenes
    s = score(pal, frames)
    assert s["robots_in_contact"] >= 6
    assert s["recall"] == 1.0 and s["false_positives"] == 0
    assert s["position_error_px"]["median"] < 0.5
    assert s["heading_error_deg"]["median"] < 2.0 and s["heading_error_deg"]["p99"] < 5.0
    assert s["identity_accuracy_no_contact"] == 1.0
    assert s["identity_accuracy_contact"] == 1.0


def test_colour_frames_and_8_bit_mosaics_work_too(scenes):
    pal, frames = scenes
    s = score(pal, frames, "BGR8", demosaic_bgr8)
    assert s["recall"] == 1.0 and s["identity_accuracy_no_contact"] == 1.0
    assert s["position_error_px"]["median"] < 0.6
    s8 = score(pal, frames, "BayerRG8", lambda raw: (raw >> 2).astype(np.uint8))
    assert s8["recall"] == 1.0 and s8["identity_accuracy_no_contact"] == 1.0


def test_parallax_correction_is_what_makes_corner_robots_accurate():
    # robots near the corners: their lights image ~15 px outwards; without the correction the
    # error would be that large
    pal = PaletteConfig(robots=4)
    poses = [
        RobotPose(0, 80.0, 80.0, 0.5),
        RobotPose(1, 1840.0, 80.0, 2.0),
        RobotPose(2, 80.0, 1120.0, -1.0),
        RobotPose(3, 1840.0, 1120.0, 3.0),
    ]
    raw = Renderer(None, pal).render_raw(poses, np.random.default_rng(0))
    good = Vision(AdminConfig(palette=pal)).detect(Frame(raw, 0.0, 0))
    flat = Vision(AdminConfig(palette=pal, vision=VisionConfig(light_height_m=0.0))).detect(Frame(raw, 0.0, 0))
    ids, xy, _ = truth_arrays(poses)
    for det, bound in ((good, 0.8), (flat, None)):
        order = np.argsort(det.identity)
        assert list(det.identity[order]) == [0, 1, 2, 3]
        err = np.hypot(*(det.xy_px[order] - xy).T)
        if bound is not None:
            assert err.max() < bound
        else:
            assert err.min() > 8.0


@pytest.mark.parametrize("shutter_s", [0.01, 0.05])
def test_exposure_off_by_a_factor_of_two_and_a_half_still_works(shutter_s):
    pal = PaletteConfig(robots=10)
    rng = np.random.default_rng(3)
    cfg = dataclasses.replace(RenderConfig(), exposure=ExposureConfig(shutter_s=shutter_s))
    poses = random_scene(10, rng, contact_fraction=0.2)
    raw = Renderer(cfg, pal).render_raw(poses, rng)
    sc = Score()
    sc.add_detections(Vision(AdminConfig(palette=pal)).detect(Frame(raw, 0.0, 0)), poses, R)
    s = sc.summary()
    assert s["recall"] >= 0.9
    assert s["position_error_px"]["median"] < 0.5


def test_touching_robots_face_to_face_are_both_found():
    # front LEDs facing each other across the contact: the hardest case for segmentation
    pal = PaletteConfig(robots=12)
    rng = np.random.default_rng(4)
    cases = [(0, 1), (3, 9), (2, 8), (5, 11)]  # include same-coloured fronts (3 and 9 share one)
    poses = []
    for k, (a, b) in enumerate(cases):
        x, y = 300.0 + 400 * k, 600.0
        poses += [RobotPose(a, x, y, 0.0), RobotPose(b, x + 2 * R + 0.5, y, math.pi)]
    raw = Renderer(None, pal).render_raw(poses, rng)
    det = Vision(AdminConfig(palette=pal)).detect(Frame(raw, 0.0, 0))
    sc = Score()
    sc.add_detections(det, poses, R)
    s = sc.summary()
    assert in_contact(truth_arrays(poses)[1], R).all()
    assert s["recall"] == 1.0 and s["false_positives"] == 0
    assert s["identity_accuracy_contact"] == 1.0
    assert s["position_error_px"]["max"] < 1.0


def test_an_empty_arena_gives_no_detections():
    raw = Renderer().render_raw([], np.random.default_rng(0))
    det = Vision().detect(Frame(raw, 0.0, 0))
    assert len(det) == 0 and det.dropped is None


def test_hue_of_rgb():
    np.testing.assert_allclose(
        hue_deg(np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0]])), [0, 120, 240, 60]
    )
    assert np.isnan(hue_deg(np.array([5.0, 5.0, 5.0])))


def test_wrong_measured_hue_count_is_an_error():
    from shared.errors import InputError

    with pytest.raises(InputError, match="measured_hues_deg"):
        Vision(AdminConfig(vision=VisionConfig(measured_hues_deg=(0.0, 120.0))))


def test_the_floor_estimate_waits_for_between_frames_and_changes_nothing_it_finds(scenes, monkeypatch):
    """The floor's level is estimated from a due frame's coarse image after that frame
    (``refresh_background``, off the latency's path), or at the start of the next frame when
    nobody asked: the same samples either way, so the same detections."""
    pal, frames = scenes
    every = 4
    cfg = AdminConfig(palette=pal, vision=VisionConfig(background_every=every))
    asked, lazy = Vision(cfg), Vision(cfg)
    phase = {"now": ""}
    made = {"asked": [], "lazy": []}
    for name, v in (("asked", asked), ("lazy", lazy)):
        original = v._estimate_floor

        def counting(name=name, original=original):
            made[name].append(phase["now"])
            original()

        monkeypatch.setattr(v, "_estimate_floor", counting)
    floors = []
    for k in range(13):
        raw = frames[k % len(frames)][1]
        if k in (5, 6, 7, 8):  # the floor brightens for a while: the estimate must follow
            raw = np.minimum(raw.astype(np.int32) + 24, 1023).astype(np.uint16)
        phase["now"] = "detect"
        a = asked.detect(Frame(raw, k / 40.0, k))
        b = lazy.detect(Frame(raw, k / 40.0, k))
        phase["now"] = "refresh"
        asked.refresh_background()
        floors.append(asked._floor[0])
        np.testing.assert_array_equal(a.xy_px, b.xy_px)
        np.testing.assert_array_equal(a.identity, b.identity)
    # the first frame's, then one every `every` frames (after frames 3, 7, 11)
    assert made["asked"] == ["detect", "refresh", "refresh", "refresh"]
    assert made["lazy"] == ["detect"] * 4  # and at the start of frames 4, 8 and 12 instead
    assert not lazy._floor_due and not asked._floor_due
    assert floors[7] > floors[3] + 10 and floors[11] < floors[7] - 10


@pytest.mark.parametrize("stride", [2, 4, 8])
@pytest.mark.parametrize("dtype, black, scale, top", [(np.uint16, 4.0, 1.0, 1023), (np.uint8, 1.0, 1023 / 255, 255)])
def test_the_coarse_pass_is_red_plus_green_of_every_strideth_quad(stride, dtype, black, scale, top):
    """The compiled coarse pass (one loop per literal stride) against numpy: R + G of the
    quad's red row above black, times scale, on every stride-th quad; its peak is the OR of
    what it read, above ``top`` exactly when a value read is (a bright pixel it does not read
    changes nothing)."""
    from administrator.vision import kernels

    k = kernels()
    rng = np.random.default_rng(stride)
    raw = rng.integers(0, top + 1, size=(98, 130), dtype=dtype)
    hc, wc = (raw.shape[0] - 2) // stride + 1, (raw.shape[1] - 2) // stride + 1
    coarse, peak = np.zeros((hc, wc), np.float32), np.zeros(1, np.int64)
    k.coarse_mosaic(raw, stride, black, scale, coarse, peak)
    r = raw[::stride, ::stride][:hc, :wc].astype(np.float64)
    g = raw[::stride, 1::stride][:hc, :wc].astype(np.float64)
    np.testing.assert_array_equal(coarse, ((r + g - 2.0 * black) * scale).astype(np.float32))
    assert peak[0] <= top
    if dtype == np.uint16:
        unread = raw.copy()
        unread[1, 0] = 4000  # the blue row: never read
        k.coarse_mosaic(unread, stride, black, scale, coarse, peak)
        assert peak[0] <= top
        raw[stride, stride + 1] = 1024  # a green sample one bit too many
        k.coarse_mosaic(raw, stride, black, scale, coarse, peak)
        assert peak[0] > top
