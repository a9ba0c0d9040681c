"""The exact optic flow option (matching = "exact"): edge rates from the kinematics, checked
against a finite difference of the panoramas' edges, the model core's flow and divergence
from them, the vectorised simulator against the one-run loop, and the refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.errors import ConfigError, InputError
from shared.loop_settings import LoopSettings
from shared.model.core import perceive
from shared.model.params import interpretation, with_variant
from shared.panorama import Panorama, compute_panoramas
from sim.batch import kernels, simulate_from
from sim.config import AnchorScene, SimConfig
from sim.exactflow import edge_rates
from sim.reference import run_reference
from sim.virtual import VirtualFlock

# Observer 0 turning among five discs: 1 and 2 overlap (one object, its edges from two discs),
# 3 is near contact, 4 far and 5 behind across the seam; every disc moves its own way.
XY = np.array([[0.0, 0.0], [4.0, 1.0], [4.6, 2.3], [0.3, -2.2], [-9.0, 6.0], [-4.6, -1.9]])
V = np.array([[0.8, 0.6], [-0.3, 0.95], [1.0, 0.0], [0.2, -1.0], [0.0, 1.0], [0.6, -0.8]])
HEADING, TURN = 0.4, 0.7  # rad, rad per time unit


def _panorama(t: float) -> np.ndarray:
    pos = XY + t * V
    heads = np.full(XY.shape[0], HEADING + TURN * t)
    return compute_panoramas(pos, heads)[0].edges


def _finite_difference(h: float = 1e-6) -> np.ndarray:
    before, after = _panorama(-h), _panorama(h)
    assert before.shape == after.shape  # no object appears or merges within +-h
    return (np.angle(np.exp(1j * (after - before)))) / (2.0 * h)


def test_the_scene_has_a_merged_object_and_the_seam() -> None:
    edges = _panorama(0.0)
    assert edges.shape[0] == 4  # 1 and 2 seen as one object
    assert edges[:, 1].max() > math.pi  # disc 5 behind, across the seam


def test_exact_edge_rates_match_a_finite_difference_of_the_edges() -> None:
    edges = _panorama(0.0)
    rates = edge_rates(edges, XY[0], V[0], HEADING, TURN, XY[1:], V[1:], 1.0)
    assert np.abs(rates - _finite_difference()).max() < 1e-6
    assert np.abs(rates).min() > 0.01  # every edge moves: the test can tell a wrong rate


def test_the_simulators_compiled_rates_match_the_finite_difference() -> None:
    k = kernels()
    n = XY.shape[0]
    size = n - 1
    n_pairs = n * (n - 1) // 2
    scene = np.zeros((2, n + 1, 1))
    scene[0, :n, 0], scene[1, :n, 0] = XY[:, 0], XY[:, 1]
    heads = np.full(n, HEADING)
    head = np.stack([heads, np.cos(heads), np.sin(heads)])[:, :, None].copy()
    gathered, pairs = np.zeros((8, n_pairs)), np.zeros((12, n_pairs))
    k.pair_stage(scene, head, n, n, 1.0, gathered, pairs)
    rise, fall, count = np.zeros((n, size)), np.zeros((n, size)), np.zeros(n, np.int64)
    discs = np.full((n, size + 1, 2), -2, np.int64)
    order = np.ascontiguousarray(np.broadcast_to(np.arange(size), (n, size)))
    k.merge_pairs(
        pairs, 0, 1, n, n, rise, fall, count, np.zeros((n, size, 4)), np.zeros((n, size + 1, 5)),
        np.zeros((3, size), np.int64), order, np.zeros((2, size)), True, discs,
    )  # fmt: skip
    assert count[0] == 4
    assert (discs[0, :4, 0] != discs[0, :4, 1]).sum() == 1  # the merged object's edges: two discs
    scene_v = np.zeros((2, n + 1))
    scene_v[:, :n] = V.T
    rates = np.zeros((size + 1, 2))
    k.exact_edge_rates(scene, scene_v, 0, count[0], discs[0], 1.0, TURN, rates)
    assert np.abs(rates[: count[0]] - _finite_difference()).max() < 1e-6


def _lone(distance: float, bearing: float, v_rel: tuple[float, float], turn: float, **params):
    """Observer at the origin heading 0, one disc at ``distance``, ``bearing``, moving at
    ``v_rel``: the panorama, its exact rates and the model's terms with them."""
    xy = np.array([[0.0, 0.0], [distance * math.cos(bearing), distance * math.sin(bearing)]])
    pan = compute_panoramas(xy, [0.0, 0.0])[0]
    rates = edge_rates(pan.edges, xy[0], np.zeros(2), 0.0, turn, xy[1:], np.array([v_rel]), 1.0)
    p = interpretation(matching="exact", anchor=False, k_div=1.0, **params)
    dt = 0.1
    terms = perceive(pan, pan, p, dt, heading_change_rad=turn * dt, edge_rates=rates)
    return pan, rates, terms, p


