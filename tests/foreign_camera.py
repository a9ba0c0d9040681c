"""A camera the project did not write: an independent renderer of Sphero BOLTs seen from
above, from docs/explanations/vision.md and ``shared/palette.py`` only (it imports nothing of
``sim.camera``), so vision's goals are checked on frames drawn by other physics.

What it draws, its own way: the ground point under each robot and the lights 47 mm above
it seen through a pinhole 2.3 m up (the docs' conventions: x column, y row, heading
``atan2(dy, dx)``); two LED dies per robot behind diffusers (a disc with a soft edge and a
glow), clipping where they are bright; the 8x8 matrix as 64 dots with gaps, the back half lit
white (rows 4..7, ``y = 0`` at the front); RGB emitters with their own imbalance and
crosstalk per robot (``mixing``); a translucent shell with an ambient level and two
ceiling-light highlights (a small sharp one and a broad one) fixed in the image; a textured
floor with tape lines; vignetting; a Gaussian lens blur; colour filters with crosstalk; an
IMX174-like sensor (shot noise from the electron count, read noise, column pattern noise,
black level, 10-bit clipping) and an RGGB Bayer mosaic out.

``HARSH_MIXING`` is the issue's colour balance: red dies 28 % up, blue 28 % down, 6-10 %
crosstalk, robots 4 % apart, so the camera sees magenta LEDs at 330-336 degrees of hue (the
issue measured 330-337); :class:`ForeignRig` shows the robots' lights as their links were last told, for
``flock calibrate colours``'s routine on these frames.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from administrator.config import AdminConfig
from administrator.frames import Frame
from administrator.pipeline import Administrator
from shared.palette import PaletteConfig

SS = 3  # supersampling per axis
# emitted R, G, B per command channel (rows), and the per-robot spread of each entry
HARSH_MIXING = ((1.28, 0.08, 0.10), (0.06, 1.0, 0.06), (0.02, 0.10, 0.72))
HARSH_SPREAD = 0.04


@dataclass(frozen=True)
class ForeignConfig:
    """Everything in pixels of a 1920 x 1200 frame and 10-bit DN."""

    width: int = 1920
    height: int = 1200
    radius_px: float = 15.56
    camera_height_px: float = 2.3 / (2.7 / 1200.0)
    light_height_px: float = 0.047 / (2.7 / 1200.0)
    principal_point: tuple[float, float] = (958.0, 601.5)
    led_offset_r: float = 0.70
    led_radius_r: float = 0.15
    led_peak_dn: float = 1900.0  # a full-command channel at the die's centre (clips)
    matrix_side_r: float = 0.82
    dot_fill: float = 0.62  # lit fraction of each dot pitch per axis: gaps between dots
    dot_dn: float = 1250.0
    diffuser_px: float = 0.7
    glow_fraction: float = 0.05
    shell_dn: float = 48.0
    highlights: tuple[tuple[float, float, float, float], ...] = ((-0.38, -0.22, 0.10, 380.0), (0.30, 0.26, 0.22, 260.0))
    floor_dn: float = 42.0
    floor_texture: float = 0.10
    tape_dn: float = 14.0
    vignetting: float = 0.25
    blur_px: float = 0.85
    crosstalk: tuple[tuple[float, float, float], ...] = ((0.80, 0.16, 0.04), (0.12, 0.78, 0.10), (0.04, 0.18, 0.78))
    # emitter imbalance and crosstalk of the robots' RGB LEDs (rows: emitted R, G, B)
    mixing: tuple[tuple[float, float, float], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    mixing_spread: float = 0.0
    e_per_dn: float = 18.0
    read_noise_dn: float = 1.2
    column_noise_dn: float = 0.6
    black_dn: float = 4.0
    seed: int = 1


@dataclass
class ForeignRobot:
    """A robot on the floor: ``id``, its ground point ``(x, y)`` px, heading rad (image), and
    what its LEDs show (``front``/``back`` RGB 0..255, ``matrix_level`` 0..255); ``None``
    colours: its palette pattern."""

    id: int
    x: float
    y: float
    heading: float
    front: tuple[int, int, int] | None = None
    back: tuple[int, int, int] | None = None
    matrix_level: int | None = None


@dataclass
class ForeignCamera:
    cfg: ForeignConfig = field(default_factory=ForeignConfig)
    palette: PaletteConfig = field(default_factory=PaletteConfig)

    def __post_init__(self) -> None:
        c = self.cfg
        rng = np.random.default_rng(c.seed)
        ys, xs = np.mgrid[0 : c.height, 0 : c.width].astype(np.float32)
        small = rng.standard_normal((c.height // 60 + 2, c.width // 60 + 2)).astype(np.float32)
        texture = cv2.resize(small, (c.width, c.height), interpolation=cv2.INTER_LINEAR)
        floor = c.floor_dn * (1 + c.floor_texture * texture / small.std())
        # two strips of tape across the floor
        for y0, slope in ((310.0, 0.05), (905.0, -0.03)):
            d = np.abs(ys - (y0 + slope * (xs - c.width / 2)))
            floor = floor + c.tape_dn * np.clip(4.0 - d, 0, 1)
        rho2 = ((xs - c.width / 2) ** 2 + (ys - c.height / 2) ** 2) / ((c.width / 2) ** 2 + (c.height / 2) ** 2)
        self.vig = (1 - c.vignetting * rho2).astype(np.float32)
        self.floor = np.repeat(floor[..., None], 3, axis=2).astype(np.float32)
        self.column = (c.column_noise_dn * rng.standard_normal(c.width)).astype(np.float32)
        self._mix: dict[int, np.ndarray] = {}
        # a still robot's patch, per lights shown (the calibration's frames repeat them)
        self._patches: dict[tuple, tuple] = {}

    def mixing(self, ident: int) -> np.ndarray:
        m = self._mix.get(ident)
        if m is None:
            rng = np.random.default_rng([self.cfg.seed, ident])
            m = np.asarray(self.cfg.mixing) * (1 + self.cfg.mixing_spread * rng.uniform(-1, 1, (3, 3)))
            self._mix[ident] = m
        return m

    def _lights(self, rb: ForeignRobot):
        pat = self.palette.pattern(rb.id)
        front = pat.front_rgb if rb.front is None else rb.front
        back = pat.back_rgb if rb.back is None else rb.back
        level = round(255 * pat.matrix_level) if rb.matrix_level is None else rb.matrix_level
        return np.asarray(front, float) / 255, np.asarray(back, float) / 255, level / 255

    def _patch(self, rb: ForeignRobot):
        """``(x0, y0, (h, w, 3) radiance in DN, shell coverage (h, w))``, read-only."""
        key = (rb.id, rb.x, rb.y, rb.heading, rb.front, rb.back, rb.matrix_level)
        hit = self._patches.get(key)
        if hit is None:
            if len(self._patches) >= 512:
                self._patches.clear()
            hit = self._patches[key] = self._draw_patch(rb)
        return hit

    def _draw_patch(self, rb: ForeignRobot):
        c = self.cfg
        r = c.radius_px
        pp = np.asarray(c.principal_point)
        ground = np.array([rb.x, rb.y])
        lights = pp + (ground - pp) * c.camera_height_px / (c.camera_height_px - c.light_height_px)
        shell = pp + (ground - pp) * c.camera_height_px / (c.camera_height_px - r)
        half = int(r * 1.4) + 4
        x0, y0 = int(round(shell[0])) - half, int(round(shell[1])) - half
        n = 2 * half + 1
        g = ((np.arange(n * SS) + 0.5) / SS - 0.5).astype(np.float32)
        X, Y = np.meshgrid(np.float32(x0) + g, np.float32(y0) + g)
        u = np.array([math.cos(rb.heading), math.sin(rb.heading)])
        v = np.array([-u[1], u[0]])
        dx, dy = X - np.float32(lights[0]), Y - np.float32(lights[1])
        along = dx * np.float32(u[0] / r) + dy * np.float32(u[1] / r)
        across = dx * np.float32(v[0] / r) + dy * np.float32(v[1] / r)
        mix = self.mixing(rb.id)
        front, back, level = self._lights(rb)
        img = np.zeros(X.shape + (3,), np.float32)
        # the dies behind their diffusers: a soft disc and a glow
        for rgb, sign in ((front, 1.0), (back, -1.0)):
            d = np.hypot(along - sign * c.led_offset_r, across) / c.led_radius_r
            shape = np.clip(1.4 - 0.8 * d, 0, 1) ** 1.5 + 0.08 * np.exp(-d / 1.5)
            img += shape[..., None].astype(np.float32) * (c.led_peak_dn * (mix @ rgb)).astype(np.float32)
        # 64 dots with gaps; rows y = 0 (front) .. 7 (back), the back half lit
        pitch = c.matrix_side_r / 8
        fy = (c.matrix_side_r / 2 - along) / pitch  # 0 at the front edge
        fx = (across + c.matrix_side_r / 2) / pitch
        inside = (fy >= 4) & (fy < 8) & (fx >= 0) & (fx < 8)
        gap = (1 - c.dot_fill) / 2
        dot = (np.abs(fy % 1 - 0.5) < 0.5 - gap) & (np.abs(fx % 1 - 0.5) < 0.5 - gap) & inside
        img += dot[..., None].astype(np.float32) * (c.dot_dn * level * mix.sum(axis=1)).astype(np.float32)
        img = cv2.resize(img, (n, n), interpolation=cv2.INTER_AREA)
        img = cv2.GaussianBlur(img, (0, 0), c.diffuser_px)
        img = img + c.glow_fraction * cv2.GaussianBlur(img, (0, 0), 0.45 * r)
        xs = x0 + np.arange(n)
        ys = y0 + np.arange(n)
        Xp, Yp = np.meshgrid(xs, ys)
        cover = np.clip(r + 0.5 - np.hypot(Xp - shell[0], Yp - shell[1]), 0, 1).astype(np.float32)
        spec = np.zeros((n, n), np.float32)
        for ox, oy, s, dn in c.highlights:
            spec += dn * np.exp(-0.5 * ((Xp - shell[0] - ox * r) ** 2 + (Yp - shell[1] - oy * r) ** 2) / (s * r) ** 2)
        img = img * cover[..., None] + ((c.shell_dn + spec) * cover)[..., None]
        return x0, y0, img, cover

    def radiance(self, robots: list[ForeignRobot]) -> np.ndarray:
        """``(H, W, 3)`` light reaching the lens, DN."""
        c = self.cfg
        out = self.floor.copy()
        for rb in robots:
            x0, y0, img, cover = self._patch(rb)
            n = img.shape[0]
            xa, ya = max(0, x0), max(0, y0)
            xb, yb = min(c.width, x0 + n), min(c.height, y0 + n)
            if xa >= xb or ya >= yb:
                continue
            sub = (slice(ya - y0, yb - y0), slice(xa - x0, xb - x0))
            region = out[ya:yb, xa:xb]
            region *= 1 - cover[sub][..., None]
            region += img[sub]
        return out

    def raw(self, robots: list[ForeignRobot], rng: np.random.Generator) -> np.ndarray:
        """``(H, W)`` uint16 RGGB Bayer mosaic, 10-bit."""
        c = self.cfg
        rad = cv2.GaussianBlur(self.radiance(robots), (0, 0), c.blur_px)
        sensed = rad @ np.asarray(c.crosstalk, np.float32).T
        sensed *= self.vig[..., None]
        mosaic = np.empty((c.height, c.width), np.float32)
        mosaic[0::2, 0::2] = sensed[0::2, 0::2, 0]
        mosaic[0::2, 1::2] = sensed[0::2, 1::2, 1]
        mosaic[1::2, 0::2] = sensed[1::2, 0::2, 1]
        mosaic[1::2, 1::2] = sensed[1::2, 1::2, 2]
        mosaic = np.clip(mosaic, 0, None)
        noise = np.sqrt(mosaic / c.e_per_dn + c.read_noise_dn**2)
        mosaic += noise * rng.standard_normal(mosaic.shape, dtype=np.float32) + self.column[None, :]
        return np.clip(np.round(mosaic + c.black_dn), 0, 1023).astype(np.uint16)


def scene(n: int, rng: np.random.Generator, cfg: ForeignConfig, touching: float = 0.3) -> list[ForeignRobot]:
    """``n`` robots at random, about ``touching`` of them in touching pairs."""
    r = cfg.radius_px
    placed: list[ForeignRobot] = []
    ids = list(rng.permutation(n))
    pairs = int(round(n * touching / 2))
    tries = 0
    while len(placed) < n:
        tries += 1
        if tries > 100000:
            raise RuntimeError("scene: no room")
        x = rng.uniform(60, cfg.width - 60)
        y = rng.uniform(60, cfg.height - 60)
        group = [(x, y)]
        if len(placed) < 2 * pairs:
            a = rng.uniform(-math.pi, math.pi)
            d = 2 * r + rng.uniform(0.2, 1.2)
            group.append((x + d * math.cos(a), y + d * math.sin(a)))
        if all(math.hypot(gx - p.x, gy - p.y) > 2 * r + 8 for gx, gy in group for p in placed):
            for gx, gy in group:
                if len(placed) < n:
                    placed.append(ForeignRobot(int(ids[len(placed)]), gx, gy, rng.uniform(-math.pi, math.pi)))
    return placed


def circling(n: int, frames: int, rng: np.random.Generator, cfg: ForeignConfig, rate_hz: float = 42.0):
    """``frames`` frames of ``n`` robots each rolling forwards round its own circle (radius 2
    to 4 R, 62 px/s, either way round): every heading comes round, and with it every place
    a fixed highlight can take on the shell."""
    r = cfg.radius_px
    circles: list[tuple[float, float, float, float, float]] = []
    while len(circles) < n:
        rad = rng.uniform(2, 4) * r
        c = (rng.uniform(6 * r, cfg.width - 6 * r), rng.uniform(6 * r, cfg.height - 6 * r))
        if all(math.hypot(c[0] - o[0], c[1] - o[1]) > rad + o[2] + 2.5 * r for o in circles):
            circles.append((c[0], c[1], rad, rng.uniform(-math.pi, math.pi), rng.choice([-1.0, 1.0])))
    ids = rng.permutation(n)
    out = []
    for k in range(frames):
        t = k / rate_hz
        robots = []
        for i, (cx, cy, rad, phase, sense) in enumerate(circles):
            a = phase + sense * 62.0 / rad * t
            robots.append(
                ForeignRobot(int(ids[i]), cx + rad * math.cos(a), cy + rad * math.sin(a), a + sense * math.pi / 2)
            )
        out.append(robots)
    return out


def foreign_admin(cfg: ForeignConfig, palette: PaletteConfig, colour_model: str = "") -> AdminConfig:
    """Vision's configuration for ``cfg``'s frames (their size, the image centre as the
    principal point), identifying with ``colour_model`` when given."""
    a = AdminConfig(palette=palette)
    return dataclasses.replace(
        a,
        camera=dataclasses.replace(a.camera, width_px=cfg.width, height_px=cfg.height),
        vision=dataclasses.replace(
            a.vision, principal_point_px=((cfg.width - 1) / 2, (cfg.height - 1) / 2), colour_model=colour_model
        ),
    )


class ForeignRig:
    """Still robots on the foreign camera, their lights as their links were last told (the
    rig protocol of :mod:`deploy.calibrate.rigs`), seen by the administrator at 42 frames/s."""

    def __init__(self, cam: ForeignCamera, robots: list[ForeignRobot], seed: int = 9) -> None:
        self.cam, self.poses = cam, robots
        self.robots = len(robots)
        self.identities = [r.id for r in robots]
        self.vision = Administrator(foreign_admin(cam.cfg, cam.palette))
        self.rng = np.random.default_rng(seed)
        self.t = 0.0
        self.patterns = [None] * self.robots

    def show(self, patterns) -> None:
        self.patterns = list(patterns)

    def now(self) -> float:
        return self.t

    def check(self) -> None:
        pass

    def frame(self):
        robots = [
            dataclasses.replace(r, front=p.front, back=p.back, matrix_level=p.matrix_level)
            for r, p in zip(self.poses, self.patterns)
        ]
        self.t += 1 / 42
        return self.t, self.vision.process(Frame(self.cam.raw(robots, self.rng), self.t, int(self.t * 42))), None
