"""The simulated camera's LED colour balance: emitter imbalance and crosstalk per robot
(``appearance.led_mixing``, ``led_mixing_jitter``), default off."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from administrator.config import AdminConfig
from administrator.frames import Frame
from administrator.vision import Vision
from shared.errors import ConfigError
from shared.palette import PaletteConfig
from sim.camera.config import AppearanceConfig, RenderConfig, SensorConfig
from sim.camera.render import Renderer, RobotPose

# a red die 25 % strong, a blue one 25 % weak, and the crosstalk of ordinary RGB LEDs
IMBALANCE = ((1.25, 0.06, 0.02), (0.05, 1.0, 0.05), (0.02, 0.08, 0.75))
SMALL = SensorConfig(width_px=320, height_px=240)


def _cfg(mixing=None, jitter=0.0) -> RenderConfig:
    a = AppearanceConfig() if mixing is None else AppearanceConfig(led_mixing=mixing, led_mixing_jitter=jitter)
    return RenderConfig(sensor=SMALL, appearance=a)


def _front_hue(cfg: RenderConfig, ident: int) -> float:
    pal = PaletteConfig(robots=6)
    r = Renderer(cfg, pal)
    raw = r.render_raw([RobotPose(ident, 160.0, 120.0, 0.3)], np.random.default_rng(0))
    admin = AdminConfig(palette=pal)
    admin = dataclasses.replace(admin, vision=dataclasses.replace(admin.vision, principal_point_px=(159.5, 119.5)))
    det = Vision(admin).detect(Frame(raw, 0.0, 0))
    assert len(det) == 1
    return float(det.front_hue_deg[0])


def test_default_is_the_nominal_led():
    a = AppearanceConfig()
    assert a.led_mixing == ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)) and a.led_mixing_jitter == 0.0
    assert Renderer(_cfg())._look(3).mixing is None


def test_imbalance_pulls_magenta_towards_red():
    nominal = _front_hue(_cfg(), 5)  # identity 5 shows magenta in front
    shifted = _front_hue(_cfg(IMBALANCE), 5)
    assert 285.0 < nominal < 315.0
    # more red than blue: the hue moves from magenta (300) towards red (360)
    assert shifted > nominal + 12.0


def test_robots_differ_with_jitter_and_are_reproducible():
    r = Renderer(_cfg(IMBALANCE, jitter=0.1))
    m0, m1 = r._look(0).mixing, r._look(1).mixing
    assert m0.shape == (3, 3, 3) and not np.allclose(m0, m1)
    np.testing.assert_array_equal(m0, Renderer(_cfg(IMBALANCE, jitter=0.1))._look(0).mixing)
    # the other differences of a robot stay those it has without mixing
    np.testing.assert_array_equal(r._look(0).front_gain, Renderer(_cfg())._look(0).front_gain)


def test_bad_mixing_is_refused():
    with pytest.raises(ConfigError, match="led_mixing"):
        AppearanceConfig(led_mixing=((1.0, 0.0), (0.0, 1.0), (0.0, 0.0, 1.0)))
    with pytest.raises(ConfigError, match="led_mixing"):
        AppearanceConfig(led_mixing=((3.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)))
