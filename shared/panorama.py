"""Binary panoramas: what each agent sees, as ordered (rising, falling) edge pairs.

``compute_panoramas`` gives every observer's exact panorama among discs of radius ``a``
(occlusion merges overlapping discs into one retinal object), plus the anchor as a separate,
always-visible channel. A :class:`Panorama` is also what travels on the wire to a robot's
worker; :meth:`Panorama.from_edges` validates one received from outside.

Angles are radians in the observer's frame, counter-clockwise positive, 0 straight ahead.
Each object is ``[rise, fall]`` with ``rise`` in ``[-pi, pi)`` and ``fall = rise + width``.
"""

from __future__ import annotations

import functools
import math
import operator
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from shared.arrays import as_point, as_points, as_positive, as_vector
from shared.compile import compiled
from shared.errors import InputError
from shared.model import kernels

TWO_PI = 2.0 * math.pi


def kernel_backend(compiled: bool):
    """The kernel functions: plain Python, or the numba-compiled versions of the same source."""
    if compiled:
        return _compiled_kernels()
    return kernels


@functools.cache
def _compiled_kernels():
    # cached: a worker asks on its every model step
    return compiled("shared.model.kernels")


def _turned_edge(lo: float, hi: float, turn_rad: float) -> tuple[float, float]:
    """One object ``[lo, hi]`` seen from a body turned by ``turn_rad`` (see ``rotated``)."""
    width = hi - lo
    if width >= TWO_PI:
        return -math.pi, math.pi
    rise = lo - turn_rad
    rise -= TWO_PI * math.floor((rise + math.pi) / TWO_PI)
    if rise >= math.pi:  # floor's round-off at the seam
        rise = -math.pi
    return rise, rise + width


_rise_of = operator.itemgetter(0)


@dataclass(frozen=True, eq=False)
class Panorama:
    """One observer's binary panorama.

    ``edges``: ``(K, 2)`` float64, rows ``[rise, fall]`` sorted by rise; ``anchor``: ``(2,)``
    ``[rise, fall]`` of the anchor channel, or ``None`` when there is no anchor.
    """

    edges: np.ndarray
    anchor: np.ndarray | None = None

    @property
    def count(self) -> int:
        return int(self.edges.shape[0])

    @property
    def widths(self) -> np.ndarray:
        """``(K,)`` angular widths (rad)."""
        return self.edges[:, 1] - self.edges[:, 0]

    @property
    def centres(self) -> np.ndarray:
        """``(K,)`` centre bearings (rad), wrapped to ``[-pi, pi)``."""
        c = self.edges.mean(axis=1)
        return c - TWO_PI * np.floor((c + math.pi) / TWO_PI)

    def apparent_distance(self, radius: float = 1.0, wide_objects: str = "contact") -> np.ndarray:
        """``(K,)`` apparent distances ``R = a / sin(width / 2)`` in the units of ``radius``."""
        wide = 1.0 if wide_objects == "formula" else 0.0
        return np.array([radius * kernels.distance_over_radius(w, wide) for w in self.widths])

    @property
    def coverage(self) -> float:
        """Fraction of the panorama covered by objects (the anchor channel excluded)."""
        return float(min(1.0, self.widths.sum() / TWO_PI))

    def rotated(self, turn_rad: float) -> Panorama:
        """The same scene seen from a body turned by ``turn_rad`` (counter-clockwise): every
        bearing decreases by it. Objects keep their widths; the order is re-sorted by rise (a
        full panorama stays full). Used to act on an old panorama in the current body frame."""
        if not math.isfinite(turn_rad):
            raise InputError(f"turn_rad: must be finite, got {turn_rad!r}")
        # Plain floats: a panorama has a handful of objects, and this runs in the worker for
        # every frame, where a dozen numpy calls on tiny arrays cost more than the loop.
        anchor = None
        if self.anchor is not None:
            lo, hi = self.anchor.tolist()
            anchor = np.array(_turned_edge(lo, hi, turn_rad), dtype=np.float64)
        if not self.count:
            return Panorama(self.edges, anchor)
        rows = [_turned_edge(lo, hi, turn_rad) for lo, hi in self.edges.tolist()]
        rows.sort(key=_rise_of)  # stable, as the order of equal rises must be
        return Panorama(np.array(rows, dtype=np.float64), anchor)

    def to_json(self, radius: float = 1.0) -> dict:
        return {
            "edges": self.edges.tolist(),
            "anchor": None if self.anchor is None else self.anchor.tolist(),
            "apparent_distance": self.apparent_distance(radius).tolist(),
            "coverage": self.coverage,
        }

    @classmethod
    def from_rows(cls, rows: np.ndarray, has_anchor: bool) -> Panorama:
        """A validated panorama from one ``(K, 2)`` native float64 array of ``[rise, fall]``
        rows, the anchor's last when ``has_anchor`` (as the wire carries it); the panorama
        keeps views of ``rows``. Raises InputError naming the problem. One list of the rows
        for the checks, no other conversion: a worker does this for every frame."""
        pairs = rows.tolist()
        if has_anchor:
            if not pairs:
                raise InputError("anchor: the anchor flag is set but there is no anchor pair")
            _check_rows("edges", pairs[:-1])
            _check_rows("anchor", pairs[-1:], disjoint=False)
            return cls(rows[:-1], rows[-1])
        _check_rows("edges", pairs)
        return cls(rows)

    @classmethod
    def from_edges(cls, edges: object, anchor: object | None = None) -> Panorama:
        """A validated panorama from received edges; raises InputError naming the problem."""
        arr = np.asarray(edges, dtype=np.float64) if not _is_empty(edges) else np.zeros((0, 2))
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise InputError(f"edges: expected shape (K, 2), got {arr.shape}")
        _check_objects("edges", arr)
        anc = None
        if anchor is not None:
            anc = np.asarray(anchor, dtype=np.float64)
            if anc.shape != (2,):
                raise InputError(f"anchor: expected [rise, fall], got {anchor!r}")
            _check_objects("anchor", anc[None, :], disjoint=False)
        return cls(np.ascontiguousarray(arr), anc)


