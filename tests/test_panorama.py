"""Panorama geometry: exactness against ray casting, occlusion, the seam, contact, invariances."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.errors import InputError
from shared.panorama import Panorama, compute_panoramas

TWO_PI = 2 * math.pi


def ray_cast(positions: np.ndarray, headings: np.ndarray, i: int, n_rays: int, radius: float = 1.0):
    """Ray angles (observer frame) and whether each ray meets another disc (brute force)."""
    phis = -math.pi + (np.arange(n_rays) + 0.5) * TWO_PI / n_rays
    ux, uy = np.cos(phis + headings[i]), np.sin(phis + headings[i])
    hit = np.zeros(n_rays, dtype=bool)
    for j in range(len(positions)):
        if j == i:
            continue
        dx, dy = positions[j] - positions[i]
        along = dx * ux + dy * uy
        perp2 = dx * dx + dy * dy - along**2
        hit |= (along > 0) & (perp2 <= radius * radius)
    return phis, hit


def covered(edges: np.ndarray, phis: np.ndarray) -> np.ndarray:
    cov = np.zeros(phis.shape, dtype=bool)
    for rise, fall in edges:
        cov |= np.mod(phis - rise, TWO_PI) <= fall - rise
    return cov


def distance_to_edges(edges: np.ndarray, phis: np.ndarray) -> np.ndarray:
    if len(edges) == 0:
        return np.full(phis.shape, np.inf)
    e = edges.ravel()
    d = np.abs(np.mod(phis[:, None] - e[None, :] + math.pi, TWO_PI) - math.pi)
    return d.min(axis=1)


def random_scene(rng: np.random.Generator, n: int, box: float, min_dist: float = 1.05):
    """A scene where no centre lies inside another disc (overlaps of bodies allowed)."""
    pos = []
    while len(pos) < n:
        p = rng.uniform(-box, box, 2)
        if all(np.hypot(*(p - q)) > min_dist for q in pos):
            pos.append(p)
    return np.array(pos), rng.uniform(-math.pi, math.pi, n)


@pytest.mark.parametrize("seed", range(12))
def test_edges_agree_with_ray_casting(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 16))
    pos, th = random_scene(rng, n, box=rng.uniform(2.0, 8.0))
    n_rays = 20000
    spacing = TWO_PI / n_rays
    for compiled in (False, True):
        pans = compute_panoramas(pos, th, compiled=compiled)
        for i, pan in enumerate(pans):
            phis, hit = ray_cast(pos, th, i, n_rays)
            far_from_edges = distance_to_edges(pan.edges, phis) > spacing
            assert np.array_equal(covered(pan.edges, phis)[far_from_edges], hit[far_from_edges])


def test_overlapping_discs_merge_into_one_object() -> None:
    # Two neighbours side by side at distance 4, overlapping in view.
    pos = np.array([[0.0, 0.0], [4.0, -0.8], [4.0, 0.8]])
    pan = compute_panoramas(pos, np.zeros(3))[0]
    assert pan.count == 1
    lo = math.atan2(-0.8, 4.0) - math.asin(1 / math.hypot(4.0, 0.8))
    assert pan.edges[0, 0] == pytest.approx(lo)
    assert pan.edges[0, 1] == pytest.approx(-lo)


def test_object_across_the_seam_stays_one_object() -> None:
    pos = np.array([[0.0, 0.0], [-3.0, 0.1]])  # straight behind, slightly left
    pan = compute_panoramas(pos, np.zeros(2))[0]
    assert pan.count == 1
    rise, fall = pan.edges[0]
    assert -math.pi <= rise < math.pi
    assert fall > math.pi  # runs through the seam
    assert fall - rise == pytest.approx(2 * math.asin(1 / math.hypot(3.0, 0.1)))


def test_two_objects_meeting_across_the_seam_merge() -> None:
    # One disc just left of straight behind, one just right, overlapping in view.
    pos = np.array([[0.0, 0.0], [-3.0, 0.5], [-3.0, -0.5]])
    pan = compute_panoramas(pos, np.zeros(3))[0]
    assert pan.count == 1
    assert pan.edges[0, 1] > math.pi


def test_surrounded_observer_sees_a_full_panorama() -> None:
    angles = np.linspace(0, TWO_PI, 8, endpoint=False)
    ring = np.stack([2.2 * np.cos(angles), 2.2 * np.sin(angles)], axis=1)
    pos = np.vstack([[0.0, 0.0], ring])
    pan = compute_panoramas(pos, np.zeros(len(pos)))[0]
    assert pan.edges.tolist() == [[-math.pi, math.pi]]
    assert pan.coverage == 1.0
    assert pan.apparent_distance()[0] == 1.0


def test_touching_and_inside_discs() -> None:
    # Touching (d = 2a): half-width pi/6. Centre inside (d < a): a half panorama, by convention.
    touching = compute_panoramas([[0, 0], [2, 0]], [0, 0])[0]
    assert touching.edges[0].tolist() == pytest.approx([-math.pi / 6, math.pi / 6])
    inside = compute_panoramas([[0, 0], [0, 0.5]], [0, 0])[0]
    assert inside.edges[0].tolist() == pytest.approx([0.0, math.pi])
    coincident = compute_panoramas([[0, 0], [0, 0]], [0, 0])[0]
    assert coincident.edges[0].tolist() == pytest.approx([-math.pi / 2, math.pi / 2])


def test_anchor_is_a_separate_channel_never_occluded() -> None:
    pos = np.array([[0.0, 0.0], [2.5, 0.0]])  # a neighbour right between observer and anchor
    pan = compute_panoramas(pos, np.zeros(2), anchor=(10.0, 0.0), anchor_radius=1.0)[0]
    assert pan.count == 1
    assert pan.anchor.tolist() == pytest.approx([-math.asin(0.1), math.asin(0.1)])


def test_apparent_distance_and_coverage() -> None:
    pan = compute_panoramas([[0, 0], [5, 0]], [0, 0], radius=2.0)[0]
    assert pan.apparent_distance(radius=2.0)[0] == pytest.approx(5.0)
    assert pan.coverage == pytest.approx(2 * math.asin(2 / 5) / TWO_PI)


@pytest.mark.parametrize("seed", range(5))
def test_rotating_and_translating_the_scene_changes_no_panorama(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    pos, th = random_scene(rng, 9, 6.0)
    angle = rng.uniform(-math.pi, math.pi)
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    moved = pos @ rot.T + rng.uniform(-50, 50, 2)
    base = compute_panoramas(pos, th, anchor=(1.0, 2.0))
    anchor_moved = (np.array([1.0, 2.0]) @ rot.T) + (moved[0] - pos[0] @ rot.T)
    other = compute_panoramas(moved, th + angle, anchor=tuple(anchor_moved))
    for a, b in zip(base, other):
        assert a.count == b.count
        # Edges may move by a full turn when an edge sits on the seam; compare on the circle.
        diff = np.mod(a.edges - b.edges + math.pi, TWO_PI) - math.pi
        assert np.abs(diff).max() < 1e-9
        assert np.abs(np.mod(a.anchor - b.anchor + math.pi, TWO_PI) - math.pi).max() < 1e-9


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(1, 14),
    seed=st.integers(0, 2**32 - 1),
    box=st.floats(0.5, 20.0),
)
def test_properties_sorted_disjoint_bounded(n: int, seed: int, box: float) -> None:
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-box, box, (n, 2))
    th = rng.uniform(-math.pi, math.pi, n)
    for pan in compute_panoramas(pos, th):
        e = pan.edges
        assert pan.count <= n - 1
        assert np.all(e[:, 0] >= -math.pi) and np.all(e[:, 0] < math.pi)
        assert np.all(e[:, 1] > e[:, 0])
        assert np.all(e[1:, 0] > e[:-1, 1])  # sorted and disjoint
        if pan.count > 1:
            assert e[-1, 1] - TWO_PI < e[0, 0]  # the last does not wrap onto the first
        assert pan.widths.sum() <= TWO_PI + 1e-12
        Panorama.from_edges(e, None)  # what travels on the wire validates


@pytest.mark.parametrize(
    "positions, headings, radius, message",
    [
        ([[0, 0], [float("nan"), 1]], [0, 0], 1.0, "positions: point 1 is not finite"),
        ([[0, 0], [float("inf"), 1]], [0, 0], 1.0, "positions: point 1 is not finite"),
        ([[0, 0, 0]], [0], 1.0, "positions: expected shape (N, 2)"),
        ([[0, 0], [1, 1]], [0], 1.0, "headings: expected 2 values"),
        ([[0, 0], [1, 1]], [0, float("nan")], 1.0, "headings: value 1 is not finite"),
        ([[0, 0], [1, 1]], [0, 0], 0.0, "radius: must be a finite number > 0"),
        ([[0, 0], [1, 1]], [0, 0], -1.0, "radius: must be a finite number > 0"),
        ([], [], 1.0, "positions"),
    ],
)
def test_bad_input_names_the_problem(positions, headings, radius, message) -> None:
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        compute_panoramas(positions, headings, radius=radius)


@pytest.mark.parametrize(
    "edges, message",
    [
        ([[0.5, 0.2]], "width"),
        ([[3.5, 3.6]], "rise"),
        ([[0.0, 0.5], [0.4, 0.9]], "disjoint"),
        ([[-3.0, -2.0], [2.0, 3.5]], "wraps"),
        ([[0.0, float("nan")]], "finite"),
    ],
)
def test_received_edges_are_validated(edges, message) -> None:
    with pytest.raises(InputError, match=message):
        Panorama.from_edges(edges)


def test_a_rotated_panorama_is_the_view_from_the_turned_body() -> None:
    """``Panorama.rotated(d)`` equals the panorama computed with every heading turned by d,
    objects across the seam and the anchor included."""
    import math

    import numpy as np

    from shared.panorama import compute_panoramas

    rng = np.random.default_rng(21)
    for trial in range(40):
        pos = rng.uniform(-6, 6, (7, 2))
        th = rng.uniform(-math.pi, math.pi, 7)
        turn = rng.uniform(-4, 4)
        base = compute_panoramas(pos, th, anchor=(1.0, 2.0), anchor_radius=2.0)
        want = compute_panoramas(pos, th + turn, anchor=(1.0, 2.0), anchor_radius=2.0)
        for got, exp in zip((p.rotated(turn) for p in base), want):
            assert got.count == exp.count
            d = np.abs(got.edges - exp.edges)
            d = np.minimum(d, np.abs(d - 2 * math.pi))
            assert d.max() < 1e-9, trial
            assert np.allclose(got.edges[:, 1] - got.edges[:, 0], exp.edges[:, 1] - exp.edges[:, 0], atol=1e-9)
            assert (
                np.abs(got.anchor - exp.anchor).max() < 1e-9
                or np.abs(np.abs(got.anchor - exp.anchor) - 2 * math.pi).max() < 1e-9
            )
    from shared.panorama import Panorama

    full = Panorama.from_edges([[-math.pi, math.pi]])
    assert full.rotated(1.0).edges.tolist() == [[-math.pi, math.pi]]
    assert Panorama.from_edges([]).rotated(0.5).count == 0


@pytest.mark.parametrize("compiled", [False, True])
def test_panorama_edge_trig_from_the_geometry_is_the_edges_cos_and_sin(compiled: bool) -> None:
    """The simulator takes each object's edge cos and sin from the discs' geometry (no
    trigonometric call); they must be those of the edges the panorama reports, through
    occlusion, the seam behind the observer, contact, coincident centres and full views."""
    from shared.panorama import kernel_backend

    k = kernel_backend(compiled)
    rng = np.random.default_rng(3)
    checked = 0
    for scene in range(150):
        n = int(rng.integers(2, 12))
        spread = [0.8, 3.0, 12.0][scene % 3]  # crowded (contact, full views), dense, sparse
        pos = rng.normal(0.0, spread, (n, 2))
        if scene % 10 == 0:
            pos[1] = pos[0]  # coincident centres
        h = rng.uniform(-np.pi, np.pi, n)
        size = n - 1
        rise, fall, count = np.zeros((n, size)), np.zeros((n, size)), np.zeros(n, dtype=np.int64)
        slot_trig, edge_trig = np.zeros((n, size, 4)), np.zeros((n, size + 1, 5))
        k.panoramas(
            pos[:, 0].copy(),
            pos[:, 1].copy(),
            h,
            np.cos(h),
            np.sin(h),
            n,
            1.0,
            rise,
            fall,
            count,
            True,
            slot_trig,
            edge_trig,
            np.zeros((3, size), dtype=np.int64),
        )
        for i in range(n):
            r, f = rise[i, : count[i]], fall[i, : count[i]]
            got = edge_trig[i, : count[i]]
            want = np.stack([np.cos(r), np.sin(r), np.cos(f), np.sin(f), np.sin(0.5 * (f - r))], axis=1)
            assert np.abs(got - want).max() < 1e-12, (scene, i)
            checked += count[i]
    assert checked > 500


def _reference_problem(rows, disjoint):
    """The rules of an object list, one at a time (what _check_rows must enforce)."""
    for r, f in rows:
        if not (math.isfinite(r) and math.isfinite(f)):
            return "finite"
        if not -math.pi <= r < math.pi:
            return "rise"
        if not 0.0 < f - r <= 2 * math.pi + 1e-12:
            return "width"
    if disjoint and len(rows) > 1:
        if any(rows[q + 1][0] <= rows[q][1] for q in range(len(rows) - 1)):
            return "order"
        if rows[-1][1] - 2 * math.pi >= rows[0][0]:
            return "wrap"
    return None


def test_edge_row_checks_refuse_exactly_what_the_rules_refuse():
    """The edge checks' one-loop fast path accepts exactly the valid lists (random lists with
    NaN, infinities, seams, overlaps, wrap-around and full circles mixed in)."""
    from shared.panorama import _check_rows

    rng = np.random.default_rng(11)
    special = [math.nan, math.inf, -math.inf, -math.pi, math.pi, math.pi - 1e-15, 0.0, 2 * math.pi]
    seen = {None: 0, "finite": 0, "rise": 0, "width": 0, "order": 0, "wrap": 0}
    for _ in range(6000):
        k = int(rng.integers(0, 6))
        rises = np.sort(rng.uniform(-math.pi, math.pi, k))
        rows = [[float(r), float(r + rng.uniform(0.01, 1.5))] for r in rises]
        for _ in range(int(rng.integers(0, 3))):
            if rows:
                q, side = int(rng.integers(0, len(rows))), int(rng.integers(0, 2))
                rows[q][side] = (
                    special[int(rng.integers(0, len(special)))]
                    if rng.random() < 0.5
                    else rows[q][side] + float(rng.normal(0, 1.0))
                )
        for disjoint in (True, False):
            want = _reference_problem(rows, disjoint)
            seen[want] += 1
            if want is None:
                _check_rows("edges", rows, disjoint)
            else:
                with pytest.raises(InputError, match="^edges: "):
                    _check_rows("edges", rows, disjoint)
    assert all(n > 20 for n in seen.values()), seen
