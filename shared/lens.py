"""OpenCV's lens model, shared by the simulated camera (which draws through it) and the
administrator's calibration (which undoes it on detected points).

A point's *normalised* coordinates are ``((x_px - cx) / fx, (y_px - cy) / fy)`` for a perfect
pinhole with camera matrix ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``; the lens moves them:

- ``"pinhole"`` (Brown-Conrady, OpenCV's default): coefficients ``(k1, k2, p1, p2, k3)`` in
  OpenCV's order, ``r^2 = x^2 + y^2``, ``x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y +
  p2 (r^2 + 2 x^2)`` and ``y_d`` the same with ``x, y`` and ``p1, p2`` swapped; a negative
  ``k1`` is barrel distortion;
- ``"fisheye"`` (``cv2.fisheye``): coefficients ``(k1, k2, k3, k4)`` on the ray's angle
  ``theta = atan(r)``: ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``,
  ``(x_d, y_d) = (theta_d / r) (x, y)``.
"""

from __future__ import annotations

import numpy as np

from shared.arrays import as_points
from shared.errors import ConfigError

LENS_MODELS: tuple[str, ...] = ("pinhole", "fisheye")


def check_coefficients(model: str, coefficients: object) -> np.ndarray:
    """``coefficients`` as the float64 vector OpenCV takes for ``model`` (pinhole: up to five,
    padded with zeros; fisheye: exactly four); ``ConfigError`` otherwise."""
    if model not in LENS_MODELS:
        raise ConfigError(f"lens model {model!r}: must be one of {', '.join(map(repr, LENS_MODELS))}")
    c = np.asarray(coefficients, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(c)):
        raise ConfigError(f"lens coefficients {c.tolist()}: must be finite")
    if model == "fisheye":
        if c.shape[0] != 4:
            raise ConfigError(f"fisheye lens: four coefficients (k1, k2, k3, k4), got {c.shape[0]}")
        return c
    if c.shape[0] > 5:
        raise ConfigError(f"pinhole lens: at most five coefficients (k1, k2, p1, p2, k3), got {c.shape[0]}")
    return np.concatenate([c, np.zeros(5 - c.shape[0])])


def distort_normalised(xy: object, model: str, coefficients: object) -> np.ndarray:
    """``(N, 2)`` normalised points of a perfect pinhole to ``(N, 2)`` normalised points
    through the lens (the model in the module's docstring)."""
    p = as_points("xy", xy)
    c = check_coefficients(model, coefficients)
    x, y = p[:, 0], p[:, 1]
    r2 = x * x + y * y
    if model == "fisheye":
        r = np.sqrt(r2)
        theta = np.arctan(r)
        t2 = theta * theta
        theta_d = theta * (1 + t2 * (c[0] + t2 * (c[1] + t2 * (c[2] + t2 * c[3]))))
        # at the axis theta_d / r tends to 1
        scale = np.where(r > 1e-12, theta_d / np.where(r > 1e-12, r, 1.0), 1.0)
        return np.stack([x * scale, y * scale], axis=1)
    k1, k2, p1, p2, k3 = c
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=1)


class LensModel:
    """One calibrated lens: the ``(3, 3)`` ``camera_matrix`` (px), the ``model`` and its
    ``coefficients``, checked once, for the many small calls a frame makes."""

    def __init__(self, camera_matrix: object, model: str, coefficients: object) -> None:
        k = np.asarray(camera_matrix, dtype=np.float64)
        if k.shape != (3, 3) or not np.all(np.isfinite(k)) or not (k[0, 0] > 0 and k[1, 1] > 0):
            raise ConfigError("lens: the camera matrix must be a finite 3 x 3 matrix with positive focal lengths")
        self.camera_matrix, self.model = k, model
        self.coefficients = check_coefficients(model, coefficients)
        self._eye = np.eye(3)
        self._criteria = None

    def undistort(
        self, points_px: np.ndarray, rotation: np.ndarray | None = None, new_camera_matrix: np.ndarray | None = None
    ) -> np.ndarray:
        """``(N, 2)`` float64 pixels seen through the lens to pixels of the perfect pinhole
        ``new_camera_matrix`` (default: the lens's own), turned by the ``(3, 3)`` ``rotation``
        first when given (OpenCV's ``undistortPoints`` and ``fisheye.undistortPoints``,
        iterated to well under 0.001 px for distortions of a few per cent)."""
        import cv2

        if points_px.shape[0] == 0:
            return np.zeros((0, 2))
        if self._criteria is None:
            self._criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-12)
        p = points_px.reshape(-1, 1, 2)
        k = self.camera_matrix
        r = self._eye if rotation is None else rotation
        new_k = k if new_camera_matrix is None else new_camera_matrix
        if self.model == "fisheye":
            out = cv2.fisheye.undistortPoints(p, k, self.coefficients, R=r, P=new_k, criteria=self._criteria)
        else:
            out = cv2.undistortPoints(p, k, self.coefficients, R=r, P=new_k, criteria=self._criteria)
        return out.reshape(-1, 2).astype(np.float64, copy=False)

    def distort(self, points_px: np.ndarray) -> np.ndarray:
        """``(N, 2)`` pixels of the perfect pinhole to where the lens images them (the
        inverse of :meth:`undistort` without a rotation)."""
        k = self.camera_matrix
        x = (points_px[:, 0] - k[0, 2]) / k[0, 0]
        y = (points_px[:, 1] - k[1, 2]) / k[1, 1]
        d = distort_normalised(np.stack([x, y], axis=1), self.model, self.coefficients)
        # skew k[0, 1] is zero for every camera here, but honour it as OpenCV does
        return np.stack([k[0, 0] * d[:, 0] + k[0, 1] * d[:, 1] + k[0, 2], k[1, 1] * d[:, 1] + k[1, 2]], axis=1)


def undistort_px(
    points_px: object,
    camera_matrix: object,
    model: str,
    coefficients: object,
    rotation: object | None = None,
    new_camera_matrix: object | None = None,
) -> np.ndarray:
    """:meth:`LensModel.undistort` for one call: ``(N, 2)`` pixels seen to pixels of the
    perfect pinhole."""
    r = None if rotation is None else np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    nk = None if new_camera_matrix is None else np.asarray(new_camera_matrix, dtype=np.float64).reshape(3, 3)
    return LensModel(camera_matrix, model, coefficients).undistort(as_points("points_px", points_px), r, nk)


def distort_px(points_px: object, camera_matrix: object, model: str, coefficients: object) -> np.ndarray:
    """:meth:`LensModel.distort` for one call."""
    return LensModel(camera_matrix, model, coefficients).distort(as_points("points_px", points_px))
