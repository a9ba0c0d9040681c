"""The vectorised simulator agrees with the one-run loop over the model core's public API."""

from __future__ import annotations

import numpy as np
import pytest

from shared.errors import ConfigError
from shared.model.params import VARIANTS, interpretation, with_variant
from sim.batch import run_rng, simulate, simulate_from
from sim.config import AnchorScene, SimConfig
from sim.reference import run_reference

CFG = SimConfig(duration_tu=20.0, window_tu=10.0, sample_every_tu=0.5)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("matching", ["paper", "gated"])
@pytest.mark.parametrize("frame", ["self", "compensated"])
def test_vectorised_matches_reference_loop(variant: str, matching: str, frame: str) -> None:
    params = with_variant(
        interpretation(
            "literal", matching=matching, flow_frame=frame, alignment_at="edges" if frame == "self" else "integral"
        ),
        variant,
    )
    n_runs = 3
    starts = [CFG.init.sample(CFG.n_agents, np.random.default_rng(s)) for s in range(n_runs)]
    noise = np.random.default_rng(99).standard_normal((n_runs, CFG.steps, CFG.n_agents))
    batch = simulate_from(
        np.stack([s[0] for s in starts]), np.stack([s[1] for s in starts]), params, CFG, noise, record_state=True
    )
    every = CFG.sample_every
    for b, (pos, th) in enumerate(starts):
        ref = run_reference(pos, th, params, CFG.dt_tu, CFG.steps, noise[b], sample_every=every)
        assert np.abs(batch.positions[b] - ref.positions).max() < 1e-9
        assert np.abs(batch.headings[b] - ref.headings).max() < 1e-9
        assert np.abs(batch.final_positions[b] - ref.final_positions).max() < 1e-9
        for name in ("P", "M", "O"):
            assert np.abs(getattr(batch, name)[b] - getattr(ref, name)).max() < 1e-9
        assert np.array_equal(batch.collision_agents[b], ref.collision_agents)


@pytest.mark.parametrize("extension", [{"k_div": 0.5}, {"blind_sector_rad": 1.2}])
def test_vectorised_matches_reference_loop_with_extensions(extension: dict) -> None:
    # 15 a/U: with the blind sector, an object crossing its border amplifies the round-off
    # between the two (1e-16 at first: the simulator views the anchor from the geometry, the
    # loop from its interval) past 1e-9 around 18 a/U for this start (measured).
    cfg = SimConfig(duration_tu=15.0, window_tu=10.0, sample_every_tu=0.5)
    params = with_variant(interpretation("literal", flow_frame="self", **extension), "supplemented")
    pos, th = cfg.init.sample(cfg.n_agents, np.random.default_rng(4))
    noise = np.random.default_rng(5).standard_normal((1, cfg.steps, cfg.n_agents))
    batch = simulate_from(pos[None], th[None], params, cfg, noise, record_state=True)
    ref = run_reference(pos, th, params, cfg.dt_tu, cfg.steps, noise[0], sample_every=cfg.sample_every)
    assert np.abs(batch.positions[0] - ref.positions).max() < 1e-9


def _scene_run(scene: AnchorScene, params, seed: int):
    """One run of 20 a/U under ``scene``, vectorised and in the reference loop, same start
    and noise: ``(cfg, positions, headings, noise, batch, reference)``."""
    cfg = SimConfig(duration_tu=20.0, window_tu=10.0, sample_every_tu=0.5, anchor=scene)
    pos, th = cfg.init.sample(cfg.n_agents, np.random.default_rng(seed))
    noise = np.random.default_rng(seed + 1).standard_normal((1, cfg.steps, cfg.n_agents))
    batch = simulate_from(pos[None], th[None], params, cfg, noise, record_state=True)
    path = scene.positions(np.arange(cfg.steps) * cfg.dt_tu, cfg.anchor_xy_a)
    ref = run_reference(
        pos,
        th,
        params,
        cfg.dt_tu,
        cfg.steps,
        noise[0],
        sample_every=cfg.sample_every,
        anchor_path=path,
        anchor_seen_as=scene.seen_as,
        guard=scene.guard(cfg.dt_tu, cfg.speed),
    )
    return cfg, pos, th, noise, batch, ref


