"""The batch stepping kernel: many runs of the model, agents and steps in one compiled loop.

Calls the model core's kernels (:mod:`shared.model.kernels`) for every agent, in exactly the
order of :mod:`sim.reference`; only the bookkeeping (state arrays with the batch axis first,
the delay ring buffer, in-loop metrics) lives here, and the panoramas the agents perceive,
computed as the model core's are but faster (:func:`pair_stage`, :func:`merge_pairs`: a
vectorised pair loop, the sort started from last step's order; the same objects within an ulp
or two, which keeps the agreement with the one-run loop at 1e-9). Compiled by
:func:`shared.compile.compiled`.
"""

from __future__ import annotations

import math

from shared.model.kernels import (
    anchor_view_at,
    heading_rate,
    merge_circular,
    panoramas,
    perceive,
    set_trig,
    wrap_angle,
)

TWO_PI = 2.0 * math.pi
PI = math.pi
HALF_PI = 0.5 * math.pi
QUARTER_PI = 0.25 * math.pi
# Cephes' atan (S. Moshier): a rational approximation, 1.8e-16 relative on |x| <= 0.66.
TAN_PI_8 = 0.41421356237309504880
ATAN_MOREBITS = 6.123233995736765886130e-17
ATAN_P = (
    -8.750608600031904122785e-1,
    -1.615753718733365076637e1,
    -7.500855792314704667340e1,
    -1.228866684490136173410e2,
    -6.485021904942025371773e1,
)
ATAN_Q = (
    2.485846490142306297962e1,
    1.650270098316988542046e2,
    4.328810604912902668951e2,
    4.853903996359136964868e2,
    1.945506571482613964425e2,
)


def fast_atan2(y, x):
    """``atan2(y, x)`` in ``[-pi, pi]``, within 2 ulp of libm's (``tests/test_sim_speed_kernels.py``;
    ``(0, 0)`` gives 0 like it), with no branch: every choice is a select, so a loop of it
    vectorises (libm's atan2 and asin are calls, which a vector loop cannot hold).

    Cephes' atan (S. Moshier) after reducing ``t = min / max`` of ``|x|, |y|`` to
    ``|t| <= tan(pi / 8)`` (``t > tan(pi / 8)`` becomes ``(t - 1) / (t + 1)`` plus ``pi / 4``)."""
    ax = abs(x)
    ay = abs(y)
    mx = ax if ax >= ay else ay
    mn = ay if ax >= ay else ax
    big = mn > TAN_PI_8 * mx
    num = mn - mx if big else mn
    den = mn + mx if big else mx
    den = den if mx > 0.0 else 1.0
    t = num / den
    z = t * t
    poly_p = (((ATAN_P[0] * z + ATAN_P[1]) * z + ATAN_P[2]) * z + ATAN_P[3]) * z + ATAN_P[4]
    poly_q = ((((z + ATAN_Q[0]) * z + ATAN_Q[1]) * z + ATAN_Q[2]) * z + ATAN_Q[3]) * z + ATAN_Q[4]
    r = t * (z * poly_p / poly_q) + t
    r = r + (QUARTER_PI + 0.5 * ATAN_MOREBITS if big else 0.0)
    r = (HALF_PI + ATAN_MOREBITS) - r if ay > ax else r
    r = (PI + 2.0 * ATAN_MOREBITS) - r if x < 0.0 else r
    return -r if y < 0.0 else r


# Cephes' sin and cos (S. Moshier) on |r| <= pi / 4, and pi / 2 in three parts whose first two
# have few enough bits that k times them is exact for |k| < 2^29 (Cody and Waite's reduction).
SIN_P = (
    1.58962301576546568060e-10,
    -2.50507477628578072866e-8,
    2.75573136213857245213e-6,
    -1.98412698295895385996e-4,
    8.33333333332211858878e-3,
    -1.66666666666666307295e-1,
)
COS_P = (
    -1.13585365213876817300e-11,
    2.08757008419747316778e-9,
    -2.75573141792967388112e-7,
    2.48015872888517045348e-5,
    -1.38888888888730564116e-3,
    4.16666666666665929218e-2,
)
PIO2_1 = 1.570796251296997070312
PIO2_2 = 7.549789415861596353e-8
PIO2_3 = 5.390302858158119053e-15
TWO_OVER_PI = 0.63661977236758134308


