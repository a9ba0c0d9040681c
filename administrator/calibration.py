"""Pixel to arena coordinates: a scale and origin, a homography from four floor marks, or the
plane ``flock calibrate camera`` measured, each after undoing the lens when one is calibrated.

Image points are ``(x_px, y_px)``: column, row (y down). Arena points are ``(x_m, y_m)`` in
metres in the arena frame the panoramas use: headings counter-clockwise from +x *seen from
above*. A camera looking down sees the floor with the image's y axis pointing towards the
viewer's "down", so with ``y_up`` (the default) the scale mode flips y. A homography takes
whatever handedness its four arena points define; :attr:`Calibration.mirrored` says whether it
flips orientation relative to the image (it should, for a camera that looks down and does not
mirror its image).

With a lens (``camera_matrix``, ``distortion``), the detected points, not the frames, are
undistorted (OpenCV's model, :mod:`shared.lens`): a few points per frame instead of two
million pixels, so vision's cost stays. A heading is the direction, in the arena, from the
undistorted point to the undistorted point one pixel along the image heading.
"""

from __future__ import annotations

import math

import numpy as np

from administrator.config import CalibrationConfig
from shared.arrays import as_points
from shared.errors import ConfigError, InputError
from shared.lens import LensModel


def homography_from_points(src: object, dst: object) -> np.ndarray:
    """The ``(3, 3)`` homography ``H`` with ``dst ~ H @ [src, 1]`` from four point pairs
    (the direct linear transform, ``H[2, 2] = 1``); ``ConfigError`` for a degenerate set."""
    s = np.asarray(src, dtype=np.float64)
    d = np.asarray(dst, dtype=np.float64)
    if s.shape != (4, 2) or d.shape != (4, 2) or not (np.all(np.isfinite(s)) and np.all(np.isfinite(d))):
        raise ConfigError("calibration: a homography needs four finite (x, y) points on each side")
    for name, pts in (("image_points", s), ("arena_points", d)):
        for i in range(4):
            for j in range(i + 1, 4):
                for k in range(j + 1, 4):
                    a, b, c = pts[i], pts[j], pts[k]
                    area = abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
                    scale = max(np.ptp(pts[:, 0]), np.ptp(pts[:, 1]), 1e-12) ** 2
                    if area < 1e-6 * scale:
                        raise ConfigError(f"calibration.{name}: points {i}, {j}, {k} are collinear")
    a = np.zeros((8, 8))
    rhs = np.zeros(8)
    for i in range(4):
        x, y = s[i]
        u, v = d[i]
        a[2 * i] = [x, y, 1, 0, 0, 0, -u * x, -u * y]
        a[2 * i + 1] = [0, 0, 0, x, y, 1, -v * x, -v * y]
        rhs[2 * i] = u
        rhs[2 * i + 1] = v
    try:
        h = np.linalg.solve(a, rhs)
    except np.linalg.LinAlgError:
        raise ConfigError("calibration: the four point pairs do not define a homography") from None
    return np.append(h, 1.0).reshape(3, 3)