@pytest.mark.parametrize(
    "scene",
    [
        AnchorScene(),
        AnchorScene(motion="circle", circle_radius_a=6.0, circle_period_tu=30.0, seen_as="both"),
        AnchorScene(motion="guard", circle_radius_a=10.0, circle_period_tu=20.0, guard_speed_u=1.5),
    ],
)
@pytest.mark.parametrize("reading", ["literal", "self-referred"])
def test_vectorised_matches_reference_loop_with_the_delay_in_the_current_frame(
    scene: AnchorScene, reading: str
) -> None:
    """``delay_frame = "current"``: the delayed scene (agents and anchor) in the current body frame."""
    params = with_variant(interpretation(reading, delay_frame="current"), "supplemented")
    cfg, pos, th, noise, batch, ref = _scene_run(scene, params, 12)
    assert np.abs(batch.positions[0] - ref.positions).max() < 1e-9
    assert np.abs(batch.headings[0] - ref.headings).max() < 1e-9
    for name in ("P", "M", "O"):
        assert np.abs(getattr(batch, name)[0] - getattr(ref, name)).max() < 1e-9
    # It is a different model from the delayed terms once the agents turn.
    past = simulate_from(pos[None], th[None], params.replace(delay_frame="past"), cfg, noise, record_state=True)
    assert np.abs(past.headings[0] - batch.headings[0]).max() > 1e-3


def test_the_delay_frame_does_not_matter_without_delay() -> None:
    params = with_variant(interpretation("self-referred"), "anchor")
    pos, th = CFG.init.sample(CFG.n_agents, np.random.default_rng(14))
    noise = np.random.default_rng(15).standard_normal((1, CFG.steps, CFG.n_agents))
    a = simulate_from(pos[None], th[None], params, CFG, noise, record_state=True)
    b = simulate_from(pos[None], th[None], params.replace(delay_frame="current"), CFG, noise, record_state=True)
    assert np.array_equal(a.headings, b.headings) and np.array_equal(a.O, b.O)


@pytest.mark.parametrize(
    "scene",
    [
        AnchorScene(motion="circle", circle_radius_a=8.0, circle_period_tu=40.0),
        AnchorScene(motion="path", path=((0.0, 0.0, 0.0), (10.0, 5.0, 0.0), (20.0, 5.0, 5.0))),
        AnchorScene(seen_as="individual"),
        AnchorScene(motion="circle", circle_radius_a=5.0, circle_period_tu=30.0, seen_as="both"),
        AnchorScene(motion="guard", circle_radius_a=12.0, circle_period_tu=25.0, guard_speed_u=1.5),
        AnchorScene(motion="guard", circle_radius_a=6.0, circle_period_tu=15.0, seen_as="individual"),
    ],
)
def test_vectorised_matches_reference_loop_with_anchor_scenes(scene: AnchorScene) -> None:
    params = with_variant(interpretation("literal", flow_frame="self"), "anchor")
    cfg, pos, th, noise, batch, ref = _scene_run(scene, params, 8)
    assert np.abs(batch.positions[0] - ref.positions).max() < 1e-9
    assert np.abs(batch.O[0] - ref.O).max() < 1e-9


def test_anchor_scene_positions_and_validation() -> None:
    circle = AnchorScene(motion="circle", circle_radius_a=4.0, circle_period_tu=8.0)
    pts = circle.positions(np.array([0.0, 2.0, 4.0]), (1.0, 1.0))
    assert np.allclose(pts, [[5.0, 1.0], [1.0, 5.0], [-3.0, 1.0]])
    path = AnchorScene(motion="path", path=((0.0, 0.0, 0.0), (10.0, 10.0, 0.0)))
    assert path.positions(np.array([-1.0, 5.0, 20.0]), (0.0, 0.0)).tolist() == [[0, 0], [5, 0], [10, 0]]
    with pytest.raises(ConfigError, match="anchor.path"):
        AnchorScene(motion="path")
    with pytest.raises(ConfigError, match="times must increase"):
        AnchorScene(motion="path", path=((1.0, 0.0, 0.0), (1.0, 1.0, 1.0)))
    with pytest.raises(ConfigError, match="anchor.seen_as"):
        AnchorScene(seen_as="ghost")


def test_a_run_does_not_depend_on_its_batch() -> None:
    params = with_variant(interpretation("literal"), "supplemented")
    together = simulate(params, CFG, seed=5, run_ids=[0, 1, 2, 3])
    alone = simulate(params, CFG, seed=5, run_ids=[2])
    assert np.array_equal(together.P[2], alone.P[0])
    assert np.array_equal(together.final_positions[2], alone.final_positions[0])
    again = simulate(params, CFG, seed=5, run_ids=[0, 1, 2, 3])
    assert np.array_equal(together.P, again.P)
    other_seed = simulate(params, CFG, seed=6, run_ids=[2])
    assert not np.array_equal(other_seed.P[0], alone.P[0])


