"""Demosaic the crops round candidate robots: bilinear, black level off, white balance on,
10-bit DN, into one flat buffer (``offsets``/``tops`` say where each crop starts)."""

from __future__ import annotations

KERNELS = (
    "_px",
    "_bilinear",
    "demosaic_crops",
    "colour_crops",
)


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
                        g = 0.25 * (
                            float(raw[y - 1, x]) + float(raw[y + 1, x]) + float(raw[y, x - 1]) + float(raw[y, x + 1])
                        )
                        b = 0.25 * (
                            float(raw[y - 1, x - 1])
                            + float(raw[y - 1, x + 1])
                            + float(raw[y + 1, x - 1])
                            + float(raw[y + 1, x + 1])
                        )
                    elif red_row:  # G on a red row
                        r = 0.5 * (float(raw[y, x - 1]) + float(raw[y, x + 1]))
                        g = c
                        b = 0.5 * (float(raw[y - 1, x]) + float(raw[y + 1, x]))
                    elif red_col:  # G on a blue row
                        r = 0.5 * (float(raw[y - 1, x]) + float(raw[y + 1, x]))
                        g = c
                        b = 0.5 * (float(raw[y, x - 1]) + float(raw[y, x + 1]))
                    else:  # B site
                        r = 0.25 * (
                            float(raw[y - 1, x - 1])
                            + float(raw[y - 1, x + 1])
                            + float(raw[y + 1, x - 1])
                            + float(raw[y + 1, x + 1])
                        )
                        g = 0.25 * (
                            float(raw[y - 1, x]) + float(raw[y + 1, x]) + float(raw[y, x - 1]) + float(raw[y, x + 1])
                        )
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
