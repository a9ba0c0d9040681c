"""Vision's goals on frames the project did not draw (:mod:`foreign_camera`: its own LED dies,
dots with gaps, diffusers, two ceiling-light highlights, tape on a textured floor, noise and a
25 % red/blue emitter imbalance with crosstalk, per robot): after ``flock calibrate colours``'s
routine ran on that camera, recall >= 99 %, identity >= 99.5 %, heading p95 <= 3 degrees."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
from foreign_camera import ForeignCamera, ForeignConfig, ForeignRig, ForeignRobot, circling, foreign_admin, scene

from administrator.config import AdminConfig
from administrator.evaluate import Score
from administrator.frames import Frame
from administrator.pipeline import Administrator
from administrator.vision import Vision
from deploy.calibrate.colours import measure_colours, write_colour_model
from shared.palette import PaletteConfig

IMBALANCE = ((1.25, 0.06, 0.02), (0.05, 1.0, 0.05), (0.02, 0.08, 0.75))
PAL = PaletteConfig(robots=10)
# a quarter of the paper's frame (the robots as large): the test's frames draw 4x faster
CFG = ForeignConfig(width=960, height=600, principal_point=(478.0, 301.5), mixing=IMBALANCE, mixing_spread=0.04)


def _admin(model: str = "") -> AdminConfig:
    return foreign_admin(CFG, PAL, model)


@pytest.fixture(scope="module")
def foreign(tmp_path_factory):
    cam = ForeignCamera(CFG, PAL)
    still = scene(10, np.random.default_rng(2), CFG, touching=0.0)
    model, report = measure_colours(ForeignRig(cam, still), PAL, frames=2, settle_s=0.0, timeout_s=120.0)
    assert report["misses"] == 0 and len(report["located"]) == 10
    path = tmp_path_factory.mktemp("foreign") / "colours.json"
    write_colour_model(path, model)
    return cam, str(path)


def test_goals_on_foreign_frames_after_calibration(foreign):
    cam, path = foreign
    vision = Vision(_admin(path))
    score = Score()
    rng = np.random.default_rng(21)
    for k in range(12):
        robots = scene(10, rng, CFG, touching=0.3)
        truth = [SimpleNamespace(id=r.id, x_px=r.x, y_px=r.y, heading_rad=r.heading) for r in robots]
        score.add_detections(vision.detect(Frame(cam.raw(robots, rng), 0.0, k)), truth, CFG.radius_px)
    s = score.summary()
    identity = (score.id_correct_free + score.id_correct_contact) / (score.id_total_free + score.id_total_contact)
    heading = np.asarray(score.heading_err_deg)
    assert s["recall"] >= 0.99 and s["false_positives"] == 0
    assert identity >= 0.995
    assert np.percentile(heading, 95) <= 3.0 and heading.max() < 90.0
    assert s["position_error_px"]["median"] <= 0.5


def test_the_foreign_camera_is_its_own():
    # the renderer draws what the docs say: the lights image further out than the ground point
    cam = ForeignCamera(CFG, PAL)
    c = CFG
    far = ForeignRobot(0, 100.0, 100.0, 0.0)
    det = Vision(_admin()).detect(Frame(cam.raw([far], np.random.default_rng(0)), 0.0, 0))
    assert len(det) == 1 and math.hypot(det.xy_px[0, 0] - 100.0, det.xy_px[0, 1] - 100.0) < 1.0
    shift = (c.camera_height_px / (c.camera_height_px - c.light_height_px) - 1) * math.hypot(100 - 478.0, 100 - 301.5)
    assert shift > 8.0  # without vision's parallax correction the error would be this large


@pytest.mark.parametrize("level_dn", [450.0, 650.0])
def test_tracked_headings_on_foreign_frames_with_a_broad_highlight(foreign, level_dn):
    # the broad ceiling light brighter than the half matrix: single frames read some robots
    # the wrong way round; the tracker's turn bound and their travel must not
    _, path = foreign
    cfg = dataclasses.replace(CFG, highlights=((-0.38, -0.22, 0.10, 380.0), (0.30, -0.30, 0.25, level_dn)))
    cam = ForeignCamera(cfg, PAL)
    admin = Administrator(_admin(path))
    rng = np.random.default_rng(31)
    errors, tracked, truth, right = [], 0, 0, 0
    for k, robots in enumerate(circling(10, 48, np.random.default_rng(5), cfg)):
        state = admin.process(Frame(cam.raw(robots, rng), k / 42.0, k)).state
        for r in robots:
            truth += 1
            if state.status[r.id] != 1:
                continue
            tracked += 1
            right += math.hypot(state.xy_px[r.id, 0] - r.x, state.xy_px[r.id, 1] - r.y) < 0.5 * CFG.radius_px
            if state.heading_settled[r.id]:
                errors.append(
                    abs(math.degrees((state.heading_rad[r.id] - r.heading + math.pi) % (2 * math.pi) - math.pi))
                )
    e = np.asarray(errors)
    assert tracked / truth >= 0.99 and right == tracked  # every track on its own robot
    assert len(e) / tracked >= 0.9
    assert np.percentile(e, 95) <= 3.0 and e.max() < 90.0
