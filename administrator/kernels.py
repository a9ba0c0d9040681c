"""Compiled inner loops of the administrator's vision and tracking.

Plain Python functions over numpy arrays and scalars, compiled with numba through
:func:`shared.compile.compiled` (``compiled("administrator.kernels")``), the same machinery as
the model's kernels. Nothing here touches the whole frame: the coarse pass reads two pixels of
one Bayer quad every ``stride`` pixels (one mosaic row in ``stride``), and only the crops
around candidate robots are demosaiced and segmented.

Component statistics are rows of ``STAT_COLUMNS`` floats (see the ``C_*`` indices).
"""

from __future__ import annotations

import math

import numpy as np

KERNELS = (
    "_find", "_union", "_label_row", "_finish_labels", "_mosaic_span", "_mosaic_row", "_colour_row", "_row_lit", "_px", "_bilinear", "_hue", "_hue_gap", "_flood", "_accumulate", "_two_means_cut",
    "_white_axis", "_absorb", "_led_loglik", "identify_robots", "track_step",
    "coarse_mosaic", "coarse_colour", "label_coarse", "detect_mosaic", "detect_colour", "cluster_boxes", "demosaic_crops", "colour_crops", "segment_crops",
    "assemble_robots", "assign",
)

# with a literal stride the compiler vectorises the coarse pass (see _mosaic_span)
INLINE = ("_mosaic_span",)

# coarse component statistics
K_COUNT, K_SUM, K_SX, K_SY, K_XMIN, K_XMAX, K_YMIN, K_YMAX = range(8)
COARSE_COLUMNS = 8

# crop component statistics
(C_CROP, C_KIND, C_COUNT, C_W, C_WX, C_WY, C_WXX, C_WYY, C_WXY, C_R, C_G, C_B, C_NFREE,
 C_NCLIP, C_RA, C_GA, C_BA) = range(17)
STAT_COLUMNS = 17
KIND_WHITE = 0.0
KIND_COLOUR = 1.0

# assembled robots
(R_CROP, R_X, R_Y, R_HEADING, R_WHITE, R_FRONT, R_BACK, R_SCORE, R_SINGLE) = range(9)
ROBOT_COLUMNS = 9


def _find(parent, i):
    root = i
    while parent[root] != root:
        root = parent[root]
    while parent[i] != root:
        nxt = parent[i]
        parent[i] = root
        i = nxt
    return root


def _union(parent, a, b):
    ra = _find(parent, a)
    rb = _find(parent, b)
    if ra < rb:
        parent[rb] = ra
    elif rb < ra:
        parent[ra] = rb


def _label_row(values, i, threshold, parent, prov, prev_row, cur_row, n_prov):
    """Label row ``i`` of ``values > threshold`` (8-connected union-find against the previous
    row's labels in ``prev_row``); returns the new provisional label count, or -1 when
    ``parent`` is full (a cluttered frame). Leaves row ``i``'s labels in ``prev_row``."""
    wc = values.shape[1]
    max_prov = parent.shape[0]
    for j in range(wc):
        v = values[i, j]
        if v <= threshold:
            cur_row[j] = -1
            continue
        lab = -1
        if j > 0 and cur_row[j - 1] >= 0:
            lab = cur_row[j - 1]
        for dj in (-1, 0, 1):
            jj = j + dj
            if 0 <= jj < wc and prev_row[jj] >= 0:
                if lab < 0:
                    lab = prev_row[jj]
                elif prev_row[jj] != lab:
                    _union(parent, lab, prev_row[jj])
        if lab < 0:
            if n_prov >= max_prov:
                return -1
            lab = n_prov
            parent[lab] = lab
            prov[lab, K_COUNT] = 0.0
            prov[lab, K_SUM] = 0.0
            prov[lab, K_SX] = 0.0
            prov[lab, K_SY] = 0.0
            prov[lab, K_XMIN] = j
            prov[lab, K_XMAX] = j
            prov[lab, K_YMIN] = i
            prov[lab, K_YMAX] = i
            n_prov += 1
        cur_row[j] = lab
        prov[lab, K_COUNT] += 1.0
        prov[lab, K_SUM] += v
        prov[lab, K_SX] += v * j
        prov[lab, K_SY] += v * i
        if j < prov[lab, K_XMIN]:
            prov[lab, K_XMIN] = j
        if j > prov[lab, K_XMAX]:
            prov[lab, K_XMAX] = j
        if i > prov[lab, K_YMAX]:
            prov[lab, K_YMAX] = i
    for j in range(wc):
        prev_row[j] = cur_row[j]
    return n_prov


