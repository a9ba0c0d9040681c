"""Identity keeping: assignment, contacts, coasting, lost and found; and through rendered contacts."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from administrator.config import AdminConfig, TrackerConfig
from administrator.evaluate import TrackScore
from administrator.frames import Frame
from administrator.kernels import track as track_kernels
from administrator.kernels.track import TrackerParams
from administrator.pipeline import Administrator
from administrator.tracking import COASTING, LOST, TRACKED, UNSEEN, Tracker
from administrator.vision import Detections
from shared.compile import compiled
from shared.palette import PaletteConfig
from sim.camera.render import Renderer
from sim.camera.scenes import contact_sequence

R = 15.56


def detections(xy, ids, n_ids, confidence=0.95) -> Detections:
    """Detections at ``xy`` whose colours say ``ids`` with ``confidence`` (None: no clue)."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    d = xy.shape[0]
    post = np.full((d, n_ids), 1.0 / n_ids)
    for j, k in enumerate(ids):
        if k is not None:
            post[j] = (1 - confidence) / max(1, n_ids - 1)
            post[j, k] = confidence if n_ids > 1 else 1.0
    ll = np.log(post)
    return Detections(
        xy,
        np.zeros(d),
        ll,
        post.argmax(1),
        post.max(1),
        np.ones(d),
        np.zeros(d, bool),
        np.full(d, np.nan),
        np.full(d, np.nan),
        np.zeros(d, np.int64),
        d,
    )


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 5), st.integers(0, 3), st.randoms(use_true_random=False))
def test_assignment_is_optimal(n, extra, rnd):
    m = n + extra
    cost = np.array([[rnd.uniform(0, 10) for _ in range(m)] for _ in range(n)])
    tracker = Tracker(TrackerConfig(), [0], R)
    row_of_col = tracker._assign(cost)
    rows = sorted(int(r) for r in row_of_col if r >= 0)
    assert rows == list(range(n))
    total = sum(cost[r, c] for c, r in enumerate(row_of_col) if r >= 0)
    best = min(sum(cost[i, p[i]] for i in range(n)) for p in itertools.permutations(range(m), n))
    assert total == pytest.approx(best)


def test_colour_beats_motion_when_robots_cross():
    # two robots pass so close that motion alone would swap them: their colours decide
    tr = Tracker(TrackerConfig(), [0, 1], R)
    tr.update(0.0, detections([[100, 100], [131, 100]], [0, 1], 2))
    tr.update(0.1, detections([[110, 100], [121, 100]], [0, 1], 2))
    s = tr.update(0.2, detections([[121, 100], [110, 100]], [0, 1], 2))
    assert list(s.status) == [TRACKED, TRACKED]
    np.testing.assert_allclose(s.xy_px[0], [121, 100])  # robot 0 went on to the right
    assert s.contacts == [(0, 1)]


def test_coasting_lost_and_found():
    cfg = TrackerConfig(lost_after_s=0.3)
    tr = Tracker(cfg, [0, 1, 2], R)
    s = tr.update(0.0, detections([[100, 100], [300, 300]], [0, 1], 3))
    assert list(s.status) == [TRACKED, TRACKED, UNSEEN]
    assert ("found", 0) in s.events and ("found", 1) in s.events
    s = tr.update(0.1, detections([[101, 100]], [0], 3))
    assert s.status[1] == COASTING and s.confidence[1] < s.confidence[0]
    s = tr.update(0.5, detections([[103, 100]], [0], 3))
    assert s.status[1] == LOST and ("lost", 1) in s.events and s.confidence[1] == 0.0
    # found again far away, by its colours alone
    s = tr.update(0.6, detections([[104, 100], [900, 500]], [0, 1], 3))
    assert s.status[1] == TRACKED and ("found", 1) in s.events
    np.testing.assert_allclose(s.xy_px[1], [900, 500])


def test_an_unconvincing_detection_does_not_take_a_lost_identity():
    tr = Tracker(TrackerConfig(reacquire_confidence=0.6), [0, 1], R)
    s = tr.update(0.0, detections([[500, 500]], [None], 2))
    assert list(s.status) == [UNSEEN, UNSEEN]
    assert list(s.detection) == [-1, -1]


def test_prediction_follows_a_moving_robot_through_a_missed_frame():
    tr = Tracker(TrackerConfig(velocity_gain=1.0), [0], R)
    for k in range(4):
        tr.update(k * 0.1, detections([[100 + 5 * k, 100]], [0], 1))
    s = tr.update(0.4, detections([], [], 1))
    assert s.status[0] == COASTING
    np.testing.assert_allclose(s.xy_px[0], [120, 100], atol=1e-6)


def test_identities_kept_through_rendered_contacts():
    # two robots orbit each other touching, two brush past each other, six roll elsewhere
    rng = np.random.default_rng(2)
    pal = PaletteConfig(robots=10)
    renderer = Renderer(None, pal)
    admin = Administrator(AdminConfig(palette=pal))
    score = TrackScore()
    frames = contact_sequence(rng, 24, frame_rate_hz=8.0, n_free=6, speed_px_s=62.0)
    contacts_seen = set()
    for k, poses in enumerate(frames):
        res = admin.process(Frame(renderer.render_raw(poses, rng), k / 8.0, k))
        score.add(res.state, poses, R)
        contacts_seen.update(res.state.contacts)
    s = score.summary()
    assert (0, 1) in contacts_seen and (2, 3) in contacts_seen
    assert s["contact_robot_frames"] > 40
    assert s["identity_kept"] == 1.0 and s["swaps"] == 0


def test_the_tracker_parameters_reach_the_kernel_by_name() -> None:
    """Every field of TrackerParams survives the float64 array the kernel takes, in place (a
    field added to the tuple but not to tracker_params, or two swapped, fails), compiled and
    plain; and the tracker builds that array from its configuration field by field."""
    params = TrackerParams(*(float(k) + 0.5 for k in range(len(TrackerParams._fields))))
    array = np.array(params, dtype=np.float64)
    assert track_kernels.tracker_params(array) == params
    assert compiled("administrator.kernels.track").tracker_params(array) == params
    cfg = TrackerConfig()
    tracker = Tracker(cfg, [0, 1], R, contact_margin_px=3.0)
    named = track_kernels.tracker_params(tracker._params)
    assert named.gate_px == cfg.gate_px and named.lost_after_s == cfg.lost_after_s
    assert named.confidence_tau_s == cfg.confidence_tau_s and named.contact_px == 2 * R + 3.0
