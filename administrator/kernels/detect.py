"""Detect (coarse): the frame sampled every ``stride`` pixels, labelled, and the blobs merged
into full-resolution crop boxes round candidate robots.

The coarse pass reads two pixels of one Bayer quad every ``stride`` pixels (one mosaic row in
``stride``): nothing else here reads the whole frame.
"""

from __future__ import annotations

import math

import numpy as np

from administrator.kernels.labels import (
    K_COUNT,
    K_XMAX,
    K_XMIN,
    K_YMAX,
    K_YMIN,
    find,
    finish_labels,
    label_row,
    union,
)

KERNELS = (
    "_mosaic_span",
    "_mosaic_row",
    "_colour_row",
    "coarse_mosaic",
    "coarse_colour",
    "_row_lit",
    "label_coarse",
    "detect_mosaic",
    "detect_colour",
    "cluster_boxes",
)

# with a literal stride the compiler vectorises the coarse pass (see _mosaic_span)
INLINE = ("_mosaic_span",)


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
            n_prov = label_row(coarse, i, threshold, parent, prov, prev_row, cur_row, n_prov)
            if n_prov < 0:
                return -1
        open_row = lit
    return finish_labels(parent, prov, stats, n_prov)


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
            n_prov = label_row(coarse, i, threshold, parent, prov, prev_row, cur_row, n_prov)
        open_row = lit
    peak[0] = top
    if n_prov < 0:
        return -1
    return finish_labels(parent, prov, stats, n_prov)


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
            n_prov = label_row(coarse, i, threshold, parent, prov, prev_row, cur_row, n_prov)
        open_row = lit
    peak[0] = top
    if n_prov < 0:
        return -1
    return finish_labels(parent, prov, stats, n_prov)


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
                union(parent, a, b)
    nb = 0
    for a in range(n):
        if find(parent, a) != a:
            continue
        x0 = 1e18
        x1 = -1e18
        y0 = 1e18
        y1 = -1e18
        count = 0.0
        for b in range(n):
            if find(parent, b) == a:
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
