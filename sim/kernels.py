"""The batch stepping kernel: many runs of the model, agents and steps in one compiled loop.

Calls the model core's kernels (:mod:`shared.model.kernels`) for every agent, in exactly the
order of :mod:`sim.reference`; only the bookkeeping (state arrays with the batch axis first,
the delay ring buffer, in-loop metrics) lives here. Compiled by :func:`shared.compile.compiled`.
"""

from __future__ import annotations

import math

from shared.model.kernels import anchor_view_at, heading_rate, panoramas, perceive

TWO_PI = 2.0 * math.pi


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


def scene_panoramas(
    x,
    y,
    h,
    cos_h,
    sin_h,
    n,
    ax,
    ay,
    anchor_disc,
    disc_x,
    disc_y,
    radius,
    rise,
    fall,
    count,
    want_trig,
    slot_trig,
    edge_trig,
    work,
):
    """The ``n`` agents' panoramas of agents at ``x, y`` ``(N,)`` with headings ``h``; with
    ``anchor_disc`` the anchor at ``(ax, ay)`` is one more disc among them (``disc_x, disc_y``:
    ``(N + 1,)`` scratch). Writes ``rise, fall`` ``(N, K)`` and ``count`` ``(N,)``, and with
    ``want_trig`` the objects' trig to ``edge_trig`` (:func:`shared.model.kernels.panoramas`)."""
    if anchor_disc:
        for i in range(n):
            disc_x[i] = x[i]
            disc_y[i] = y[i]
        disc_x[n] = ax
        disc_y[n] = ay
        panoramas(disc_x, disc_y, h, cos_h, sin_h, n, radius, rise, fall, count, want_trig, slot_trig, edge_trig, work)
    else:
        panoramas(x, y, h, cos_h, sin_h, n, radius, rise, fall, count, want_trig, slot_trig, edge_trig, work)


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
    disc_x,
    disc_y,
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
    out_metrics,
    out_px,
    out_py,
    out_th,
    out_anchor,
    record_state,
):
    """Advance ``B`` runs by ``n_steps`` steps, in place.

    State ``px, py, th``: ``(B, N)``. ``noise``: ``(B, n_steps, N)`` standard normals.
    ``anchor_xy``: ``(n_steps, 2)`` the anchor's position at each step (a moving anchor is a
    path), unless ``guard[0]`` (``(4,)``, :func:`guard_dog_step`): then the anchor is each
    run's guard dog, ``dog`` ``(B, 2)``, moved at the start of every step; with ``anchor_disc`` the anchor is also a static individual every agent sees among
    its neighbours (a disc of the agents' radius; ``disc_x, disc_y``: ``(N + 1,)`` scratch).
    Panorama buffers ``rise, fall, prev_rise, prev_fall``: ``(B, N, K)``, and
    ``prev_half`` ``(B, N, K)`` the previous objects' half-width sines (kept from the terms'
    ``trig``, so no object's sine is computed twice); ``count, prev_count``: ``(B, N)`` int;
    ``has_prev``: ``(B,)`` int; ``prev_th``: ``(B, N)``. ``head_cos, head_sin``: ``(B, N)``
    scratch, the cos and sin of each heading (set on entry, then kept from the integration).
    Delay ring ``ring``: ``(B, max(delay_steps, 1), N, 4)``, write position ``ring_pos``: ``(B,)``.
    With ``p.delay_now`` (``delay_frame = "current"``) the ring holds the scene instead:
    ``ring_xy`` ``(B, max(delay_steps, 1), N + 1, 2)``, every agent's position and the
    anchor's (last row), and each agent perceives the scene of ``delay_steps`` ago in its
    current body frame (no terms act before that scene exists); ``now_rise, now_fall``
    ``(N, K)``, ``now_count`` ``(N,)``: the current panoramas, for the opacity samples.
    Scratch: ``anc_half, anc_diff``: ``(N,)`` (the anchor's view, ``anchor_view_at``); ``match``:
    ``(N + 1,)`` int; ``slot_trig`` ``(N, K, 4)``, ``edge_trig`` ``(N, K + 1, 5)`` and ``work``
    ``(3, K)`` int (the panoramas' edge trig); ``edges_buf``: ``(5, N + 1)``; ``scene_x, scene_y``: ``(N,)`` (the delayed scene's agents). Samples of the step ``s`` state, for ``(step0 + s) % sample_every == 0`` and ``step0 + s >= sample_from``
    (a sweep needs only its window's: samples cost a tenth of the run),
    go to ``out_metrics[b, j] = (P, M, O, collision agents)`` (``(B, S, 4)``) and, when
    ``record_state``, to ``out_px, out_py, out_th`` ``(B, S, N)``; ``j`` counts samples from
    the first sampled step of this call, and the anchor's position to ``out_anchor`` ``(B, S, 2)``.
    Returns the number of samples written per run.
    """
    n_runs = px.shape[0]
    n = px.shape[1]
    written = 0
    scene_delay = p.delay_now != 0.0 and delay_steps > 0
    # want_trig as runtime booleans, not the constants True and False: numba compiles a callee
    # once per literal argument, and the two constants cost a second compile of
    # scene_panoramas (6 to 9 s of a cold start, measured); non-literal booleans cost one.
    trig_on = n >= 0
    trig_off = not trig_on
    for b in range(n_runs):
        for i in range(n):
            head_cos[b, i] = math.cos(th[b, i])
            head_sin[b, i] = math.sin(th[b, i])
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
            if perceives:
                scene_panoramas(
                    sx,
                    sy,
                    h,
                    head_cos[b],
                    head_sin[b],
                    n,
                    sax,
                    say,
                    anchor_disc,
                    disc_x,
                    disc_y,
                    radius,
                    rise[b],
                    fall[b],
                    count[b],
                    trig_on,
                    slot_trig,
                    edge_trig,
                    work,
                )
                if p.anchor != 0.0:
                    for i in range(n):
                        s0, c0 = anchor_view_at(sax - sx[i], say - sy[i], head_cos[b, i], head_sin[b, i], anchor_radius)
                        anc_half[i] = s0
                        anc_diff[i] = c0
            if sampled:
                if scene_delay:
                    # Opacity is of the flock as it is, not as the agents last saw it.
                    scene_panoramas(
                        x,
                        y,
                        h,
                        head_cos[b],
                        head_sin[b],
                        n,
                        ax,
                        ay,
                        anchor_disc,
                        disc_x,
                        disc_y,
                        radius,
                        now_rise,
                        now_fall,
                        now_count,
                        trig_off,
                        slot_trig,
                        edge_trig,
                        work,
                    )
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
                c = math.cos(h[i])
                sn = math.sin(h[i])
                head_cos[b, i] = c
                head_sin[b, i] = sn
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


KERNELS = ("sample_metrics", "guard_dog_step", "scene_panoramas", "step_batch", "step_virtual")
INLINE = ("sample_metrics",)
