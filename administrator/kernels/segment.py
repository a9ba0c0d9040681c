"""Segment each crop into white components (a robot's back half matrix) and coloured ones
(its LEDs), with thresholds adapted to the crop.

Component statistics are rows of ``STAT_COLUMNS`` floats (see the ``C_*`` indices); ``hue``
and ``hue_gap`` are shared with identification (:mod:`administrator.kernels.assemble`).
"""

from __future__ import annotations

import math

KERNELS = (
    "hue",
    "hue_gap",
    "_flood",
    "_accumulate",
    "_two_means_cut",
    "segment_crops",
)

# crop component statistics
(C_CROP, C_KIND, C_COUNT, C_W, C_WX, C_WY, C_WXX, C_WYY, C_WXY, C_R, C_G, C_B, C_NFREE, C_NCLIP, C_RA, C_GA, C_BA) = (
    range(17)
)
STAT_COLUMNS = 17
KIND_WHITE = 0.0
KIND_COLOUR = 1.0


def hue(r, g, b):
    """Hue of an RGB triple in degrees ``[0, 360)``, or -1 for a grey. (No ``%``: a
    floating-point remainder costs tens of cycles, and this runs per LED pixel.)"""
    mx = max(r, max(g, b))
    mn = min(r, min(g, b))
    c = mx - mn
    if c <= 0.0:
        return -1.0
    if mx == r:
        h = (g - b) / c
        if h < 0.0:
            h += 6.0
    elif mx == g:
        h = (b - r) / c + 2.0
    else:
        h = (r - g) / c + 4.0
    h *= 60.0
    return h - 360.0 if h >= 360.0 else h


def hue_gap(a, b):
    """Angular distance of two hues in ``[0, 360)``."""
    d = abs(a - b)
    return 360.0 - d if d > 180.0 else d


def _flood(buf, base, cw, ch, kind_map, hue_map, labels, start, stack, members, kind, hue_join, tag):
    """Collect one component of ``kind`` grown from ``start`` into ``members`` (rows of pixel
    index in the crop, x, y), marking it ``tag`` in ``labels``; returns its pixel count.
    ``stack`` is ``(capacity, 3)`` scratch of the same rows: carrying x and y spares every
    pixel an integer division.

    A coloured component only takes a neighbour whose hue (``hue_map``) is within ``hue_join``
    degrees of the component's hue so far: two LEDs of different colours that touch (robots
    face to face) stay two components; the pixels left out seed their own.
    """
    top = 0
    stack[0, 0] = start
    stack[0, 1] = start % cw
    stack[0, 2] = start // cw
    top = 1
    labels[start] = tag
    n = 0
    sr = 0.0
    sg = 0.0
    sb = 0.0
    colour = kind == KIND_COLOUR and hue_join > 0.0
    while top > 0:
        top -= 1
        p = stack[top, 0]
        px = stack[top, 1]
        py = stack[top, 2]
        members[n, 0] = p
        members[n, 1] = px
        members[n, 2] = py
        n += 1
        mean_hue = -1.0
        if colour:
            sr += buf[base + p, 0]
            sg += buf[base + p, 1]
            sb += buf[base + p, 2]
            mean_hue = hue(sr, sg, sb)
        for dy in (-1, 0, 1):
            qy = py + dy
            if qy < 0 or qy >= ch:
                continue
            for dx in (-1, 0, 1):
                qx = px + dx
                if qx < 0 or qx >= cw or (dx == 0 and dy == 0):
                    continue
                q = p + dy * cw + dx
                if labels[q] >= 0 or kind_map[q] != kind:
                    continue
                if mean_hue >= 0.0:
                    hq = hue_map[q]
                    if hq >= 0.0 and hue_gap(hq, mean_hue) > hue_join:
                        continue
                labels[q] = tag
                stack[top, 0] = q
                stack[top, 1] = qx
                stack[top, 2] = qy
                top += 1
    return n


