"""Scalar kernels of the visual model: panorama geometry, feature matching, closed-form terms.

Written in the subset of Python that numba compiles (plain loops, ``math``, preallocated numpy
arrays, a namedtuple of floats for the parameters; no allocation, since they are compiled
without reference counting), and nothing else: :mod:`shared.compile`
compiles this very module for the simulator and the administrator, while the worker and the
tests may run it as ordinary Python. One source, two speeds, the same numbers.

Conventions (all angles in radians, observer frame, counter-clockwise positive, 0 = heading):

- A retinal object is a closed interval ``[rise, fall]`` with ``rise`` in ``[-pi, pi)`` and
  ``fall = rise + width`` (so ``fall`` may exceed ``pi`` for an object across the seam behind
  the observer). Objects of one panorama are disjoint and sorted by ``rise``.
- A full panorama (the observer surrounded) is the single object ``[-pi, pi]``.
- Lengths are in agent radii ``a``; the apparent distance of an object of width ``w`` is
  ``R / a = 1 / sin(w / 2)``.
"""

from __future__ import annotations

import math
from collections import namedtuple

PI = math.pi
TWO_PI = 2.0 * math.pi
HALF_PI = 0.5 * math.pi
NAN = math.nan

# Every field is a float so the tuple is homogeneous for numba; switches are 0.0 or 1.0 and
# ``average`` is 0 (mean over objects), 1 (plain sum) or 2 (field average, sum / 2 pi).
KernelParams = namedtuple(
    "KernelParams",
    [
        "k_att",
        "k_par",
        "k_anc",
        "eps",
        "avoid",
        "avoid_distance",
        "avoid_strength",
        "anchor",
        "average",
        "p_att",
        "p_par",
        "p_anc",
        "align_edges",
        "compensated",
        "gated",
        "gate_rate",
        "wide_formula",
        "c_att",
        "c_par",
        "c_anc",
        "k_div",
        "blind_half",
        "delay_now",
        "inverse_width",
        "exact",
        "sim_arith",
    ],
)

AVERAGE_CODES = {"mean": 0.0, "sum": 1.0, "field": 2.0}


def wrap_angle(x):
    """``x`` wrapped into ``[-pi, pi)``."""
    # Branches first: nearly every call is within a turn of the range, and floor is slow.
    if x >= PI:
        y = x - TWO_PI if x < 3.0 * PI else x - TWO_PI * math.floor((x + PI) / TWO_PI)
    elif x < -PI:
        y = x + TWO_PI if x >= -3.0 * PI else x - TWO_PI * math.floor((x + PI) / TWO_PI)
    else:
        return x
    return -PI if y >= PI else y


def disc_interval(dx, dy, heading, radius):
    """Rise and half-width of a disc of ``radius`` centred at ``(dx, dy)`` from the observer.

    A disc whose centre is within ``radius`` of the observer (the observer touching, or with
    its centre inside, the other body) is seen as a half panorama (half-width pi/2): the clamp
    ``alpha = arcsin(min(1, a / d))`` keeps the view continuous as ``d`` falls through ``a``.
    Coincident centres (``d == 0``, numerically only) are taken as straight ahead.
    """
    d2 = dx * dx + dy * dy
    r2 = radius * radius
    if d2 > r2:
        alpha = math.asin(radius / math.sqrt(d2))
        centre = math.atan2(dy, dx) - heading
    elif d2 > 0.0:
        alpha = HALF_PI
        centre = math.atan2(dy, dx) - heading
    else:
        alpha = HALF_PI
        centre = 0.0
    return wrap_angle(centre - alpha), alpha


def sort_intervals(start, end, slot, m):
    """Sort the first ``m`` intervals by start, in place, with ``slot`` (int) following them
    (insertion sort: m is small)."""
    for q in range(1, m):
        s = start[q]
        e = end[q]
        w = slot[q]
        p = q - 1
        while p >= 0 and start[p] > s:
            start[p + 1] = start[p]
            end[p + 1] = end[p]
            slot[p + 1] = slot[p]
            p -= 1
        start[p + 1] = s
        end[p + 1] = e
        slot[p + 1] = w