def _finish_labels(parent, prov, stats, n_prov):
    """Fold provisional labels into their components; returns the component count (or -1)."""
    # number the roots 0..n-1 (a root's parent becomes -(index + 1)), then fold every
    # provisional label's sums into its root's row
    for lab in range(n_prov):
        _find(parent, lab)
    index = 0
    for lab in range(n_prov):
        if parent[lab] == lab:
            if index >= stats.shape[0]:
                return -1
            stats[index, K_COUNT] = 0.0
            stats[index, K_SUM] = 0.0
            stats[index, K_SX] = 0.0
            stats[index, K_SY] = 0.0
            stats[index, K_XMIN] = 1e18
            stats[index, K_XMAX] = -1e18
            stats[index, K_YMIN] = 1e18
            stats[index, K_YMAX] = -1e18
            parent[lab] = -(index + 1)
            index += 1
    for lab in range(n_prov):
        root = lab
        while parent[root] >= 0:
            root = parent[root]
        out = -parent[root] - 1
        stats[out, K_COUNT] += prov[lab, K_COUNT]
        stats[out, K_SUM] += prov[lab, K_SUM]
        stats[out, K_SX] += prov[lab, K_SX]
        stats[out, K_SY] += prov[lab, K_SY]
        stats[out, K_XMIN] = min(stats[out, K_XMIN], prov[lab, K_XMIN])
        stats[out, K_XMAX] = max(stats[out, K_XMAX], prov[lab, K_XMAX])
        stats[out, K_YMIN] = min(stats[out, K_YMIN], prov[lab, K_YMIN])
        stats[out, K_YMAX] = max(stats[out, K_YMAX], prov[lab, K_YMAX])
    return index


def _mosaic_span(row, out, step, off, scale):
    """``out[j] = (row[step*j] + row[step*j + 1] - off) * scale`` for every ``j``; returns the
    OR of the raw values read and the largest ``out`` value. Inlined with ``step`` a literal,
    so the compiler knows the stride and vectorises the loop: 0.40 -> 0.22 ms for a 1920x1200
    frame at stride 4 (``max`` of the raw values and a per-sample ``lit`` flag kept it scalar)."""
    bits = row[0] & 0  # the mosaic's own integer type
    peak = -np.inf
    for j in range(out.shape[0]):
        r = row[step * j]
        g = row[step * j + 1]
        bits |= r | g
        v = (np.float64(r) + np.float64(g) - off) * scale
        out[j] = v
        peak = max(peak, v)
    return bits, peak


def _mosaic_row(raw, coarse, i, stride, black, scale, threshold):
    """Coarse row ``i`` of a raw RGGB mosaic: R + G of the quad's first row (the red row) at
    ``(stride*i, stride*j)``, above black, times ``scale``. Reading one mosaic row in
    ``stride`` touches a quarter of the frame's memory for stride 4 (the blue row would double
    it); every robot carries the white matrix, which the red row sees. Returns the OR of the
    raw values read (a value above the format's ``2**bits - 1`` sets a bit above them) and
    whether any sample exceeds ``threshold``."""
    row = raw[i * stride]
    out = coarse[i]
    off = 2.0 * black
    # one literal stride per configurable choice (2, 4, 8): see _mosaic_span
    if stride == 4:
        bits, peak = _mosaic_span(row, out, 4, off, scale)
    elif stride == 2:
        bits, peak = _mosaic_span(row, out, 2, off, scale)
    elif stride == 8:
        bits, peak = _mosaic_span(row, out, 8, off, scale)
    else:
        bits, peak = _mosaic_span(row, out, stride, off, scale)
    return bits, peak > threshold