def fast_sincos(x):
    """``(cos x, sin x)`` within 2e-16 of libm's (``tests/test_sim_speed_kernels.py``) for
    ``|x| < 1e6`` (a milling heading after millions of turns), with no branch and no call:
    libm's sincos is a call, around which the step spills its registers (2 % of it, measured).

    ``x = k pi / 2 + r``, ``|r| <= pi / 4`` (Cody-Waite), Cephes' polynomials for ``r``, and
    the quadrant ``k mod 4`` swaps and negates them."""
    k = math.floor(x * TWO_OVER_PI + 0.5)
    r = ((x - k * PIO2_1) - k * PIO2_2) - k * PIO2_3
    z = r * r
    sin_r = r + r * z * (((((SIN_P[0] * z + SIN_P[1]) * z + SIN_P[2]) * z + SIN_P[3]) * z + SIN_P[4]) * z + SIN_P[5])
    cos_r = (
        1.0
        - 0.5 * z
        + z * z * (((((COS_P[0] * z + COS_P[1]) * z + COS_P[2]) * z + COS_P[3]) * z + COS_P[4]) * z + COS_P[5])
    )
    quadrant = int(k) & 3
    c = -sin_r if quadrant == 1 else cos_r
    c = -cos_r if quadrant == 2 else c
    c = sin_r if quadrant == 3 else c
    sn = cos_r if quadrant == 1 else sin_r
    sn = -sin_r if quadrant == 2 else sn
    sn = -cos_r if quadrant == 3 else sn
    return c, sn


def wrap_near(x):
    """:func:`shared.model.kernels.wrap_angle` of ``x`` in ``(-3 pi, 3 pi)``, the same number,
    with selects instead of branches (vectorises)."""
    y = x - TWO_PI if x >= PI else x
    y = y + TWO_PI if x < -PI else y
    return -PI if y >= PI else y


def pair_stage(scene, head, n_obs, m, radius, gathered, out):
    """Step one of the panoramas of ``B`` runs (the simulator passes one): every pair's two
    intervals and their edges' directions, what :func:`shared.model.kernels.panoramas` computes
    pair by pair, as one loop over every (pair, run) that vectorises: :func:`fast_atan2` stands
    in for libm's atan2 and asin (calls, which a vector loop cannot hold), and the loop reads one
    array and writes one, so the compiler's overlap checks run once per call (they need
    :func:`sim.batch.allow_overlap_checks`) instead of once per pair.

    ``scene``: ``(2, M, B)`` the discs' ``x, y``, observers first; ``head``: ``(3, N, B)`` each
    observer's heading wrapped into ``[-pi, pi)`` (:func:`wrap_near` needs it so), its cos and
    sin. ``gathered``: ``(8, P * B)`` scratch, ``P`` the pairs ``(i, j)``, ``i < j``, ``i < n_obs``
    (:func:`pair_index`). Writes ``out`` ``(12, P * B)``, column ``pair * B + run``: rows 0-5
    ``i``'s view of ``j``, rows 6-11 ``j``'s of ``i`` (meaningless when ``j >= n_obs``), each
    ``(rise, fall, cos rise, sin rise, cos fall, sin fall)``: ``panoramas``'s numbers but for the
    rises' last ulp or two (the edges' directions are the same arithmetic)."""
    n_runs = scene.shape[2]
    t = 0
    for i in range(n_obs):
        for j in range(i + 1, m):
            both = j < n_obs
            for b in range(n_runs):
                gathered[0, t] = scene[0, j, b] - scene[0, i, b]
                gathered[1, t] = scene[1, j, b] - scene[1, i, b]
                gathered[2, t] = head[0, i, b]
                gathered[3, t] = head[1, i, b]
                gathered[4, t] = head[2, i, b]
                gathered[5, t] = head[0, j, b] if both else 0.0
                gathered[6, t] = head[1, j, b] if both else 1.0
                gathered[7, t] = head[2, j, b] if both else 0.0
                t += 1
    r2 = radius * radius
    total = t
    for t in range(total):
        dx = gathered[0, t]
        dy = gathered[1, t]
        d2 = dx * dx + dy * dy
        d = math.sqrt(d2)
        far = d2 > r2
        apart = d2 > 0.0
        root = math.sqrt(d2 - r2 if far else 0.0)
        alpha = fast_atan2(radius, root) if far else HALF_PI
        bearing = fast_atan2(dy, dx)
        inv = d if apart else 1.0
        ux = dx / inv if apart else 0.0
        uy = dy / inv if apart else 0.0
        sin_a = radius / d if far else 1.0
        cos_a = root / d if far else 0.0
        width = 2.0 * alpha
        start = wrap_near(bearing - gathered[2, t] - alpha) if apart else -alpha
        vx = ux * gathered[3, t] + uy * gathered[4, t] if apart else 1.0
        vy = uy * gathered[3, t] - ux * gathered[4, t] if apart else 0.0
        out[0, t] = start
        out[1, t] = start + width
        out[2, t] = vx * cos_a + vy * sin_a
        out[3, t] = vy * cos_a - vx * sin_a
        out[4, t] = vx * cos_a - vy * sin_a
        out[5, t] = vy * cos_a + vx * sin_a
        start = wrap_near(bearing + PI - gathered[5, t] - alpha) if apart else -alpha
        vx = -ux * gathered[6, t] - uy * gathered[7, t] if apart else 1.0
        vy = ux * gathered[7, t] - uy * gathered[6, t] if apart else 0.0
        out[6, t] = start
        out[7, t] = start + width
        out[8, t] = vx * cos_a + vy * sin_a
        out[9, t] = vy * cos_a - vx * sin_a
        out[10, t] = vx * cos_a - vy * sin_a
        out[11, t] = vy * cos_a + vx * sin_a