def merge_circular(start, end, slot, m, out_rise, out_fall, rise_slot, fall_slot):
    """Union of ``m`` intervals on the circle into disjoint sorted objects; returns their count.

    ``start`` must lie in ``[-pi, pi)`` and ``end - start`` in ``[0, pi]``. Overlapping or
    touching intervals merge into one retinal object (occlusion). ``start``/``end``/``slot``
    are used as scratch and sorted in place. ``slot[q]`` names interval ``q``; object ``k``'s
    rising edge is the start of interval ``rise_slot[k]`` and its falling edge the end of
    ``fall_slot[k]`` (``-1`` for both when the objects cover the whole circle).
    """
    if m == 0:
        return 0
    sort_intervals(start, end, slot, m)
    k = 0
    cur_s = start[0]
    cur_e = end[0]
    slot_s = slot[0]
    slot_e = slot[0]
    # Without a branch: whether the next interval overlaps is a coin toss, and a mispredicted
    # branch per interval cost the simulator's step 4 % (measured). The object being built
    # is written at k every time, and k moves on when an interval starts a new one (in place,
    # k < q: interval q is read before anything is written over it).
    for q in range(1, m):
        s = start[q]
        e = end[q]
        w = slot[q]
        new = s > cur_e
        out_rise[k] = cur_s
        out_fall[k] = cur_e
        rise_slot[k] = slot_s
        fall_slot[k] = slot_e
        k += 1 if new else 0
        # a new object's end is always beyond the last one's, so one test serves both cases
        longer = e > cur_e
        slot_e = w if longer else slot_e
        cur_e = e if longer else cur_e
        cur_s = s if new else cur_s
        slot_s = w if new else slot_s
    out_rise[k] = cur_s
    out_fall[k] = cur_e
    rise_slot[k] = slot_s
    fall_slot[k] = slot_e
    k += 1
    # The last object may run past +pi and cover the first ones again: fold them into it.
    last = k - 1
    first = 0
    while first < last and out_rise[first] + TWO_PI <= out_fall[last]:
        wrapped = out_fall[first] + TWO_PI
        if wrapped > out_fall[last]:
            out_fall[last] = wrapped
            fall_slot[last] = fall_slot[first]
        first += 1
    if out_fall[last] - out_rise[last] >= TWO_PI:
        out_rise[0] = -PI
        out_fall[0] = PI
        rise_slot[0] = -1
        fall_slot[0] = -1
        return 1
    if first > 0:
        for q in range(first, k):
            out_rise[q - first] = out_rise[q]
            out_fall[q - first] = out_fall[q]
            rise_slot[q - first] = rise_slot[q]
            fall_slot[q - first] = fall_slot[q]
        k -= first
    return k


def half_width_sine(c_lo, s_lo, c_hi, s_hi):
    """``sin(w / 2)`` of an object of width ``w = hi - lo`` in ``[0, 2 pi]`` from its edges'
    cos and sin, without a trigonometric call (the simulator's hottest line).

    ``sin^2(w / 2) = (1 - cos w) / 2``; where ``cos w > 0`` that difference cancels, so it is
    taken as ``sin^2 w / (2 (1 + cos w))`` instead: a few ulp from ``sin(w / 2)`` everywhere.
    """
    cos_w = c_hi * c_lo + s_hi * s_lo
    if cos_w > 0.0:
        sin_w = s_hi * c_lo - c_hi * s_lo
        return math.sqrt(sin_w * sin_w / (2.0 * (1.0 + cos_w)))
    return math.sqrt(0.5 * (1.0 - cos_w))


def set_trig(trig, q, c_lo, s_lo, c_hi, s_hi):
    """``trig[q] = (cos rise, sin rise, cos fall, sin fall, sin(width / 2))`` from the edges'
    cos and sin: the row :func:`object_trig` and :func:`panoramas` both write."""
    trig[q, 0] = c_lo
    trig[q, 1] = s_lo
    trig[q, 2] = c_hi
    trig[q, 3] = s_hi
    trig[q, 4] = half_width_sine(c_lo, s_lo, c_hi, s_hi)


def _edge_directions(vx, vy, sin_a, cos_a, slot_trig, c):
    """Store the unit vectors of the two edges of a disc seen in direction ``(vx, vy)`` (observer
    frame) under half-width ``alpha`` as ``slot_trig[c] = (cos, sin)`` of rise then fall."""
    slot_trig[c, 0] = vx * cos_a + vy * sin_a
    slot_trig[c, 1] = vy * cos_a - vx * sin_a
    slot_trig[c, 2] = vx * cos_a - vy * sin_a
    slot_trig[c, 3] = vy * cos_a + vx * sin_a


