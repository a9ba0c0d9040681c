"""Order metrics, collisions and phase classification on constructed states."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.errors import InputError
from shared.metrics import (
    PhaseRule,
    classify,
    collision_agents,
    collision_pairs,
    collision_stats,
    majority_phase,
    milling,
    opacity,
    polarization,
)
from shared.panorama import compute_panoramas


def mill_state(n: int = 10, radius: float = 5.0, direction: float = 1.0):
    angles = np.linspace(0, 2 * math.pi, n, endpoint=False)
    pos = radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return pos, angles + direction * math.pi / 2


def test_perfect_school_has_p_one_and_m_zero() -> None:
    # a school whose shape is symmetric about its centre of mass: each agent's angular momentum
    # about the centre is cancelled by its mirror image's, whatever the common heading
    rng = np.random.default_rng(0)
    half = rng.uniform(-5, 5, (5, 2))
    pos = np.concatenate([half, -half]) + [3.0, -2.0]
    for heading in (0.0, 0.7, 2.0, -2.5):
        heads = np.full(10, heading)
        assert polarization(heads) == pytest.approx(1.0)
        assert milling(pos, heads) == pytest.approx(0.0, abs=1e-12)
    line = np.stack([np.arange(10.0), np.zeros(10)], axis=1)  # a file moving along itself
    assert milling(line, np.zeros(10)) == pytest.approx(0.0, abs=1e-12)


def test_an_asymmetric_school_mills_as_much_as_its_shape_says() -> None:
    # three agents at the corners of a right triangle heading +x: centre (1, 1), offsets
    # (-1, -1), (2, -1), (-1, 2); y_i x e_i = -dy_i / |r_i| = 1/sqrt 2, 1/sqrt 5, -2/sqrt 5
    pos = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]])
    expected = (1 / math.sqrt(2) - 1 / math.sqrt(5)) / 3
    assert milling(pos, np.zeros(3)) == pytest.approx(expected)
    assert polarization(np.zeros(3)) == pytest.approx(1.0)


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_perfect_mill_has_m_one_and_p_zero(direction: float) -> None:
    pos, heads = mill_state(direction=direction)
    assert milling(pos, heads) == pytest.approx(1.0)
    assert polarization(heads) == pytest.approx(0.0, abs=1e-12)


def test_metrics_are_vectorised_over_time() -> None:
    pos, heads = mill_state()
    series_pos = np.stack([pos, pos + 3.0])
    series_heads = np.stack([heads, np.zeros(10)])
    assert milling(series_pos, series_heads).shape == (2,)
    assert polarization(series_heads).tolist() == pytest.approx([0.0, 1.0], abs=1e-12)


def test_known_opacity() -> None:
    # Two agents 4a apart: each sees the other over 2 arcsin(1/4).
    pans = compute_panoramas([[0, 0], [4, 0]], [0, 1])
    expected = 2 * math.asin(0.25) / (2 * math.pi)
    assert opacity([p.coverage for p in pans]) == pytest.approx(expected)


def test_collisions() -> None:
    pos = np.array([[0.0, 0.0], [1.9, 0.0], [10.0, 0.0], [11.5, 0.0], [30.0, 0.0]])
    assert collision_agents(pos) == 4
    assert collision_pairs(pos) == 2
    assert collision_agents(np.array([[0.0, 0.0], [2.0, 0.0]])) == 0  # exactly touching: not closer
    stats = collision_stats(np.array([0, 0, 2, 3, 0, 2]))
    assert stats.time_fraction == pytest.approx(0.5)
    assert stats.mean_agents_when_colliding == pytest.approx(7 / 3)
    assert stats.agents_histogram == (3, 0, 2, 1)


def test_classification_by_thresholds() -> None:
    t = np.arange(1000)
    assert classify(np.full(1000, 0.9), np.full(1000, 0.1), 1.0).phase == "schooling"
    assert classify(np.full(1000, 0.1), np.full(1000, 0.8), 1.0).phase == "milling"
    assert classify(np.full(1000, 0.3), np.full(1000, 0.2), 1.0).phase == "swarming"
    # Alternating stretches of schooling and milling: bistable.
    school = (t // 200) % 2 == 0
    P = np.where(school, 0.9, 0.2)
    M = np.where(school, 0.1, 0.8)
    result = classify(P, M, 1.0)
    assert result.phase == "bistable"
    assert result.schooling_fraction == pytest.approx(0.6, abs=0.02)  # 3 of 5 stretches
    assert result.milling_fraction == pytest.approx(0.4, abs=0.02)
    # Brief excursions below the bistable fraction do not make it bistable.
    M2 = np.where(t < 100, 0.8, 0.1)
    P2 = np.where(t < 100, 0.2, 0.9)
    assert classify(P2, M2, 1.0).phase == "schooling"


def test_classification_smooths_noise() -> None:
    rng = np.random.default_rng(1)
    P = np.clip(0.3 + 0.3 * rng.standard_normal(2000), 0, 1)
    M = np.clip(0.3 + 0.3 * rng.standard_normal(2000), 0, 1)
    assert classify(P, M, 0.5, PhaseRule(smooth_tu=10.0)).phase == "swarming"


def test_classification_rejects_bad_series() -> None:
    with pytest.raises(InputError):
        classify(np.zeros(3), np.zeros(4), 1.0)
    with pytest.raises(InputError):
        classify(np.zeros(3), np.zeros(3), 0.0)


def test_majority_phase() -> None:
    assert majority_phase(["milling", "swarming", "milling"]) == "milling"
    assert majority_phase(["milling", "schooling"]) == "schooling"  # tie: PHASES order