def pair_index(i, j, m):
    """Index of pair ``(i, j)``, ``i < j < m``, in :func:`pair_stage`'s order: row by row, row
    ``i`` holding ``(i, i + 1) ... (i, m - 1)``."""
    return i * (m - 1) - (i * (i - 1)) // 2 + (j - i - 1)


def read_interval(pairs, t, e, unsorted, slot_trig, c):
    """Interval ``c`` of an observer from :func:`pair_stage`'s column ``t``, rows ``e`` to
    ``e + 5`` (``e = 0``: the pair's first disc's view, ``6``: its second's): its rise and fall
    to ``unsorted[:, c]``, its edges' cos and sin to ``slot_trig[c]``."""
    unsorted[0, c] = pairs[e, t]
    unsorted[1, c] = pairs[e + 1, t]
    slot_trig[c, 0] = pairs[e + 2, t]
    slot_trig[c, 1] = pairs[e + 3, t]
    slot_trig[c, 2] = pairs[e + 4, t]
    slot_trig[c, 3] = pairs[e + 5, t]


def merge_pairs(
    pairs, b, n_runs, n_obs, m, rise, fall, count, slot_trig, edge_trig, work, order, unsorted, keep_discs, edge_disc
):
    """Steps two and three of run ``b``'s panoramas from :func:`pair_stage`'s ``pairs``: each
    observer's intervals merged, and the objects' trig, into ``rise, fall, count, edge_trig`` as
    :func:`shared.model.kernels.panoramas` writes them (``slot_trig`` ``(n_obs, K, 4)``,
    ``work`` ``(3, K)`` int, rows 1 and 2 used, and ``unsorted`` ``(2, K)``: scratch).

    The intervals go to the merge's insertion sort in ``order`` ``(n_obs, K)`` int, the order it
    sorted them into last step (interval ``c`` is of disc ``c``, or ``c + 1`` from ``c = i`` on;
    the identity at first), and this step's sorted order is left there: bearings move little
    in a step, so the sort has next to nothing to move. A stable sort's result does not depend
    on where it starts (but for exactly equal rises, a numerical accident), so the panoramas
    are those of the disc order.

    With ``keep_discs`` (the exact optic flow), ``edge_disc`` ``(n_obs, >= K, 2)`` int also gets
    the disc of each object's rising and falling edge (``-1`` for a full panorama), for
    :func:`exact_edge_rates`; without it ``edge_disc`` is not touched."""
    rise_slot = work[1]
    fall_slot = work[2]
    intervals = m - 1
    for i in range(n_obs):
        # Read in disc order (the discs below i saw i second, in rows 6-11), handed to the sort
        # in last step's order below (a gather, no branch).
        for c in range(i):
            read_interval(pairs, pair_index(c, i, m) * n_runs + b, 6, unsorted, slot_trig[i], c)
        for c in range(i, intervals):
            read_interval(pairs, pair_index(i, c + 1, m) * n_runs + b, 0, unsorted, slot_trig[i], c)
        for q in range(intervals):
            c = order[i, q]
            rise[i, q] = unsorted[0, c]
            fall[i, q] = unsorted[1, c]
        # In place: the merge writes object k only after reading interval q >= k; the sort
        # leaves this step's order in order[i] for the next.
        k = merge_circular(rise[i], fall[i], order[i], intervals, rise[i], fall[i], rise_slot, fall_slot)
        count[i] = k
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
            if keep_discs:
                # interval c is of disc c below the observer's own index, of disc c + 1 from it on
                edge_disc[i, q, 0] = r if r < i else r + 1
                edge_disc[i, q, 1] = f if f < i else f + 1
                if r < 0:
                    edge_disc[i, q, 0] = -1
                    edge_disc[i, q, 1] = -1