def panoramas(px, py, heading, cos_h, sin_h, n_obs, radius, rise, fall, count, want_trig, slot_trig, edge_trig, work):
    """Binary panoramas of the first ``n_obs`` of ``M`` discs of ``radius``, among all ``M``.

    ``px, py``: ``(M,)`` disc centres, observers first (any further discs are seen but do not
    observe: the virtual agents of mixed reality); ``heading``: ``(>= n_obs,)``. Writes
    ``rise, fall``: ``(n_obs, K)`` with ``K >= M - 1`` and ``count``: ``(n_obs,)`` objects per
    observer. Each pair's distance and bearing is computed once for both ends. Scratch:
    ``work``: ``(3, K)`` int.

    With ``want_trig``, also ``edge_trig[i, q]`` ``(n_obs, K + 1, 5)`` = :func:`object_trig`
    of each object, from the geometry instead of trigonometric calls (the edges' unit
    vectors are the bearing's turned by the half-width): ``cos_h, sin_h`` ``(>= n_obs,)`` are
    the headings' cos and sin, ``slot_trig`` ``(n_obs, K, 4)`` scratch. Without it those
    three are not touched.
    """
    m = px.shape[0]
    slot = work[0]
    rise_slot = work[1]
    fall_slot = work[2]
    for i in range(n_obs):
        count[i] = 0
    for i in range(n_obs):
        for j in range(i + 1, m):
            dx = px[j] - px[i]
            dy = py[j] - py[i]
            d2 = dx * dx + dy * dy
            d = math.sqrt(d2)
            if d2 > radius * radius:
                alpha = math.asin(radius / d)
                bearing = math.atan2(dy, dx)
            elif d2 > 0.0:
                alpha = HALF_PI
                bearing = math.atan2(dy, dx)
            else:
                alpha = HALF_PI
                bearing = NAN
            c = count[i]
            if bearing != bearing:
                start = -alpha  # coincident centres: straight ahead, by convention
            else:
                start = wrap_angle(bearing - heading[i] - alpha)
            rise[i, c] = start
            fall[i, c] = start + 2.0 * alpha
            count[i] = c + 1
            if want_trig:
                ux = 0.0
                uy = 0.0
                sin_a = 1.0
                cos_a = 0.0
                if bearing == bearing:
                    ux = dx / d
                    uy = dy / d
                    if d2 > radius * radius:
                        sin_a = radius / d
                        cos_a = math.sqrt(d2 - radius * radius) / d
                if bearing != bearing:
                    _edge_directions(1.0, 0.0, sin_a, cos_a, slot_trig[i], c)
                else:
                    _edge_directions(
                        ux * cos_h[i] + uy * sin_h[i], uy * cos_h[i] - ux * sin_h[i], sin_a, cos_a, slot_trig[i], c
                    )
            if j < n_obs:
                c = count[j]
                if bearing != bearing:
                    start = -alpha
                else:
                    start = wrap_angle(bearing + PI - heading[j] - alpha)
                rise[j, c] = start
                fall[j, c] = start + 2.0 * alpha
                count[j] = c + 1
                if want_trig:
                    if bearing != bearing:
                        _edge_directions(1.0, 0.0, sin_a, cos_a, slot_trig[j], c)
                    else:
                        _edge_directions(
                            -ux * cos_h[j] - uy * sin_h[j], ux * sin_h[j] - uy * cos_h[j], sin_a, cos_a, slot_trig[j], c
                        )
    for i in range(n_obs):
        k = count[i]
        for q in range(k):
            slot[q] = q
        # In place: the merge writes object k only after reading interval q >= k.
        k = merge_circular(rise[i], fall[i], slot, k, rise[i], fall[i], rise_slot, fall_slot)
        count[i] = k
        if want_trig:
            for q in range(k):
                r = rise_slot[q]
                f = fall_slot[q]
                if r < 0:
                    c_lo = math.cos(rise[i, q])
                    s_lo = math.sin(rise[i, q])
                    c_hi = math.cos(fall[i, q])
                    s_hi = math.sin(fall[i, q])
                else:
                    c_lo = slot_trig[i, r, 0]
                    s_lo = slot_trig[i, r, 1]
                    c_hi = slot_trig[i, f, 2]
                    s_hi = slot_trig[i, f, 3]
                set_trig(edge_trig[i], q, c_lo, s_lo, c_hi, s_hi)


def anchor_interval(x, y, heading, ax, ay, anchor_radius):
    """``(rise, fall)`` of the anchor disc seen from ``(x, y)``; never occluded, never occludes."""
    s, alpha = disc_interval(ax - x, ay - y, heading, anchor_radius)
    return s, s + 2.0 * alpha


def anchor_intervals(px, py, heading, n, ax, ay, anchor_radius, out):
    """:func:`anchor_interval` of the first ``n`` observers into ``out`` ``(>= n, 2)``."""
    for i in range(n):
        rise, fall = anchor_interval(px[i], py[i], heading[i], ax, ay, anchor_radius)
        out[i, 0] = rise
        out[i, 1] = fall


def distance_over_radius(width, wide_formula):
    """Apparent distance ``R / a`` of an object of angular ``width``.

    ``R = a / sin(width / 2)`` decreases until ``width = pi`` and grows again beyond; with
    ``wide_formula == 0`` an object wider than ``pi`` is taken at contact distance (``R = a``).
    A full panorama is at contact distance in both readings.
    """
    return distance_from_half_sine(width, math.sin(0.5 * width), wide_formula, 0.0)


def held_at_contact(width, wide_formula):
    """Whether an object of ``width`` is taken at contact distance, ``R = a``: a full panorama,
    or wider than ``pi`` unless ``wide_formula`` (see :func:`distance_over_radius`)."""
    return width >= PI and (wide_formula == 0.0 or width >= TWO_PI)


def by_half_sine(width, wide_formula, inverse_width):
    """Whether :func:`distance_from_half_sine` gives an object of ``width`` ``a / sin(w / 2)``
    (not the inverse width, not held at contact distance)."""
    return inverse_width == 0.0 and not held_at_contact(width, wide_formula)


