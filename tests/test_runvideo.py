"""The run video's overlays: every mark is drawn where it belongs, in its colour (anchor
cross, virtual agents, true positions, tracked and coasting robots with heading lines, the
panorama strip with objects across the seam and the anchor channel)."""

from __future__ import annotations

import math

import numpy as np

from deploy.run.video import STRIP_H, draw_overlay

ORANGE, CYAN, MAGENTA, GREEN, GREY, WHITE = (
    (0, 140, 255),
    (255, 200, 0),
    (255, 0, 255),
    (80, 255, 80),
    (160, 160, 160),
    (255, 255, 255),
)


def has(img, colour, x0, y0, x1, y1, tol=40) -> bool:
    """Whether some pixel of ``img[y0:y1, x0:x1]`` is within ``tol`` of ``colour`` (antialiased lines blend)."""
    patch = img[y0:y1, x0:x1].astype(int)
    return bool((np.abs(patch - np.array(colour)).max(axis=-1) <= tol).any())


def blank(h=300, w=400):
    return np.zeros((h, w, 3), np.uint8)


def test_marks_are_drawn_where_they_belong_at_the_video_scale():
    s = 0.5  # video pixels per camera pixel
    seen = [
        {"id": 3, "x_px": 200.0, "y_px": 200.0, "heading_rad": 0.0, "status": "tracked"},
        {"id": 4, "x_px": 600.0, "y_px": 300.0, "heading_rad": math.pi / 2, "status": "coasting"},
        {"id": 5, "x_px": None, "y_px": None, "heading_rad": None, "status": "lost"},
    ]
    img = draw_overlay(
        blank(),
        s,
        seen,
        np.array([[400.0, 100.0], [np.nan, np.nan]]),
        (700.0, 80.0),
        "t = 1",
        virtual_px=np.array([[100.0, 400.0]]),
    )
    assert has(img, ORANGE, 340, 30, 360, 50, tol=10)  # the anchor's cross at (350, 40)
    assert has(img, CYAN, 40, 190, 60, 210)  # a virtual agent's ring round (50, 200)
    assert has(img, MAGENTA, 198, 48, 203, 53, tol=5)  # the true position (200, 50), a dot
    assert has(img, GREEN, 100, 90, 130, 110)  # robot 3 tracked, ring round (100, 100)
    # the ring's radius is 10 video pixels here, the heading line twice that
    assert has(img, GREEN, 113, 99, 119, 102)  # its heading line to the right (0 rad)
    assert has(img, GREY, 290, 140, 310, 160)  # robot 4 coasting, grey, round (300, 150)
    assert has(img, GREY, 298, 163, 302, 169)  # heading +pi/2 in image coordinates: down
    assert not has(img, GREY, 298, 128, 302, 137, tol=10)  # and not up
    assert has(img, WHITE, 8, 5, 60, 22)  # the text line


def test_the_strip_draws_objects_across_the_seam_and_the_anchor():
    w, h = 400, 300
    # straight ahead (0 rad) is the centre column; +pi is the left edge; an object from 3.0 to
    # 3.4 rad runs across the seam: at the left edge and at the right edge
    strip = {"robot": 2, "edges": np.array([[-0.1, 0.1], [3.0, 3.4]]), "anchor": np.array([1.4, 1.7])}
    img = draw_overlay(blank(h, w), 1.0, [], None, None, "", strip)
    y = h - 4
    assert has(img, WHITE, w // 2 - 5, y, w // 2 - 2, y + 1, tol=5)  # the object ahead, left of the red centre line
    assert has(img, (0, 0, 255), w // 2, y, w // 2 + 1, y + 1, tol=5)  # the centre line
    assert has(img, WHITE, 0, y, 3, y + 1, tol=5) and has(img, WHITE, w - 3, y, w, y + 1, tol=5)  # across the seam
    x_anchor = int((math.pi - 1.55) / (2 * math.pi) * w)
    assert has(img, ORANGE, x_anchor - 2, h - STRIP_H + 2, x_anchor + 2, h - STRIP_H + 5, tol=5)
    assert not has(img, ORANGE, x_anchor - 2, y, x_anchor + 2, y + 1, tol=5)  # the anchor channel is its own row
    assert not has(img, WHITE, w // 4, y, w // 4 + 1, y + 1, tol=5)  # nothing at +pi/2 (left)
