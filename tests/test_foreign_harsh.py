"""The foreign renderer (:mod:`foreign_camera`) at the issue's colour balance
(``HARSH_MIXING``: magenta LEDs at 330-336 degrees of hue): the nominal hues misread robots;
after ``flock calibrate colours``'s routine ran on those frames, recall >= 99 %, identity
>= 99.5 %, heading p95 <= 3 degrees."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
from foreign_camera import (
    HARSH_MIXING,
    HARSH_SPREAD,
    ForeignCamera,
    ForeignConfig,
    ForeignRig,
    ForeignRobot,
    foreign_admin,
    scene,
)

from administrator.evaluate import Score
from administrator.frames import Frame
from administrator.vision import Vision
from deploy.calibrate.colours import measure_colours, write_colour_model
from shared.palette import PaletteConfig, hue_distance_deg

PAL = PaletteConfig(robots=10)
# a quarter of the paper's frame (the robots as large): the frames draw 4x faster
CFG = ForeignConfig(
    width=960, height=600, principal_point=(478.0, 301.5), mixing=HARSH_MIXING, mixing_spread=HARSH_SPREAD
)
MAGENTA = (255, 0, 255)


@pytest.fixture(scope="module")
def harsh(tmp_path_factory):
    cam = ForeignCamera(CFG, PAL)
    still = scene(10, np.random.default_rng(2), CFG, touching=0.0)
    model, report = measure_colours(ForeignRig(cam, still), PAL, frames=2, settle_s=0.0, timeout_s=120.0)
    assert report["misses"] == 0 and len(report["located"]) == 10
    path = tmp_path_factory.mktemp("harsh") / "colours.json"
    write_colour_model(path, model)
    return cam, str(path)


def _score(cam: ForeignCamera, model: str, frames: int = 12, seed: int = 21) -> dict:
    vision = Vision(foreign_admin(CFG, PAL, model))
    score = Score()
    rng = np.random.default_rng(seed)
    for k in range(frames):
        robots = scene(10, rng, CFG, touching=0.3)
        truth = [SimpleNamespace(id=r.id, x_px=r.x, y_px=r.y, heading_rad=r.heading) for r in robots]
        score.add_detections(vision.detect(Frame(cam.raw(robots, rng), 0.0, k)), truth, CFG.radius_px)
    s = score.summary()
    s["identity"] = (score.id_correct_free + score.id_correct_contact) / (score.id_total_free + score.id_total_contact)
    s["heading_p95_deg"] = float(np.percentile(score.heading_err_deg, 95))
    s["heading_max_deg"] = float(np.max(score.heading_err_deg))
    return s


def test_magenta_reads_at_the_issues_hue(harsh):
    # every robot shows magenta on both LEDs: the camera sees it 30-36 degrees towards red
    cam, _ = harsh
    robots = [
        dataclasses.replace(r, front=MAGENTA, back=MAGENTA)
        for r in scene(10, np.random.default_rng(4), CFG, touching=0.0)
    ]
    det = Vision(foreign_admin(CFG, PAL)).detect(Frame(cam.raw(robots, np.random.default_rng(1)), 0.0, 0))
    hues = np.concatenate([det.front_hue_deg, det.back_hue_deg])
    assert len(det) == 10 and np.all(hues >= 0)
    assert 329.0 <= hues.min() and hues.max() <= 337.0 and np.median(hues) >= 331.0
    # the foreign camera's milder default balance keeps magenta within 30 degrees of nominal
    assert hue_distance_deg(float(np.median(hues)), 300.0) > 30.0


def test_the_nominal_hues_misread_robots_there(harsh):
    cam, _ = harsh
    s = _score(cam, "", frames=6)
    assert s["recall"] >= 0.99  # found, but the magenta robot is taken for another
    assert s["identity"] < 0.995


def test_goals_on_harsh_foreign_frames_after_calibration(harsh):
    cam, path = harsh
    s = _score(cam, path)
    assert s["recall"] >= 0.99 and s["false_positives"] == 0
    assert s["identity"] >= 0.995
    assert s["heading_p95_deg"] <= 3.0 and s["heading_max_deg"] < 90.0


def test_a_robot_showing_nothing_is_not_found():
    # the routine's locating rounds rely on dark robots staying unseen
    cam = ForeignCamera(CFG, PAL)
    dark = ForeignRobot(3, 300.0, 200.0, 0.0, front=(0, 0, 0), back=(0, 0, 0), matrix_level=0)
    assert len(Vision(foreign_admin(CFG, PAL)).detect(Frame(cam.raw([dark], np.random.default_rng(0)), 0.0, 0))) == 0