def _is_empty(edges: object) -> bool:
    return isinstance(edges, (list, tuple)) and len(edges) == 0


def _check_objects(name: str, arr: np.ndarray, disjoint: bool = True) -> None:
    _check_rows(name, arr.tolist(), disjoint)


def _check_rows(name: str, rows: list, disjoint: bool = True) -> None:
    """Raise :class:`InputError` (naming ``name``) unless ``rows``, ``[[rise, fall], ...]`` as
    plain floats, are valid objects: finite, rise in ``[-pi, pi)``, width in ``(0, 2 pi]``, and
    (``disjoint``) sorted by rise without overlap or wrap-around onto the first."""
    # Plain floats in one loop: a panorama holds a handful of objects, and a worker validates
    # every frame it receives (a dozen tiny numpy reductions cost ten times more; all() over
    # generators, 2.0 us against 0.6 for three objects). A comparison with NaN is false, so
    # the rise range and the width catch non-finite values. Only a failure looks further, for
    # the message.
    last = -math.inf
    for r, f in rows:
        if not (-math.pi <= r < math.pi and 0.0 < f - r <= TWO_PI + 1e-12 and (r > last or not disjoint)):
            break
        last = f
    else:
        if not disjoint or len(rows) < 2 or rows[-1][1] - TWO_PI < rows[0][0]:
            return
    if not all(math.isfinite(r) and math.isfinite(f) for r, f in rows):
        raise InputError(f"{name}: edges must be finite")
    if not all(-math.pi <= r < math.pi for r, _ in rows):
        raise InputError(f"{name}: every rise must lie in [-pi, pi)")
    if not all(0.0 < f - r <= TWO_PI + 1e-12 for r, f in rows):
        raise InputError(f"{name}: every width (fall - rise) must lie in (0, 2 pi]")
    if disjoint and len(rows) > 1:
        if any(rows[q + 1][0] <= rows[q][1] for q in range(len(rows) - 1)):
            raise InputError(f"{name}: objects must be sorted by rise and disjoint")
        if rows[-1][1] - TWO_PI >= rows[0][0]:
            raise InputError(f"{name}: the last object wraps onto the first")
    raise InputError(f"{name}: invalid edges")  # unreachable: the loop above fails only where these do


def compute_panoramas(
    positions: object,
    headings: object,
    radius: float = 1.0,
    anchor: Sequence[float] | None = None,
    anchor_radius: float = 1.0,
    extra_positions: object | None = None,
    compiled: bool = False,
) -> list[Panorama]:
    """Every observer's panorama among discs of ``radius``.

    ``positions``: ``(N, 2)``; ``headings``: ``(N,)`` rad (world frame, CCW from +x);
    ``anchor``: ``(x, y)`` of the anchor disc of ``anchor_radius``, or ``None``;
    ``extra_positions``: ``(M, 2)`` virtual agents that every observer also sees (mixed
    reality). ``compiled`` selects the numba-compiled kernels (same code, faster for large N).
    Returns ``N`` panoramas in the order of ``positions``.
    """
    pos = as_points("positions", positions)
    n = pos.shape[0]
    if n == 0:
        raise InputError("positions: at least one agent is needed")
    th = as_vector("headings", headings, n)
    radius = as_positive("radius", radius)
    extra = np.zeros((0, 2)) if extra_positions is None else as_points("extra_positions", extra_positions)
    anchor_xy = None if anchor is None else as_point("anchor", anchor)
    anchor_radius = as_positive("anchor_radius", anchor_radius)
    k = kernel_backend(compiled)
    discs = np.concatenate([pos, extra]) if extra.shape[0] else pos
    size = max(discs.shape[0] - 1, 1)
    rise, fall = np.zeros((n, size)), np.zeros((n, size))
    count = np.zeros(n, dtype=np.int64)
    px, py = np.ascontiguousarray(discs[:, 0]), np.ascontiguousarray(discs[:, 1])
    no_trig = np.zeros((0, 0, 0))  # the edges' cos and sin are the terms' business
    k.panoramas(
        px, py, th, th, th, n, radius, rise, fall, count, False, no_trig, no_trig, np.zeros((3, size), dtype=np.int64)
    )
    # one (N, size, 2) array and one anchor call for all: each panorama's edges are its leading
    # rows (C-contiguous views); per observer, np.stack and a kernel call cost 4 us apiece
    both = np.stack([rise, fall], axis=2)
    anchors = None
    if anchor_xy is not None:
        anchors = np.zeros((n, 2))
        k.anchor_intervals(px, py, th, n, float(anchor_xy[0]), float(anchor_xy[1]), anchor_radius, anchors)
    counts = count.tolist()
    return [Panorama(both[i, : counts[i]], None if anchors is None else anchors[i]) for i in range(n)]
