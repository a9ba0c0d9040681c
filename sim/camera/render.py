"""Render Sphero BOLTs as the overhead camera sees them, down to the raw Bayer RG10 mosaic.

Image conventions (shared with the administrator): ``x_px`` is the column, ``y_px`` the row,
pixel centres at integers, ``(0, 0)`` the centre of the top-left pixel; headings are measured in
the image, ``atan2(dy, dx)`` with x to the right and y *downward* (so +pi/2 points down the
image). A robot's ``(x_px, y_px)`` is where the point of the floor under its centre images (a
floor mark there would appear at that pixel): the lights, higher up, image further from the
optical axis. The mosaic is RGGB: ``R`` at (even row, even column), ``B`` at (odd, odd).

The pipeline follows the light: the robot's internal emitters (two LEDs, 32 matrix dots)
sampled on a supersampled grid and area-averaged (a pixel integrates its area), diffused by the
shell; the shell's glow lit by its own and its neighbours' LEDs; motion over the shutter time;
the lens's point spread function (core plus halo); vignetting; the colour filter array with
crosstalk and an imperfect white balance; pixel gain non-uniformity; shot and read noise from
the electron counts; clipping at the full well and at the 10-bit range; quantisation.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

from shared.compile import compiled
from shared.errors import InputError
from shared.palette import PaletteConfig
from sim.camera.config import REFERENCE_GAIN_DB, REFERENCE_SHUTTER_S, RenderConfig
from sim.camera.kernels import MATRIX_SIZE  # the BOLT's 8 x 8 LED matrix (plain Python module)
from sim.camera.lens import apply_lens

SUPERSAMPLE = 4
_POSE_KEYS = {"id", "x_px", "y_px", "heading_rad", "vx_px_s", "vy_px_s", "pitch_rad"}


@dataclass(frozen=True, eq=False)
class Lights:
    """What a robot's lights actually show, as its BOLT was told (the emulated BOLT records it).

    ``front_rgb``, ``back_rgb``: LED commands (0..255 per channel); ``matrix``: ``(8, 8, 3)``
    uint8 commands of the 8x8 matrix indexed ``[y, x]`` in the BOLT's matrix coordinates, row
    ``y = 0`` at the front edge and ``y = 7`` at the back (so the identity pattern's rows 4..7
    are the back half), column ``x`` across the heading. A robot whose worker never set its
    LEDs is dark, and the camera sees it dark.
    """

    front_rgb: tuple[int, int, int]
    back_rgb: tuple[int, int, int]
    matrix: np.ndarray

    def __post_init__(self) -> None:
        m = np.asarray(self.matrix)
        if m.shape != (MATRIX_SIZE, MATRIX_SIZE, 3):
            raise InputError(f"lights.matrix: expected shape (8, 8, 3), got {m.shape}")
        for name in ("front_rgb", "back_rgb"):
            rgb = getattr(self, name)
            if len(rgb) != 3 or any(not 0 <= int(c) <= 255 for c in rgb):
                raise InputError(f"lights.{name} = {rgb!r}: expected three values 0..255")


@dataclass(frozen=True)
class RobotPose:
    """Where a robot is at mid-exposure: the image of its ground point, its heading in the
    image (see the module's conventions).

    ``vx_px_s, vy_px_s``: its velocity (blurs it over the shutter time); ``pitch_rad``: nose-up
    tilt of its internals when it accelerates or rolls, which shifts the lights backwards.
    ``lights``: what its LEDs and matrix show; ``None`` draws its palette pattern (the
    renderer's ``palette``, identity ``id``), as a robot configured correctly shows it.
    """

    id: int
    x_px: float
    y_px: float
    heading_rad: float
    vx_px_s: float = 0.0
    vy_px_s: float = 0.0
    pitch_rad: float = 0.0
    lights: Lights | None = None

    def to_json(self) -> dict:
        out = {
            "id": self.id,
            "x_px": self.x_px,
            "y_px": self.y_px,
            "heading_rad": self.heading_rad,
            "vx_px_s": self.vx_px_s,
            "vy_px_s": self.vy_px_s,
            "pitch_rad": self.pitch_rad,
        }
        if self.lights is not None:
            out["lights"] = {
                "front_rgb": list(self.lights.front_rgb),
                "back_rgb": list(self.lights.back_rgb),
                "matrix": np.asarray(self.lights.matrix).tolist(),
            }
        return out


def poses_from_json(data: object) -> list[RobotPose]:
    """Poses from a JSON list of ``{"id", "x_px", "y_px", "heading_rad"}`` (plus the optional
    ``vx_px_s``, ``vy_px_s``, ``pitch_rad``); ``InputError`` names the first bad entry."""
    if not isinstance(data, list):
        raise InputError("poses: expected a JSON list of objects")
    out: list[RobotPose] = []
    seen: set[int] = set()
    for i, item in enumerate(data):
        if not isinstance(item, dict):
            raise InputError(f"poses[{i}]: expected an object, got {item!r:.60}")
        unknown = sorted(set(item) - _POSE_KEYS)
        if unknown:
            raise InputError(f"poses[{i}]: unknown key {unknown[0]!r} (known: {', '.join(sorted(_POSE_KEYS))})")
        for key in ("id", "x_px", "y_px", "heading_rad"):
            if key not in item:
                raise InputError(f"poses[{i}]: missing {key!r}")
        ident = item["id"]
        if isinstance(ident, bool) or not isinstance(ident, int) or ident < 0:
            raise InputError(f"poses[{i}].id = {ident!r}: expected an integer >= 0")
        if ident in seen:
            raise InputError(f"poses[{i}].id = {ident}: duplicate id")
        seen.add(ident)
        values = {}
        for key in ("x_px", "y_px", "heading_rad", "vx_px_s", "vy_px_s", "pitch_rad"):
            if key not in item:
                continue
            v = item[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InputError(f"poses[{i}].{key} = {v!r}: expected a finite number")
            values[key] = float(v)
        if abs(values.get("pitch_rad", 0.0)) > 0.5 * math.pi:
            raise InputError(f"poses[{i}].pitch_rad = {values['pitch_rad']!r}: must be within +-pi/2")
        out.append(RobotPose(id=ident, **values))
    return out


def _gain(db: float) -> float:
    return 10.0 ** (db / 20.0)


def _gaussian_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    import cv2

    if sigma <= 1e-3:
        return img
    return cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_CONSTANT)


def _motion_kernel(dx: float, dy: float) -> np.ndarray | None:
    """A normalised line kernel for a displacement ``(dx, dy)`` px over the exposure."""
    length = math.hypot(dx, dy)
    if length < 0.05:
        return None
    half = int(math.ceil(length / 2)) + 1
    size = 2 * half + 1
    k = np.zeros((size, size), np.float32)
    steps = max(8, int(length * 8))
    for t in (np.arange(steps) + 0.5) / steps - 0.5:
        x, y = half + t * dx, half + t * dy
        x0, y0 = int(math.floor(x)), int(math.floor(y))
        fx, fy = x - x0, y - y0
        k[y0, x0] += (1 - fx) * (1 - fy)
        k[y0, x0 + 1] += fx * (1 - fy)
        k[y0 + 1, x0] += (1 - fx) * fy
        k[y0 + 1, x0 + 1] += fx * fy
    return k / k.sum()


def _source_rows(sources: Sequence[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """``(K, 5)`` float64 rows ``(x, y, r, g, b)`` of light sources ``(position, power)``."""
    rows = np.zeros((len(sources), 5), np.float64)
    for q, (pos, power) in enumerate(sources):
        rows[q, :2] = pos
        rows[q, 2:] = power
    return rows


@dataclass(frozen=True)
class _RobotLook:
    """One robot's fixed manufacturing differences (drawn once, never seen by vision)."""

    front_gain: np.ndarray  # (3,) multiplies the front LED's emitters
    back_gain: np.ndarray
    matrix_gain: np.ndarray
    front_offset: np.ndarray  # (2,) (along, across) the heading, px
    back_offset: np.ndarray
    # (3, 3, 3): the front LED's, the back LED's and the matrix's emitted RGB per commanded
    # RGB (appearance.led_mixing with this robot's spread); None: the nominal LED
    mixing: np.ndarray | None = None

    def emitted(self, which: int, rgb) -> np.ndarray:
        """``(3,)`` float32 emitter drive (fractions of full) of LED ``which`` (0 front, 1
        back) commanded ``rgb`` (0..255)."""
        if self.mixing is None:
            return np.asarray(rgb, np.float32) / np.float32(255.0)
        return (self.mixing[which] @ (np.asarray(rgb, np.float64) / 255.0)).astype(np.float32)

    def emitted_matrix(self, matrix: np.ndarray) -> np.ndarray:
        """``(8, 8, 3)`` float32 emitter drive of the matrix commanded ``matrix`` (fractions)."""
        if self.mixing is None:
            return matrix
        return np.ascontiguousarray(matrix @ self.mixing[2].T.astype(np.float32), np.float32)


class Renderer:
    """Renders frames of robots for one camera and scene.

    ``cfg``: the camera, optics, robots' look and floor; ``palette``: the identity patterns.
    The camera's fixed patterns (pixel gains, white-balance error) and the floor come from
    ``cfg.scene.scene_seed``; each frame's noise from the generator passed to
    :meth:`render_raw`, so a frame is a deterministic function of (configuration, poses, seed).
    """

    def __init__(self, cfg: RenderConfig | None = None, palette: PaletteConfig | None = None) -> None:
        self.cfg = cfg or RenderConfig()
        self.palette = palette or PaletteConfig()
        s = self.cfg.sensor
        self.shape = (s.height_px, s.width_px)
        rng = np.random.default_rng([self.cfg.scene.scene_seed, 0xCA3E7A])
        wb_err = self.cfg.optics.white_balance_error
        self.wb = (1.0 + rng.uniform(-wb_err, wb_err, 3)).astype(np.float32)
        self._prnu = None if s.prnu == 0 else (1.0 + s.prnu * rng.standard_normal(self.shape, dtype=np.float32))
        self._floor_rng_seed = int(rng.integers(0, 2**62))
        # hot pixels: a few sites with a large dark signal, the same in every frame
        self._hot = None
        if s.hot_pixels:
            self._hot = (
                rng.integers(0, self.shape[0], s.hot_pixels),
                rng.integers(0, self.shape[1], s.hot_pixels),
                rng.uniform(0.2, 1.0, s.hot_pixels).astype(np.float32) * (2**s.bit_depth - 1),
            )
        self._floor: np.ndarray | None = None
        self._floor_level: np.ndarray | None = None
        self._looks: dict[int, _RobotLook] = {}
        self._cfa_index = np.array([[0, 1], [1, 2]])  # RGGB
        m = np.asarray(self.cfg.optics.crosstalk, np.float32) * self.wb[:, None]
        self._response = m  # (filter, emitter)

    # ----------------------------------------------------------------- fixed parts
    @property
    def exposure_scale(self) -> float:
        """DN at the configured exposure per DN at the reference exposure."""
        e = self.cfg.exposure
        return (e.shutter_s / REFERENCE_SHUTTER_S) * _gain(e.gain_db) / _gain(REFERENCE_GAIN_DB)

    def vignetting(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """Relative illumination at pixel coordinates: 1 at the centre, ``1 - vignetting`` in
        the corners, with the cos^4-like shape ``(1 + a rho^2)^-2``."""
        h, w = self.shape
        cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
        rho2 = ((xs - cx) ** 2 + (ys - cy) ** 2) / (cx * cx + cy * cy)
        return (1.0 + self._vignetting_a * rho2) ** -2

    @property
    def _vignetting_a(self) -> float:
        return (1.0 / math.sqrt(1.0 - self.cfg.optics.vignetting)) - 1.0

    def _cfa_filters(self, x0: int, y0: int, h: int, w: int) -> np.ndarray:
        """``(h, w)`` int: each pixel's filter (a row of :attr:`_response`)."""
        rows = (np.arange(y0, y0 + h) % 2)[:, None]
        cols = (np.arange(x0, x0 + w) % 2)[None, :]
        return self._cfa_index[rows, cols]

    def _cfa_response(self, x0: int, y0: int, h: int, w: int) -> np.ndarray:
        """``(h, w, 3)``: each pixel's response to the three emitters (its filter's row)."""
        return self._response[self._cfa_filters(x0, y0, h, w)]

    def floor_signal(self) -> np.ndarray:
        """``(H, W)`` float32 mean signal of the empty floor, DN at the reference exposure."""
        if self._floor is None:
            import cv2

            sc = self.cfg.scene
            h, w = self.shape
            rng = np.random.default_rng(self._floor_rng_seed)
            gh = max(2, int(math.ceil(h / sc.floor_texture_scale_px)) + 1)
            gw = max(2, int(math.ceil(w / sc.floor_texture_scale_px)) + 1)
            coarse = rng.standard_normal((gh, gw)).astype(np.float32)
            texture = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
            texture = 1.0 + sc.floor_texture * texture / max(1e-6, float(coarse.std()))
            self._floor_level = (sc.floor_dn * np.clip(texture, 0.0, None)).astype(np.float32)
            # a row and a column of coordinates broadcast to the same numbers as a full grid
            xs = np.arange(w, dtype=np.float32)[None, :]
            ys = np.arange(h, dtype=np.float32)[:, None]
            # a grey floor through the filters: each filter's response summed once, not per pixel
            grey = self._response.sum(axis=-1)[self._cfa_filters(0, 0, h, w)]
            self._floor = (self._floor_level * grey * self.vignetting(xs, ys)).astype(np.float32)
        return self._floor

    def _look(self, ident: int) -> _RobotLook:
        look = self._looks.get(ident)
        if look is None:
            a = self.cfg.appearance
            rng = np.random.default_rng([a.variation_seed, ident, 0x1ED])

            def gains() -> np.ndarray:
                overall = 1.0 + a.brightness_jitter * rng.uniform(-1, 1)
                return (overall * (1.0 + a.colour_jitter * rng.uniform(-1, 1, 3))).astype(np.float32)

            jit = a.position_jitter_r * a.radius_px
            g = (gains(), gains(), gains(), jit * rng.standard_normal(2), jit * rng.standard_normal(2))
            base = np.asarray(a.led_mixing, np.float64)
            mixing = None
            if a.led_mixing_jitter > 0 or not np.array_equal(base, np.eye(3)):
                # drawn after the other differences, so they stay those of a nominal robot
                spread = 1.0 + a.led_mixing_jitter * rng.uniform(-1, 1, (3, 3, 3)) if a.led_mixing_jitter else 1.0
                mixing = np.broadcast_to(base, (3, 3, 3)) * spread
            look = _RobotLook(*g, mixing)
            self._looks[ident] = look
        return look

    # ----------------------------------------------------------------- one robot
    def _pattern(self, pose: RobotPose) -> tuple[tuple, tuple, np.ndarray]:
        """``(front rgb, back rgb, matrix)`` of what the robot shows: LED commands 0..255 and
        the matrix as ``(8, 8, 3)`` float32 fractions of full white, ``[y, x]`` with ``y = 0``
        at the front edge. From ``pose.lights`` when given, else from the palette (the back
        half, rows 4..7, at the palette's white level)."""
        if pose.lights is not None:
            lit = pose.lights
            matrix = np.asarray(lit.matrix, np.float32) / np.float32(255.0)
            return tuple(lit.front_rgb), tuple(lit.back_rgb), matrix
        pat = self.palette.pattern(pose.id)
        matrix = np.zeros((MATRIX_SIZE, MATRIX_SIZE, 3), np.float32)
        # the level as the BOLT takes it (one byte per channel), so a robot drawn from the
        # palette and one drawn from what its BOLT was told look the same
        matrix[MATRIX_SIZE // 2 :] = np.float32(round(255 * pat.matrix_level)) / np.float32(255.0)
        return pat.front_rgb, pat.back_rgb, matrix

    def _geometry(self, pose: RobotPose) -> tuple[np.ndarray, float, np.ndarray, float]:
        """Where the camera sees a robot whose ground point images at ``(x_px, y_px)``:
        ``(shell centre (2,), shell radius, light-pattern centre (2,), light magnification)``.

        A camera at ``camera_height_px`` above the floor (in floor pixels) sees a point at
        height ``z`` pushed away from the principal point by ``H / (H - z)``: the shell's centre
        (height ``R``) and the lights (height ``light_height_r * R``) do not image where the
        robot stands, by up to tens of pixels in the corners. Pitch tilts the lights backwards.
        """
        a, sc = self.cfg.appearance, self.cfg.scene
        r = a.radius_px
        pp = np.asarray(sc.principal_point_px, dtype=np.float64)
        hcam = sc.camera_height_px
        ground = np.array([pose.x_px, pose.y_px])
        u = np.array([math.cos(pose.heading_rad), math.sin(pose.heading_rad)])
        m_shell = hcam / (hcam - r)
        z_light = a.light_height_r * r
        m_light = hcam / (hcam - z_light)
        shell = pp + (ground - pp) * m_shell
        lights_floor = ground - (z_light - r) * math.sin(pose.pitch_rad) * u
        lights = pp + (lights_floor - pp) * m_light
        return shell, r * m_shell, lights, m_light

    def _sources(self, pose: RobotPose) -> list[tuple[np.ndarray, np.ndarray]]:
        """The robot's light sources as (image position (2,) px, total power (3,) DN px^2), for
        the shell glow, the floor spill and the light its neighbours' shells pick up."""
        a = self.cfg.appearance
        look = self._look(pose.id)
        front_rgb, back_rgb, matrix = self._pattern(pose)
        _, _, c, mag = self._geometry(pose)
        r = a.radius_px * mag
        u = np.array([math.cos(pose.heading_rad), math.sin(pose.heading_rad)])
        v = np.array([-u[1], u[0]])
        emit = np.asarray(a.led_emitter_gain, np.float64)
        led_area = math.pi * (a.led_radius_r * r) ** 2
        out = []
        for rgb, gain, off, sign in (
            (front_rgb, look.front_gain, look.front_offset, 1.0),
            (back_rgb, look.back_gain, look.back_offset, -1.0),
        ):
            pos = c + (sign * a.led_offset_r * r + off[0]) * u + off[1] * v
            if look.mixing is None:
                out.append((pos, a.led_dn * led_area * emit * gain * np.asarray(rgb) / 255.0))
            else:
                out.append((pos, a.led_dn * led_area * emit * gain * look.emitted(0 if sign > 0 else 1, rgb)))
        # The matrix as one source at the brightness-weighted centre of its lit dots (the
        # back half's centre, a quarter side behind the centre, for the identity pattern).
        pitch = a.matrix_side_r * r / MATRIX_SIZE
        matrix = look.emitted_matrix(matrix)
        weight = matrix.astype(np.float64).sum(axis=2)
        total = float(weight.sum())
        if total > 0:
            ys, xs = np.mgrid[0:MATRIX_SIZE, 0:MATRIX_SIZE]
            along = float(((MATRIX_SIZE / 2 - (ys + 0.5)) * weight).sum() / total) * pitch
            across = float((((xs + 0.5) - MATRIX_SIZE / 2) * weight).sum() / total) * pitch
            dot_area = (pitch * a.matrix_fill) ** 2
            power = a.matrix_dot_dn * dot_area * matrix.astype(np.float64).sum(axis=(0, 1))
            out.append((c + along * u + across * v, power * emit * look.matrix_gain))
        return out

    def _internal(self, pose: RobotPose, x0: int, y0: int, h: int, w: int) -> np.ndarray:
        """``(h, w, 3)`` sharp internal emission (LEDs and matrix), area-averaged per pixel."""
        a = self.cfg.appearance
        look = self._look(pose.id)
        front_rgb, back_rgb, matrix = self._pattern(pose)
        _, _, c, mag = self._geometry(pose)
        r = a.radius_px * mag
        emit = np.asarray(a.led_emitter_gain, np.float32)
        leds = np.empty((2, 5), np.float32)
        for q, (rgb, gain, off, sign) in enumerate(
            ((front_rgb, look.front_gain, look.front_offset, 1.0), (back_rgb, look.back_gain, look.back_offset, -1.0))
        ):
            leds[q, 0] = sign * a.led_offset_r * r + off[0]
            leds[q, 1] = off[1]
            if look.mixing is None:
                leds[q, 2:] = a.led_dn * emit * gain * np.asarray(rgb, np.float32) / 255.0
            else:
                leds[q, 2:] = a.led_dn * emit * gain * look.emitted(q, rgb)
        # Matrix dots: row y = 0 at the front edge, y = 7 at the back; column x across the
        # heading. Each dot lights ``matrix_fill`` of its pitch per axis.
        dot_scale = (np.float32(a.matrix_dot_dn) * emit * look.matrix_gain).astype(np.float32)
        out = np.empty((h, w, 3), np.float32)
        compiled("sim.camera.kernels").internal_emission(
            x0,
            y0,
            SUPERSAMPLE,
            float(c[0]),
            float(c[1]),
            math.cos(pose.heading_rad),
            math.sin(pose.heading_rad),
            float((a.led_radius_r * r) ** 2),
            leds,
            float(a.matrix_side_r * r / MATRIX_SIZE),
            a.matrix_fill / 2.0,
            np.ascontiguousarray(look.emitted_matrix(matrix), np.float32),
            dot_scale,
            out,
        )
        return out

    def _robot(
        self,
        pose: RobotPose,
        neighbour_sources: Sequence[tuple[np.ndarray, np.ndarray]],
        own_sources: Sequence[tuple[np.ndarray, np.ndarray]],
    ) -> tuple[int, int, np.ndarray] | None:
        """The robot's contribution over the floor: ``(x0, y0, (h, w, 3) DN)`` or ``None``
        when it lies wholly outside the image."""
        cfg = self.cfg
        a, o = cfg.appearance, cfg.optics
        shell_c, shell_r, light_c, _ = self._geometry(pose)
        r = a.radius_px
        mx = pose.vx_px_s * cfg.exposure.shutter_s
        my = pose.vy_px_s * cfg.exposure.shutter_s
        spill_reach = 3.0 * a.spill_length_r * r if a.spill_fraction > 0 else 0.0
        margin = max(3.0 * max(o.halo_sigma_px if o.halo_fraction > 0 else 0.0, o.blur_sigma_px, 1.0), spill_reach - r)
        half = int(math.ceil(shell_r + margin + 0.5 * math.hypot(mx, my) + abs(shell_c - light_c).max() + 2))
        hh, ww = self.shape
        cx, cy = int(round(shell_c[0])), int(round(shell_c[1]))
        x0, y0 = cx - half, cy - half
        size = 2 * half + 1
        if x0 + size <= 0 or y0 + size <= 0 or x0 >= ww or y0 >= hh:
            return None
        patch = np.zeros((size, size, 3), np.float32)
        # internal lights, diffused by the shell
        ih = int(math.ceil(r * 1.1 + 2))
        ix0, iy0 = int(round(light_c[0])) - ih, int(round(light_c[1])) - ih
        inner = self._internal(pose, ix0, iy0, 2 * ih + 1, 2 * ih + 1)
        inner = _gaussian_blur(inner, a.diffuse_sigma_r * r)
        oy, ox = iy0 - y0, ix0 - x0
        patch[oy : oy + inner.shape[0], ox : ox + inner.shape[1]] += inner
        # the shell: ambient look, a highlight of the room light, and glow from its own and
        # its neighbours' lights (on the shell's window only); outside it, the lights spill
        # onto the floor
        wh = int(math.ceil(shell_r + 1))
        wy0, wx0 = max(0, cy - wh - y0), max(0, cx - wh - x0)
        wy1, wx1 = min(size, cy + wh + 1 - y0), min(size, cx + wh + 1 - x0)
        lam = a.glow_length_r * r
        norm = 1.0 / (2.0 * math.pi * lam * lam)
        lam_s = a.spill_length_r * r
        spill_weight = a.spill_fraction / (2.0 * math.pi * lam_s * lam_s) if a.spill_fraction > 0 else 0.0
        hx, hy = shell_c + np.asarray(a.specular_offset_r) * shell_r
        specular = np.array([hx, hy, max(0.3, a.specular_radius_r * r), a.specular_dn], np.float64)
        compiled("sim.camera.kernels").shell_light(
            x0,
            y0,
            float(shell_c[0]),
            float(shell_c[1]),
            float(shell_r),
            self._floor_patch(x0, y0, size),
            float(a.shell_ambient_dn),
            wx0,
            wx1,
            wy0,
            wy1,
            lam,
            _source_rows(own_sources),
            a.glow_fraction * norm if a.glow_fraction > 0 else 0.0,
            _source_rows(neighbour_sources),
            a.bleed_fraction * norm if a.bleed_fraction > 0 else 0.0,
            specular,
            lam_s,
            spill_weight,
            patch,
        )
        # motion over the exposure, then the lens
        kernel = _motion_kernel(mx, my)
        if kernel is not None:
            import cv2

            patch = cv2.filter2D(patch, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        core = _gaussian_blur(patch, o.blur_sigma_px)
        if o.halo_fraction > 0:
            patch = (1.0 - o.halo_fraction) * core + o.halo_fraction * _gaussian_blur(patch, o.halo_sigma_px)
        else:
            patch = core
        return x0, y0, patch

    def _floor_patch(self, x0: int, y0: int, size: int) -> np.ndarray:
        """The floor's grey level (DN, before filters and vignetting) under a patch,
        edge-replicated outside the image."""
        self.floor_signal()
        floor = self._floor_level
        h, w = self.shape
        ys = np.clip(np.arange(y0, y0 + size), 0, h - 1)
        xs = np.clip(np.arange(x0, x0 + size), 0, w - 1)
        return floor[np.ix_(ys, xs)]

    # ----------------------------------------------------------------- frames
    def render_signal(self, poses: Iterable[RobotPose]) -> np.ndarray:
        """``(H, W)`` float32 noise-free mean signal in DN at the configured exposure, above
        the black level, before clipping: what the pixels would read on average."""
        return self._signal(poses) * np.float32(self.exposure_scale)

    def _signal(self, poses: Iterable[RobotPose]) -> np.ndarray:
        """The mean signal at the reference exposure (see :meth:`render_signal`)."""
        poses = list(poses)
        for p in poses:
            if p.id >= self.palette.capacity:
                raise InputError(f"pose id {p.id}: the palette has only {self.palette.capacity} patterns")

        k = compiled("sim.camera.kernels")
        signal = self.floor_signal().copy()
        sources = [self._sources(p) for p in poses]
        centres = np.array([self._geometry(p)[0] for p in poses]).reshape(-1, 2)
        reach = self.cfg.appearance.radius_px * (2.0 + 6.0 * self.cfg.appearance.glow_length_r)
        for i, pose in enumerate(poses):
            near = np.hypot(*(centres - centres[i]).T) < reach
            near[i] = False
            neighbour_sources = [s for j in np.flatnonzero(near) for s in sources[j]]
            out = self._robot(pose, neighbour_sources, sources[i])
            if out is None:
                continue
            x0, y0, patch = out
            k.add_patch(
                signal,
                np.ascontiguousarray(patch, np.float32),
                x0,
                y0,
                self._response.astype(np.float64),
                self._vignetting_a,
            )
        sc = self.cfg.scene
        return apply_lens(signal, self.cfg.lens, sc.principal_point_px, sc.camera_height_px)

    def render_raw(self, poses: Iterable[RobotPose], rng: np.random.Generator) -> np.ndarray:
        """``(H, W)`` uint16 raw Bayer RGGB mosaic, values in ``[0, 2**bit_depth - 1]``
        (10-bit RG10 by default), the sensor noise drawn from ``rng`` (:func:`noise_codes`)."""
        if not isinstance(rng, np.random.Generator):
            raise InputError("rng: expected a numpy.random.Generator")
        s = self.cfg.sensor
        codes = noise_codes(rng, self.shape) if s.noise_scale > 0 else np.zeros((1, 1), np.uint16)
        signal = self._signal(poses)

        k = compiled("sim.camera.kernels")
        e_per_dn = s.e_per_dn_0db / _gain(self.cfg.exposure.gain_db) * (1023.0 / (2**s.bit_depth - 1))
        out = np.empty(self.shape, np.uint16)
        empty_i = np.zeros(0, np.int64)
        hot_y, hot_x, hot_dn = self._hot if self._hot is not None else (empty_i, empty_i, np.zeros(0, np.float32))
        prnu = self._prnu if self._prnu is not None else np.ones((1, 1), np.float32)
        # Shot noise is Poisson in the electrons; for the counts that matter here (tens of
        # electrons and up) its Gaussian approximation is exact to well under 1 %.
        k.sensor_raw(
            signal,
            float(self.exposure_scale),
            prnu,
            self._prnu is not None,
            codes,
            normal_quantiles(),
            float(s.noise_scale),
            float(e_per_dn),
            float(s.full_well_e),
            float(s.read_noise_e**2),
            float(s.black_level_dn),
            int(2**s.bit_depth - 1),
            hot_y.astype(np.int64),
            hot_x.astype(np.int64),
            hot_dn.astype(np.float32),
            out,
        )
        return out


NOISE_CODES = 1 << 16


@functools.cache
def normal_quantiles() -> np.ndarray:
    """``(65536,)`` float32: the standard normal's quantile at the middle of each of 65536
    equal slices of probability, so a uniform 16-bit code maps to a standard normal.

    The sensor's noise is drawn this way instead of with ``standard_normal``: 16 random bits
    per pixel come from the generator 15x faster than a normal (1.6 ms against 26 ms for a
    1920x1200 frame here), and the table is finer than anything that survives rounding to
    DN (steps of 4e-5 sigma near the mean). Its tails stop at 4.32 sigma, beyond which a
    normal has 1.5e-5 of its mass: no image is told apart by that."""
    inv = NormalDist().inv_cdf
    return np.array([inv((k + 0.5) / NOISE_CODES) for k in range(NOISE_CODES)], np.float32)


def noise_codes(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """``shape`` uint16 uniform codes for :func:`normal_quantiles`, from ``rng``'s bit
    generator (four codes per 64-bit draw): the same seed gives the same frame's noise."""
    size = int(np.prod(shape))
    raw = rng.bit_generator.random_raw((size + 3) // 4)
    return raw.view(np.uint16)[:size].reshape(shape)


def demosaic_bgr8(raw: np.ndarray, bit_depth: int = 10) -> np.ndarray:
    """An 8-bit BGR image from a raw RGGB mosaic, as a camera's own conversion would give."""
    import cv2

    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise InputError(f"raw: expected a (H, W) uint16 mosaic, got {raw.dtype} {raw.shape}")
    # OpenCV names Bayer patterns after the second row's first two pixels: RGGB is "BG".
    bgr16 = cv2.cvtColor(raw, cv2.COLOR_BayerBG2BGR)
    return np.clip(bgr16 >> (bit_depth - 8), 0, 255).astype(np.uint8)