def exact_edge_rates(scene, scene_v, i, k, edge_disc, radius, turn, rates):
    """The exact optic flow of observer ``i``'s ``k`` objects: ``rates[q] = (rise', fall')``,
    the body-frame angular rates (rad per time unit) of each object's edges, from the discs'
    positions ``scene`` ``(2, M, 1)`` and velocities ``scene_v`` ``(2, M)``, the edges' discs
    ``edge_disc`` ``(>= k, 2)`` (:func:`merge_pairs`) and the observer's own turning rate
    ``turn``: ``beta' -+ alpha' - turn`` (:mod:`sim.exactflow` has the derivation). A full
    panorama's picture and a coincident disc's do not move: 0."""
    r2 = radius * radius
    for q in range(k):
        for e in range(2):
            j = edge_disc[q, e]
            if j < 0:
                rates[q, e] = 0.0
                continue
            dx = scene[0, j, 0] - scene[0, i, 0]
            dy = scene[1, j, 0] - scene[1, i, 0]
            vx = scene_v[0, j] - scene_v[0, i]
            vy = scene_v[1, j] - scene_v[1, i]
            d2 = dx * dx + dy * dy
            if d2 == 0.0:
                rates[q, e] = 0.0
                continue
            beta = (dx * vy - dy * vx) / d2
            alpha = -radius * (dx * vx + dy * vy) / (d2 * math.sqrt(d2 - r2)) if d2 > r2 else 0.0
            rates[q, e] = (beta - alpha if e == 0 else beta + alpha) - turn


def sample_metrics(px, py, th, count, rise, fall, radius):
    """``(P, M, O, agents in collision)`` of one run's state, as :mod:`shared.metrics` defines them."""
    n = px.shape[0]
    sc = 0.0
    ss = 0.0
    cx = 0.0
    cy = 0.0
    for i in range(n):
        sc += math.cos(th[i])
        ss += math.sin(th[i])
        cx += px[i]
        cy += py[i]
    pol = math.hypot(sc / n, ss / n)
    cx /= n
    cy /= n
    cross = 0.0
    for i in range(n):
        rx = px[i] - cx
        ry = py[i] - cy
        norm = math.hypot(rx, ry)
        if norm > 0.0:
            cross += (rx * math.sin(th[i]) - ry * math.cos(th[i])) / norm
    mill = abs(cross / n)
    cov_total = 0.0
    for i in range(n):
        w = 0.0
        for q in range(count[i]):
            w += fall[i, q] - rise[i, q]
        cov = w / TWO_PI
        if cov > 1.0:
            cov = 1.0
        cov_total += cov
    opac = cov_total / n
    limit = 4.0 * radius * radius
    agents = 0
    for i in range(n):
        for j in range(n):
            if j != i:
                dx = px[j] - px[i]
                dy = py[j] - py[i]
                if dx * dx + dy * dy < limit:
                    agents += 1
                    break
    return pol, mill, opac, agents


def guard_dog_step(dog, x, y, n, t, first, guard):
    """Move the guard dog ``dog`` ``(2,)`` in place one step (``sim.config.AnchorScene``,
    ``motion = "guard"``): toward its goal, the centre of mass of the ``n`` agents at ``x, y``
    plus ``guard[1]`` in the direction ``guard[2] * t``, by at most ``guard[3]``; on the
    ``first`` step it is put on its goal."""
    cx = 0.0
    cy = 0.0
    for i in range(n):
        cx += x[i]
        cy += y[i]
    gx = cx / n + guard[1] * math.cos(guard[2] * t)
    gy = cy / n + guard[1] * math.sin(guard[2] * t)
    dx = gx - dog[0]
    dy = gy - dog[1]
    dist = math.hypot(dx, dy)
    if first or dist <= guard[3]:
        dog[0] = gx
        dog[1] = gy
    else:
        dog[0] += dx / dist * guard[3]
        dog[1] += dy / dist * guard[3]