def distance_from_half_sine(width, sin_half, wide_formula, inverse_width):
    """:func:`distance_over_radius` given ``sin(width / 2)`` already computed; with
    ``inverse_width != 0`` the ``neighbour_distance = "inverse_width"`` reading instead,
    ``R / a = 1 / width`` (the paper: R "inversely depends on this optical size"; 3.18 at
    ``width = pi / 10``, under 1 for an object wider than a radian)."""
    if inverse_width != 0.0:
        return 1.0 / width
    if held_at_contact(width, wide_formula):
        return 1.0
    return 1.0 / sin_half


def int_sin_b_trig(c_lo, s_lo, c_hi, s_hi, eps):
    """Integral of ``(1 + eps cos phi) sin phi`` over ``[lo, hi]`` from the edges' cos and sin."""
    return (c_lo - c_hi) + 0.5 * eps * (s_hi * s_hi - s_lo * s_lo)


def int_cos_b_trig(lo, hi, c_lo, s_lo, c_hi, s_hi, eps):
    """Integral of ``(1 + eps cos phi) cos phi`` over ``[lo, hi]`` from the edges' cos and sin."""
    return (s_hi - s_lo) + eps * (0.5 * (hi - lo) + 0.5 * (s_hi * c_hi - s_lo * c_lo))


def int_sin_b(lo, hi, eps):
    """Integral of ``(1 + eps cos phi) sin phi`` over ``[lo, hi]``."""
    return int_sin_b_trig(math.cos(lo), math.sin(lo), math.cos(hi), math.sin(hi), eps)


def int_cos_b(lo, hi, eps):
    """Integral of ``(1 + eps cos phi) cos phi`` over ``[lo, hi]``."""
    return int_cos_b_trig(lo, hi, math.cos(lo), math.sin(lo), math.cos(hi), math.sin(hi), eps)


def object_trig(rise, fall, k, trig):
    """Per object ``q < k``: ``trig[q] = (cos rise, sin rise, cos fall, sin fall, sin(width/2))``.

    Computed once per panorama so every term reuses them (``trig``: ``(>= k, 5)``).
    """
    for q in range(k):
        c_lo = math.cos(rise[q])
        s_lo = math.sin(rise[q])
        c_hi = math.cos(fall[q])
        s_hi = math.sin(fall[q])
        set_trig(trig, q, c_lo, s_lo, c_hi, s_hi)


def power(x, p):
    """``x ** p`` with the common integer cases exact and cheap."""
    if p == 0.0:
        return 1.0
    if p == 1.0:
        return x
    if p == 2.0:
        return x * x
    return x**p


def normalise(total, n, average):
    """Apply the paper's ``<...>`` to a sum over ``n`` objects."""
    if average == 0.0:
        return total / n if n > 0 else 0.0
    if average == 2.0:
        return total / TWO_PI
    return total


def attraction(rise, fall, k, trig, p):
    """Attraction with avoidance ``< sum_k R^p A(R) int b sin >`` over ``k`` objects."""
    total = 0.0
    for q in range(k):
        r = distance_from_half_sine(fall[q] - rise[q], trig[q, 4], p.wide_formula, p.inverse_width)
        factor = 1.0
        if p.avoid != 0.0 and r < p.avoid_distance:
            factor = p.avoid_strength
        total += power(r, p.p_att) * factor * int_sin_b_trig(trig[q, 0], trig[q, 1], trig[q, 2], trig[q, 3], p.eps)
    return p.c_att * normalise(total, k, p.average)


def match_objects(rise, fall, k, prev_rise, prev_fall, k_prev, dt, p, match):
    """Match current objects to the previous panorama's; ``match[q]`` = index or -1.

    ``paper``: only when both panoramas hold the same number of objects, in order with the
    cyclic shift that minimises the squared change of centre and width (an object crossing
    the seam behind the observer rotates the order); otherwise nothing is matched.
    ``gated``: mutual nearest neighbours by the larger displacement of the two edges, within
    ``gate_rate * dt``; a merge or split moves an edge far, so it drops only those objects.
    Returns the number of matched objects.
    """
    for q in range(k):
        match[q] = -1
    if k == 0 or k_prev == 0:
        return 0
    if p.gated == 0.0:
        if k != k_prev:
            return 0
        if k == 1:
            match[0] = 0
            return 1
        best_shift = 0
        best_cost = 0.0
        for shift in range(k):
            cost = 0.0
            for q in range(k):
                r = q + shift
                if r >= k:
                    r -= k
                dc = wrap_angle(0.5 * (rise[q] + fall[q]) - 0.5 * (prev_rise[r] + prev_fall[r]))
                dw = (fall[q] - rise[q]) - (prev_fall[r] - prev_rise[r])
                cost += dc * dc + dw * dw
                if shift > 0 and cost >= best_cost:
                    break  # the terms are non-negative: this shift cannot win any more
            if shift == 0 or cost < best_cost:
                best_cost = cost
                best_shift = shift
        for q in range(k):
            r = q + best_shift
            if r >= k:
                r -= k
            match[q] = r
        return k
    gate = p.gate_rate * dt
    matched = 0
    for q in range(k):
        best = -1
        best_cost = 0.0
        for r in range(k_prev):
            c = edge_displacement(rise[q], fall[q], prev_rise[r], prev_fall[r])
            if best < 0 or c < best_cost:
                best = r
                best_cost = c
        if best < 0 or best_cost > gate:
            continue
        # Mutual: no other current object is nearer to that previous object.
        mutual = True
        for q2 in range(k):
            if q2 == q:
                continue
            c2 = edge_displacement(rise[q2], fall[q2], prev_rise[best], prev_fall[best])
            if c2 < best_cost or (c2 == best_cost and q2 < q):
                mutual = False
                break
        if mutual:
            match[q] = best
            matched += 1
    return matched