def _colour_row(img, coarse, i, stride, scale, threshold):
    """:func:`_mosaic_row` for a demosaiced ``(H, W, 3)`` (B, G, R) image: R + G at the
    sample."""
    y = i * stride
    bits = img[0, 0, 0] & 0
    peak = -np.inf
    for j in range(coarse.shape[1]):
        x = j * stride
        g = img[y, x, 1]
        r = img[y, x, 2]
        bits |= r | g
        v = (np.float64(r) + np.float64(g)) * scale
        coarse[i, j] = v
        peak = max(peak, v)
    return bits, peak > threshold


def coarse_mosaic(raw, stride, black, scale, coarse, peak):
    """The coarse image of a raw RGGB mosaic into ``coarse`` ``(Hc, Wc)`` (see
    :func:`_mosaic_row`); ``peak[0]`` receives the OR of the raw values read, which exceeds
    the format's ``2**bits - 1`` exactly when one of them does (a corruption check: only these
    samples of the frame are read)."""
    top = 0
    for i in range(coarse.shape[0]):
        t, _ = _mosaic_row(raw, coarse, i, stride, black, scale, 0.0)
        top |= t
    peak[0] = top


def coarse_colour(img, stride, scale, coarse, peak):
    """:func:`coarse_mosaic` for an already demosaiced ``(H, W, 3)`` image (B, G, R order)."""
    top = 0
    for i in range(coarse.shape[0]):
        t, _ = _colour_row(img, coarse, i, stride, scale, 0.0)
        top |= t
    peak[0] = top


def _row_lit(coarse, i, threshold):
    for j in range(coarse.shape[1]):
        if coarse[i, j] > threshold:
            return True
    return False


def label_coarse(coarse, threshold, parent, prov, stats, prev_row, cur_row):
    """Whole-robot blobs: 8-connected components of ``coarse > threshold``. ``parent``/``prov``:
    union-find scratch; ``stats``: ``(max_components, 8)`` output in coarse pixel units.
    Returns the component count, or -1 for a frame with too many blobs."""
    for j in range(coarse.shape[1]):
        prev_row[j] = -1
    n_prov = 0
    open_row = False
    for i in range(coarse.shape[0]):
        lit = _row_lit(coarse, i, threshold)
        # a dark row after a dark row changes nothing: most rows of an arena are dark
        if lit or open_row:
            n_prov = _label_row(coarse, i, threshold, parent, prov, prev_row, cur_row, n_prov)
            if n_prov < 0:
                return -1
        open_row = lit
    return _finish_labels(parent, prov, stats, n_prov)


def detect_mosaic(raw, stride, black, scale, threshold, coarse, parent, prov, stats, prev_row, cur_row, peak):
    """:func:`coarse_mosaic` and :func:`label_coarse` in one pass (each coarse row is labelled
    while it is still in cache), for when the threshold is already known."""
    for j in range(coarse.shape[1]):
        prev_row[j] = -1
    n_prov = 0
    top = 0
    open_row = False
    for i in range(coarse.shape[0]):
        t, lit = _mosaic_row(raw, coarse, i, stride, black, scale, threshold)
        top |= t
        if (lit or open_row) and n_prov >= 0:
            n_prov = _label_row(coarse, i, threshold, parent, prov, prev_row, cur_row, n_prov)
        open_row = lit
    peak[0] = top
    if n_prov < 0:
        return -1
    return _finish_labels(parent, prov, stats, n_prov)


def detect_colour(img, stride, scale, threshold, coarse, parent, prov, stats, prev_row, cur_row, peak):
    """:func:`detect_mosaic` for an already demosaiced image."""
    for j in range(coarse.shape[1]):
        prev_row[j] = -1
    n_prov = 0
    top = 0
    open_row = False
    for i in range(coarse.shape[0]):
        t, lit = _colour_row(img, coarse, i, stride, scale, threshold)
        top |= t
        if (lit or open_row) and n_prov >= 0:
            n_prov = _label_row(coarse, i, threshold, parent, prov, prev_row, cur_row, n_prov)
        open_row = lit
    peak[0] = top
    if n_prov < 0:
        return -1
    return _finish_labels(parent, prov, stats, n_prov)


