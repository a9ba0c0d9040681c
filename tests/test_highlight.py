"""Highlights are not LEDs: a broad highlight of the room light on the shell must not pass for
the half matrix, and a heading must not turn round between frames when the robot cannot have
turned; a reading that nothing can settle is reported, not guessed."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from administrator.config import AdminConfig, TrackerConfig
from administrator.frames import Frame
from administrator.pipeline import Administrator
from administrator.tracking import TRACKED, Tracker
from administrator.vision import Detections, Vision
from shared.palette import PaletteConfig
from sim.camera.config import AppearanceConfig, RenderConfig, SceneConfig, SensorConfig
from sim.camera.render import Renderer, RobotPose
from sim.camera.scenes import contact_sequence

R = 15.56
PAL = PaletteConfig(robots=10)
HIGHLIGHT_R = 0.25  # sigma of the ceiling light's highlight: a quarter of the shell's radius


def _wrap_deg(a: float) -> float:
    return abs(math.degrees((a + math.pi) % (2 * math.pi) - math.pi))


@pytest.mark.parametrize("level_dn", [450.0, 650.0])
def test_a_turned_round_reading_never_claims_to_be_settled(level_dn):
    # one robot in a small frame, every heading: where the highlight lies on the front half
    # a frame can read it the wrong way round, but it must then say it is not sure
    pp = (79.5, 59.5)
    cfg = RenderConfig(
        sensor=SensorConfig(width_px=160, height_px=120),
        appearance=AppearanceConfig(specular_dn=level_dn, specular_radius_r=HIGHLIGHT_R),
        scene=SceneConfig(principal_point_px=pp),
    )
    admin = AdminConfig(palette=PAL)
    admin = dataclasses.replace(admin, vision=dataclasses.replace(admin.vision, principal_point_px=pp))
    vision = Vision(admin)
    renderer = Renderer(cfg, PAL)
    settle = admin.tracker.orientation_settle
    found = clear = 0
    for k, deg in enumerate(range(0, 360, 15)):
        pose = RobotPose(2, 80.0, 60.0, math.radians(deg))
        det = vision.detect(Frame(renderer.render_raw([pose], np.random.default_rng(k)), 0.0, k))
        assert len(det) == 1
        found += 1
        err = _wrap_deg(det.heading_rad[0] - pose.heading_rad)
        if err > 90:
            assert det.orientation[0] < settle, (deg, det.orientation[0])
        else:
            assert err < 3.0
            clear += det.orientation[0] >= settle
    assert found == 24 and clear >= 12  # most headings settle on their own


@pytest.fixture(scope="module")
def sequences():
    return contact_sequence(np.random.default_rng(4), 56, frame_rate_hz=42.0)


@pytest.mark.parametrize("level_dn", [450.0, 650.0])
def test_tracked_headings_stay_right_under_a_broad_highlight(sequences, level_dn):
    renderer = Renderer(
        RenderConfig(appearance=AppearanceConfig(specular_dn=level_dn, specular_radius_r=HIGHLIGHT_R)), PAL
    )
    admin = Administrator(AdminConfig(palette=PAL))
    rng = np.random.default_rng(5)
    errors, tracked, settled, truth = [], 0, 0, 0
    for k, poses in enumerate(sequences):
        state = admin.process(Frame(renderer.render_raw(poses, rng), k / 42.0, k)).state
        for p in poses:
            truth += 1
            if state.status[p.id] != TRACKED:
                continue
            tracked += 1
            if state.heading_settled[p.id]:
                settled += 1
                errors.append(_wrap_deg(state.heading_rad[p.id] - p.heading_rad))
    e = np.asarray(errors)
    assert tracked / truth >= 0.99
    assert settled / tracked >= 0.9  # the rest: reported unsettled, early in the sequence
    assert np.percentile(e, 95) <= 3.0
    assert e.max() < 90.0  # no front/back flip among settled headings
    flips = admin.tracker.heading_flips
    assert flips["corrected"] > 0  # the highlight did turn readings round, and they were turned back


def _det(xy, heading, orientation, n_ids=2, ident=0) -> Detections:
    post = np.full((1, n_ids), 0.05 / (n_ids - 1))
    post[0, ident] = 0.95
    ll = np.log(post)
    return Detections(
        np.asarray([xy], float),
        np.asarray([heading], float),
        ll,
        np.asarray([ident]),
        np.asarray([0.95]),
        np.ones(1),
        np.zeros(1, bool),
        np.full(1, np.nan),
        np.full(1, np.nan),
        np.zeros(1, np.int64),
        1,
        orientation=np.asarray([orientation], float),
        identity_loglik_flipped=np.log(np.full((1, n_ids), 1.0 / n_ids)),
    )


def test_the_turn_bound_turns_a_reversed_reading_back():
    tr = Tracker(TrackerConfig(), [0, 1], R)
    t, dt = 0.0, 1 / 42
    for k in range(5):
        s = tr.update(t, _det((100 + 1.5 * k, 100), 0.0, 0.9))
        t += dt
    assert s.heading_settled[0]
    # the highlight makes the next frames read the robot the wrong way round
    for k in range(5, 10):
        s = tr.update(t, _det((100 + 1.5 * k, 100), math.pi, 0.2))
        t += dt
        assert s.status[0] == TRACKED and abs(s.heading_rad[0]) < 1e-9
    assert tr.heading_flips == {"corrected": 5, "unsettled": 0}


def test_a_reversed_reading_after_a_long_gap_is_reported_not_guessed():
    tr = Tracker(TrackerConfig(lost_after_s=2.0), [0, 1], R)
    tr.update(0.0, _det((100, 100), 0.0, 0.9))
    # 0.3 s unseen: it could have turned round; an unclear frame cannot settle it
    s = tr.update(0.3, _det((100, 100), math.pi, 0.2))
    assert not s.heading_settled[0]
    assert tr.heading_flips == {"corrected": 0, "unsettled": 1}


def test_travel_settles_a_robot_first_seen_the_wrong_way_round():
    cfg = TrackerConfig()
    tr = Tracker(cfg, [0, 1], R)
    t, dt = 0.0, 1 / 42
    # rolling towards +x at 84 px/s, read facing -x with no clear half matrix
    for k in range(cfg.settle_frames + 4):
        s = tr.update(t, _det((100 + 2.0 * k, 100), math.pi, 0.2))
        t += dt
    assert s.heading_settled[0] and abs(s.heading_rad[0]) < 1e-9
    # turned round once by its travel, then every reading after it by the turn bound
    assert tr.heading_flips["corrected"] >= 2