@pytest.mark.parametrize("reading", ["half_sine", "inverse_width"])
def test_the_divergence_is_minus_the_log_rate_of_the_apparent_distance(reading: str) -> None:
    # approaching (D > 0: the looming term carries -D int b sin), in both distance readings
    pan, rates, terms, p = _lone(5.0, 0.5, (-0.6, -0.5), 0.0, neighbour_distance=reading)

    def distance(w: float) -> float:
        return 1.0 / w if reading == "inverse_width" else 1.0 / math.sin(0.5 * w)

    width = float(pan.widths[0])
    width_rate = rates[0, 1] - rates[0, 0]
    h = 1e-6
    expected = -(math.log(distance(width + h * width_rate)) - math.log(distance(width - h * width_rate))) / (2 * h)
    lo, hi = pan.edges[0]
    side = (math.cos(lo) - math.cos(hi)) + 0.5 * (math.sin(hi) ** 2 - math.sin(lo) ** 2)
    assert expected > 0.05
    assert -terms.looming / side == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("frame", ["self", "compensated"])
def test_a_lone_neighbours_alignment_from_the_exact_flow(frame: str) -> None:
    # the disc's own kinematics give O = beta' - turn (self frame) or beta' (compensated) and
    # D = -d'/d (R = d for a disc): the alignment term is then c_par R (-D int b sin + O int b cos)
    d, bearing, v, turn = 6.0, -0.8, (0.3, 0.9), 0.4
    pan, rates, terms, p = _lone(d, bearing, v, turn, flow_frame=frame)
    r = np.array([d * math.cos(bearing), d * math.sin(bearing)])
    beta_rate = (r[0] * v[1] - r[1] * v[0]) / d**2
    flow = beta_rate - (turn if frame == "self" else 0.0)
    div = -(r @ np.array(v)) / d**2
    lo, hi = pan.edges[0]
    int_sin = (math.cos(lo) - math.cos(hi)) + 0.5 * (math.sin(hi) ** 2 - math.sin(lo) ** 2)
    int_cos = (math.sin(hi) - math.sin(lo)) + 0.5 * (hi - lo) + 0.25 * (math.sin(2 * hi) - math.sin(2 * lo))
    expected = p.c_par * d * (-div * int_sin + flow * int_cos)
    assert terms.n_matched == 1
    assert abs(terms.alignment) > 0.01
    assert terms.alignment == pytest.approx(expected, rel=1e-9)


def test_exact_flow_is_the_limit_of_matched_flow_over_a_short_step() -> None:
    # no merge within the step: the paper's matching then differences the same edges
    dt = 1e-4
    now = Panorama(_panorama(0.0))
    before = Panorama(_panorama(-dt))
    rates = edge_rates(now.edges, XY[0], V[0], HEADING, TURN, XY[1:], V[1:], 1.0)
    for frame in ("self", "compensated"):
        exact = perceive(now, before, interpretation(matching="exact", flow_frame=frame, anchor=False), dt,
                         heading_change_rad=TURN * dt, edge_rates=rates)  # fmt: skip
        matched = perceive(
            now, before, interpretation(flow_frame=frame, anchor=False), dt, heading_change_rad=TURN * dt
        )
        assert matched.n_matched == exact.n_matched == 4
        assert exact.alignment == pytest.approx(matched.alignment, rel=1e-3)