def cluster_boxes(stats, n, stride, min_count, gap_px, margin_px, max_side_px, height, width, parent, boxes):
    """Merge coarse components closer than ``gap_px`` into candidates; write full-resolution
    crop boxes ``[x0, y0, x1, y1)`` (even-aligned so the Bayer phase is kept) into ``boxes``.

    Components of fewer than ``min_count`` coarse pixels that end up alone are dropped (noise).
    Returns the number of boxes.
    """
    for a in range(n):
        parent[a] = a
    for a in range(n):
        ax0 = stats[a, K_XMIN] * stride
        ax1 = stats[a, K_XMAX] * stride + 2
        ay0 = stats[a, K_YMIN] * stride
        ay1 = stats[a, K_YMAX] * stride + 2
        for b in range(a + 1, n):
            bx0 = stats[b, K_XMIN] * stride
            bx1 = stats[b, K_XMAX] * stride + 2
            by0 = stats[b, K_YMIN] * stride
            by1 = stats[b, K_YMAX] * stride + 2
            dx = max(0.0, max(bx0 - ax1, ax0 - bx1))
            dy = max(0.0, max(by0 - ay1, ay0 - by1))
            if dx <= gap_px and dy <= gap_px:
                _union(parent, a, b)
    nb = 0
    for a in range(n):
        if _find(parent, a) != a:
            continue
        x0 = 1e18
        x1 = -1e18
        y0 = 1e18
        y1 = -1e18
        count = 0.0
        for b in range(n):
            if _find(parent, b) == a:
                x0 = min(x0, stats[b, K_XMIN] * stride)
                x1 = max(x1, stats[b, K_XMAX] * stride + 2)
                y0 = min(y0, stats[b, K_YMIN] * stride)
                y1 = max(y1, stats[b, K_YMAX] * stride + 2)
                count += stats[b, K_COUNT]
        if count < min_count:
            continue
        # an oversized blob (glare, a hand) is cut to max_side around its middle
        if x1 - x0 > max_side_px:
            mid = 0.5 * (x0 + x1)
            x0 = mid - 0.5 * max_side_px
            x1 = mid + 0.5 * max_side_px
        if y1 - y0 > max_side_px:
            mid = 0.5 * (y0 + y1)
            y0 = mid - 0.5 * max_side_px
            y1 = mid + 0.5 * max_side_px
        bx0 = int(math.floor(x0 - margin_px))
        by0 = int(math.floor(y0 - margin_px))
        bx1 = int(math.ceil(x1 + margin_px))
        by1 = int(math.ceil(y1 + margin_px))
        bx0 = max(0, bx0 - (bx0 % 2))
        by0 = max(0, by0 - (by0 % 2))
        bx1 = min(width, bx1 + (bx1 % 2))
        by1 = min(height, by1 + (by1 % 2))
        if bx1 - bx0 < 4 or by1 - by0 < 4 or nb >= boxes.shape[0]:
            continue
        boxes[nb, 0] = bx0
        boxes[nb, 1] = by0
        boxes[nb, 2] = bx1
        boxes[nb, 3] = by1
        nb += 1
    return nb


def _px(raw, y, x, h, w):
    # reflect at the image border keeps each sample on its own colour plane
    if y < 0:
        y = -y
    elif y >= h:
        y = 2 * h - 2 - y
    if x < 0:
        x = -x
    elif x >= w:
        x = 2 * w - 2 - x
    return float(raw[y, x])


