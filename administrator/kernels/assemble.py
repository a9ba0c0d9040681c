"""Assemble crop components into robots (white half, back LED just behind it, front LED
ahead, on one line: centre and heading) and identify each from its LEDs' colours: by hue
distance to the palette's hues (:func:`identify_robots`), or by a measured colour model, a
Gaussian per identity and LED in rg chromaticity (:func:`identify_measured`).

Assembled robots are rows of ``ROBOT_COLUMNS`` floats (see the ``R_*`` indices).
"""

from __future__ import annotations

import math

from administrator.kernels.segment import (
    C_B,
    C_BA,
    C_COUNT,
    C_CROP,
    C_G,
    C_GA,
    C_KIND,
    C_NFREE,
    C_R,
    C_RA,
    C_W,
    C_WX,
    C_WXX,
    C_WXY,
    C_WY,
    C_WYY,
    KIND_COLOUR,
    KIND_WHITE,
    hue,
    hue_gap,
)

KERNELS = (
    "_white_axis",
    "_absorb",
    "assemble_robots",
    "_rect_quantile",
    "orient_robots",
    "_led_loglik",
    "_led_hue",
    "_normalise",
    "_dedupe",
    "_led_chroma",
    "identify_robots",
    "_gauss_lik",
    "identify_measured",
)

# assembled robots
(R_CROP, R_X, R_Y, R_HEADING, R_WHITE, R_FRONT, R_BACK, R_SCORE, R_SINGLE, R_ORIENT) = range(10)
ROBOT_COLUMNS = 10
# the half-matrix test's samples: along the heading (behind the centre) x across it
ORIENT_ALONG = 4
ORIENT_ACROSS = 7


def _white_axis(comps, w):
    """Long-axis angle of white component ``w`` and how elongated it is (0 round, 1 a line)."""
    sw = comps[w, C_W]
    mx = comps[w, C_WX] / sw
    my = comps[w, C_WY] / sw
    cxx = comps[w, C_WXX] / sw - mx * mx
    cyy = comps[w, C_WYY] / sw - my * my
    cxy = comps[w, C_WXY] / sw - mx * my
    angle = 0.5 * math.atan2(2.0 * cxy, cxx - cyy)
    spread = math.sqrt((cxx - cyy) ** 2 + 4.0 * cxy * cxy)
    total = cxx + cyy
    elong = spread / total if total > 0 else 0.0
    return angle, elong


def _absorb(comps, start, end, used, x, y, reach):
    """Mark every component of the crop whose centroid lies within ``reach`` of a robot found
    at ``(x, y)`` as used: fragments of its lights must not make a second robot."""
    for c in range(start, end):
        if used[c]:
            continue
        cx = comps[c, C_WX] / comps[c, C_W]
        cy = comps[c, C_WY] / comps[c, C_W]
        if math.hypot(cx - x, cy - y) < reach:
            used[c] = 1


