"""Virtual agents (mixed reality): the same model as the simulator, with robots as discs."""

from __future__ import annotations

import numpy as np
import pytest

from shared.errors import InputError
from shared.model.params import interpretation, with_variant
from sim.batch import simulate_from
from sim.config import SimConfig
from sim.virtual import VirtualFlock, start_positions


@pytest.mark.parametrize("variant", ["anchor", "supplemented"])
@pytest.mark.parametrize("frame", ["past", "current"])
def test_without_robots_virtual_agents_are_the_simulator(variant: str, frame: str) -> None:
    params = with_variant(interpretation(delay_frame=frame), variant)
    n, steps, dt = 12, 300, 0.1
    rng = np.random.default_rng(4)
    xy = start_positions(n, 6.0, 2.5, rng)
    h = rng.uniform(-np.pi, np.pi, n)
    flock = VirtualFlock(n, params, dt, np.random.default_rng(9), start_xy_a=xy, start_h=h)
    for _ in range(steps):
        flock.step(np.zeros((0, 2)), np.zeros(0))
    noise = np.random.default_rng(9).standard_normal((1, steps, n))
    cfg = SimConfig(n_agents=n, dt_tu=dt, duration_tu=steps * dt, window_tu=steps * dt, sample_every_tu=dt)
    ref = simulate_from(xy[None], h[None], params, cfg, noise)
    assert np.allclose(flock.positions, ref.final_positions[0], atol=1e-9)
    assert np.allclose(flock.headings, ref.final_headings[0], atol=1e-9)


def test_robots_are_seen_by_the_virtual_agents() -> None:
    params = with_variant(interpretation(), "anchor").replace(k_noise=0.0)
    xy = np.array([[0.0, 0.0]])
    alone = VirtualFlock(1, params, 0.1, np.random.default_rng(0), start_xy_a=xy, start_h=np.zeros(1))
    beside = VirtualFlock(1, params, 0.1, np.random.default_rng(0), start_xy_a=xy, start_h=np.zeros(1))
    for _ in range(5):
        alone.step(np.zeros((0, 2)), np.zeros(0))
        beside.step(np.array([[6.0, 4.0], [np.nan, 0.0]]), np.array([0.0, 0.0]))  # the NaN robot is unseen
    # a robot ahead-left attracts: the virtual agent turns left of where it turns alone
    assert beside.headings[0] > alone.headings[0] + 1e-3


def test_with_the_delay_in_the_current_frame_robots_are_seen_tau_late() -> None:
    """The default reading (``delay_frame = "current"``): a virtual agent sees the scene of
    ``tau`` ago, robots included, so nothing turns it before ``tau`` has passed."""
    params = with_variant(interpretation(), "supplemented").replace(k_noise=0.0)
    assert params.delay_frame == "current"
    delay = params.delay_steps(0.1)
    flock = VirtualFlock(1, params, 0.1, np.random.default_rng(0), start_xy_a=np.zeros((1, 2)), start_h=np.zeros(1))
    headings = []
    for _ in range(delay + 3):
        flock.step(np.array([[6.0, 4.0]]), np.array([0.0]))
        headings.append(flock.headings[0])
    assert headings[delay - 1] == 0.0  # blind until the first delayed scene
    assert headings[delay] > 1e-4  # then the robot ahead-left (and the anchor) turn it left


def test_bad_input_is_named() -> None:
    params = interpretation()
    with pytest.raises(InputError, match="n = 0"):
        VirtualFlock(0, params, 0.1, np.random.default_rng(0))
    flock = VirtualFlock(3, params, 0.1, np.random.default_rng(0))
    with pytest.raises(InputError, match="2 positions and 1 headings"):
        flock.step(np.zeros((2, 2)), np.zeros(1))
    with pytest.raises(InputError, match="enlarge virtual.disc_radius_a"):
        start_positions(50, 2.0, 2.5, np.random.default_rng(0), max_tries=1000)


def test_the_mixed_reality_example_loads() -> None:
    from pathlib import Path

    from deploy.run.config import read_run_config

    cfg = read_run_config(Path(__file__).resolve().parents[1] / "deploy/examples/mixed-reality.toml")
    assert cfg.virtual.agents == 200 and cfg.anchor.motion == "circle" and cfg.run.robots == 10
