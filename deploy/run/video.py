"""The run's overhead video: the simulated camera's frames with what the loop knew drawn on top.

Each video frame is a cheap preview of the raw RG10 mosaic (one colour pixel per Bayer quad,
so half the camera's size, then scaled), brightened by a fixed gamma so the dark floor and the
bright LEDs both show, and overlays: every robot vision sees (its id, a ring at its position,
a line along its heading; coasting robots dashed grey), the true position from the world as a
small dot (the distance between dot and ring is the vision error), the anchor, the frame's
scene time and P, M, and optionally one robot's binary panorama as a strip along the bottom
(left edge = straight behind on its left, centre = straight ahead; objects white, the anchor
channel orange).

Written by :class:`VideoWriter` with OpenCV's MJPG codec in an AVI container, which
opencv-python-headless writes on every platform without external codecs. The file's frame rate
follows the frames' own times: OpenCV needs a rate before the first frame, so the writer opens
at a nominal one and, on closing, rewrites the AVI header's rate (:func:`set_avi_rate`) to the
rate the frames were recorded at (frames per second of their times), so the video plays the
scene at its pace whether the loop kept up or skipped frames.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import cv2
import numpy as np

from shared.errors import HardwareError, InputError

STRIP_H = 28


def gamma_lut(bit_depth: int = 10, gamma: float = 0.45, gain: float = 1.0) -> np.ndarray:
    """``(2**bit_depth,)`` uint8 lookup table: ``255 * (gain * v / top) ** gamma``."""
    top = 2**bit_depth - 1
    v = np.arange(top + 1, dtype=np.float64) / top
    return np.clip(255.0 * np.power(np.clip(gain * v, 0.0, 1.0), gamma), 0, 255).astype(np.uint8)


def preview(raw: np.ndarray, lut: np.ndarray, scale: float) -> np.ndarray:
    """``(H*scale, W*scale, 3)`` uint8 BGR image of an ``(H, W)`` RGGB mosaic: one pixel per
    Bayer quad (R, mean of the two G, B), through ``lut``, then resized by ``scale * 2``."""
    r = raw[0::2, 0::2]
    g = ((raw[0::2, 1::2].astype(np.uint32) + raw[1::2, 0::2]) >> 1).astype(raw.dtype)
    b = raw[1::2, 1::2]
    top = lut.shape[0] - 1
    bgr = np.stack([lut[np.minimum(b, top)], lut[np.minimum(g, top)], lut[np.minimum(r, top)]], axis=2)
    factor = 2.0 * scale
    if abs(factor - 1.0) > 1e-9:
        h, w = bgr.shape[:2]
        bgr = cv2.resize(
            bgr, (max(2, int(round(w * factor))), max(2, int(round(h * factor)))), interpolation=cv2.INTER_AREA
        )
    return np.ascontiguousarray(bgr)


def _angle_x(phi: np.ndarray | float, width: int) -> np.ndarray:
    """Strip column of bearing ``phi`` (rad, CCW, 0 ahead): +pi at the left edge, 0 centre."""
    return (math.pi - np.asarray(phi, dtype=np.float64)) / (2 * math.pi) * width


def draw_overlay(
    img: np.ndarray,
    scale_px: float,
    seen: list[dict],
    true_px: np.ndarray | None,
    anchor_px: tuple[float, float] | None,
    text: str,
    strip: dict | None = None,
    virtual_px: np.ndarray | None = None,
) -> np.ndarray:
    """Draw on ``img`` (BGR, modified and returned). ``scale_px``: video pixels per camera
    pixel; ``seen``: ``{"id", "x_px", "y_px", "heading_rad", "status"}`` in camera pixels and
    image headings; ``true_px``: ``(N, 2)`` camera pixels of the true positions; ``strip``:
    ``{"robot", "edges" (K, 2), "anchor" (2,) or None}`` for the panorama strip;
    ``virtual_px``: ``(M, 2)`` camera pixels of virtual agents (mixed reality), drawn as discs."""
    s = scale_px
    radius = max(3, int(round(15.5 * s * 1.25)))
    if anchor_px is not None:
        ax, ay = int(round(anchor_px[0] * s)), int(round(anchor_px[1] * s))
        cv2.drawMarker(img, (ax, ay), (0, 140, 255), cv2.MARKER_CROSS, max(8, radius), 1)
    if virtual_px is not None:
        body = max(2, int(round(15.5 * s)))
        for x, y in np.asarray(virtual_px).reshape(-1, 2):
            if np.isfinite(x) and np.isfinite(y):
                cv2.circle(img, (int(round(x * s)), int(round(y * s))), body, (255, 200, 0), 1, cv2.LINE_AA)
    if true_px is not None:
        for x, y in np.asarray(true_px).reshape(-1, 2):
            if np.isfinite(x) and np.isfinite(y):
                cv2.circle(img, (int(round(x * s)), int(round(y * s))), 2, (255, 0, 255), -1)
    for r in seen:
        if r.get("x_px") is None:
            continue
        x, y, h = r["x_px"] * s, r["y_px"] * s, r["heading_rad"]
        tracked = r["status"] == "tracked"
        colour = (80, 255, 80) if tracked else (160, 160, 160)
        c = (int(round(x)), int(round(y)))
        cv2.circle(img, c, radius, colour, 1, cv2.LINE_AA)
        tip = (int(round(x + 2.0 * radius * math.cos(h))), int(round(y + 2.0 * radius * math.sin(h))))
        cv2.line(img, c, tip, colour, 1, cv2.LINE_AA)
        cv2.putText(
            img,
            str(r["id"]),
            (c[0] + radius + 2, c[1] - radius),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            colour,
            1,
            cv2.LINE_AA,
        )
    cv2.putText(img, text, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    if strip is not None:
        h, w = img.shape[:2]
        y0 = h - STRIP_H
        img[y0:, :] = (30, 30, 30)
        for rise, fall in np.asarray(strip["edges"]).reshape(-1, 2):
            # an object across the seam (fall > pi) is drawn in two pieces
            for a, b in (
                ((rise, min(fall, math.pi)), (-math.pi, fall - 2 * math.pi)) if fall > math.pi else ((rise, fall),)
            ):
                if b <= a:
                    continue
                x1, x0 = _angle_x(a, w), _angle_x(b, w)
                cv2.rectangle(img, (int(x0), y0 + 8), (int(math.ceil(x1)), h - 1), (255, 255, 255), -1)
        anc = strip.get("anchor")
        if anc is not None:
            rise, fall = anc
            for a, b in (
                ((rise, min(fall, math.pi)), (-math.pi, fall - 2 * math.pi)) if fall > math.pi else ((rise, fall),)
            ):
                if b > a:
                    cv2.rectangle(
                        img, (int(_angle_x(b, w)), y0 + 1), (int(math.ceil(_angle_x(a, w))), y0 + 6), (0, 140, 255), -1
                    )
        cv2.line(img, (w // 2, y0), (w // 2, h - 1), (0, 0, 255), 1)
        cv2.putText(
            img, f"robot {strip['robot']}", (4, y0 - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA
        )
    return img


def set_avi_rate(path: str | Path, fps: float) -> None:
    """Rewrite an AVI's frame rate in place (the main header's microseconds per frame, the
    first video stream's ``dwRate / dwScale``); frames and index are untouched. Raises
    ``InputError`` for a file that is not an AVI with a video stream."""
    if not (math.isfinite(fps) and fps > 0):
        raise InputError(f"video {path}: frame rate {fps!r} is not a positive number")
    with open(path, "r+b") as fh:
        head = fh.read(1 << 16)  # the header lists come first and are a few kB
        if head[:4] != b"RIFF" or head[8:12] != b"AVI ":
            raise InputError(f"video {path}: not an AVI file")
        avih, strh = _avi_header_chunks(head)
        if avih is None or strh is None:
            raise InputError(f"video {path}: no main header or video stream header")
        scale = 1000
        fh.seek(avih)
        fh.write(struct.pack("<I", int(round(1e6 / fps))))
        fh.seek(strh + 20)  # dwScale, dwRate follow fccType, fccHandler, dwFlags, wPriority, wLanguage, dwInitialFrames
        fh.write(struct.pack("<II", scale, max(1, int(round(fps * scale)))))


def _avi_header_chunks(data: bytes) -> tuple[int | None, int | None]:
    """Offsets of the ``avih`` chunk's data and of the first ``vids`` ``strh`` chunk's data
    inside ``hdrl`` (``None`` when missing)."""
    avih = strh = None

    def walk(start: int, end: int) -> None:
        nonlocal avih, strh
        pos = start
        while pos + 8 <= end:
            tag, size = data[pos : pos + 4], struct.unpack_from("<I", data, pos + 4)[0]
            body = pos + 8
            if tag == b"LIST" and data[body : body + 4] in (b"hdrl", b"strl"):
                walk(body + 4, min(end, body + size))
            elif tag == b"avih" and avih is None:
                avih = body
            elif tag == b"strh" and strh is None and data[body : body + 4] == b"vids":
                strh = body
            pos = body + size + (size & 1)  # chunks are padded to even sizes

    walk(12, len(data))
    return avih, strh


class VideoWriter:
    """An MJPG AVI; raises ``HardwareError`` if OpenCV cannot open it. Frames must all have
    the size of the first. ``fps`` is the rate the file opens at; frames written with their
    times (``write(img, t_s)``) set the rate on closing to theirs: ``(frames - 1)`` over the
    span of their times (``fps`` stays when fewer than two frames or no span). ``rate`` is
    the rate the file was closed with."""

    def __init__(self, path: str | Path, fps: float) -> None:
        self.path, self.fps = Path(path), float(fps)
        self._w = None
        self.frames = 0
        self.rate: float | None = None
        self._t: list[float] = []  # first and last frame time (s), when given

    def measured_fps(self) -> float | None:
        """Frames per second of the frame times given, or ``None`` (fewer than two, no span)."""
        if len(self._t) < 2 or self.frames < 2 or self._t[1] <= self._t[0]:
            return None
        return (self.frames - 1) / (self._t[1] - self._t[0])

    def write(self, img: np.ndarray, t_s: float | None = None) -> None:
        if self._w is None:
            h, w = img.shape[:2]
            self._w = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"MJPG"), self.fps, (w, h))
            if not self._w.isOpened():
                self._w = None
                raise HardwareError(f"video {self.path}: OpenCV cannot write MJPG AVI here")
        self._w.write(img)
        self.frames += 1
        if t_s is not None:
            self._t = [float(t_s)] if not self._t else [self._t[0], float(t_s)]

    def close(self) -> None:
        if self._w is not None:
            self._w.release()
            self._w = None
            measured = self.measured_fps()
            self.rate = self.fps if measured is None else measured
            if measured is not None and abs(measured - self.fps) > 1e-6 * self.fps:
                set_avi_rate(self.path, measured)

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