def log_ratio(x, series):
    """``log(x)`` of an apparent distance's ratio between two steps: libm's, or with ``series``
    (``KernelParams.sim_arith``, the simulator's) for ``|x - 1| <= 1 / 16`` (99.6 % of them in
    the bench's flock) the series ``2 atanh(u)``, ``u = (x - 1) / (x + 1)``, within 2 ulp of
    libm's (``tests/test_sim_fast_log.py``): inline arithmetic instead of a call, around which
    the compiled step spills its registers (libm's log was a tenth of the simulator's step at
    N = 10, perf)."""
    if series != 0.0:
        d = x - 1.0  # exact for x in [1/2, 2] (Sterbenz)
        if abs(d) <= 0.0625:
            u = d / (2.0 + d)
            u2 = u * u
            # |u| <= 1 / 31: the first term left out, u^12 / 13, is under 1e-19 of the sum
            poly = u2 * (1.0 / 3.0 + u2 * (1.0 / 5.0 + u2 * (1.0 / 7.0 + u2 * (1.0 / 9.0 + u2 * (1.0 / 11.0)))))
            return 2.0 * (u + u * poly)
    return math.log(x)


def sine_log_ratio(sin_half, sin_half_prev):
    """``log(R_prev / R) = log(sin_half / sin_half_prev)`` for apparent distances
    ``R = a / sin(w / 2)`` (the simulator's: :func:`log_ratio`'s series, or libm's log,
    without the three divisions that make the two distances and their ratio). With
    ``x = s / s_prev`` the series' ``u = (x - 1) / (x + 1)`` is ``(s - s_prev) / (s + s_prev)``,
    and ``|x - 1| <= 1 / 16`` is ``|s - s_prev| <= s_prev / 16``; the difference is exact there
    (Sterbenz)."""
    d = sin_half - sin_half_prev
    if abs(d) <= 0.0625 * sin_half_prev:
        u = d / (sin_half + sin_half_prev)
        u2 = u * u
        poly = u2 * (1.0 / 3.0 + u2 * (1.0 / 5.0 + u2 * (1.0 / 7.0 + u2 * (1.0 / 9.0 + u2 * (1.0 / 11.0)))))
        return 2.0 * (u + u * poly)
    return math.log(sin_half / sin_half_prev)


def per_time(x, dt, sim_arith):
    """``x / dt``; with ``sim_arith`` (the simulator's) ``x * (1 / dt)``, within an ulp or two of
    it and a product instead of a division (one ``1 / dt`` for a whole loop)."""
    if sim_arith != 0.0:
        return x * (1.0 / dt)
    return x / dt


def edge_displacement(r1, f1, r0, f0):
    """The larger angular displacement of the rising and falling edges between two objects."""
    a = abs(wrap_angle(r1 - r0))
    b = abs(wrap_angle(f1 - f0))
    return a if a > b else b


def object_alignment(rise, fall, trig, q, dist, flow, div, p):
    """Object ``q``'s share of the alignment sum, ``R^p int (-D sin phi + O cos phi) b`` (or the
    two edges' values under ``alignment_at = "edges"``), from its apparent distance ``dist``
    (a), flow ``O`` and divergence ``D`` (rad and 1 per time unit), matched or exact. Returns
    ``(term, side)``, ``side = int b sin`` for the looming sum."""
    c_lo = trig[q, 0]
    s_lo = trig[q, 1]
    c_hi = trig[q, 2]
    s_hi = trig[q, 3]
    side = int_sin_b_trig(c_lo, s_lo, c_hi, s_hi, p.eps)
    if p.align_edges != 0.0:
        value = (-div * s_lo + flow * c_lo) * (1.0 + p.eps * c_lo) + (-div * s_hi + flow * c_hi) * (1.0 + p.eps * c_hi)
    else:
        value = -div * side + flow * int_cos_b_trig(rise[q], fall[q], c_lo, s_lo, c_hi, s_hi, p.eps)
    return power(dist, p.p_par) * value, side


