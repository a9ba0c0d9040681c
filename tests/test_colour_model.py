"""Identity from a measured colour model (``flock calibrate colours``, ``vision.colour_model``):
with a 25 % red/blue emitter imbalance and crosstalk the nominal hues misread identities;
after the robots showed each colour to the camera, identity is back above 99.5 %."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from administrator.config import AdminConfig
from administrator.evaluate import Score
from administrator.frames import Frame
from administrator.vision import Vision
from deploy.calibrate.colours import colour_pattern, measure_colours, separations, write_colour_model
from shared.errors import ConfigError
from shared.palette import ChromaGaussian, ColourModel, PaletteConfig, evenly_spaced
from sim.camera.config import AppearanceConfig, RenderConfig
from sim.camera.render import Renderer
from sim.camera.scenes import random_scene

from rendered_rig import RenderedRig

IMBALANCE = ((1.25, 0.06, 0.02), (0.05, 1.0, 0.05), (0.02, 0.08, 0.75))
RADIUS = 15.56
PAPER_SPEED_PX_S = 62.0


def _render_cfg() -> RenderConfig:
    return RenderConfig(appearance=AppearanceConfig(led_mixing=IMBALANCE, led_mixing_jitter=0.05))


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    pal = PaletteConfig(robots=10)
    renderer = Renderer(_render_cfg(), pal)
    poses = random_scene(10, np.random.default_rng(3), radius_px=RADIUS, contact_fraction=0.0)
    rig = RenderedRig(renderer, AdminConfig(palette=pal), poses)
    model, report = measure_colours(rig, pal, frames=3, settle_s=0.0, timeout_s=120.0)
    path = tmp_path_factory.mktemp("colours") / "model.json"
    write_colour_model(path, model)
    return pal, renderer, path, model, report, rig


def _identity(renderer: Renderer, admin: AdminConfig, frames: int, seed: int) -> dict:
    vision = Vision(admin)
    score = Score()
    rng = np.random.default_rng(seed)
    for k in range(frames):
        poses = random_scene(10, rng, radius_px=RADIUS, speed_px_s=PAPER_SPEED_PX_S)
        score.add_detections(vision.detect(Frame(renderer.render_raw(poses, rng), 0.0, k)), poses, RADIUS)
    s = score.summary()
    n_free, n_contact = score.id_total_free, score.id_total_contact
    s["identity"] = (score.id_correct_free + score.id_correct_contact) / (n_free + n_contact)
    return s


def test_the_routine_locates_then_shows_every_colour(calibrated):
    pal, _, _, model, report, rig = calibrated
    assert report["located"] == rig.identities and report["misses"] == 0
    # one robot alone per locating round, then every colour on every robot, then identities again
    assert len(rig.shown) == rig.robots + len(pal.colours) + 1
    lit = [sum(p.matrix_level > 0 for p in round_) for round_ in rig.shown[: rig.robots]]
    assert lit == [1] * rig.robots
    assert rig.shown[rig.robots] == [colour_pattern(pal, 0)] * rig.robots
    assert {i for i, _, _ in model.robots} == set(rig.identities)
    assert all(g is not None and g.n >= 3 * 2 * rig.robots for g in model.pooled)
    # the camera sees magenta (colour 5) pulled towards red: closer to red than nominal
    assert separations(model)[0]["sigmas"] > 3.0


def test_identity_reaches_the_goal_after_calibration(calibrated):
    pal, renderer, path, _, _, _ = calibrated
    nominal = _identity(renderer, AdminConfig(palette=pal), 16, seed=11)
    admin = AdminConfig(palette=pal, vision=dataclasses.replace(AdminConfig().vision, colour_model=str(path)))
    measured = _identity(renderer, admin, 16, seed=11)
    assert nominal["identity"] < 0.995  # the nominal hues misread the imbalanced LEDs
    assert measured["identity"] >= 0.995
    assert measured["recall"] >= 0.99 and measured["false_positives"] == 0


def test_model_file_round_trips_and_is_checked(calibrated, tmp_path):
    pal, _, path, model, _, _ = calibrated
    data = json.loads(path.read_text())
    again = ColourModel.from_json(data)
    np.testing.assert_allclose(again.identity_table(pal), model.identity_table(pal), rtol=1e-4)
    with pytest.raises(ConfigError, match="measure again"):
        model.identity_table(evenly_spaced(7, 10))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**data, "version": 2}))
    with pytest.raises(ConfigError, match="colour_model.*version"):
        Vision(AdminConfig(palette=pal, vision=dataclasses.replace(AdminConfig().vision, colour_model=str(bad))))
    with pytest.raises(ConfigError, match="cannot read"):
        Vision(
            AdminConfig(palette=pal, vision=dataclasses.replace(AdminConfig().vision, colour_model=str(tmp_path / "x")))
        )
    with pytest.raises(ConfigError, match="positive definite"):
        ChromaGaussian((0.3, 0.3), ((1.0, 2.0), (2.0, 1.0)))


def test_a_robot_not_measured_uses_the_pooled_model(calibrated):
    pal, _, _, model, _, _ = calibrated
    partial = ColourModel(model.colours, model.pooled, model.robots[:3])
    table = partial.identity_table(pal)
    absent = next(k for k in range(pal.robots) if k not in {i for i, _, _ in partial.robots})
    f, _ = pal.indices(absent)
    assert table[absent][0][:2] == pytest.approx(model.pooled[f].mean)


@pytest.mark.slow
def test_calibrate_colours_on_the_emulated_rig(tmp_path):
    cfg = tmp_path / "rig.toml"
    cfg.write_text(
        "[render.appearance]\nled_mixing = " + json.dumps([list(r) for r in IMBALANCE]) + "\nled_mixing_jitter = 0.05\n"
    )
    out = tmp_path / "model.json"
    proc = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "calibrate", "colours", "--sim", "--robots", "2", "--config", str(cfg)]
        + ["--out", str(out), "--json"],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    report = json.loads(proc.stdout)
    assert report["located"] == [0, 1] and report["misses"] == 0
    model = ColourModel.from_json(json.loads(out.read_text()))
    assert all(g is not None for g in model.pooled)