def assemble_robots(comps, m, nb, radius, led_offset_r, matrix_side_r, min_white, min_led, cand, used, out):
    """Group each crop's components into robots: one white half-matrix, a back LED just behind
    it and a front LED further ahead, on one line.

    Geometry (nominal, in robot radii ``R``): LEDs at +-``led_offset_r``; the white half's
    centroid ``matrix_side_r / 4`` behind the centre, its long axis across the heading. A
    (white, front, back) triple is scored by how far the white centroid is from where the LED
    pair puts it, how far the LED separation is from nominal, and how far the white half's
    long axis is from square to the LED axis; the best-scoring disjoint triples win, and each
    robot found absorbs the other fragments within ``0.9 R`` of its centre. A white half left
    with a single usable LED gives a *single* detection (pose from the white centroid and that
    LED, lower confidence). ``cand``: ``(K, 4)`` scratch; ``used``: ``(m,)`` scratch. Writes
    ``ROBOT_COLUMNS`` per robot to ``out``; returns the count.
    """
    sep0 = 2.0 * led_offset_r * radius
    m_off = 0.25 * matrix_side_r * radius
    reach = 0.9 * radius
    for i in range(m):
        used[i] = 0
    n_out = 0
    start = 0
    for k in range(nb):
        # rows of crop k are contiguous
        end = start
        while end < m and int(comps[end, C_CROP]) == k:
            end += 1
        n_c = 0
        for w in range(start, end):
            if comps[w, C_KIND] != KIND_WHITE or comps[w, C_COUNT] < min_white:
                continue
            wx = comps[w, C_WX] / comps[w, C_W]
            wy = comps[w, C_WY] / comps[w, C_W]
            w_angle, w_elong = _white_axis(comps, w)
            for f in range(start, end):
                if comps[f, C_KIND] != KIND_COLOUR or comps[f, C_COUNT] < min_led:
                    continue
                fx = comps[f, C_WX] / comps[f, C_W]
                fy = comps[f, C_WY] / comps[f, C_W]
                for b in range(start, end):
                    if b == f or comps[b, C_KIND] != KIND_COLOUR or comps[b, C_COUNT] < min_led:
                        continue
                    bx = comps[b, C_WX] / comps[b, C_W]
                    by = comps[b, C_WY] / comps[b, C_W]
                    s = math.hypot(fx - bx, fy - by)
                    if s < 0.6 * sep0 or s > 1.4 * sep0:
                        continue
                    ux = (fx - bx) / s
                    uy = (fy - by) / s
                    px = 0.5 * (fx + bx) - m_off * ux
                    py = 0.5 * (fy + by) - m_off * uy
                    e = math.hypot(wx - px, wy - py)
                    if e > 0.45 * radius:
                        continue
                    # the half matrix lies across the heading: its long axis is square to it
                    skew = abs(math.cos(math.atan2(uy, ux) - w_angle)) * w_elong
                    if skew > 0.6:
                        continue
                    score = e / radius + abs(s - sep0) / sep0 + 0.5 * skew
                    if n_c < cand.shape[0]:
                        cand[n_c, 0] = score
                        cand[n_c, 1] = w
                        cand[n_c, 2] = f
                        cand[n_c, 3] = b
                        n_c += 1
        # greedy: best score first, components used once
        while True:
            best = -1
            for c in range(n_c):
                if cand[c, 0] >= 0.0 and (best < 0 or cand[c, 0] < cand[best, 0]):
                    best = c
            if best < 0:
                break
            score = cand[best, 0]
            cand[best, 0] = -1.0
            w = int(cand[best, 1])
            f = int(cand[best, 2])
            b = int(cand[best, 3])
            if used[w] or used[f] or used[b] or n_out >= out.shape[0]:
                continue
            used[w] = 1
            used[f] = 1
            used[b] = 1
            fx = comps[f, C_WX] / comps[f, C_W]
            fy = comps[f, C_WY] / comps[f, C_W]
            bx = comps[b, C_WX] / comps[b, C_W]
            by = comps[b, C_WY] / comps[b, C_W]
            x = 0.5 * (fx + bx)
            y = 0.5 * (fy + by)
            out[n_out, R_CROP] = k
            out[n_out, R_X] = x
            out[n_out, R_Y] = y
            out[n_out, R_HEADING] = math.atan2(fy - by, fx - bx)
            out[n_out, R_WHITE] = w
            out[n_out, R_FRONT] = f
            out[n_out, R_BACK] = b
            out[n_out, R_SCORE] = score
            out[n_out, R_SINGLE] = 0.0
            n_out += 1
            _absorb(comps, start, end, used, x, y, reach)
        # A white half left over with two LEDs left that make a robot's pair: a highlight of
        # the room light on the shell pulled its centroid off (or made it round), so the pair
        # is taken on a looser test; orient_robots then says which end is the front.
        for w in range(start, end):
            if used[w] or comps[w, C_KIND] != KIND_WHITE or comps[w, C_COUNT] < min_white:
                continue
            wx = comps[w, C_WX] / comps[w, C_W]
            wy = comps[w, C_WY] / comps[w, C_W]
            best_score = 1e18
            best_f = -1
            best_b = -1
            for f in range(start, end):
                if used[f] or comps[f, C_KIND] != KIND_COLOUR or comps[f, C_COUNT] < min_led:
                    continue
                fx = comps[f, C_WX] / comps[f, C_W]
                fy = comps[f, C_WY] / comps[f, C_W]
                for b in range(f + 1, end):
                    if used[b] or comps[b, C_KIND] != KIND_COLOUR or comps[b, C_COUNT] < min_led:
                        continue
                    bx = comps[b, C_WX] / comps[b, C_W]
                    by = comps[b, C_WY] / comps[b, C_W]
                    s = math.hypot(fx - bx, fy - by)
                    if s < 0.8 * sep0 or s > 1.2 * sep0:
                        continue
                    e = math.hypot(wx - 0.5 * (fx + bx), wy - 0.5 * (fy + by))
                    if e > 0.8 * radius:
                        continue
                    score = e / radius + abs(s - sep0) / sep0 + 0.5
                    if score < best_score:
                        best_score = score
                        best_f = f
                        best_b = b
            if best_f < 0 or n_out >= out.shape[0]:
                continue
            used[w] = 1
            used[best_f] = 1
            used[best_b] = 1
            fx = comps[best_f, C_WX] / comps[best_f, C_W]
            fy = comps[best_f, C_WY] / comps[best_f, C_W]
            bx = comps[best_b, C_WX] / comps[best_b, C_W]
            by = comps[best_b, C_WY] / comps[best_b, C_W]
            x = 0.5 * (fx + bx)
            y = 0.5 * (fy + by)
            out[n_out, R_CROP] = k
            out[n_out, R_X] = x
            out[n_out, R_Y] = y
            out[n_out, R_HEADING] = math.atan2(fy - by, fx - bx)
            out[n_out, R_WHITE] = w
            out[n_out, R_FRONT] = best_f
            out[n_out, R_BACK] = best_b
            out[n_out, R_SCORE] = best_score
            out[n_out, R_SINGLE] = 0.0
            n_out += 1
            _absorb(comps, start, end, used, x, y, reach)
        # a white half with only one LED left: pose from the white centroid and that LED
        for w in range(start, end):
            if used[w] or comps[w, C_KIND] != KIND_WHITE or comps[w, C_COUNT] < min_white:
                continue
            wx = comps[w, C_WX] / comps[w, C_W]
            wy = comps[w, C_WY] / comps[w, C_W]
            w_angle, w_elong = _white_axis(comps, w)
            best = -1
            best_e = 1e18
            best_front = False
            for j in range(start, end):
                if used[j] or comps[j, C_KIND] != KIND_COLOUR or comps[j, C_COUNT] < min_led:
                    continue
                jx = comps[j, C_WX] / comps[j, C_W]
                jy = comps[j, C_WY] / comps[j, C_W]
                d = math.hypot(jx - wx, jy - wy)
                if abs(math.cos(math.atan2(jy - wy, jx - wx) - w_angle)) * w_elong > 0.6:
                    continue
                ef = abs(d - (0.5 * sep0 + m_off))
                eb = abs(d - (0.5 * sep0 - m_off))
                e = min(ef, eb)
                if e < 0.25 * radius and e < best_e:
                    best = j
                    best_e = e
                    best_front = ef <= eb
            if best < 0 or n_out >= out.shape[0]:
                continue
            used[w] = 1
            used[best] = 1
            jx = comps[best, C_WX] / comps[best, C_W]
            jy = comps[best, C_WY] / comps[best, C_W]
            d = math.hypot(jx - wx, jy - wy)
            ux = (jx - wx) / d
            uy = (jy - wy) / d
            if not best_front:
                ux = -ux
                uy = -uy
            x = wx + m_off * ux
            y = wy + m_off * uy
            out[n_out, R_CROP] = k
            out[n_out, R_X] = x
            out[n_out, R_Y] = y
            out[n_out, R_HEADING] = math.atan2(uy, ux)
            out[n_out, R_WHITE] = w
            out[n_out, R_FRONT] = best if best_front else -1
            out[n_out, R_BACK] = -1 if best_front else best
            out[n_out, R_SCORE] = best_e / radius + 0.5
            out[n_out, R_SINGLE] = 1.0
            n_out += 1
            _absorb(comps, start, end, used, x, y, reach)
        start = end
    return n_out


