"""The simulator's arithmetic (KernelParams.sim_arith): the distance ratio's log by its series
(shared.model.kernels.log_ratio, and sine_log_ratio from the half-width sines) and rates as products by 1 / dt (per_time), each within 2 ulp
of the model core's, compiled and plain alike; the worker's parameters keep the core's exactly."""

from __future__ import annotations

import decimal
import math

import numpy as np

from shared.compile import compiled
from shared.model.core import kernel_params
from shared.model.kernels import by_half_sine, log_ratio, sine_log_ratio
from shared.model.params import ModelParams
from sim.batch import simulator_params


def _ratios() -> np.ndarray:
    rng = np.random.default_rng(0)
    near = 1.0 + rng.uniform(-0.0625, 0.0625, 20000)
    tiny = 1.0 + rng.uniform(-1e-7, 1e-7, 2000)
    edges = [1.0, 1.0 - 0.0625, 1.0625, np.nextafter(1.0, 2.0), np.nextafter(1.0, 0.0)]
    far = np.exp(rng.uniform(-3.0, 3.0, 2000))  # libm's own range: merges, wide objects
    return np.concatenate([near, tiny, edges, far])


def test_the_series_is_within_two_ulp_of_libm_compiled_and_plain() -> None:
    fast = compiled("shared.model.kernels").log_ratio
    x = _ratios()
    want = np.array([math.log(v) for v in x])
    got = np.array([fast(v, 1.0) for v in x])
    assert np.all(np.abs(got - want) <= 2.0 * np.spacing(np.abs(want)))
    assert np.count_nonzero(got != want) > 0  # the series did run (it is not libm's to the bit)
    # the plain source computes what the compiled kernel does (one source, two speeds)
    assert all(log_ratio(v, 1.0) == g for v, g in zip(x[::97], got[::97]))
    assert fast(1.0, 1.0) == 0.0
    assert math.isnan(fast(math.nan, 1.0))


def test_without_the_series_it_is_libms_log_to_the_bit() -> None:
    fast = compiled("shared.model.kernels").log_ratio
    x = _ratios()
    assert all(fast(v, 0.0) == math.log(v) for v in x)
    far = x[np.abs(x - 1.0) > 0.0625]
    assert far.size > 100
    assert all(fast(v, 1.0) == math.log(v) for v in far)


def test_per_time_is_the_division_without_sim_arith_and_within_an_ulp_or_two_with() -> None:
    fast = compiled("shared.model.kernels").per_time
    rng = np.random.default_rng(1)
    x = rng.standard_normal(5000) * np.exp(rng.uniform(-5.0, 5.0, 5000))
    for dt in (0.1, 0.05, 1.0 / 3.0, 0.25):
        assert all(fast(v, dt, 0.0) == v / dt for v in x)
        got = np.array([fast(v, dt, 1.0) for v in x])
        assert np.all(np.abs(got - x / dt) <= 2.0 * np.spacing(np.abs(x / dt)))


def test_only_the_simulator_takes_the_series() -> None:
    params = ModelParams(k_att=0.07, k_par=0.16)
    assert kernel_params(params).sim_arith == 0.0  # the worker's, the reference loop's
    sim = simulator_params(params)
    assert sim.sim_arith == 1.0
    assert sim._replace(sim_arith=0.0) == kernel_params(params)


def _exact_log_ratio(s: float, s_prev: float) -> float:
    with decimal.localcontext() as ctx:
        ctx.prec = 50
        return float((decimal.Decimal(s) / decimal.Decimal(s_prev)).ln())


def test_the_sines_log_ratio_is_its_series_within_two_ulp_or_libms_log_compiled_and_plain() -> None:
    fast = compiled("shared.model.kernels").sine_log_ratio
    rng = np.random.default_rng(2)
    s_prev = np.exp(rng.uniform(-6.0, 0.0, 3000))  # sin(w / 2) of objects from far to touching
    s = np.minimum(s_prev * rng.choice(_ratios(), s_prev.size), 1.0)
    got = np.array([fast(a, b) for a, b in zip(s, s_prev)])
    # both of its ways ran: the series within 2 ulp of the exact log, and beyond it (a merge, a
    # wide object) libm's log of the ratio, to the bit
    near = np.abs(s - s_prev) <= 0.0625 * s_prev
    assert 0 < np.count_nonzero(near) < s.size
    want = np.array([_exact_log_ratio(a, b) for a, b in zip(s[near], s_prev[near])])
    assert np.all(np.abs(got[near] - want) <= 2.0 * np.spacing(np.abs(want)))
    assert all(g == math.log(a / b) for a, b, g in zip(s[~near], s_prev[~near], got[~near]))
    assert all(sine_log_ratio(a, b) == g for a, b, g in zip(s[::37], s_prev[::37], got[::37]))
    assert fast(0.3, 0.3) == 0.0
    # log(R_prev / R) for R = a / sin(w / 2): what the divisions it saves would compute
    assert abs(fast(0.2, 0.25) - log_ratio((1.0 / 0.25) / (1.0 / 0.2), 1.0)) < 1e-15


def test_only_distances_from_the_half_sine_take_the_sines_log_ratio() -> None:
    assert by_half_sine(1.0, 0.0, 0.0)
    assert not by_half_sine(1.0, 0.0, 1.0)  # R = a / w
    assert not by_half_sine(math.pi, 0.0, 0.0)  # held at contact distance
    assert by_half_sine(math.pi + 0.1, 1.0, 0.0)  # the wide formula's R grows again
    assert not by_half_sine(2.0 * math.pi, 1.0, 0.0)  # a full panorama