def _bilinear(raw, y, x, h, w, interior):
    """Bilinear R, G, B at ``(y, x)`` of an RGGB mosaic (reflecting at the border unless
    ``interior``, when every neighbour exists)."""
    if interior:
        c = float(raw[y, x])
        n = float(raw[y - 1, x])
        s = float(raw[y + 1, x])
        e = float(raw[y, x + 1])
        o = float(raw[y, x - 1])
        ne = float(raw[y - 1, x + 1])
        nw = float(raw[y - 1, x - 1])
        se = float(raw[y + 1, x + 1])
        sw = float(raw[y + 1, x - 1])
    else:
        c = _px(raw, y, x, h, w)
        n = _px(raw, y - 1, x, h, w)
        s = _px(raw, y + 1, x, h, w)
        e = _px(raw, y, x + 1, h, w)
        o = _px(raw, y, x - 1, h, w)
        ne = _px(raw, y - 1, x + 1, h, w)
        nw = _px(raw, y - 1, x - 1, h, w)
        se = _px(raw, y + 1, x + 1, h, w)
        sw = _px(raw, y + 1, x - 1, h, w)
    ey = (y % 2) == 0
    ex = (x % 2) == 0
    if ey and ex:  # R site
        return c, 0.25 * (n + s + e + o), 0.25 * (ne + nw + se + sw)
    if ey:  # G on a red row
        return 0.5 * (e + o), c, 0.5 * (n + s)
    if ex:  # G on a blue row
        return 0.5 * (n + s), c, 0.5 * (e + o)
    return 0.25 * (ne + nw + se + sw), 0.25 * (n + s + e + o), c  # B site


def demosaic_crops(raw, boxes, nb, black, wb, scale, top, buf, offsets, tops):
    """Bilinear demosaic of each crop of an RGGB mosaic into ``buf`` (float32, per pixel R, G,
    B, min, max: black-subtracted, white-balanced by ``wb`` (3,), scaled to 10-bit DN).

    ``offsets[k]`` receives where crop ``k`` starts in ``buf`` (in pixels), ``tops[k]`` its
    largest min-channel and largest chroma (for the crop's adaptive thresholds). Returns the
    total pixel count, -1 when ``buf`` is too small, -2 when a raw value exceeds ``top`` (the
    format's range: a corrupted frame).
    """
    h, w = raw.shape
    pos = 0
    for k in range(nb):
        x0, y0, x1, y1 = boxes[k, 0], boxes[k, 1], boxes[k, 2], boxes[k, 3]
        if pos + (x1 - x0) * (y1 - y0) > buf.shape[0]:
            return -1
        offsets[k] = pos
        interior = x0 >= 1 and y0 >= 1 and x1 <= w - 1 and y1 <= h - 1
        top_min = 0.0
        top_chroma = 0.0
        for y in range(y0, y1):
            red_row = (y & 1) == 0
            for x in range(x0, x1):
                v = raw[y, x]
                if v > top:
                    return -2
                c = float(v)
                red_col = (x & 1) == 0
                if interior:
                    # written out (no helper call): this loop runs for every crop pixel
                    if red_row and red_col:  # R site
                        r = c
                        g = 0.25 * (float(raw[y - 1, x]) + float(raw[y + 1, x]) + float(raw[y, x - 1])
                                    + float(raw[y, x + 1]))
                        b = 0.25 * (float(raw[y - 1, x - 1]) + float(raw[y - 1, x + 1]) + float(raw[y + 1, x - 1])
                                    + float(raw[y + 1, x + 1]))
                    elif red_row:  # G on a red row
                        r = 0.5 * (float(raw[y, x - 1]) + float(raw[y, x + 1]))
                        g = c
                        b = 0.5 * (float(raw[y - 1, x]) + float(raw[y + 1, x]))
                    elif red_col:  # G on a blue row
                        r = 0.5 * (float(raw[y - 1, x]) + float(raw[y + 1, x]))
                        g = c
                        b = 0.5 * (float(raw[y, x - 1]) + float(raw[y, x + 1]))
                    else:  # B site
                        r = 0.25 * (float(raw[y - 1, x - 1]) + float(raw[y - 1, x + 1]) + float(raw[y + 1, x - 1])
                                    + float(raw[y + 1, x + 1]))
                        g = 0.25 * (float(raw[y - 1, x]) + float(raw[y + 1, x]) + float(raw[y, x - 1])
                                    + float(raw[y, x + 1]))
                        b = c
                else:
                    r, g, b = _bilinear(raw, y, x, h, w, False)
                r = (r - black) * wb[0] * scale
                g = (g - black) * wb[1] * scale
                b = (b - black) * wb[2] * scale
                mx = max(r, max(g, b))
                mn = min(r, min(g, b))
                buf[pos, 0] = r
                buf[pos, 1] = g
                buf[pos, 2] = b
                buf[pos, 3] = mn
                buf[pos, 4] = mx
                top_min = max(top_min, mn)
                top_chroma = max(top_chroma, mx - mn)
                pos += 1
        tops[k, 0] = top_min
        tops[k, 1] = top_chroma
    return pos