def _rect_quantile(buf, base, x0, y0, cw, ch, cx, cy, ux, uy, sign, side, scratch):
    """The lower quartile of the min channel (white light) over the half-matrix rectangle
    behind (``sign = -1``) or ahead of (``+1``) the centre ``(cx, cy)`` along ``(ux, uy)``:
    ``ORIENT_ALONG x ORIENT_ACROSS`` samples, nearest pixel; -1 when fewer than half lie in
    the crop. A quartile, not a mean: the half matrix lights its whole rectangle, a
    highlight only part of one."""
    n = 0
    half = 0.5 * side
    for i in range(ORIENT_ALONG):
        a = sign * (i + 0.5) / ORIENT_ALONG * half
        for j in range(ORIENT_ACROSS):
            c = (j - 0.5 * (ORIENT_ACROSS - 1)) / (0.5 * (ORIENT_ACROSS - 1)) * 0.8 * half
            px = int(math.floor(cx + a * ux - c * uy + 0.5)) - x0
            py = int(math.floor(cy + a * uy + c * ux + 0.5)) - y0
            if px < 0 or py < 0 or px >= cw or py >= ch:
                continue
            v = buf[base + py * cw + px, 3]
            # insertion into the sorted scratch
            k = n
            while k > 0 and scratch[k - 1] > v:
                scratch[k] = scratch[k - 1]
                k -= 1
            scratch[k] = v
            n += 1
    if 2 * n < ORIENT_ALONG * ORIENT_ACROSS:
        return -1.0
    return scratch[n // 4]


def orient_robots(robots, nr, buf, offsets, boxes, matrix_side_px, floor_dn, scratch):
    """Front or back, from the half matrix's shape: per robot, the white light over the
    rectangle the half matrix fills behind the LEDs' midpoint against the same rectangle
    ahead of it (:func:`_rect_quantile`, above ``floor_dn``). ``R_ORIENT`` gets the
    contrast ``(behind - ahead) / max(behind, ahead)`` in ``[-1, 1]``; a two-LED robot
    whose rectangle ahead is the brighter is turned round (LEDs swapped, heading + pi):
    the assembly took a broad highlight for the half matrix. A one-LED robot keeps its
    orientation (its position depends on it) and only gets the contrast. ``scratch``:
    ``(ORIENT_ALONG * ORIENT_ACROSS,)``."""
    for i in range(nr):
        k = int(robots[i, R_CROP])
        x0 = boxes[k, 0]
        y0 = boxes[k, 1]
        cw = boxes[k, 2] - x0
        ch = boxes[k, 3] - y0
        ux = math.cos(robots[i, R_HEADING])
        uy = math.sin(robots[i, R_HEADING])
        cx = robots[i, R_X]
        cy = robots[i, R_Y]
        behind = _rect_quantile(buf, offsets[k], x0, y0, cw, ch, cx, cy, ux, uy, -1.0, matrix_side_px, scratch)
        ahead = _rect_quantile(buf, offsets[k], x0, y0, cw, ch, cx, cy, ux, uy, 1.0, matrix_side_px, scratch)
        if behind < 0.0 or ahead < 0.0:
            robots[i, R_ORIENT] = 0.0
            continue
        behind = max(behind - floor_dn, 0.0)
        ahead = max(ahead - floor_dn, 0.0)
        top = max(behind, ahead)
        contrast = (behind - ahead) / top if top > 0.0 else 0.0
        if contrast < 0.0 and robots[i, R_SINGLE] == 0.0:
            f = robots[i, R_FRONT]
            robots[i, R_FRONT] = robots[i, R_BACK]
            robots[i, R_BACK] = f
            h = robots[i, R_HEADING] + math.pi
            robots[i, R_HEADING] = h - 2.0 * math.pi if h > math.pi else h
            contrast = -contrast
        robots[i, R_ORIENT] = contrast
    return nr


def _led_loglik(comps, row, hues, sigma, outlier, out):
    """Normalised log-likelihood of each palette colour (``out`` (C,)) for LED component
    ``row`` (-1: missing, all colours equally likely); returns its hue (-1 when none).

    The hue comes from the pixels that did not clip (a clipped channel bends the hue), or from
    all of them when every pixel clipped.
    """
    c = hues.shape[0]
    if row < 0:
        for i in range(c):
            out[i] = -math.log(c)
        return -1.0
    if comps[row, C_NFREE] > 0:
        h = hue(comps[row, C_R], comps[row, C_G], comps[row, C_B])
    else:
        h = hue(comps[row, C_RA], comps[row, C_GA], comps[row, C_BA])
    if h < 0.0:
        for i in range(c):
            out[i] = -math.log(c)
        return -1.0
    total = 0.0
    for i in range(c):
        d = hue_gap(h, hues[i]) / sigma
        out[i] = math.exp(-0.5 * d * d) + outlier
        total += out[i]
    for i in range(c):
        out[i] = math.log(out[i] / total)
    return h


def _led_hue(comps, row):
    """Hue of LED component ``row`` as :func:`_led_loglik` takes it; -1 when missing or grey."""
    if row < 0:
        return -1.0
    if comps[row, C_NFREE] > 0:
        return hue(comps[row, C_R], comps[row, C_G], comps[row, C_B])
    return hue(comps[row, C_RA], comps[row, C_GA], comps[row, C_BA])


def _normalise(ll, d, n_ids, top):
    """Row ``d`` of ``ll`` minus its log-sum-exp (``top`` its maximum)."""
    total = 0.0
    for k in range(n_ids):
        total += math.exp(ll[d, k] - top)
    norm = top + math.log(total)
    for k in range(n_ids):
        ll[d, k] -= norm


def _dedupe(robots, nr, radius, keep):
    """Mark in ``keep`` the robots to keep: of any two closer than one ``radius`` (shells
    cannot overlap: such a pair is one robot seen twice, from fragments of its lights) the
    weaker goes."""
    for i in range(nr):
        keep[i] = 1
    for i in range(nr):
        for j in range(i + 1, nr):
            if (
                keep[i]
                and keep[j]
                and math.hypot(robots[i, R_X] - robots[j, R_X], robots[i, R_Y] - robots[j, R_Y]) < radius
            ):
                rank_i = robots[i, R_SCORE] + robots[i, R_SINGLE]
                rank_j = robots[j, R_SCORE] + robots[j, R_SINGLE]
                if rank_j >= rank_i:
                    keep[j] = 0
                else:
                    keep[i] = 0


def _led_chroma(comps, row, out, d, led):
    """rg chromaticity ``R / (R + G + B), G / (R + G + B)`` of LED component ``row`` into
    ``out[d, led]`` (from the pixels that did not clip, or all when every one clipped); -1
    for a missing LED. Returns whether there is one."""
    if row < 0:
        out[d, led, 0] = -1.0
        out[d, led, 1] = -1.0
        return False
    if comps[row, C_NFREE] > 0:
        r, g, b = comps[row, C_R], comps[row, C_G], comps[row, C_B]
    else:
        r, g, b = comps[row, C_RA], comps[row, C_GA], comps[row, C_BA]
    total = r + g + b
    if total <= 0.0:
        out[d, led, 0] = -1.0
        out[d, led, 1] = -1.0
        return False
    out[d, led, 0] = r / total
    out[d, led, 1] = g / total
    return True


def identify_robots(
    robots,
    nr,
    comps,
    radius,
    hues,
    sigma,
    outlier,
    front_index,
    back_index,
    keep,
    llf,
    llb,
    ll,
    llx,
    hue_out,
    chroma_out,
    best,
    conf,
):
    """Identity of each assembled robot from its two LED hues.

    First drops the weaker of any two robots closer than one ``radius`` (:func:`_dedupe`),
    marking ``keep``. Then, per kept robot ``j``, ``ll[j, k]`` = log p(identity k | colours)
    under a flat prior over the identities in play (identity ``k`` shows colours
    ``front_index[k]``, ``back_index[k]``), ``best[j]`` its argmax, ``conf[j]`` that
    posterior, ``hue_out[j]`` the front and back hues (-1 when missing), ``chroma_out[j]``
    ``(2, 2)`` their rg chromaticities (-1 when missing), ``llx[j]`` the same as ``ll[j]``
    for the robot turned round (its LEDs swapped: what the tracker uses when the frame took
    a highlight for the half matrix). Returns the number kept (rows ``0 .. kept - 1`` of the
    outputs, in the order of ``robots``).
    """
    _dedupe(robots, nr, radius, keep)
    n_ids = front_index.shape[0]
    d = 0
    for i in range(nr):
        if not keep[i]:
            continue
        hue_out[d, 0] = _led_loglik(comps, int(robots[i, R_FRONT]), hues, sigma, outlier, llf)
        hue_out[d, 1] = _led_loglik(comps, int(robots[i, R_BACK]), hues, sigma, outlier, llb)
        _led_chroma(comps, int(robots[i, R_FRONT]), chroma_out, d, 0)
        _led_chroma(comps, int(robots[i, R_BACK]), chroma_out, d, 1)
        top = -1e300
        topx = -1e300
        for k in range(n_ids):
            v = llf[front_index[k]] + llb[back_index[k]]
            ll[d, k] = v
            if v > top:
                top = v
                best[d] = k
            vx = llf[back_index[k]] + llb[front_index[k]]
            llx[d, k] = vx
            topx = max(topx, vx)
        _normalise(llx, d, n_ids, topx)
        total = 0.0
        for k in range(n_ids):
            total += math.exp(ll[d, k] - top)
        norm = top + math.log(total)
        for k in range(n_ids):
            ll[d, k] -= norm
        conf[d] = math.exp(ll[d, best[d]])
        d += 1
    return d


def _gauss_lik(x, y, model, k, led, outlier):
    """Likelihood (unnormalised Gaussian plus the ``outlier`` floor) of chromaticity
    ``(x, y)`` under ``model[k, led]`` = ``(mean x, mean y, P_xx, P_xy, P_yy)``, ``P`` the
    inverse covariance."""
    dx = x - model[k, led, 0]
    dy = y - model[k, led, 1]
    q = model[k, led, 2] * dx * dx + 2.0 * model[k, led, 3] * dx * dy + model[k, led, 4] * dy * dy
    return math.exp(-0.5 * q) + outlier


def identify_measured(robots, nr, comps, radius, model, outlier, keep, ll, llx, hue_out, chroma_out, best, conf):
    """Identity of each assembled robot from a measured colour model: ``model`` ``(N, 2, 5)``
    the Gaussian of identity ``k``'s front (``[k, 0]``) and back (``[k, 1]``) LED in rg
    chromaticity, as the camera saw that robot show its colours (see :func:`_gauss_lik`).
    ``ll[j, k]`` = log p(identity k | colours) under a flat prior: the two LEDs' likelihoods
    multiplied (a missing LED says nothing). Outputs as :func:`identify_robots`'s."""
    _dedupe(robots, nr, radius, keep)
    n_ids = model.shape[0]
    d = 0
    for i in range(nr):
        if not keep[i]:
            continue
        fr = int(robots[i, R_FRONT])
        br = int(robots[i, R_BACK])
        hue_out[d, 0] = _led_hue(comps, fr)
        hue_out[d, 1] = _led_hue(comps, br)
        has_f = _led_chroma(comps, fr, chroma_out, d, 0)
        has_b = _led_chroma(comps, br, chroma_out, d, 1)
        top = -1e300
        topx = -1e300
        for k in range(n_ids):
            v = 0.0
            vx = 0.0
            if has_f:
                v += math.log(_gauss_lik(chroma_out[d, 0, 0], chroma_out[d, 0, 1], model, k, 0, outlier))
                vx += math.log(_gauss_lik(chroma_out[d, 0, 0], chroma_out[d, 0, 1], model, k, 1, outlier))
            if has_b:
                v += math.log(_gauss_lik(chroma_out[d, 1, 0], chroma_out[d, 1, 1], model, k, 1, outlier))
                vx += math.log(_gauss_lik(chroma_out[d, 1, 0], chroma_out[d, 1, 1], model, k, 0, outlier))
            ll[d, k] = v
            llx[d, k] = vx
            if v > top:
                top = v
                best[d] = k
            topx = max(topx, vx)
        _normalise(llx, d, n_ids, topx)
        total = 0.0
        for k in range(n_ids):
            total += math.exp(ll[d, k] - top)
        norm = top + math.log(total)
        for k in range(n_ids):
            ll[d, k] -= norm
        conf[d] = math.exp(ll[d, best[d]])
        d += 1
    return d
