"""Union-find labelling of a thresholded image, one row at a time: the coarse pass's blobs.

Provisional labels and their sums are rows of ``prov``; :func:`finish_labels` folds them into
component statistics, rows of ``COARSE_COLUMNS`` floats (see the ``K_*`` indices), in coarse
pixel units.
"""

from __future__ import annotations

KERNELS = (
    "find",
    "union",
    "label_row",
    "finish_labels",
)

# coarse component statistics
K_COUNT, K_SUM, K_SX, K_SY, K_XMIN, K_XMAX, K_YMIN, K_YMAX = range(8)
COARSE_COLUMNS = 8


def find(parent, i):
    root = i
    while parent[root] != root:
        root = parent[root]
    while parent[i] != root:
        nxt = parent[i]
        parent[i] = root
        i = nxt
    return root


def union(parent, a, b):
    ra = find(parent, a)
    rb = find(parent, b)
    if ra < rb:
        parent[rb] = ra
    elif rb < ra:
        parent[ra] = rb


def label_row(values, i, threshold, parent, prov, prev_row, cur_row, n_prov):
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
                    union(parent, lab, prev_row[jj])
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


def finish_labels(parent, prov, stats, n_prov):
    """Fold provisional labels into their components; returns the component count (or -1)."""
    # number the roots 0..n-1 (a root's parent becomes -(index + 1)), then fold every
    # provisional label's sums into its root's row
    for lab in range(n_prov):
        find(parent, lab)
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