def colour_crops(img, boxes, nb, black, wb, scale, top, buf, offsets, tops):
    """:func:`demosaic_crops` for an already demosaiced ``(H, W, 3)`` B, G, R image (8-bit
    values cannot exceed their range: ``top`` is unused, kept for one signature)."""
    pos = 0
    for k in range(nb):
        x0, y0, x1, y1 = boxes[k, 0], boxes[k, 1], boxes[k, 2], boxes[k, 3]
        if pos + (x1 - x0) * (y1 - y0) > buf.shape[0]:
            return -1
        offsets[k] = pos
        top_min = 0.0
        top_chroma = 0.0
        for y in range(y0, y1):
            for x in range(x0, x1):
                r = (float(img[y, x, 2]) - black) * wb[0] * scale
                g = (float(img[y, x, 1]) - black) * wb[1] * scale
                b = (float(img[y, x, 0]) - black) * wb[2] * scale
                mx = max(r, max(g, b))
                mn = min(r, min(g, b))
                buf[pos, 0] = r
                buf[pos, 1] = g
                buf[pos, 2] = b
                buf[pos, 3] = mn
                buf[pos, 4] = mx
                top_min = max(top_min, mn)
                top_chroma = max(top_chroma, mx - mn)
                pos += 1
        tops[k, 0] = top_min
        tops[k, 1] = top_chroma
    return pos


def _hue(r, g, b):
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


def _hue_gap(a, b):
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
            mean_hue = _hue(sr, sg, sb)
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
                    if hq >= 0.0 and _hue_gap(hq, mean_hue) > hue_join:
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


def segment_crops(buf, offsets, tops, boxes, nb, floor_dn, white_dn, white_rel, chroma_dn, chroma_rel, saturation,
                  clip_dn, min_count, hue_join, split_px, kind_map, hue_map, labels, stack, members, out):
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
                hue_map[p] = _hue(buf[base + p, 0], buf[base + p, 1], buf[base + p, 2])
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


def assemble_robots(comps, m, nb, radius, led_offset_r, matrix_side_r, min_white, min_led,
                    cand, used, out):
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
        h = _hue(comps[row, C_R], comps[row, C_G], comps[row, C_B])
    else:
        h = _hue(comps[row, C_RA], comps[row, C_GA], comps[row, C_BA])
    if h < 0.0:
        for i in range(c):
            out[i] = -math.log(c)
        return -1.0
    total = 0.0
    for i in range(c):
        d = _hue_gap(h, hues[i]) / sigma
        out[i] = math.exp(-0.5 * d * d) + outlier
        total += out[i]
    for i in range(c):
        out[i] = math.log(out[i] / total)
    return h


