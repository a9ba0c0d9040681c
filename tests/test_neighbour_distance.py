"""``neighbour_distance``: a neighbour's apparent distance from its angular width, read as
``a / sin(w / 2)`` (exact for a disc: the default) or ``a / w`` (the paper: R "inversely
depends on this optical size"), the same in the model core, the simulator and its loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.model import kernels
from shared.model.params import interpretation, with_variant
from sim.batch import simulate_from
from sim.config import SimConfig
from sim.reference import run_reference


def test_the_two_readings_at_the_papers_three_radii():
    w = math.pi / 10  # a disc of radius a seen at 6.39 a, centre to centre
    exact = kernels.distance_from_half_sine(w, math.sin(w / 2), 0.0, 0.0)
    inverse = kernels.distance_from_half_sine(w, math.sin(w / 2), 0.0, 1.0)
    assert exact == pytest.approx(1 / math.sin(math.pi / 20)) and exact == pytest.approx(6.39, abs=0.01)
    assert inverse == pytest.approx(10 / math.pi) and inverse == pytest.approx(3.18, abs=0.01)
    # touching (w = pi): contact under the exact reading, closer than contact under a / w
    assert kernels.distance_from_half_sine(math.pi, 1.0, 0.0, 0.0) == 1.0
    assert kernels.distance_from_half_sine(math.pi, 1.0, 0.0, 1.0) == pytest.approx(1 / math.pi)
    assert interpretation().neighbour_distance == "half_sine"


def test_vectorised_matches_reference_loop_under_the_inverse_width_reading() -> None:
    cfg = SimConfig(duration_tu=20.0, window_tu=10.0, sample_every_tu=0.5)
    params = with_variant(interpretation(neighbour_distance="inverse_width"), "supplemented")
    pos, th = cfg.init.sample(cfg.n_agents, np.random.default_rng(7))
    noise = np.random.default_rng(8).standard_normal((1, cfg.steps, cfg.n_agents))
    batch = simulate_from(pos[None], th[None], params, cfg, noise, record_state=True)
    ref = run_reference(pos, th, params, cfg.dt_tu, cfg.steps, noise[0], sample_every=cfg.sample_every)
    assert np.abs(batch.headings[0] - ref.headings).max() < 1e-9
    # and the reading changes the run: the same start and noise under the default differ
    default = simulate_from(pos[None], th[None], with_variant(interpretation(), "supplemented"), cfg, noise)
    assert np.abs(default.final_headings[0] - batch.final_headings[0]).max() > 1e-3
