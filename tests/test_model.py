"""Model terms: closed forms against quadrature, symmetry, two-agent behaviour, matching, options."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.errors import ConfigError, InputError
from shared.model import kernels as K
from shared.model.core import DelayLine, Terms, kernel_params, perceive
from shared.model.params import ModelParams, interpretation, with_variant
from shared.panorama import Panorama, compute_panoramas

GL_X, GL_W = np.polynomial.legendre.leggauss(200)


def quad(f, lo: float, hi: float) -> float:
    x = 0.5 * (hi - lo) * GL_X + 0.5 * (hi + lo)
    return float(0.5 * (hi - lo) * np.sum(GL_W * f(x)))


@pytest.mark.parametrize(
    "lo, width", [(-3.0, 0.4), (-0.2, 0.4), (2.9, 0.6), (3.1, 2.5), (-math.pi, 2 * math.pi), (1.0, 0.01)]
)
@pytest.mark.parametrize("eps", [0.0, 0.5, 1.0])
def test_closed_forms_match_quadrature(lo: float, width: float, eps: float) -> None:
    hi = lo + width
    assert K.int_sin_b(lo, hi, eps) == pytest.approx(
        quad(lambda p: (1 + eps * np.cos(p)) * np.sin(p), lo, hi), abs=1e-9
    )
    assert K.int_cos_b(lo, hi, eps) == pytest.approx(
        quad(lambda p: (1 + eps * np.cos(p)) * np.cos(p), lo, hi), abs=1e-9
    )


def test_attraction_term_matches_quadrature_of_the_integrand() -> None:
    p = interpretation("literal", avoidance=True, avoid_distance_a=3.0, avoid_strength=-5.0, average="sum")
    kp = kernel_params(p)
    rise = np.array([-2.0, 0.5, 2.9])
    fall = np.array([-1.2, 0.7, 3.5])
    expected = 0.0
    for r, f in zip(rise, fall):
        R = 1 / math.sin((f - r) / 2)
        A = -5.0 if R < 3.0 else 1.0
        expected += quad(lambda phi: R**2 * A * (1 + np.cos(phi)) * np.sin(phi), r, f)  # noqa: B023
    trig = np.zeros((3, 5))
    K.object_trig(rise, fall, 3, trig)
    assert K.attraction(rise, fall, 3, trig, kp) == pytest.approx(expected, abs=1e-9)


def test_alignment_term_matches_quadrature_of_the_integrand() -> None:
    p = interpretation("literal", average="sum", flow_frame="self", par_distance_power=1.0)
    kp = kernel_params(p)
    prev = np.array([[-1.0, -0.6], [2.0, 2.3]])
    now = np.array([[-0.95, -0.5], [2.05, 2.3]])
    dt = 0.1
    expected = 0.0
    for (r0, f0), (r1, f1) in zip(prev, now):
        R0, R1 = 1 / math.sin((f0 - r0) / 2), 1 / math.sin((f1 - r1) / 2)
        O = ((r1 + f1) / 2 - (r0 + f0) / 2) / dt
        D = -(math.log(R1) - math.log(R0)) / dt
        expected += R1 * quad(lambda phi: (-D * np.sin(phi) + O * np.cos(phi)) * (1 + np.cos(phi)), r1, f1)  # noqa: B023
    match = np.zeros(2, dtype=np.int64)
    trig = np.zeros((2, 5))
    K.object_trig(now[:, 0].copy(), now[:, 1].copy(), 2, trig)
    prev_half = np.sin(0.5 * (prev[:, 1] - prev[:, 0]))
    w, _, n = K.alignment(
        now[:, 0].copy(),
        now[:, 1].copy(),
        2,
        trig,
        prev[:, 0].copy(),
        prev[:, 1].copy(),
        prev_half,
        2,
        0.0,
        dt,
        kp,
        match,
        None,  # the exact flow's rates: not read under matching
    )
    assert n == 2
    assert w == pytest.approx(expected, abs=1e-9)


def two_step_terms(params: ModelParams, pos0, th0, pos1, th1, anchor=(0.0, 0.0), dt=0.1) -> Terms:
    anc = anchor if params.anchor else None
    p0 = compute_panoramas(pos0, th0, anchor=anc, anchor_radius=params.anchor_radius_a)[0]
    p1 = compute_panoramas(pos1, th1, anchor=anc, anchor_radius=params.anchor_radius_a)[0]
    return perceive(p1, p0, params, dt, heading_change_rad=th1[0] - th0[0])


BASE = ModelParams(k_noise=0.0, delay_tu=0.0, anchor=False)


def test_attraction_turns_toward_a_distant_neighbour() -> None:
    pan = compute_panoramas([[0, 0], [8, 4]], [0, 0])[0]  # ahead-left, far
    t = perceive(pan, None, BASE, 0.1)
    assert t.attraction > 0 and t.heading_rate(BASE) > 0
    pan = compute_panoramas([[0, 0], [8, -4]], [0, 0])[0]
    assert perceive(pan, None, BASE, 0.1).attraction < 0


def test_avoidance_turns_away_from_a_close_neighbour() -> None:
    pan = compute_panoramas([[0, 0], [1.5, 1.5]], [0, 0])[0]  # ahead-left, R about 2.1a < 3a
    assert perceive(pan, None, BASE, 0.1).attraction < 0
    no_avoid = BASE.replace(avoidance=False)
    assert perceive(pan, None, no_avoid, 0.1).attraction > 0


@pytest.mark.parametrize("frame", ["compensated", "self"])
@pytest.mark.parametrize("side", [1.0, -1.0])
def test_alignment_turns_toward_the_neighbours_heading(frame: str, side: float) -> None:
    # A neighbour beside the observer heading 30 degrees to one side of the observer's heading.
    params = BASE.replace(flow_frame=frame, alignment_at="integral")
    dt = 0.1
    turn = side * math.radians(30)
    pos0 = np.array([[0.0, 0.0], [0.0, 4.0 * side]])
    th = np.array([0.0, turn])
    pos1 = pos0 + dt * np.stack([np.cos(th), np.sin(th)], axis=1)
    t = two_step_terms(params, pos0, th, pos1, th, dt=dt)
    assert t.n_matched == 1
    assert np.sign(t.alignment) == side


@pytest.mark.parametrize("observer_turn", [0.5, -0.5])
def test_compensated_alignment_ignores_the_observers_own_turning(observer_turn: float) -> None:
    dt = 0.1
    pos0 = np.array([[0.0, 0.0], [3.0, 3.0]])  # ahead-left
    th0 = np.array([0.0, 0.5])  # the neighbour heads to the left of the observer

    def alignment(frame: str, turn: float) -> float:
        th1 = th0 + np.array([turn * dt, 0.0])
        pos1 = pos0 + dt * np.stack([np.cos(th1), np.sin(th1)], axis=1)
        return two_step_terms(BASE.replace(flow_frame=frame), pos0, th0, pos1, th1, dt=dt).alignment

    assert alignment("compensated", observer_turn) > 0
    # Compensated, the observer's own turn barely matters; uncompensated it adds a flow
    # -turn over the whole panorama, which dominates the change.
    comp_change = abs(alignment("compensated", observer_turn) - alignment("compensated", 0.0))
    self_change = abs(alignment("self", observer_turn) - alignment("self", 0.0))
    assert comp_change < 0.2 * self_change


def test_anchor_turns_toward_its_point() -> None:
    params = BASE.replace(anchor=True)
    left = compute_panoramas([[0, 0]], [0], anchor=(5.0, 5.0))[0]
    right = compute_panoramas([[0, 0]], [0], anchor=(5.0, -5.0))[0]
    assert perceive(left, None, params, 0.1).anchor > 0
    assert perceive(right, None, params, 0.1).anchor < 0
    behind_left = compute_panoramas([[0, 0]], [0], anchor=(-5.0, 0.5))[0]
    assert perceive(behind_left, None, params, 0.1).anchor > 0
    # The pull grows with distance (literal R^2 weighting).
    far = compute_panoramas([[0, 0]], [0], anchor=(20.0, 20.0))[0]
    assert perceive(far, None, params, 0.1).anchor > perceive(left, None, params, 0.1).anchor


def test_blind_spot_silences_a_neighbour_behind() -> None:
    pan = compute_panoramas([[0, 0], [-6.0, 1.0]], [0, 0])[0]  # behind, slightly left
    seen = perceive(pan, None, BASE.replace(blind_spot_eps=0.0), 0.1).attraction
    blind = perceive(pan, None, BASE.replace(blind_spot_eps=1.0), 0.1).attraction
    assert abs(blind) < 0.05 * abs(seen)


@pytest.mark.parametrize("variant", ["original", "avoidance", "anchor"])
@pytest.mark.parametrize("matching", ["paper", "gated"])
@pytest.mark.parametrize("frame", ["self", "compensated"])
@pytest.mark.parametrize("at", ["integral", "edges"])
def test_mirroring_the_scene_flips_every_turning_term(variant, matching, frame, at) -> None:
    rng = np.random.default_rng(7)
    params = with_variant(ModelParams(matching=matching, flow_frame=frame, alignment_at=at), variant)
    pos0 = rng.uniform(-5, 5, (7, 2))
    th0 = rng.uniform(-math.pi, math.pi, 7)
    th1 = th0 + rng.normal(0, 0.05, 7)
    pos1 = pos0 + 0.1 * np.stack([np.cos(th1), np.sin(th1)], axis=1)
    mirror = np.array([1.0, -1.0])
    anchor = (1.0, 2.0)
    a = two_step_terms(params, pos0, th0, pos1, th1, anchor=anchor)
    b = two_step_terms(params, pos0 * mirror, -th0, pos1 * mirror, -th1, anchor=(1.0, -2.0))
    assert a.n_matched == b.n_matched
    assert b.attraction == pytest.approx(-a.attraction, abs=1e-9)
    assert b.alignment == pytest.approx(-a.alignment, abs=1e-9)
    assert b.anchor == pytest.approx(-a.anchor, abs=1e-9)


def objects(*pairs) -> Panorama:
    return Panorama(np.array(pairs, dtype=float))


def match_of(now: Panorama, prev: Panorama, params: ModelParams, dt: float = 0.1) -> list[int]:
    m = np.zeros(max(now.count, 1), dtype=np.int64)
    K.match_objects(
        now.edges[:, 0].copy(),
        now.edges[:, 1].copy(),
        now.count,
        prev.edges[:, 0].copy(),
        prev.edges[:, 1].copy(),
        prev.count,
        dt,
        kernel_params(params),
        m,
    )
    return m[: now.count].tolist()


def test_paper_rule_matches_in_order_with_a_cyclic_shift_across_the_seam() -> None:
    p = ModelParams(matching="paper")
    prev = objects((-3.13, -2.9), (0.0, 0.3), (1.0, 1.2))
    now = objects((0.02, 0.32), (1.01, 1.21), (3.12, 3.4))  # the first object crossed the seam
    assert match_of(now, prev, p) == [1, 2, 0]


def test_paper_rule_matches_nothing_when_counts_differ() -> None:
    p = ModelParams(matching="paper")
    prev = objects((-1.0, -0.8), (0.0, 0.3), (1.0, 1.2))
    now = objects((-1.0, -0.8), (0.0, 1.2))  # two objects merged
    assert match_of(now, prev, p) == [-1, -1]


def test_gated_rule_drops_only_the_objects_that_merged() -> None:
    p = ModelParams(matching="gated", match_gate_rad_per_tu=2.0)
    prev = objects((-1.0, -0.8), (0.0, 0.3), (0.35, 0.6), (2.0, 2.2))
    now = objects((-0.98, -0.79), (0.01, 0.61), (2.01, 2.21))  # objects 1 and 2 merged
    assert match_of(now, prev, p) == [0, -1, 3]


def test_gated_rule_respects_the_gate() -> None:
    p = ModelParams(matching="gated", match_gate_rad_per_tu=1.0)  # 0.1 rad at dt = 0.1
    prev = objects((0.0, 0.3))
    assert match_of(objects((0.05, 0.35)), prev, p) == [0]
    assert match_of(objects((0.2, 0.5)), prev, p) == [-1]


def test_terms_are_zero_without_anything_to_see() -> None:
    t = perceive(Panorama(np.zeros((0, 2))), None, BASE, 0.1)
    assert (t.attraction, t.alignment, t.anchor, t.n_objects) == (0.0, 0.0, 0.0, 0)


def test_average_options() -> None:
    pan = compute_panoramas([[0, 0], [8, 4], [6, -1], [-3, 7]], [0, 0, 0, 0])[0]
    total = perceive(pan, None, BASE.replace(average="sum"), 0.1).attraction
    assert perceive(pan, None, BASE.replace(average="mean"), 0.1).attraction == pytest.approx(total / pan.count)
    assert perceive(pan, None, BASE.replace(average="field"), 0.1).attraction == pytest.approx(total / (2 * math.pi))


def test_scale_constants_and_distance_powers() -> None:
    pan = compute_panoramas([[0, 0], [8, 4]], [0, 0])[0]
    base = perceive(pan, None, BASE, 0.1).attraction
    c = BASE.c_att
    assert perceive(pan, None, BASE.replace(c_att=0.25 * c), 0.1).attraction == pytest.approx(0.25 * base)
    R = pan.apparent_distance()[0]
    p = BASE.att_distance_power
    assert perceive(pan, None, BASE.replace(att_distance_power=p + 2.0), 0.1).attraction == pytest.approx(base * R**2)


def test_compiled_kernels_give_the_same_terms() -> None:
    rng = np.random.default_rng(3)
    params = ModelParams(flow_frame="self", matching="gated", alignment_at="edges")
    pos0 = rng.uniform(-6, 6, (10, 2))
    th0 = rng.uniform(-3, 3, 10)
    pos1 = pos0 + 0.1 * np.stack([np.cos(th0), np.sin(th0)], axis=1)
    for compiled in (False, True):
        p0 = compute_panoramas(pos0, th0, anchor=(0, 0), compiled=compiled)
        p1 = compute_panoramas(pos1, th0 + 0.01, anchor=(0, 0), compiled=compiled)
        terms = [perceive(b, a, params, 0.1, 0.01, compiled=compiled) for a, b in zip(p0, p1)]
        if not compiled:
            reference = terms
    assert terms == reference


def test_delay_line_delays_by_whole_steps() -> None:
    line = DelayLine(3)
    values = [Terms(float(i), 0.0, 0.0, 0, 0) for i in range(6)]
    out = [line.push(v).attraction for v in values]
    assert out == [0.0, 0.0, 0.0, 0.0, 1.0, 2.0]
    passthrough = DelayLine(0)
    assert passthrough.push(values[4]) is values[4]


def test_parameters_reject_bad_values_by_name() -> None:
    with pytest.raises(ConfigError, match="average = 'median'"):
        ModelParams(average="median")
    with pytest.raises(ConfigError, match="blind_spot_eps = 1.5"):
        ModelParams(blind_spot_eps=1.5)
    with pytest.raises(ConfigError, match="k_att = nan"):
        ModelParams(k_att=float("nan"))
    with pytest.raises(ConfigError, match="unknown model parameter bogus"):
        ModelParams().replace(bogus=1)
    with pytest.raises(ConfigError, match="interpretation = 'nope'"):
        interpretation("nope")
    with pytest.raises(ConfigError, match="variant = 'nope'"):
        with_variant(ModelParams(), "nope")
    with pytest.raises(ConfigError, match="not a whole number of steps"):
        ModelParams(delay_tu=0.25).delay_steps(0.1)
    assert ModelParams(delay_tu=2.4).delay_steps(0.1) == 24


def test_perceive_rejects_bad_arguments() -> None:
    pan = compute_panoramas([[0, 0], [3, 0]], [0, 0])[0]
    with pytest.raises(InputError, match="dt_tu"):
        perceive(pan, pan, BASE, 0.0)
    with pytest.raises(InputError, match="anchor channel"):
        perceive(pan, None, BASE.replace(anchor=True), 0.1)


def test_looming_term_turns_away_from_an_approaching_neighbour() -> None:
    params = BASE.replace(k_div=1.0, k_att=0.0, k_par=0.0)
    dt = 0.1
    # A neighbour ahead-left coming straight at the observer.
    pos0 = np.array([[0.0, 0.0], [6.0, 3.0]])
    th = np.array([0.0, math.atan2(-3.0, -6.0)])
    pos1 = pos0 + dt * np.stack([np.cos(th), np.sin(th)], axis=1)
    t = two_step_terms(params, pos0, th, pos1, th, dt=dt)
    assert t.looming < 0 and t.heading_rate(params) < 0
    # Receding: no looming at all.
    t_away = two_step_terms(params, pos1, th + math.pi, pos0, th + math.pi, dt=dt)
    assert t_away.looming == 0.0
    assert BASE.k_div == 0.0  # off unless asked for: not part of the paper's model


@pytest.mark.parametrize(
    "edges, half, expected",
    [
        ([[-0.5, 0.5]], 0.5, [[-0.5, 0.5]]),
        ([[2.5, 3.0]], 0.5, [[2.5, math.pi - 0.5]]),
        ([[3.0, 3.6]], 0.5, []),  # entirely behind
        ([[2.0, 4.5]], 0.5, [[-math.pi + 0.5, 4.5 - 2 * math.pi], [2.0, math.pi - 0.5]]),  # across: cut in two
        ([[-math.pi, math.pi]], 0.5, [[-math.pi + 0.5, math.pi - 0.5]]),
    ],
)
def test_blind_sector_clipping(edges, half, expected) -> None:
    e = np.array(edges, dtype=float).reshape(-1, 2)
    out_r, out_f = np.zeros(len(e) + 1), np.zeros(len(e) + 1)
    m = K.clip_blind_sector(e[:, 0].copy(), e[:, 1].copy(), len(e), half, out_r, out_f)
    got = np.stack([out_r[:m], out_f[:m]], axis=1).tolist()
    assert np.allclose(got, expected) if expected else got == []


def test_true_blind_sector_sees_nothing_behind() -> None:
    pan = compute_panoramas([[0, 0], [-6.0, 1.0]], [0, 0])[0]  # behind, slightly left
    eps_only = perceive(pan, None, BASE.replace(blind_spot_eps=0.0), 0.1)
    sector = perceive(pan, None, BASE.replace(blind_spot_eps=0.0, blind_sector_rad=1.0), 0.1)
    assert eps_only.attraction != 0.0
    assert sector.attraction == 0.0
    ahead = compute_panoramas([[0, 0], [6.0, 1.0]], [0, 0])[0]
    assert perceive(ahead, None, BASE.replace(blind_sector_rad=1.0), 0.1) == perceive(ahead, None, BASE, 0.1)


def test_field_defaults_are_the_default_interpretation() -> None:
    # A configuration that names only gains must get the project's reading, not a mixture.
    from shared.model.params import DEFAULT_INTERPRETATION, INTERPRETATIONS

    assert ModelParams() == interpretation(DEFAULT_INTERPRETATION)
    assert interpretation("literal") != ModelParams()
    assert set(INTERPRETATIONS) >= {"literal", "self-referred"}


def test_the_parameter_array_holds_every_kernel_parameter_in_order():
    """perceive_edges takes the parameters as a float array (params_from_array names every
    field by position): a field added to KernelParams must be added there too."""
    from shared.model import kernels
    from shared.model.core import kernel_params
    from shared.model.params import ModelParams

    kp = kernel_params(ModelParams(k_att=0.07, k_par=0.16, k_noise=0.0))
    assert len(kernels.KernelParams._fields) == 26
    assert all(isinstance(v, float) for v in kp)
    assert kernels.params_from_array(np.array(kp, dtype=np.float64)) == kp
