"""Calibration targets for the simulated camera: a ChArUco board held at chosen poses and ArUco
markers laid on the floor, drawn as the floor's reflectance, so they go through the camera's
lens, vignetting and sensor like everything else it renders.

Poses are in the renderer's own space: floor pixels (the perfect camera's image of the floor,
``x`` right, ``y`` down), height ``z`` up from the floor, the camera ``camera_height_px`` above
the principal point. Printed targets are matt paper: white reflects ``white_rel`` times the
floor's light, black ``black_rel`` times (a bright sheet under a dim room light).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from shared.config import setting, validate
from shared.errors import ConfigError, InputError
from sim.camera.config import RenderConfig
from sim.camera.feed import CameraPlacement
from sim.camera.render import Renderer


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: ``squares_x`` by ``squares_y`` squares of ``square_m``, ArUco markers
    of ``marker_m`` from ``dictionary`` (an OpenCV predefined dictionary's name) in the white
    squares, ids from 0."""

    squares_x: int = setting(10, lo=3, hi=100)
    squares_y: int = setting(7, lo=3, hi=100)
    square_m: float = setting(0.1, lo=1e-3, hi=10.0)
    marker_m: float = setting(0.075, lo=1e-3, hi=10.0)
    dictionary: str = "DICT_4X4_100"

    def __post_init__(self) -> None:
        validate(self, "board.")
        if self.marker_m >= self.square_m:
            raise ConfigError("board: markers must be smaller than the squares")

    def aruco_dictionary(self):
        import cv2

        code = getattr(cv2.aruco, self.dictionary, None)
        if not isinstance(code, int):
            raise ConfigError(f"board.dictionary = {self.dictionary!r}: not one of OpenCV's (DICT_4X4_100 ...)")
        return cv2.aruco.getPredefinedDictionary(code)

    def board(self):
        """The ``cv2.aruco.CharucoBoard``."""
        import cv2

        return cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_m, self.marker_m, self.aruco_dictionary()
        )

    @property
    def size_m(self) -> tuple[float, float]:
        return (self.squares_x * self.square_m, self.squares_y * self.square_m)


@dataclass(frozen=True)
class FloorMarker:
    """One ArUco marker on the floor: its id, centre in the arena (m), side (m) and turn
    (``angle_deg`` counter-clockwise, 0: the printed marker's top towards the arena's +y)."""

    id: int
    x_m: float
    y_m: float
    side_m: float = 0.15
    angle_deg: float = 0.0

    def corners_m(self) -> np.ndarray:
        """``(4, 2)`` arena corners in ArUco's order: top-left, top-right, bottom-right,
        bottom-left of the printed marker."""
        h = self.side_m / 2
        local = np.array([[-h, h], [h, h], [h, -h], [-h, -h]])
        a = math.radians(self.angle_deg)
        rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        return local @ rot.T + np.array([self.x_m, self.y_m])


def default_floor_markers(dictionary_ids_from: int = 50) -> list[FloorMarker]:
    """Fifteen markers over the default camera's view (five across, three down, 0.15 m),
    ids from ``dictionary_ids_from`` (clear of the board's)."""
    xs = (-1.8, -0.9, 0.0, 0.9, 1.8)
    ys = (1.1, 0.0, -1.1)
    return [FloorMarker(dictionary_ids_from + i, x, y) for i, (y, x) in enumerate((y, x) for y in ys for x in xs)]


@dataclass(frozen=True)
class BoardPose:
    """Where the board is held: its centre at floor pixel ``(x_px, y_px)`` and ``height_px``
    above the floor, turned by ``spin_deg`` in its plane, tilted by ``tilt_deg`` about the
    horizontal axis at ``tilt_axis_deg`` (image angle)."""

    x_px: float
    y_px: float
    height_px: float = 0.0
    spin_deg: float = 0.0
    tilt_deg: float = 0.0
    tilt_axis_deg: float = 0.0


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: ``(3, 3)`` rotation by ``angle`` rad about the unit ``axis``."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