def step_batch(
    px,
    py,
    th,
    p,
    dt,
    n_steps,
    step0,
    delay_steps,
    speed,
    radius,
    anchor_xy,
    guard,
    dog,
    anchor_radius,
    anchor_disc,
    noise_scale,
    noise,
    sample_every,
    sample_from,
    rise,
    fall,
    count,
    prev_rise,
    prev_fall,
    prev_half,
    prev_count,
    has_prev,
    prev_th,
    head_cos,
    head_sin,
    head_wrap,
    ring,
    ring_pos,
    ring_xy,
    now_rise,
    now_fall,
    now_count,
    anc_half,
    anc_diff,
    match,
    slot_trig,
    edge_trig,
    work,
    edges_buf,
    scene_x,
    scene_y,
    scene,
    head,
    gathered,
    pairs,
    order,
    unsorted,
    out_metrics,
    out_px,
    out_py,
    out_th,
    out_anchor,
    record_state,
    edge_disc,
    rates,
    scene_v,
    ring_v,
    anchor_prev,
):
    """Advance ``B`` runs by ``n_steps`` steps, in place.

    State ``px, py, th``: ``(B, N)``. ``noise``: ``(B, n_steps, N)`` standard normals.
    ``anchor_xy``: ``(n_steps, 2)`` the anchor's position at each step (a moving anchor is a
    path), unless ``guard[0]`` (``(4,)``, :func:`guard_dog_step`): then the anchor is each
    run's guard dog, ``dog`` ``(B, 2)``, moved at the start of every step; with ``anchor_disc`` the anchor is also a static individual every agent sees among
    its neighbours (a disc of the agents' radius).
    Panorama buffers ``rise, fall, prev_rise, prev_fall``: ``(B, N, K)``, and
    ``prev_half`` ``(B, N, K)`` the previous objects' half-width sines (kept from the terms'
    ``trig``, so no object's sine is computed twice); ``count, prev_count``: ``(B, N)`` int;
    ``has_prev``: ``(B,)`` int; ``prev_th``: ``(B, N)``. ``head_cos, head_sin``: ``(B, N)``
    scratch, the cos and sin of each heading (set on entry, then kept from the integration), and
    ``head_wrap`` ``(B, N)`` the heading wrapped into ``[-pi, pi)``, the one the panoramas are
    measured from: a milling agent's heading grows without bound, and every bearing taken from
    it would need wrap_angle's slow path (a division and a floor, 8 % of the step, perf).
    Delay ring ``ring``: ``(B, max(delay_steps, 1), N, 4)``, write position ``ring_pos``: ``(B,)``.
    With ``p.delay_now`` (``delay_frame = "current"``) the ring holds the scene instead:
    ``ring_xy`` ``(B, max(delay_steps, 1), N + 1, 2)``, every agent's position and the
    anchor's (last row), and each agent perceives the scene of ``delay_steps`` ago in its
    current body frame (no terms act before that scene exists); ``now_rise, now_fall``
    ``(N, K)``, ``now_count`` ``(N,)``: the current panoramas, for the opacity samples.
    Scratch: ``anc_half, anc_diff``: ``(N,)`` (the anchor's view, ``anchor_view_at``); ``match``:
    ``(N + 1,)`` int; ``slot_trig`` ``(N, K, 4)``, ``edge_trig`` ``(N, K + 1, 5)`` and ``work``
    ``(3, K)`` int (the panoramas' edge trig); ``edges_buf``: ``(5, N + 1)``; ``scene_x, scene_y``: ``(N,)`` (the delayed scene's agents). The panoramas the agents perceive
    are :func:`pair_stage` then :func:`merge_pairs` (``scene`` ``(2, N + 1, 1)``, ``head``
    ``(3, N, 1)``, ``gathered`` ``(8, P)``, ``pairs`` ``(12, P)`` scratch, ``P`` the pairs of
    ``N`` observers among ``N`` discs, ``N + 1`` with ``anchor_disc``; ``order`` ``(B, N, K)``
    int each observer's intervals as the merge last sorted them, the identity at first, and
    ``unsorted`` ``(2, K)`` scratch). Samples of the step ``s`` state, for ``(step0 + s) % sample_every == 0`` and ``step0 + s >= sample_from``
    (a sweep needs only its window's: samples cost a tenth of the run),
    go to ``out_metrics[b, j] = (P, M, O, collision agents)`` (``(B, S, 4)``) and, when
    ``record_state``, to ``out_px, out_py, out_th`` ``(B, S, N)``; ``j`` counts samples from
    the first sampled step of this call, and the anchor's position to ``out_anchor`` ``(B, S, 2)``.
    With ``p.exact`` (``matching = "exact"``) the alignment's flow comes from the kinematics
    instead of matching (:func:`exact_edge_rates`): ``edge_disc`` ``(N, K + 1, 2)`` int and
    ``rates`` ``(N, K + 1, 2)`` scratch, ``scene_v`` ``(2, N + 1)`` the perceived discs'
    velocities (an agent's is ``U e(theta)``, the one that brought it where it is; the anchor's,
    its last step's displacement over ``dt``), ``ring_v`` ``(B, max(delay_steps, 1), N + 1, 2)``
    the velocities beside ``ring_xy`` and ``anchor_prev`` ``(B, 2)`` the anchor's last position;
    without it none of these is touched.
    Returns the number of samples written per run.
    """
    n_runs = px.shape[0]
    n = px.shape[1]
    m = n + 1 if anchor_disc else n
    written = 0
    scene_delay = p.delay_now != 0.0 and delay_steps > 0
    exact = p.exact != 0.0
    for b in range(n_runs):
        for i in range(n):
            head_cos[b, i] = math.cos(th[b, i])
            head_sin[b, i] = math.sin(th[b, i])
            head_wrap[b, i] = wrap_angle(th[b, i])
    for b in range(n_runs):
        written = 0
        for s in range(n_steps):
            x = px[b]
            y = py[b]
            h = th[b]
            if guard[0] != 0.0:
                guard_dog_step(dog[b], x, y, n, (step0 + s) * dt, step0 + s == 0, guard)
                ax = dog[b, 0]
                ay = dog[b, 1]
            else:
                ax = anchor_xy[s, 0]
                ay = anchor_xy[s, 1]
            sampled = (step0 + s) % sample_every == 0 and step0 + s >= sample_from
            pos = ring_pos[b]
            if exact:
                # every disc's velocity now (row n: the anchor, 0 before it has moved once)
                for i in range(n):
                    scene_v[0, i] = speed * head_cos[b, i]
                    scene_v[1, i] = speed * head_sin[b, i]
                first = step0 + s == 0
                scene_v[0, n] = 0.0 if first else (ax - anchor_prev[b, 0]) / dt
                scene_v[1, n] = 0.0 if first else (ay - anchor_prev[b, 1]) / dt
                anchor_prev[b, 0] = ax
                anchor_prev[b, 1] = ay
                if scene_delay:
                    # the velocities of the scene perceived (delay_steps ago) in, this step's out
                    for i in range(n + 1):
                        vx = ring_v[b, pos, i, 0]
                        vy = ring_v[b, pos, i, 1]
                        ring_v[b, pos, i, 0] = scene_v[0, i]
                        ring_v[b, pos, i, 1] = scene_v[1, i]
                        scene_v[0, i] = vx
                        scene_v[1, i] = vy
            # What the agents perceive this step: the scene now, or (scene_delay) the scene
            # of delay_steps ago, which the ring slot about to be overwritten holds.
            sx = x
            sy = y
            sax = ax
            say = ay
            perceives = True
            if scene_delay:
                perceives = step0 + s >= delay_steps
                if perceives:
                    for i in range(n):
                        scene_x[i] = ring_xy[b, pos, i, 0]
                        scene_y[i] = ring_xy[b, pos, i, 1]
                    sx = scene_x
                    sy = scene_y
                    sax = ring_xy[b, pos, n, 0]
                    say = ring_xy[b, pos, n, 1]
                for i in range(n):
                    ring_xy[b, pos, i, 0] = x[i]
                    ring_xy[b, pos, i, 1] = y[i]
                ring_xy[b, pos, n, 0] = ax
                ring_xy[b, pos, n, 1] = ay
            for i in range(n):
                head[0, i, 0] = head_wrap[b, i]
                head[1, i, 0] = head_cos[b, i]
                head[2, i, 0] = head_sin[b, i]
            if sampled and scene_delay:
                # Opacity is of the flock as it is, not as the agents last saw it. Before the
                # perceived panoramas, which then take edge_trig over; the sort starts from and
                # leaves an order that stays a permutation (the result does not depend on it).
                for i in range(n):
                    scene[0, i, 0] = x[i]
                    scene[1, i, 0] = y[i]
                scene[0, n, 0] = ax
                scene[1, n, 0] = ay
                pair_stage(scene, head, n, m, radius, gathered, pairs)
                merge_pairs(
                    pairs,
                    0,
                    1,
                    n,
                    m,
                    now_rise,
                    now_fall,
                    now_count,
                    slot_trig,
                    edge_trig,
                    work,
                    order[b],
                    unsorted,
                    False,
                    edge_disc,
                )
            if perceives:
                for i in range(n):
                    scene[0, i, 0] = sx[i]
                    scene[1, i, 0] = sy[i]
                scene[0, n, 0] = sax
                scene[1, n, 0] = say
                pair_stage(scene, head, n, m, radius, gathered, pairs)
                merge_pairs(
                    pairs,
                    0,
                    1,
                    n,
                    m,
                    rise[b],
                    fall[b],
                    count[b],
                    slot_trig,
                    edge_trig,
                    work,
                    order[b],
                    unsorted,
                    exact,
                    edge_disc,
                )
                if p.anchor != 0.0:
                    for i in range(n):
                        s0, c0 = anchor_view_at(sax - sx[i], say - sy[i], head_cos[b, i], head_sin[b, i], anchor_radius)
                        anc_half[i] = s0
                        anc_diff[i] = c0
            if sampled:
                if scene_delay:
                    pol, mill, opac, agents = sample_metrics(x, y, h, now_count, now_rise, now_fall, radius)
                else:
                    pol, mill, opac, agents = sample_metrics(x, y, h, count[b], rise[b], fall[b], radius)
                out_metrics[b, written, 0] = pol
                out_metrics[b, written, 1] = mill
                out_metrics[b, written, 2] = opac
                out_metrics[b, written, 3] = agents
                if record_state:
                    for i in range(n):
                        out_px[b, written, i] = x[i]
                        out_py[b, written, i] = y[i]
                        out_th[b, written, i] = h[i]
                    out_anchor[b, written, 0] = ax
                    out_anchor[b, written, 1] = ay
                written += 1
            for i in range(n):
                rate = 0.0
                if perceives:
                    if exact and has_prev[b] != 0:
                        exact_edge_rates(
                            scene,
                            scene_v,
                            i,
                            count[b, i],
                            edge_disc[i],
                            radius,
                            wrap_angle(h[i] - prev_th[b, i]) / dt,
                            rates[i],
                        )
                    w_att, w_par, w_anc, w_div, n_matched = perceive(
                        rise[b, i],
                        fall[b, i],
                        count[b, i],
                        prev_rise[b, i],
                        prev_fall[b, i],
                        prev_half[b, i],
                        prev_count[b, i],
                        has_prev[b] != 0,
                        anc_half[i],
                        anc_diff[i],
                        h[i] - prev_th[b, i],
                        dt,
                        p,
                        match,
                        edge_trig[i],
                        True,
                        edges_buf,
                        rates[i],
                    )
                    if delay_steps > 0 and not scene_delay:
                        d_att = ring[b, pos, i, 0]
                        d_par = ring[b, pos, i, 1]
                        d_anc = ring[b, pos, i, 2]
                        d_div = ring[b, pos, i, 3]
                        ring[b, pos, i, 0] = w_att
                        ring[b, pos, i, 1] = w_par
                        ring[b, pos, i, 2] = w_anc
                        ring[b, pos, i, 3] = w_div
                    else:
                        d_att = w_att
                        d_par = w_par
                        d_anc = w_anc
                        d_div = w_div
                    rate = heading_rate(d_att, d_par, d_anc, d_div, p)
                    # The previous panorama of agent i is no longer needed once its terms are
                    # computed, so this panorama can take its place now.
                    k = count[b, i]
                    for q in range(k):
                        prev_rise[b, i, q] = rise[b, i, q]
                        prev_fall[b, i, q] = fall[b, i, q]
                        prev_half[b, i, q] = edge_trig[i, q, 4]  # without a blind sector; perceive redoes it with one
                    prev_count[b, i] = k
                    prev_th[b, i] = h[i]
                h[i] = h[i] + dt * rate + noise_scale * noise[b, s, i]
            if delay_steps > 0:
                ring_pos[b] = (pos + 1) % delay_steps
            if perceives:
                has_prev[b] = 1
            for i in range(n):
                c, sn = fast_sincos(h[i])
                head_cos[b, i] = c
                head_sin[b, i] = sn
                head_wrap[b, i] = wrap_angle(h[i])
                x[i] = x[i] + speed * dt * c
                y[i] = y[i] + speed * dt * sn
    return written