class Calibration:
    """Maps image pixels to arena metres and back, and image headings to arena headings."""

    HEADING_STEP_PX = 1.0

    def __init__(
        self, cfg: CalibrationConfig | None = None, parallax: tuple[tuple[float, float], float] | None = None
    ) -> None:
        """``parallax``: ``(principal_point_px, scale)`` when the robot positions given to
        :meth:`poses_px_to_arena` are lights vision already moved towards that point by
        ``scale`` (``(H - h) / H``, its parallax correction in the image as seen); through a
        lens that correction is redone where it holds, in undistorted pixels about the lens's
        principal point (for a lens bending the corners by a few per cent it differs by under
        a pixel; for a fisheye by several)."""
        self.cfg = cfg or CalibrationConfig()
        c = self.cfg
        self.parallax = None
        if parallax is not None:
            centre, scale = parallax
            if not 0.0 < float(scale) <= 1.0:
                raise ConfigError(f"calibration: parallax scale {scale!r} must be in (0, 1]")
            self.parallax = (np.asarray(centre, dtype=np.float64).reshape(2), float(scale))
        self.lens = LensModel(c.camera_matrix, c.lens_model, c.distortion) if c.camera_matrix else None
        self.camera_matrix = None if self.lens is None else self.lens.camera_matrix
        if c.mode == "scale":
            s = c.metres_per_px
            sy = -s if c.y_up else s
            ox, oy = self.undistort([c.origin_px])[0]
            self.h = np.array([[s, 0.0, -s * ox], [0.0, sy, -sy * oy], [0.0, 0.0, 1.0]])
        elif c.mode == "homography":
            self.h = homography_from_points(self.undistort(c.image_points), c.arena_points)
        else:
            self.h = np.asarray(c.homography, dtype=np.float64)
            if self.h.shape != (3, 3) or not np.all(np.isfinite(self.h)):
                raise ConfigError("calibration.homography: expected a finite 3 x 3 matrix")
        try:
            self.h_inv = np.linalg.inv(self.h)
        except np.linalg.LinAlgError:
            raise ConfigError("calibration: the mapping is not invertible") from None

    @property
    def has_lens(self) -> bool:
        return self.lens is not None

    def undistort(self, points_px: object) -> np.ndarray:
        """``(N, 2)`` pixels as seen to pixels of the lens's perfect pinhole (the same
        points without a lens)."""
        pts = as_points("points_px", points_px)
        return pts if self.lens is None else self.lens.undistort(pts)

    def distort(self, points_px: object) -> np.ndarray:
        """The inverse of :meth:`undistort`."""
        pts = as_points("points_px", points_px)
        return pts if self.lens is None else self.lens.distort(pts)

    @property
    def mirrored(self) -> bool:
        """True when image orientation is reversed in the arena (counter-clockwise in the
        arena is clockwise in the image), judged at the image origin."""
        return float(np.linalg.det(self._jacobian(np.zeros((1, 2)))[0])) < 0

    @staticmethod
    def _apply(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
        w = pts @ h[:2, :2].T + h[:2, 2]
        z = pts @ h[2, :2] + h[2, 2]
        if np.any(np.abs(z) < 1e-12):
            raise InputError("point maps to infinity under the calibration (behind the horizon)")
        return w / z[:, None]

    def px_to_arena(self, points_px: object) -> np.ndarray:
        """``(N, 2)`` image points (px) to ``(N, 2)`` arena points (m)."""
        return self._apply(self.h, self.undistort(points_px))

    def arena_to_px(self, points_m: object) -> np.ndarray:
        """``(N, 2)`` arena points (m) to ``(N, 2)`` image points (px)."""
        return self.distort(self._apply(self.h_inv, as_points("points_m", points_m)))

    def _plane_jacobian(self, pts: np.ndarray) -> np.ndarray:
        """``(N, 2, 2)`` derivative of the plane map (undistorted px to m) at ``pts``."""
        h = self.h
        num = pts @ h[:2, :2].T + h[:2, 2]  # (N, 2)
        z = pts @ h[2, :2] + h[2, 2]  # (N,)
        # d(num/z)/dp = (A z - num g^T) / z^2, A = h[:2,:2], g = h[2,:2]
        a = h[:2, :2][None, :, :] * z[:, None, None]
        b = num[:, :, None] * h[2, :2][None, None, :]
        return (a - b) / (z * z)[:, None, None]

    def _jacobian(self, pts: np.ndarray) -> np.ndarray:
        """``(N, 2, 2)`` derivative of the image-to-arena map at ``pts`` (px): exact without
        a lens, central differences of half a pixel through it."""
        if self.lens is None:
            return self._plane_jacobian(pts)
        d = 0.5
        n = pts.shape[0]
        offsets = np.array([[d, 0.0], [-d, 0.0], [0.0, d], [0.0, -d]])
        m = self.px_to_arena((pts[:, None, :] + offsets[None]).reshape(-1, 2)).reshape(n, 4, 2)
        return np.stack([(m[:, 0] - m[:, 1]) / (2 * d), (m[:, 2] - m[:, 3]) / (2 * d)], axis=2)

    def heading_px_to_arena(self, points_px: object, headings_px: object) -> np.ndarray:
        """``(N,)`` image headings (rad, ``atan2(dy, dx)`` with y down) at ``points_px`` to
        arena headings (rad, counter-clockwise from the arena's +x)."""
        return self.poses_px_to_arena(points_px, headings_px)[1]

    def poses_px_to_arena(self, points_px: object, headings_px: object) -> tuple[np.ndarray, np.ndarray]:
        """``(N, 2)`` robot positions (px, as vision reports them) and their ``(N,)`` image
        headings (rad) to arena points (m) and headings (rad): :meth:`px_to_arena` and
        :meth:`heading_px_to_arena` at once (through a lens, one undistortion of the points and
        of the points a pixel ahead, the parallax redone in undistorted pixels when the
        calibration knows vision's)."""
        pts = as_points("points_px", points_px)
        th = np.asarray(headings_px, dtype=np.float64).reshape(-1)
        if th.shape[0] != pts.shape[0]:
            raise InputError(f"headings_px: expected {pts.shape[0]} values, got {th.shape[0]}")
        u = np.stack([np.cos(th), np.sin(th)], axis=1)
        if self.lens is None:
            v = np.einsum("nij,nj->ni", self._plane_jacobian(pts), u)
            return self._apply(self.h, pts), np.arctan2(v[:, 1], v[:, 0])
        n = pts.shape[0]
        both = np.concatenate([pts, pts + self.HEADING_STEP_PX * u])
        if self.parallax is None:
            und = self.lens.undistort(both)
        else:
            centre, scale = self.parallax
            c = self.lens.camera_matrix[:2, 2]
            und = c + (self.lens.undistort(centre + (both - centre) / scale) - c) * scale
        m = self._apply(self.h, und)
        v = m[n:] - m[:n]
        return m[:n], np.arctan2(v[:, 1], v[:, 0])

    def heading_arena_to_px(self, points_m: object, headings_m: object) -> np.ndarray:
        """The inverse of :meth:`heading_px_to_arena`."""
        pts_px = self.arena_to_px(points_m)
        th = np.asarray(headings_m, dtype=np.float64).reshape(-1)
        jac = np.linalg.inv(self._jacobian(pts_px))
        u = np.stack([np.cos(th), np.sin(th)], axis=1)
        v = np.einsum("nij,nj->ni", jac, u)
        return np.arctan2(v[:, 1], v[:, 0])

    def metres_per_px_at(self, point_px: object) -> float:
        """Local scale (m per px, geometric mean of the two axes) at one image point."""
        jac = self._jacobian(as_points("point_px", [point_px]))[0]
        return math.sqrt(abs(float(np.linalg.det(jac))))