def alignment(rise, fall, k, trig, prev_rise, prev_fall, prev_half_sine, k_prev, dheading, dt, p, match, rates):
    """Alignment from optic flow, ``< sum_k R^p int (-D sin phi + O cos phi) b >`` over matched k.

    ``prev_half_sine``: ``sin(width / 2)`` of each previous object (:func:`half_sines`).

    Per matched object: azimuthal flow ``O`` = rate of change of its centre bearing (plus
    ``dheading / dt`` when the flow is compensated for the observer's own turning) and
    divergence ``D = -d ln R / dt``. Also the looming term ``< sum_k -max(D, 0) int b sin >``
    (turn away from what approaches; used when ``k_div != 0``). Returns
    ``(w_par, w_div, n_matched)``. With ``p.exact`` (``matching = "exact"``) nothing is matched:
    :func:`alignment_exact` takes every object's flow from ``rates`` instead (read only then).
    """
    if p.exact != 0.0:
        return alignment_exact(rise, fall, k, trig, rates, dheading, dt, p)
    n_matched = match_objects(rise, fall, k, prev_rise, prev_fall, k_prev, dt, p, match)
    if n_matched == 0:
        return 0.0, 0.0, 0
    own = wrap_angle(dheading) / dt if p.compensated != 0.0 else 0.0
    total = 0.0
    looming = 0.0
    for q in range(k):
        r = match[q]
        if r < 0:
            continue
        width = fall[q] - rise[q]
        width_prev = prev_fall[r] - prev_rise[r]
        dist = distance_from_half_sine(width, trig[q, 4], p.wide_formula, p.inverse_width)
        flow = per_time(wrap_angle(0.5 * (rise[q] + fall[q]) - 0.5 * (prev_rise[r] + prev_fall[r])), dt, p.sim_arith)
        flow += own
        if (
            p.sim_arith != 0.0
            and by_half_sine(width, p.wide_formula, p.inverse_width)
            and by_half_sine(width_prev, p.wide_formula, p.inverse_width)
        ):
            # one division instead of a chain of four: 5 % of the simulator's step (measured)
            div = per_time(sine_log_ratio(trig[q, 4], prev_half_sine[r]), dt, p.sim_arith)
        else:
            dist_prev = distance_from_half_sine(width_prev, prev_half_sine[r], p.wide_formula, p.inverse_width)
            div = per_time(log_ratio(dist_prev / dist, p.sim_arith), dt, p.sim_arith)
        term, side = object_alignment(rise, fall, trig, q, dist, flow, div, p)
        total += term
        # a select, not a branch (the sign of div is a coin toss; x - 0.0 is x to the bit)
        looming -= div * side if div > 0.0 else 0.0
    return (p.c_par * normalise(total, n_matched, p.average), normalise(looming, n_matched, p.average), n_matched)


def exact_divergence(width, sin_half, width_rate, wide_formula, inverse_width):
    """``D = -d ln R / dt`` of an object of ``width`` (``sin_half = sin(width / 2)``) widening at
    ``width_rate`` (rad per time unit), for the apparent distance
    :func:`distance_from_half_sine` gives it: ``(w' / 2) cot(w / 2)`` for ``R = a / sin(w / 2)``,
    ``w' / w`` for ``R = a / w``, and 0 where ``R`` is held at contact distance."""
    if inverse_width != 0.0:
        return width_rate / width
    if held_at_contact(width, wide_formula):
        return 0.0
    return 0.5 * width_rate * math.cos(0.5 * width) / sin_half


def alignment_exact(rise, fall, k, trig, rates, dheading, dt, p):
    """:func:`alignment` with the exact optic flow (``matching = "exact"``): every one of the
    ``k`` objects has a flow, from ``rates`` ``(>= k, 2)``, the angular rates of its rising and
    falling edges in the observer's body frame (rad per time unit, the observer's own turning
    included, as a panorama shows them; :mod:`sim.exactflow`). Its centre's rate is ``O`` (plus
    ``dheading / dt`` when compensated, as for matched objects) and its width's rate gives ``D``
    (:func:`exact_divergence`). Returns ``(w_par, w_div, k)``."""
    if k == 0:
        return 0.0, 0.0, 0
    own = wrap_angle(dheading) / dt if p.compensated != 0.0 else 0.0
    total = 0.0
    looming = 0.0
    for q in range(k):
        width = fall[q] - rise[q]
        dist = distance_from_half_sine(width, trig[q, 4], p.wide_formula, p.inverse_width)
        flow = 0.5 * (rates[q, 0] + rates[q, 1]) + own
        div = exact_divergence(width, trig[q, 4], rates[q, 1] - rates[q, 0], p.wide_formula, p.inverse_width)
        term, side = object_alignment(rise, fall, trig, q, dist, flow, div, p)
        total += term
        looming -= div * side if div > 0.0 else 0.0
    return p.c_par * normalise(total, k, p.average), normalise(looming, k, p.average), k