def test_noise_drawn_in_chunks_equals_one_draw() -> None:
    rng_a, rng_b = run_rng(1, 2), run_rng(1, 2)
    whole = rng_a.standard_normal((5000, 10))
    parts = np.concatenate(
        [rng_b.standard_normal((2000, 10)), rng_b.standard_normal((2000, 10)), rng_b.standard_normal((1000, 10))]
    )
    assert np.array_equal(whole, parts)


def test_the_guard_dog_patrols_around_the_flock_at_its_speed() -> None:
    """A guard dog goes round the flock's centre of mass at its radius once per period, and
    never faster than its speed: a flock that moves off leaves it behind until it catches up."""
    from sim.kernels import guard_dog_step

    scene = AnchorScene(motion="guard", circle_radius_a=10.0, circle_period_tu=40.0, guard_speed_u=2.0)
    g = scene.guard(0.1, 1.0)
    assert list(g) == [1.0, 10.0, pytest.approx(2 * np.pi / 40.0), pytest.approx(0.2)]
    assert not AnchorScene(motion="circle").guard(0.1, 1.0).any()
    dog = np.zeros(2)
    flock = np.array([[0.0, 0.0], [2.0, 0.0], [1.0, 3.0]])
    guard_dog_step(dog, flock[:, 0], flock[:, 1], 3, 0.0, True, g)
    assert dog == pytest.approx([1.0 + 10.0, 1.0])  # on its goal at once
    centre = flock.mean(axis=0)
    for step in range(1, 101):  # a still flock: the dog keeps to its circle (the goal moves 0.157 a a step)
        guard_dog_step(dog, flock[:, 0], flock[:, 1], 3, step * 0.1, False, g)
        assert np.hypot(*(dog - centre)) == pytest.approx(10.0, abs=1e-9)
    assert np.arctan2(*(dog - centre)[::-1]) == pytest.approx(2 * np.pi * 10.0 / 40.0)
    moved = flock + [30.0, 0.0]  # the flock jumps 30 a away: the dog runs after it at 0.2 a per step
    before = dog.copy()
    guard_dog_step(dog, moved[:, 0], moved[:, 1], 3, 10.1, False, g)
    assert np.hypot(*(dog - before)) == pytest.approx(0.2)
    for step in range(200):
        guard_dog_step(dog, moved[:, 0], moved[:, 1], 3, 10.2 + 0.1 * step, False, g)
    assert np.hypot(*(dog - moved.mean(axis=0))) == pytest.approx(10.0, abs=1e-9)


def test_a_guard_dog_is_the_same_for_every_batch_layout() -> None:
    """Each run has its own dog: a run's result does not depend on which batch computed it."""
    scene = AnchorScene(motion="guard", circle_radius_a=8.0, circle_period_tu=20.0)
    cfg = SimConfig(duration_tu=10.0, window_tu=5.0, sample_every_tu=0.5, anchor=scene)
    params = with_variant(interpretation("literal", flow_frame="self"), "anchor")
    rng = np.random.default_rng(3)
    starts = [cfg.init.sample(cfg.n_agents, rng) for _ in range(3)]
    pos = np.stack([s[0] for s in starts])
    th = np.stack([s[1] for s in starts])
    noise = np.random.default_rng(4).standard_normal((3, cfg.steps, cfg.n_agents))
    together = simulate_from(pos, th, params, cfg, noise, record_state=True)
    alone = simulate_from(pos[2:], th[2:], params, cfg, noise[2:], record_state=True)
    assert np.array_equal(together.positions[2], alone.positions[0])


@pytest.mark.parametrize("frame", ["past", "current"])
def test_window_only_sampling_gives_the_window_and_the_same_runs(frame: str) -> None:
    # a sweep samples only its window: the same window numbers, the same trajectories
    params = with_variant(interpretation(delay_frame=frame), "supplemented")
    cfg = SimConfig(duration_tu=30.0, window_tu=10.0, sample_every_tu=0.7)
    full = simulate(params, cfg, 3, range(2), record_state=True)
    window = simulate(params, cfg, 3, range(2), record_state=True, window_only=True)
    w = cfg.window_samples
    assert window.P.shape == (2, w) and np.array_equal(window.t, full.t[-w:])
    for name in ("P", "M", "O", "collision_agents", "positions", "headings", "anchor"):
        assert np.array_equal(getattr(window, name), getattr(full, name)[:, -w:]), name
    assert np.array_equal(window.final_positions, full.final_positions)
    assert np.array_equal(window.final_headings, full.final_headings)