def identify_robots(robots, nr, comps, radius, hues, sigma, outlier, front_index, back_index, keep,
                    llf, llb, ll, hue_out, best, conf):
    """Identity of each assembled robot from its two LED hues.

    First drops the weaker of any two robots closer than one ``radius`` (shells cannot
    overlap: such a pair is one robot seen twice, from fragments of its lights), marking
    ``keep``. Then, per kept robot ``j``, ``ll[j, k]`` = log p(identity k | colours) under a
    flat prior over the identities in play (identity ``k`` shows colours ``front_index[k]``,
    ``back_index[k]``), ``best[j]`` its argmax, ``conf[j]`` that posterior, ``hue_out[j]``
    the front and back hues (-1 when missing). Returns the number kept (rows ``0 .. kept - 1``
    of the outputs, in the order of ``robots``).
    """
    for i in range(nr):
        keep[i] = 1
    for i in range(nr):
        for j in range(i + 1, nr):
            if keep[i] and keep[j] and math.hypot(robots[i, R_X] - robots[j, R_X],
                                                  robots[i, R_Y] - robots[j, R_Y]) < radius:
                rank_i = robots[i, R_SCORE] + robots[i, R_SINGLE]
                rank_j = robots[j, R_SCORE] + robots[j, R_SINGLE]
                if rank_j >= rank_i:
                    keep[j] = 0
                else:
                    keep[i] = 0
    n_ids = front_index.shape[0]
    d = 0
    for i in range(nr):
        if not keep[i]:
            continue
        hue_out[d, 0] = _led_loglik(comps, int(robots[i, R_FRONT]), hues, sigma, outlier, llf)
        hue_out[d, 1] = _led_loglik(comps, int(robots[i, R_BACK]), hues, sigma, outlier, llb)
        top = -1e300
        for k in range(n_ids):
            v = llf[front_index[k]] + llb[back_index[k]]
            ll[d, k] = v
            if v > top:
                top = v
                best[d] = k
        total = 0.0
        for k in range(n_ids):
            total += math.exp(ll[d, k] - top)
        norm = top + math.log(total)
        for k in range(n_ids):
            ll[d, k] -= norm
        conf[d] = math.exp(ll[d, best[d]])
        d += 1
    return d


def assign(cost, row_of_col, u, v, p, way, minv, used):
    """Minimum-cost assignment of every row of ``cost`` (``n <= m``) to a distinct column.

    The shortest-augmenting-path Hungarian algorithm with potentials, O(n^2 m). Scratch arrays
    have length ``m + 1`` (``u``: ``n + 1``); ``row_of_col[j]`` receives the row given column
    ``j`` or -1. Returns the total cost.
    """
    n, m = cost.shape
    for i in range(n + 1):
        u[i] = 0.0
    for j in range(m + 1):
        v[j] = 0.0
        p[j] = 0
        way[j] = 0
    for i in range(1, n + 1):
        p[0] = i
        j0 = 0
        for j in range(m + 1):
            minv[j] = np.inf
            used[j] = 0
        while True:
            used[j0] = 1
            i0 = p[j0]
            delta = np.inf
            j1 = 0
            for j in range(1, m + 1):
                if used[j] == 0:
                    cur = cost[i0 - 1, j - 1] - u[i0] - v[j]
                    if cur < minv[j]:
                        minv[j] = cur
                        way[j] = j0
                    if minv[j] < delta:
                        delta = minv[j]
                        j1 = j
            for j in range(m + 1):
                if used[j]:
                    u[p[j]] += delta
                    v[j] -= delta
                else:
                    minv[j] -= delta
            j0 = j1
            if p[j0] == 0:
                break
        while True:
            j1 = way[j0]
            p[j0] = p[j1]
            j0 = j1
            if j0 == 0:
                break
    total = 0.0
    for j in range(1, m + 1):
        row_of_col[j - 1] = p[j] - 1
        if p[j] > 0:
            total += cost[p[j] - 1, j - 1]
    return total