CFG = SimConfig(duration_tu=20.0, window_tu=10.0, sample_every_tu=0.5)


@pytest.mark.parametrize(
    "variant, options",
    [
        ("original", {}),
        ("original", {"flow_frame": "compensated", "alignment_at": "edges"}),
        ("supplemented", {}),
        ("supplemented", {"delay_frame": "past", "flow_frame": "compensated", "k_div": 0.5}),
        ("supplemented", {"neighbour_distance": "inverse_width", "wide_objects": "formula"}),
    ],
)
def test_vectorised_matches_reference_loop_with_exact_flow(variant: str, options: dict) -> None:
    params = with_variant(interpretation(matching="exact", **options), variant)
    pos, th = CFG.init.sample(CFG.n_agents, np.random.default_rng(7))
    noise = np.random.default_rng(8).standard_normal((1, CFG.steps, CFG.n_agents))
    batch = simulate_from(pos[None], th[None], params, CFG, noise, record_state=True)
    ref = run_reference(pos, th, params, CFG.dt_tu, CFG.steps, noise[0], sample_every=CFG.sample_every)
    assert np.abs(batch.positions[0] - ref.positions).max() < 1e-9
    assert np.abs(batch.headings[0] - ref.headings).max() < 1e-9
    for name in ("P", "M", "O"):
        assert np.abs(getattr(batch, name)[0] - getattr(ref, name)).max() < 1e-9
    # the option changes the run: exact flow is not matched flow
    matched = simulate_from(pos[None], th[None], params.replace(matching="paper"), CFG, noise, record_state=True)
    assert np.abs(matched.headings[0] - batch.headings[0]).max() > 1e-3


def test_vectorised_matches_reference_loop_with_exact_flow_and_a_moving_anchor_disc() -> None:
    scene = AnchorScene(motion="circle", circle_radius_a=6.0, circle_period_tu=30.0, seen_as="both")
    cfg = SimConfig(duration_tu=20.0, window_tu=10.0, sample_every_tu=0.5, anchor=scene)
    params = with_variant(interpretation(matching="exact"), "supplemented")
    pos, th = cfg.init.sample(cfg.n_agents, np.random.default_rng(3))
    noise = np.random.default_rng(4).standard_normal((1, cfg.steps, cfg.n_agents))
    batch = simulate_from(pos[None], th[None], params, cfg, noise, record_state=True)
    path = scene.positions(np.arange(cfg.steps) * cfg.dt_tu, cfg.anchor_xy_a)
    ref = run_reference(
        pos, th, params, cfg.dt_tu, cfg.steps, noise[0], sample_every=cfg.sample_every,
        anchor_path=path, anchor_seen_as=scene.seen_as,
    )  # fmt: skip
    assert np.abs(batch.headings[0] - ref.headings).max() < 1e-9


def test_a_robot_has_no_exact_flow() -> None:
    exact = interpretation(matching="exact")
    with pytest.raises(ConfigError, match="matching = 'exact'"):
        LoopSettings(model=exact)
    pan = compute_panoramas(XY, np.zeros(XY.shape[0]))[0]
    with pytest.raises(InputError, match="matching = 'exact'"):
        perceive(pan, pan, exact.replace(anchor=False), 0.1)
    with pytest.raises(InputError, match="matching = 'exact'"):
        VirtualFlock(2, exact, 0.1, np.random.default_rng(0))
    with pytest.raises(ConfigError, match="blind_sector_rad"):
        exact.replace(blind_sector_rad=1.0)
