"""``noise_step``: how the paper's ``k_eta`` enters one step (``k_eta sqrt(dt) xi``, ``k_eta xi``
or ``dt k_eta xi``), the same in the vectorised simulator, the one-run loop and the worker."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.errors import ConfigError
from shared.model.params import NOISE_STEPS, interpretation, with_variant
from sim.batch import simulate_from
from sim.config import InitialConditions, SimConfig
from sim.reference import run_reference


def test_the_three_readings_differ_tenfold_at_the_papers_step():
    p = interpretation()
    assert p.noise_step == "sqrt_dt"  # the default: a Wiener increment, as before
    got = {s: p.replace(noise_step=s).noise_per_step(0.1) for s in NOISE_STEPS}
    assert got == pytest.approx({"sqrt_dt": 0.01 * math.sqrt(0.1), "per_step": 0.01, "dt": 0.001})
    with pytest.raises(ConfigError, match="noise_step"):
        p.replace(noise_step="sqrt")
    with pytest.raises(ConfigError, match="dt"):
        p.noise_per_step(0.0)


@pytest.mark.parametrize("noise_step", NOISE_STEPS)
def test_vectorised_matches_reference_loop_under_every_noise_reading(noise_step: str) -> None:
    cfg = SimConfig(duration_tu=20.0, window_tu=10.0, sample_every_tu=0.5)
    params = with_variant(interpretation(noise_step=noise_step, k_noise=0.05), "supplemented")
    pos, th = cfg.init.sample(cfg.n_agents, np.random.default_rng(3))
    noise = np.random.default_rng(4).standard_normal((1, cfg.steps, cfg.n_agents))
    batch = simulate_from(pos[None], th[None], params, cfg, noise, record_state=True)
    ref = run_reference(pos, th, params, cfg.dt_tu, cfg.steps, noise[0], sample_every=cfg.sample_every)
    assert np.abs(batch.headings[0] - ref.headings).max() < 1e-9
    assert np.abs(batch.positions[0] - ref.positions).max() < 1e-9


def test_the_reading_changes_the_run_by_its_factor() -> None:
    # Without any term but the noise (all gains 0), a heading's change over one step is the
    # noise alone: its spread over many agents and steps is the step's standard deviation.
    cfg = SimConfig(
        n_agents=40, duration_tu=5.0, window_tu=5.0, sample_every_tu=0.1, init=InitialConditions(disc_radius_a=20.0)
    )
    noise = np.random.default_rng(0).standard_normal((1, cfg.steps, cfg.n_agents))
    pos, th = cfg.init.sample(cfg.n_agents, np.random.default_rng(1))
    spreads = {}
    for s in NOISE_STEPS:
        params = with_variant(interpretation(noise_step=s, k_att=0.0, k_par=0.0, k_anc=0.0, k_noise=0.05), "original")
        res = simulate_from(pos[None], th[None], params, cfg, noise, record_state=True)
        turns = np.angle(np.exp(1j * np.diff(res.headings[0], axis=0)))
        spreads[s] = float(turns.std())
    assert spreads["per_step"] == pytest.approx(0.05, rel=0.05)
    assert spreads["sqrt_dt"] == pytest.approx(0.05 * math.sqrt(0.1), rel=0.05)
    assert spreads["dt"] == pytest.approx(0.005, rel=0.05)