def clip_blind_sector(rise, fall, k, half, out_rise, out_fall):
    """The objects with the sector ``|phi| > pi - half`` behind the observer removed.

    An object reaching into the sector is cut at its border; one across it (through the seam)
    becomes two. ``out_*``: ``(>= k + 1,)``; returns the new count, objects sorted by rise.
    """
    lo = -PI + half
    hi = PI - half
    m = 0
    if k > 0 and fall[k - 1] - TWO_PI > lo:
        # The part of the last object that runs past +pi reappears first, just after -pi + half.
        out_rise[0] = lo
        out_fall[0] = fall[k - 1] - TWO_PI
        m = 1
    for q in range(k):
        a = rise[q] if rise[q] > lo else lo
        b = fall[q] if fall[q] < hi else hi
        if b > a:
            out_rise[m] = a
            out_fall[m] = b
            m += 1
    return m


def anchor_view(rise, fall):
    """``(sin(w / 2), cos rise - cos fall)`` of the anchor's interval ``[rise, fall]`` (width
    ``w <= pi``): all :func:`anchor_term` needs of it."""
    return math.sin(0.5 * (fall - rise)), math.cos(rise) - math.cos(fall)


def anchor_view_at(dx, dy, cos_h, sin_h, anchor_radius):
    """:func:`anchor_view` of the anchor disc of ``anchor_radius`` centred at ``(dx, dy)`` from
    an observer heading ``(cos_h, sin_h)``, without a trigonometric call: the interval is
    ``c -+ alpha`` about the bearing ``c``, so ``cos rise - cos fall = 2 sin c sin alpha`` with
    ``sin alpha = a / d`` (1 inside the disc, as :func:`disc_interval` clamps it)."""
    d2 = dx * dx + dy * dy
    if d2 == 0.0:
        return 1.0, 0.0  # coincident centres: straight ahead, by convention
    d = math.sqrt(d2)
    sin_c = (dy * cos_h - dx * sin_h) / d
    sin_alpha = anchor_radius / d if d2 > anchor_radius * anchor_radius else 1.0
    return sin_alpha, 2.0 * sin_c * sin_alpha


def anchor_term(half_sine, cos_diff, p):
    """Anchor ``int R^p sin phi / a`` over its interval (no blind spot, never averaged), from
    :func:`anchor_view`: the anchor is never wider than pi, so ``R / a = 1 / sin(w / 2)``."""
    return p.c_anc * power(1.0 / half_sine, p.p_anc) * cos_diff


def half_sines(rise, fall, k, out):
    """``out[q] = sin(width / 2)`` of the first ``k`` objects, exactly as :func:`object_trig`
    computes it (``out``: ``(>= k,)``)."""
    for q in range(k):
        out[q] = half_width_sine(math.cos(rise[q]), math.sin(rise[q]), math.cos(fall[q]), math.sin(fall[q]))


def perceive(
    rise,
    fall,
    k,
    prev_rise,
    prev_fall,
    prev_half_sine,
    k_prev,
    has_prev,
    anchor_half_sine,
    anchor_cos_diff,
    dheading,
    dt,
    p,
    match,
    trig,
    trig_given,
    edges_buf,
    rates,
):
    """The model terms for one observer: ``(w_att, w_par, w_anc, w_div, n_matched)``.

    ``rise, fall``: this panorama's ``k`` objects; ``prev_*``: the previous panorama's
    (ignored unless ``has_prev``), with ``prev_half_sine`` their :func:`half_sines` (the
    simulator keeps them from the previous step's ``trig``); ``anchor_*``: the anchor's
    :func:`anchor_view`; ``dheading``: the observer's own heading change between the two
    panoramas; ``dt``: the time between them (time units). Scratch: ``match``: ``(>= k + 1,)``
    int; ``trig``: ``(>= k + 1, 5)``, left holding this panorama's :func:`object_trig` (with
    ``trig_given`` it holds them already, as :func:`panoramas` makes them, unless a blind sector
    changes the objects);
    ``edges_buf``: ``(5, >= max(k, k_prev) + 1)`` (used only with a blind sector); ``rates``:
    ``(>= k, 2)`` the objects' exact edge rates (:func:`alignment_exact`, read only with
    ``p.exact``; ``matching = "exact"`` excludes a blind sector). Terms
    switched off by ``p`` are 0; the anchor is virtual and is seen even in the blind sector.
    """
    if p.blind_half > 0.0:
        k = clip_blind_sector(rise, fall, k, p.blind_half, edges_buf[0], edges_buf[1])
        rise = edges_buf[0]
        fall = edges_buf[1]
        if has_prev:
            k_prev = clip_blind_sector(prev_rise, prev_fall, k_prev, p.blind_half, edges_buf[2], edges_buf[3])
            prev_rise = edges_buf[2]
            prev_fall = edges_buf[3]
            # Clipping changes the widths, so the kept half sines no longer apply.
            half_sines(prev_rise, prev_fall, k_prev, edges_buf[4])
            prev_half_sine = edges_buf[4]
    if p.blind_half > 0.0 or not trig_given:
        object_trig(rise, fall, k, trig)
    w_att = attraction(rise, fall, k, trig, p)
    w_par = 0.0
    w_div = 0.0
    n_matched = 0
    if has_prev and dt > 0.0:
        w_par, w_div, n_matched = alignment(
            rise, fall, k, trig, prev_rise, prev_fall, prev_half_sine, k_prev, dheading, dt, p, match, rates
        )
    w_anc = 0.0
    if p.anchor != 0.0:
        w_anc = anchor_term(anchor_half_sine, anchor_cos_diff, p)
    return w_att, w_par, w_anc, w_div, n_matched


