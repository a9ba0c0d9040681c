"""The simulator's fast panoramas (sim.kernels: pair_stage, merge_pairs, fast_atan2) against the
model core's (shared.model.kernels.panoramas): the same objects, to the last ulp or two; and its
heading's cos and sin (fast_sincos) against libm's."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.compile import compiled
from sim.batch import kernels
from sim.config import InitialConditions


def test_fast_atan2_is_within_two_ulp_of_libm() -> None:
    k = kernels()
    rng = np.random.default_rng(0)
    ys = np.concatenate([rng.standard_normal(20000), rng.standard_normal(200) * 1e-9, [0.0, 0.0, 1.0, -1.0, 0.0]])
    xs = np.concatenate([rng.standard_normal(20000), rng.standard_normal(200), [0.0, -1.0, 0.0, 0.0, 1.0]])
    got = np.array([k.fast_atan2(y, x) for y, x in zip(ys, xs)])
    want = np.array([math.atan2(y, x) for y, x in zip(ys, xs)])
    assert np.all(np.abs(got - want) <= 2.0 * np.spacing(np.abs(want)) + 1e-300)
    # the plain Python source computes the same (the worker-side rule: one source, two speeds)
    from sim.kernels import fast_atan2

    assert fast_atan2(ys[0], xs[0]) == got[0]


def test_fast_sincos_is_within_an_ulp_of_one_of_libm_for_any_heading() -> None:
    k = kernels()
    rng = np.random.default_rng(1)
    # headings of a few turns, of a long milling run, of millions of turns; the quadrants' seams
    xs = np.concatenate(
        [rng.uniform(-4.0, 4.0, 20000), rng.uniform(-3e3, 3e3, 20000), rng.uniform(-1e6, 1e6, 5000)]
        + [np.arange(-40, 41) * np.pi / 4, [0.0, -0.0, 1e-300, -1e-12]]
    )
    got = np.array([k.fast_sincos(x) for x in xs])
    assert np.abs(got[:, 0] - np.cos(xs)).max() <= 2.3e-16
    assert np.abs(got[:, 1] - np.sin(xs)).max() <= 2.3e-16
    assert np.count_nonzero(got[:, 0] != np.cos(xs)) > 0  # the polynomials ran, not libm
    from sim.kernels import fast_sincos

    assert fast_sincos(xs[7]) == tuple(got[7])


def test_wrap_near_is_wrap_angle_in_its_range() -> None:
    k = kernels()
    for x in np.concatenate([np.linspace(-3 * np.pi + 1e-9, 3 * np.pi - 1e-9, 2001), [np.pi, -np.pi, 0.0]]):
        assert k.wrap_near(x) == k.wrap_angle(x)


def _scene(n: int, seed: int, runs: int):
    rng = np.random.default_rng(seed)
    init = InitialConditions(disc_radius_a=6.0 * np.sqrt(n / 10))
    starts = [init.sample(n, rng) for _ in range(runs)]
    pos = np.stack([s[0] for s in starts])
    # headings of a long run (far outside [-pi, pi)): the panoramas take them wrapped
    heads = rng.uniform(-40.0, 40.0, (runs, n))
    if n >= 3:
        pos[0, 2] = pos[0, 1]  # coincident centres
        pos[0, 0] = pos[0, 1] + [0.5, 0.0]  # one inside another
    return pos, heads


@pytest.mark.parametrize("anchor_disc", [False, True])
@pytest.mark.parametrize("n", [2, 10, 31])
def test_pair_stage_and_merge_give_the_model_cores_panoramas(n: int, anchor_disc: bool) -> None:
    k = kernels()
    core = compiled("shared.model.kernels")
    runs = 3
    pos, heads = _scene(n, n, runs)
    m = n + int(anchor_disc)
    size = max(m - 1, 1)
    n_pairs = max(n * (m - 1) - n * (n - 1) // 2, 1)
    scene = np.zeros((2, n + 1, 1))
    head = np.zeros((3, n, 1))
    gathered, pairs = np.zeros((8, n_pairs)), np.zeros((12, n_pairs))
    slot_trig, work, unsorted = np.zeros((n, size, 4)), np.zeros((3, size), np.int64), np.zeros((2, size))
    for b in range(runs):
        wrapped = np.array([core.wrap_angle(h) for h in heads[b]])
        px = np.append(pos[b, :, 0], 0.3)[:m]
        py = np.append(pos[b, :, 1], -0.2)[:m]
        rise, fall = np.zeros((n, size)), np.zeros((n, size))
        count = np.zeros(n, np.int64)
        edge_trig = np.zeros((n, size + 1, 5))
        core.panoramas(
            px, py, wrapped, np.cos(heads[b]), np.sin(heads[b]), n, 1.0, rise, fall, count, True,
            np.zeros((n, size, 4)), edge_trig, np.zeros((3, size), np.int64),
        )  # fmt: skip
        scene[0, :m, 0], scene[1, :m, 0] = px, py
        head[0, :, 0], head[1, :, 0], head[2, :, 0] = wrapped, np.cos(heads[b]), np.sin(heads[b])
        k.pair_stage(scene, head, n, m, 1.0, gathered, pairs)
        # from the disc order, and from a scrambled order (what last step's sort left)
        identity = np.ascontiguousarray(np.broadcast_to(np.arange(size), (n, size)))
        scrambled = np.stack([np.random.default_rng(i).permutation(size) for i in range(n)]) if m > 1 else identity
        for order in (identity.copy(), scrambled.copy()):
            r2, f2, c2 = np.zeros((n, size)), np.zeros((n, size)), np.zeros(n, np.int64)
            t2 = np.zeros((n, size + 1, 5))
            discs = np.full((n, size + 1, 2), -2, np.int64)
            k.merge_pairs(pairs, 0, 1, n, m, r2, f2, c2, slot_trig, t2, work, order, unsorted, True, discs)
            assert np.array_equal(c2, count)
            for i in range(n):
                q = count[i]
                assert np.abs(r2[i, :q] - rise[i, :q]).max(initial=0.0) < 1e-14
                assert np.abs(f2[i, :q] - fall[i, :q]).max(initial=0.0) < 1e-14
                assert np.array_equal(t2[i, :q], edge_trig[i, :q])  # the edges' trig: the same arithmetic
                # the order left behind is a permutation of the intervals, for the next step
                if m > 1:
                    assert sorted(order[i]) == list(range(size))