class TargetRenderer(Renderer):
    """A :class:`Renderer` whose floor carries a printed target: :meth:`show_board` or
    :meth:`show_markers`, then :meth:`render_raw` as usual (robots may be drawn over it)."""

    SUPERSAMPLE = 3

    def __init__(
        self, cfg: RenderConfig | None = None, white_rel: float = 12.0, black_rel: float = 0.4, **kw: object
    ) -> None:
        super().__init__(cfg, **kw)
        if not (white_rel > black_rel >= 0):
            raise InputError(f"white_rel {white_rel!r} must exceed black_rel {black_rel!r} >= 0")
        self.white_rel, self.black_rel = float(white_rel), float(black_rel)
        self._reflectance: np.ndarray | None = None

    def floor_signal(self) -> np.ndarray:
        base = super().floor_signal()
        if self._reflectance is None:
            return base
        return base * self._reflectance

    def clear(self) -> None:
        self._reflectance = None

    def _paint(self, items: Sequence[tuple[np.ndarray, np.ndarray]]) -> None:
        """Floor reflectance from ``(texture (h, w) in [0, 1], (4, 2) ideal image corners of
        the texture's corners in the order (0, 0), (w, 0), (w, h), (0, h))``: supersampled
        and area-averaged over each target's box, as the sensor integrates."""
        import cv2

        ss = self.SUPERSAMPLE
        h, w = self.shape
        refl = np.ones((h, w), np.float32)
        for tex, corners in items:
            c = np.asarray(corners, np.float64)
            x0, y0 = (int(max(0, math.floor(v) - 1)) for v in c.min(axis=0))
            x1 = int(min(w, math.ceil(c[:, 0].max()) + 2))
            y1 = int(min(h, math.ceil(c[:, 1].max()) + 2))
            if x1 <= x0 or y1 <= y0:
                continue
            th, tw = tex.shape
            src = np.array([[0, 0], [tw, 0], [tw, th], [0, th]], np.float32) - 0.5
            # pixel centres at integers: supersampled pixel k of the box covers ideal
            # [x0 + k/ss - 1/2, x0 + (k+1)/ss - 1/2)
            dst = ((c - [x0, y0] + 0.5) * ss - 0.5).astype(np.float32)
            m = cv2.getPerspectiveTransform(src, dst)
            size = ((x1 - x0) * ss, (y1 - y0) * ss)
            paper = self.black_rel + (self.white_rel - self.black_rel) * tex.astype(np.float32)
            value = cv2.warpPerspective(paper, m, size, flags=cv2.INTER_LINEAR)
            cover = cv2.warpPerspective(np.ones_like(paper), m, size, flags=cv2.INTER_LINEAR)
            value = cv2.resize(value, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
            cover = np.clip(cv2.resize(cover, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA), 0.0, 1.0)
            box = refl[y0:y1, x0:x1]
            refl[y0:y1, x0:x1] = box * (1.0 - cover) + value  # the bare floor where nothing lies
        self._reflectance = refl

    def board_corners_px(self, spec: BoardSpec, pose: BoardPose, placement: CameraPlacement) -> np.ndarray:
        """``(4, 2)`` ideal image points of the board's outer corners (the board's own
        ``(0, 0)``, ``(w, 0)``, ``(w, h)``, ``(0, h)`` in its printed image's axes) at ``pose``."""
        sc = self.cfg.scene
        cx, cy = sc.principal_point_px
        hc = sc.camera_height_px
        bw, bh = (v / placement.metres_per_px for v in spec.size_m)
        local = np.array([[-bw / 2, -bh / 2, 0], [bw / 2, -bh / 2, 0], [bw / 2, bh / 2, 0], [-bw / 2, bh / 2, 0]])
        s = math.radians(pose.spin_deg)
        spin = np.array([[math.cos(s), -math.sin(s), 0], [math.sin(s), math.cos(s), 0], [0, 0, 1]])
        a = math.radians(pose.tilt_axis_deg)
        tilt = _rotation(np.array([math.cos(a), math.sin(a), 0.0]), math.radians(pose.tilt_deg))
        world = local @ (tilt @ spin).T + np.array([pose.x_px, pose.y_px, pose.height_px])
        depth = hc - world[:, 2]
        if np.any(depth < 0.05 * hc):
            raise InputError(f"board pose {pose}: the board reaches the camera")
        return np.stack([cx + (world[:, 0] - cx) * hc / depth, cy + (world[:, 1] - cy) * hc / depth], axis=1)

    def show_board(self, spec: BoardSpec, pose: BoardPose, placement: CameraPlacement, px_per_square: int = 60) -> None:
        """The board at ``pose`` (and nothing else printed)."""
        sx, sy = spec.squares_x * px_per_square, spec.squares_y * px_per_square
        tex = spec.board().generateImage((sx, sy), marginSize=0, borderBits=1).astype(np.float32) / 255.0
        self._paint([(tex, self.board_corners_px(spec, pose, placement))])

    def show_markers(
        self, markers: Sequence[FloorMarker], dictionary, placement: CameraPlacement, px_per_marker: int = 120
    ) -> None:
        """Markers lying on the floor at their arena places, each on a white sheet one
        quarter of its side wider all round (the quiet zone detection needs)."""
        import cv2

        items = []
        for mk in markers:
            img = cv2.aruco.generateImageMarker(dictionary, mk.id, px_per_marker, borderBits=1)
            pad = px_per_marker // 4
            sheet = np.pad(img, pad, constant_values=255).astype(np.float32) / 255.0
            grow = (px_per_marker + 2 * pad) / px_per_marker
            wide = FloorMarker(mk.id, mk.x_m, mk.y_m, mk.side_m * grow, mk.angle_deg)
            corners_px, _ = placement.to_image(wide.corners_m(), np.zeros(4))
            items.append((sheet, corners_px))
        self._paint(items)


def calibration_poses(
    spec: BoardSpec, placement: CameraPlacement, renderer: TargetRenderer, count: int, rng: np.random.Generator
) -> list[BoardPose]:
    """``count`` board poses spread over the view, as one calibrates a camera by hand: the
    board held flat and tilted up to 35 degrees, low and up to 40 % of the way to the
    camera, in the image's centre, edges and corners (where distortion shows), every pose
    wholly in the view with a margin."""
    h, w = renderer.shape
    hc = renderer.cfg.scene.camera_height_px
    poses: list[BoardPose] = []
    attempts = 0
    while len(poses) < count:
        attempts += 1
        if attempts > 200 * count:
            raise InputError(f"board {spec.size_m} m: cannot place {count} views in a {w}x{h} view")
        k = len(poses)
        # alternate the view's corners, edges and centre so every region gets views
        gx, gy = [(0.2, 0.2), (0.8, 0.2), (0.8, 0.8), (0.2, 0.8), (0.5, 0.5), (0.5, 0.2), (0.8, 0.5), (0.5, 0.8)][k % 8]
        pose = BoardPose(
            x_px=w * (gx + rng.uniform(-0.08, 0.08)),
            y_px=h * (gy + rng.uniform(-0.08, 0.08)),
            height_px=hc * rng.uniform(0.0, 0.4),
            spin_deg=rng.uniform(-30, 30),
            tilt_deg=0.0 if k == 0 else rng.uniform(10, 35),
            tilt_axis_deg=rng.uniform(0, 360),
        )
        corners = renderer.board_corners_px(spec, pose, placement)
        margin = 12
        if np.all((corners >= margin) & (corners <= np.array([w - 1 - margin, h - 1 - margin]))):
            poses.append(pose)
    return poses