def _accumulate(buf, base, cw, members, n, kind, clip_dn, out, row, crop, x0, y0, ax, ay, cut, side):
    """Statistics of a component's pixels into ``out[row]``: all of them (``side == 0``) or
    those whose projection on ``(ax, ay)`` is below (``-1``) or at/above (``+1``) ``cut``."""
    # sums in locals, not in ``out``: the compiler cannot keep array elements in registers
    count = 0.0
    sw = 0.0
    swx = 0.0
    swy = 0.0
    swxx = 0.0
    swyy = 0.0
    swxy = 0.0
    sr = 0.0
    sg = 0.0
    sb = 0.0
    sra = 0.0
    sga = 0.0
    sba = 0.0
    nfree = 0.0
    nclip = 0.0
    white = kind == KIND_WHITE
    for i in range(n):
        p = members[i, 0]
        fx = float(x0 + members[i, 1])
        fy = float(y0 + members[i, 2])
        if side != 0:
            proj = fx * ax + fy * ay
            if (side < 0 and proj >= cut) or (side > 0 and proj < cut):
                continue
        q = base + p
        r = buf[q, 0]
        g = buf[q, 1]
        b = buf[q, 2]
        mn = buf[q, 3]
        mx = buf[q, 4]
        wgt = mn if white else mx - mn
        if wgt < 0.0:
            wgt = 0.0
        count += 1.0
        sw += wgt
        swx += wgt * fx
        swy += wgt * fy
        swxx += wgt * fx * fx
        swyy += wgt * fy * fy
        swxy += wgt * fx * fy
        sra += r
        sga += g
        sba += b
        if mx < clip_dn:
            sr += r
            sg += g
            sb += b
            nfree += 1.0
        else:
            nclip += 1.0
    out[row, C_CROP] = crop
    out[row, C_KIND] = kind
    out[row, C_COUNT] = count
    out[row, C_W] = sw
    out[row, C_WX] = swx
    out[row, C_WY] = swy
    out[row, C_WXX] = swxx
    out[row, C_WYY] = swyy
    out[row, C_WXY] = swxy
    out[row, C_R] = sr
    out[row, C_G] = sg
    out[row, C_B] = sb
    out[row, C_NFREE] = nfree
    out[row, C_NCLIP] = nclip
    out[row, C_RA] = sra
    out[row, C_GA] = sga
    out[row, C_BA] = sba


def _two_means_cut(buf, base, cw, members, n, x0, y0, ax, ay, cut):
    """Refine a cut along ``(ax, ay)`` by chroma-weighted 2-means; returns (cut, separation
    of the two halves' centroids in px)."""
    lo = 0.0
    hi = 0.0
    for _ in range(6):
        s0 = 0.0
        w0 = 0.0
        s1 = 0.0
        w1 = 0.0
        for i in range(n):
            p = members[i, 0]
            wgt = buf[base + p, 4] - buf[base + p, 3]
            proj = (x0 + members[i, 1]) * ax + (y0 + members[i, 2]) * ay
            if proj < cut:
                s0 += wgt * proj
                w0 += wgt
            else:
                s1 += wgt * proj
                w1 += wgt
        if w0 <= 0.0 or w1 <= 0.0:
            return cut, 0.0
        lo = s0 / w0
        hi = s1 / w1
        cut = 0.5 * (lo + hi)
    return cut, hi - lo