def track_step(t, pos, vel, heading, t_seen, status, evidence, quality, det_xy, det_heading, det_ll,
               det_quality, d, params, cost, row_of_col, u, v, p, way, minv, used, assigned, event, xy_out,
               conf_out, pairs):
    """One tracker step for ``N`` identities and ``d`` detections (see
    :class:`administrator.tracking.Tracker` for the model). Updates the state arrays in place.

    ``params``: sigma_px, accel_px_s2, gate_px, max_speed_px_s, colour_weight,
    unassigned_cost, reacquire_cost, reacquire_confidence, lost_after_s, velocity_gain,
    identity_memory, confidence_tau_s, contact distance (px). ``cost`` ``(>= d, >= N + d)`` and
    the assignment scratch are reused between frames. Outputs: ``assigned`` (N,) detection or
    -1, ``event`` (N,) 1 found / 2 lost / 0, ``xy_out`` (N, 2) the pose to report,
    ``conf_out`` (N,), ``pairs`` rows of track indices in contact. Returns the pair count.
    """
    sigma_px = params[0]
    accel = params[1]
    gate_px = params[2]
    max_speed = params[3]
    colour_w = params[4]
    unassigned = params[5]
    reacq_cost = params[6]
    reacq_conf = params[7]
    lost_after = params[8]
    vel_gain = params[9]
    memory = params[10]
    tau = params[11]
    contact_d = params[12]
    n = pos.shape[0]
    big = 1e9
    # predictions for robots seen recently (status 1 tracked, 2 coasting)
    for i in range(n):
        assigned[i] = -1
        event[i] = 0
    m = n + d
    if d > 0:
        sub = cost[:d, :m]
        for j in range(d):
            top = -1e300
            for i in range(n):
                if det_ll[j, i] > top:
                    top = det_ll[j, i]
            for c in range(m):
                sub[j, c] = big
            sub[j, n + j] = unassigned
            for i in range(n):
                dt = t - t_seen[i]
                active = (status[i] == 1 or status[i] == 2) and dt <= lost_after
                colour = colour_w * (top - det_ll[j, i])
                if active:
                    px = pos[i, 0] + vel[i, 0] * dt
                    py = pos[i, 1] + vel[i, 1] * dt
                    dist = math.hypot(det_xy[j, 0] - px, det_xy[j, 1] - py)
                    if dist <= gate_px + max_speed * dt:
                        sigma = sigma_px + 0.5 * accel * dt * dt
                        sub[j, i] = dist * dist / (2.0 * sigma * sigma) + colour
                elif math.exp(det_ll[j, i]) >= reacq_conf:
                    sub[j, i] = reacq_cost + colour
        assign(sub, row_of_col[:m], u[:d + 1], v[:m + 1], p[:m + 1], way[:m + 1], minv[:m + 1], used[:m + 1])
        for i in range(n):
            j = row_of_col[i]
            if j >= 0 and sub[j, i] < big:
                assigned[i] = j
    for i in range(n):
        dt = t - t_seen[i]
        active = (status[i] == 1 or status[i] == 2) and dt <= lost_after
        j = assigned[i]
        if j >= 0:
            if active and dt > 0:
                vel[i, 0] += vel_gain * ((det_xy[j, 0] - pos[i, 0]) / dt - vel[i, 0])
                vel[i, 1] += vel_gain * ((det_xy[j, 1] - pos[i, 1]) / dt - vel[i, 1])
            elif not active:
                vel[i, 0] = 0.0
                vel[i, 1] = 0.0
                event[i] = 1
            pr = math.exp(det_ll[j, i])
            if status[i] == 0 or status[i] == 3:
                evidence[i] = pr
            else:
                evidence[i] = memory * evidence[i] + (1.0 - memory) * pr
            pos[i, 0] = det_xy[j, 0]
            pos[i, 1] = det_xy[j, 1]
            heading[i] = det_heading[j]
            t_seen[i] = t
            quality[i] = det_quality[j]
            status[i] = 1
            xy_out[i, 0] = pos[i, 0]
            xy_out[i, 1] = pos[i, 1]
            conf_out[i] = evidence[i] * quality[i]
        elif status[i] == 0:
            xy_out[i, 0] = pos[i, 0]
            xy_out[i, 1] = pos[i, 1]
            conf_out[i] = 0.0
        elif active:
            status[i] = 2
            xy_out[i, 0] = pos[i, 0] + vel[i, 0] * dt
            xy_out[i, 1] = pos[i, 1] + vel[i, 1] * dt
            conf_out[i] = evidence[i] * quality[i] * math.exp(-dt / tau)
        else:
            if status[i] != 3:
                event[i] = 2
            status[i] = 3
            xy_out[i, 0] = pos[i, 0]
            xy_out[i, 1] = pos[i, 1]
            conf_out[i] = 0.0
        conf_out[i] = min(1.0, max(0.0, conf_out[i]))
    n_pairs = 0
    for a in range(n):
        if status[a] != 1 and status[a] != 2:
            continue
        for b in range(a + 1, n):
            if status[b] != 1 and status[b] != 2:
                continue
            if math.hypot(xy_out[a, 0] - xy_out[b, 0], xy_out[a, 1] - xy_out[b, 1]) < contact_d:
                pairs[n_pairs, 0] = a
                pairs[n_pairs, 1] = b
                n_pairs += 1
    return n_pairs