def params_from_array(a):
    """The :class:`KernelParams` held in a float64 array ``a`` (its fields in order): how the
    worker's :func:`perceive_edges` takes them, because numba types a 26-field tuple argument
    field by field on every call (2.1 us, a quarter of a worker's model step) and an array in
    0.1 us. Every field is a float, so the kernels compute exactly as with the tuple."""
    return KernelParams(
        a[0],
        a[1],
        a[2],
        a[3],
        a[4],
        a[5],
        a[6],
        a[7],
        a[8],
        a[9],
        a[10],
        a[11],
        a[12],
        a[13],
        a[14],
        a[15],
        a[16],
        a[17],
        a[18],
        a[19],
        a[20],
        a[21],
        a[22],
        a[23],
        a[24],
        a[25],
    )


def perceive_edges(
    edges, k, prev_edges, k_prev, has_prev, anchor_rise, anchor_fall, dheading, dt, p_array, match, trig, buf, rates
):
    """:func:`perceive` for one observer's panoramas as ``(K, 2)`` ``[rise, fall]`` arrays
    (``edges`` with ``k`` rows, ``prev_edges`` with ``k_prev``), the anchor as its interval,
    the parameters as :func:`params_from_array` takes them: the worker's step, one call from
    Python instead of three plus six array copies. Scratch:
    ``match`` ``(>= n,)`` int, ``trig`` ``(>= n, 5)``, ``buf`` ``(10, >= n)`` with
    ``n = max(k, k_prev) + 1``; ``rates`` ``(>= k, 2)``: :func:`perceive`'s. Same arithmetic as :func:`perceive` (the same inlined code)."""
    p = params_from_array(p_array)
    rise = buf[0]
    fall = buf[1]
    prev_rise = buf[2]
    prev_fall = buf[3]
    prev_half_sine = buf[4]
    for q in range(k):
        rise[q] = edges[q, 0]
        fall[q] = edges[q, 1]
    for q in range(k_prev):
        prev_rise[q] = prev_edges[q, 0]
        prev_fall[q] = prev_edges[q, 1]
    half_sines(prev_rise, prev_fall, k_prev, prev_half_sine)
    anchor_half_sine, anchor_cos_diff = anchor_view(anchor_rise, anchor_fall)
    return perceive(
        rise,
        fall,
        k,
        prev_rise,
        prev_fall,
        prev_half_sine,
        k_prev,
        has_prev,
        anchor_half_sine,
        anchor_cos_diff,
        dheading,
        dt,
        p,
        match,
        trig,
        False,
        buf[5:],
        rates,
    )


def heading_rate(w_att, w_par, w_anc, w_div, p):
    """Deterministic heading rate ``k_att w_att + k_par w_par + k_anc w_anc + k_div w_div``
    (rad per time unit)."""
    return p.k_att * w_att + p.k_par * w_par + p.k_anc * w_anc + p.k_div * w_div


# Compiled together, in this order, by shared.compile (callees before callers); every kernel
# but the array-level entry points is inlined into its compiled callers.
KERNELS = (
    "wrap_angle",
    "disc_interval",
    "sort_intervals",
    "merge_circular",
    "half_width_sine",
    "set_trig",
    "_edge_directions",
    "panoramas",
    "anchor_interval",
    "anchor_intervals",
    "held_at_contact",
    "by_half_sine",
    "distance_from_half_sine",
    "distance_over_radius",
    "int_sin_b_trig",
    "int_cos_b_trig",
    "int_sin_b",
    "int_cos_b",
    "object_trig",
    "power",
    "normalise",
    "attraction",
    "log_ratio",
    "sine_log_ratio",
    "per_time",
    "edge_displacement",
    "match_objects",
    "exact_divergence",
    "object_alignment",
    "alignment_exact",
    "alignment",
    "clip_blind_sector",
    "anchor_view",
    "anchor_view_at",
    "anchor_term",
    "half_sines",
    "perceive",
    "params_from_array",
    "perceive_edges",
    "heading_rate",
)
INLINE = KERNELS