def step_virtual(
    x,
    y,
    h,
    n_v,
    p,
    dt,
    delay_steps,
    speed,
    radius,
    anchor_radius,
    noise_scale,
    noise,
    scene_x,
    scene_y,
    scene_ax,
    scene_ay,
    perceives,
    rise,
    fall,
    count,
    prev_rise,
    prev_fall,
    prev_half,
    prev_count,
    has_prev,
    prev_th,
    ring,
    ring_pos,
    anc_half,
    anc_diff,
    match,
    trig,
    edges_buf,
    work,
):
    """One step of ``n_v`` virtual agents among real robots (mixed reality), in place.

    ``x, y, h``: ``(N,)`` the virtual agents first, then the robots as seen this frame; only
    the first ``n_v`` are stepped (the robots are discs the virtual agents see, occluding and
    occluded like any agent). The same order of operations as :func:`step_batch` for one run:
    panoramas, terms from this and the previous panorama, the delay ring, heading, then
    position. What the agents see is the scene ``scene_x, scene_y`` ``(M,)`` (virtual agents
    first) with the anchor at ``(scene_ax, scene_ay)``, in their current body frames: the
    current ``x, y`` and anchor, or with ``delay_frame = "current"`` the scene of ``tau`` ago
    (the caller keeps it; then ``delay_steps`` must be 0 here, and ``perceives`` is false until
    that scene exists). ``noise``: ``(n_v,)`` standard normals. Buffers as in
    :func:`step_batch` without the batch axis (``rise`` ``(M, K)``; ``ring``
    ``(max(delay_steps, 1), n_v, 4)``; ``has_prev``, ``ring_pos``: ``(1,)``).

    The per-agent block repeats :func:`step_batch`'s on purpose: factored into one inlined
    helper it cost the batch kernel 10-20 % (measured); ``tests/test_virtual.py`` holds the
    two to the same numbers (1e-9 over 300 steps, with and without delay, in both frames).
    """
    if perceives:
        # No edge trig here (the ring only stands in for the untouched trig arrays): the
        # robots' number changes between frames, so a kept buffer would not fit.
        panoramas(scene_x, scene_y, h, h, h, n_v, radius, rise, fall, count, False, ring, ring, work)
        if p.anchor != 0.0:
            for i in range(n_v):
                s0, c0 = anchor_view_at(
                    scene_ax - scene_x[i], scene_ay - scene_y[i], math.cos(h[i]), math.sin(h[i]), anchor_radius
                )
                anc_half[i] = s0
                anc_diff[i] = c0
    pos = ring_pos[0]
    for i in range(n_v):
        rate = 0.0
        if perceives:
            w_att, w_par, w_anc, w_div, n_matched = perceive(
                rise[i],
                fall[i],
                count[i],
                prev_rise[i],
                prev_fall[i],
                prev_half[i],
                prev_count[i],
                has_prev[0] != 0,
                anc_half[i],
                anc_diff[i],
                h[i] - prev_th[i],
                dt,
                p,
                match,
                trig,
                False,
                edges_buf,
                trig,  # the exact flow's rates, never read: sim.virtual refuses matching = "exact"
            )
            if delay_steps > 0:
                d_att = ring[pos, i, 0]
                d_par = ring[pos, i, 1]
                d_anc = ring[pos, i, 2]
                d_div = ring[pos, i, 3]
                ring[pos, i, 0] = w_att
                ring[pos, i, 1] = w_par
                ring[pos, i, 2] = w_anc
                ring[pos, i, 3] = w_div
            else:
                d_att = w_att
                d_par = w_par
                d_anc = w_anc
                d_div = w_div
            rate = heading_rate(d_att, d_par, d_anc, d_div, p)
            k = count[i]
            for q in range(k):
                prev_rise[i, q] = rise[i, q]
                prev_fall[i, q] = fall[i, q]
                prev_half[i, q] = trig[q, 4]
            prev_count[i] = k
            prev_th[i] = h[i]
        h[i] = h[i] + dt * rate + noise_scale * noise[i]
    if delay_steps > 0:
        ring_pos[0] = (pos + 1) % delay_steps
    if perceives:
        has_prev[0] = 1
    for i in range(n_v):
        x[i] = x[i] + speed * dt * math.cos(h[i])
        y[i] = y[i] + speed * dt * math.sin(h[i])


KERNELS = (
    "fast_atan2",
    "fast_sincos",
    "wrap_near",
    "pair_index",
    "pair_stage",
    "read_interval",
    "merge_pairs",
    "exact_edge_rates",
    "sample_metrics",
    "guard_dog_step",
    "step_batch",
    "step_virtual",
)
INLINE = ("fast_atan2", "fast_sincos", "wrap_near", "pair_index", "read_interval", "sample_metrics")