def segment_crops(
    buf,
    offsets,
    tops,
    boxes,
    nb,
    floor_dn,
    white_dn,
    white_rel,
    chroma_dn,
    chroma_rel,
    saturation,
    clip_dn,
    min_count,
    hue_join,
    split_px,
    kind_map,
    hue_map,
    labels,
    stack,
    members,
    out,
):
    """Split each demosaiced crop into white (matrix) and coloured (LED) components.

    Thresholds adapt to each crop, so that exposure, vignetting and a robot's own brightness
    do not move them: with ``top_min`` the crop's brightest min-channel (the white matrix) and
    ``top_chroma`` its largest chroma (an LED), a pixel is *coloured* when its chroma
    (max - min) exceeds both ``max(chroma_dn, chroma_rel * top_chroma)`` and ``saturation``
    times its max, *white* when it is not coloured and its min exceeds ``floor_dn +
    max(white_dn, white_rel * (top_min - floor_dn))`` (``floor_dn``: the floor's level). Coloured
    components grow only through similar hues (``hue_join``); a coloured component whose two
    halves (chroma-weighted 2-means along its long axis) are more than ``split_px`` apart is
    two same-coloured LEDs touching, and becomes two. Components of fewer than ``min_count``
    pixels are discarded. Returns the number of rows written to ``out`` (``STAT_COLUMNS``
    each), or -1 when ``out`` is full.
    """
    row = 0
    tag = 0
    for k in range(nb):
        x0, y0, x1, y1 = boxes[k, 0], boxes[k, 1], boxes[k, 2], boxes[k, 3]
        cw = x1 - x0
        ch = y1 - y0
        base = offsets[k]
        n = cw * ch
        top_min = tops[k, 0]
        top_chroma = tops[k, 1]
        white_t = floor_dn + max(white_dn, white_rel * (top_min - floor_dn))
        chroma_t = max(chroma_dn, chroma_rel * top_chroma)
        for p in range(n):
            mn = buf[base + p, 3]
            mx = buf[base + p, 4]
            chroma = mx - mn
            labels[p] = -1
            if chroma > chroma_t and chroma > saturation * mx:
                kind_map[p] = KIND_COLOUR
                hue_map[p] = hue(buf[base + p, 0], buf[base + p, 1], buf[base + p, 2])
            elif mn > white_t:
                kind_map[p] = KIND_WHITE
            else:
                kind_map[p] = -1.0
        for p in range(n):
            if labels[p] >= 0 or kind_map[p] < 0:
                continue
            if row + 2 >= out.shape[0]:
                return -1
            kind = kind_map[p]
            count = _flood(buf, base, cw, ch, kind_map, hue_map, labels, p, stack, members, kind, hue_join, tag)
            tag += 1
            if count < min_count:
                continue  # a speck: stays labelled, gets no row
            _accumulate(buf, base, cw, members, count, kind, clip_dn, out, row, k, x0, y0, 0.0, 0.0, 0.0, 0)
            if out[row, C_W] <= 0.0:
                continue
            if kind == KIND_COLOUR and count >= 2 * min_count:
                sw = out[row, C_W]
                mx_ = out[row, C_WX] / sw
                my_ = out[row, C_WY] / sw
                cxx = out[row, C_WXX] / sw - mx_ * mx_
                cyy = out[row, C_WYY] / sw - my_ * my_
                cxy = out[row, C_WXY] / sw - mx_ * my_
                angle = 0.5 * math.atan2(2.0 * cxy, cxx - cyy)
                ax = math.cos(angle)
                ay = math.sin(angle)
                cut, sep = _two_means_cut(buf, base, cw, members, count, x0, y0, ax, ay, mx_ * ax + my_ * ay)
                if sep > split_px:
                    _accumulate(buf, base, cw, members, count, kind, clip_dn, out, row, k, x0, y0, ax, ay, cut, -1)
                    _accumulate(buf, base, cw, members, count, kind, clip_dn, out, row + 1, k, x0, y0, ax, ay, cut, 1)
                    kept = 0
                    for half in range(2):
                        src = row + half
                        if out[src, C_COUNT] >= min_count and out[src, C_W] > 0.0:
                            if src != row + kept:
                                for c in range(STAT_COLUMNS):
                                    out[row + kept, c] = out[src, c]
                            kept += 1
                    row += kept
                    continue
            row += 1
    return row
