"""The simulated camera's lens: OpenCV's distortion model (:mod:`shared.lens`) and a roll of the
camera about its optical axis, applied to the rendered frame.

The renderer draws a perfect pinhole looking straight down (focal length ``camera_height_px``,
optical axis through ``scene.principal_point_px``). A real camera is turned a little about its
axis and its lens bends rays: a point the perfect camera images at ``p`` appears at
``K distort(Rz(-roll) K^-1 p)``. :func:`apply_lens` resamples the rendered mean signal
accordingly, once per frame with a map computed once per configuration, so everything the
renderer draws (robots, shells, floor, a calibration target) goes through the same lens, as
light does. The frame is a Bayer mosaic: each of its four colour planes is resampled from its
own samples (bicubic), so colours do not mix.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from shared.config import setting, validate
from shared.errors import ConfigError, InputError
from shared.lens import LENS_MODELS, distort_px, undistort_px


@dataclass(frozen=True)
class LensConfig:
    """The lens and the camera's roll; the defaults are a perfect lens, square to the arena
    (frames exactly as without a lens).

    ``model = "pinhole"`` takes ``k1, k2, k3`` (radial) and ``p1, p2`` (tangential), OpenCV's
    default model (``k1 < 0``: barrel); ``"fisheye"`` takes ``k1 .. k4`` on the ray's angle
    (``cv2.fisheye``), and is never a perfect lens (equidistant, not a pinhole, at zero).
    Barrel distortion of ``d`` (relative, at the image corner) is about ``k1 = -d / r_c^2``
    with ``r_c`` the corner's normalised radius (``r_c^2 = 1.232`` for the default camera:
    ``k1 = -0.00487`` for 0.6 %; ``flock calibrate camera --sim --barrel 0.6`` computes it).
    ``roll_deg``: the camera turned about its optical axis (positive: the scene turns
    counter-clockwise on screen). ``focal_px``: the focal length; 0 takes the scene's
    ``camera_height_px`` (the renderer's pinhole)."""

    model: Literal["pinhole", "fisheye"] = setting("pinhole", choices=LENS_MODELS)
    k1: float = setting(0.0, lo=-1.0, hi=1.0)
    k2: float = setting(0.0, lo=-1.0, hi=1.0)
    k3: float = setting(0.0, lo=-1.0, hi=1.0)
    k4: float = setting(0.0, lo=-1.0, hi=1.0, doc="fisheye only")
    p1: float = setting(0.0, lo=-0.1, hi=0.1, doc="pinhole only")
    p2: float = setting(0.0, lo=-0.1, hi=0.1, doc="pinhole only")
    roll_deg: float = setting(0.0, lo=-45.0, hi=45.0)
    focal_px: float = setting(0.0, lo=0.0, hi=1e6, doc="0: the scene's camera_height_px")

    def __post_init__(self) -> None:
        validate(self, "lens.")
        if self.model == "fisheye" and (self.p1 or self.p2):
            raise ConfigError("lens: a fisheye lens has no tangential terms (p1, p2)")
        if self.model == "pinhole" and self.k4:
            raise ConfigError("lens: k4 is a fisheye coefficient (model = 'fisheye')")

    @property
    def active(self) -> bool:
        """Whether frames change at all."""
        return self.model == "fisheye" or any((self.k1, self.k2, self.k3, self.p1, self.p2, self.roll_deg))

    @property
    def coefficients(self) -> tuple[float, ...]:
        """OpenCV's coefficient vector: ``(k1, k2, p1, p2, k3)`` or ``(k1, k2, k3, k4)``."""
        if self.model == "fisheye":
            return (self.k1, self.k2, self.k3, self.k4)
        return (self.k1, self.k2, self.p1, self.p2, self.k3)


class Lens:
    """One lens on one camera: ``shape`` ``(H, W)`` px, optical axis through
    ``principal_point_px``, focal length ``focal_px`` (the config's, when it gives one)."""

    def __init__(
        self, cfg: LensConfig, shape: tuple[int, int], principal_point_px: tuple[float, float], focal_px: float
    ) -> None:
        self.cfg, self.shape = cfg, (int(shape[0]), int(shape[1]))
        f = cfg.focal_px if cfg.focal_px > 0 else float(focal_px)
        if not f > 0:
            raise ConfigError(f"lens: focal length {f!r} px must be > 0")
        cx, cy = (float(v) for v in principal_point_px)
        self.camera_matrix = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
        a = math.radians(cfg.roll_deg)
        # perfect -> this camera, about the principal point: a positive roll turns the scene
        # counter-clockwise on screen (y down)
        self._to_camera = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])

    def image_of(self, ideal_px: object) -> np.ndarray:
        """``(N, 2)`` pixels of the perfect camera to where this camera images them."""
        k = self.camera_matrix
        p = np.asarray(ideal_px, dtype=np.float64).reshape(-1, 2) - k[:2, 2]
        turned = p @ self._to_camera.T + k[:2, 2]
        return distort_px(turned, k, self.cfg.model, self.cfg.coefficients)

    def ideal_of(self, image_px: object) -> np.ndarray:
        """``(N, 2)`` pixels of this camera to where the perfect camera images the same point."""
        rot = np.eye(3)
        rot[:2, :2] = self._to_camera.T  # camera -> ideal
        return undistort_px(image_px, self.camera_matrix, self.cfg.model, self.cfg.coefficients, rotation=rot)

    @functools.cached_property
    def _plane_maps(self) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
        """Per Bayer plane ``(dx, dy, map_x, map_y)``: for each plane pixel, where in the same
        plane of the perfect frame its light comes from (plane coordinates, float32)."""
        h, w = self.shape
        ys, xs = np.mgrid[0:h, 0:w]
        src = self.ideal_of(np.stack([xs.ravel(), ys.ravel()], axis=1)).reshape(h, w, 2)
        maps = []
        for dy in (0, 1):
            for dx in (0, 1):
                s = src[dy::2, dx::2]
                maps.append(
                    (dx, dy, ((s[..., 0] - dx) / 2).astype(np.float32), ((s[..., 1] - dy) / 2).astype(np.float32))
                )
        return maps

    def apply(self, mosaic: np.ndarray) -> np.ndarray:
        """The ``(H, W)`` float32 mean signal of a Bayer mosaic as seen through this lens (the
        light from beyond the perfect frame's edge is the edge's)."""
        import cv2

        if mosaic.shape != self.shape or mosaic.dtype != np.float32:
            raise InputError(f"lens: expected a {self.shape} float32 mosaic, got {mosaic.dtype} {mosaic.shape}")
        out = np.empty_like(mosaic)
        for dx, dy, mx, my in self._plane_maps:
            plane = np.ascontiguousarray(mosaic[dy::2, dx::2])
            out[dy::2, dx::2] = cv2.remap(plane, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        # bicubic overshoots a little at sharp edges; light is never negative
        np.maximum(out, 0.0, out=out)
        return out


@functools.lru_cache(maxsize=4)
def lens_for(cfg: LensConfig, shape: tuple[int, int], principal_point_px: tuple[float, float], focal_px: float) -> Lens:
    """The :class:`Lens` of one configuration, shared by every renderer that uses it (its map
    takes about a second to compute)."""
    return Lens(cfg, shape, principal_point_px, focal_px)


def apply_lens(
    mosaic: np.ndarray, cfg: LensConfig, principal_point_px: tuple[float, float], focal_px: float
) -> np.ndarray:
    """``mosaic`` through the lens ``cfg`` (itself, untouched, for a perfect lens)."""
    if not cfg.active:
        return mosaic
    shape = (int(mosaic.shape[0]), int(mosaic.shape[1]))
    return lens_for(cfg, shape, tuple(float(v) for v in principal_point_px), float(focal_px)).apply(mosaic)
