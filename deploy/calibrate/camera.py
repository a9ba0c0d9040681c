"""``flock calibrate camera``: the camera's lens and the arena's plane, from frames of a ChArUco
board and of ArUco markers on the floor.

1. **Intrinsics and distortion**: the board's inner corners in each view (``cv2.aruco``'s
   ``CharucoDetector``, sub-pixel) against their places on the board give OpenCV's
   ``calibrateCamera`` (``cv2.fisheye.calibrate`` for a fisheye lens) the camera matrix and the
   distortion coefficients. Views should tilt the board (up to 30-40 degrees) and reach the
   image's corners, where distortion shows.
2. **The arena's plane**: markers lying on the floor at measured arena places (their corners
   detected sub-pixel), undistorted with the lens just measured, give the least-squares
   homography from undistorted pixels to arena metres, which also absorbs the camera's roll and
   tilt.

The result is an ``[admin.calibration]`` table (``mode = "plane"``, ``homography``,
``camera_matrix``, ``distortion``, ``lens_model``) plus ``[admin.vision]``'s principal point and
camera height (parallax), which :class:`administrator.calibration.Calibration` loads.
On the emulated rig (:func:`calibrate_camera_sim`) the simulated camera draws the board and the
markers through its configured lens, and the arena error of vision's robots is measured
before and after.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from administrator.config import AdminConfig, CalibrationConfig
from administrator.frames import EndOfStream, Frame, FrameSource
from administrator.pipeline import Administrator
from shared.config import read_toml
from shared.errors import ConfigError, DeadlineError, InputError
from shared.lens import undistort_px
from shared.palette import PaletteConfig
from sim.camera.board import (
    BoardPose,
    BoardSpec,
    FloorMarker,
    TargetRenderer,
    calibration_poses,
    default_floor_markers,
)
from sim.camera.config import RenderConfig
from sim.camera.feed import CameraPlacement
from sim.camera.render import Renderer
from sim.camera.scenes import random_scene

MIN_CORNERS = 8  # board corners a view needs to count (and to constrain its pose well)


def grey_of(frame: Frame) -> np.ndarray:
    """An 8-bit grey image of a frame (Bayer RG10/RG8 or BGR8), stretched so the brightest
    0.1 % is white: a dim target in a dark room still gives the detector its contrast."""
    import cv2

    img = frame.image
    if frame.pixel_format == "BGR8":
        g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32)
    else:
        # OpenCV names Bayer patterns after the second row's first two pixels: RGGB is "BG"
        g = cv2.cvtColor(img, cv2.COLOR_BayerBG2GRAY).astype(np.float32)
    top = float(np.percentile(g[::4, ::4], 99.9))
    return np.clip(g * (255.0 / max(top, 1.0)), 0, 255).astype(np.uint8)


def board_points(grey: np.ndarray, spec: BoardSpec) -> tuple[np.ndarray, np.ndarray] | None:
    """``(object points (N, 3) m on the board, image points (N, 2) px)`` of the board's inner
    corners found in ``grey``, or ``None`` with fewer than :data:`MIN_CORNERS`."""
    import cv2

    board = spec.board()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(grey)
    if ids is None or len(ids) < MIN_CORNERS:
        return None
    obj, img = board.matchImagePoints(corners, ids)
    return obj.reshape(-1, 3).astype(np.float64), img.reshape(-1, 2).astype(np.float64)


def marker_points(
    grey: np.ndarray, dictionary, markers: Sequence[FloorMarker]
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """``(image corners (M, 2) px, arena corners (M, 2) m, marker ids seen)`` of the known
    floor markers in ``grey`` (four corners each, sub-pixel)."""
    import cv2

    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    corners, ids, _ = cv2.aruco.ArucoDetector(dictionary, params).detectMarkers(grey)
    known = {m.id: m for m in markers}
    img, arena, seen = [], [], []
    for c, i in zip(corners, [] if ids is None else ids.ravel().tolist()):
        if i in known:
            img.append(np.asarray(c, np.float64).reshape(4, 2))
            arena.append(known[i].corners_m())
            seen.append(int(i))
    if not img:
        return np.zeros((0, 2)), np.zeros((0, 2)), []
    return np.concatenate(img), np.concatenate(arena), seen


def _view_signature(spec: BoardSpec, obj: np.ndarray, img: np.ndarray) -> np.ndarray | None:
    """``(4, 2)`` where the board's four outer inner corners image in this view (through the
    board-to-image homography of the corners found): the pose, as far as telling views apart
    needs (place, size, turn and tilt)."""
    import cv2

    h, _ = cv2.findHomography(obj[:, :2], img, 0)
    if h is None:
        return None
    w, d = (spec.squares_x - 1) * spec.square_m, (spec.squares_y - 1) * spec.square_m
    q = np.array([[spec.square_m, spec.square_m, 1.0], [w, spec.square_m, 1.0], [w, d, 1.0], [spec.square_m, d, 1.0]])
    p = q @ h.T
    return p[:, :2] / p[:, 2:]


def frames_from_source(
    source: FrameSource,
    spec: BoardSpec,
    markers: Sequence[FloorMarker],
    views: int,
    seconds: float,
    min_change: float = 0.05,
    clock=time.monotonic,
) -> tuple[list[Frame], list[Frame]]:
    """``(board frames, [floor frame])`` from a live source while someone moves the board
    under the camera: a frame with the board (at least :data:`MIN_CORNERS` corners) is kept as
    a view when its corners moved by more than ``min_change`` of the image's width from every
    view kept so far; the floor frame is the one where the most known floor markers show.
    Stops at ``views`` views, at the end of a finite source, or after ``seconds``."""
    if views < 1 or not seconds > 0:
        raise InputError(f"views {views}, seconds {seconds}: need views >= 1 and seconds > 0")
    deadline = clock() + seconds
    dictionary = spec.aruco_dictionary()
    boards: list[Frame] = []
    kept: list[np.ndarray] = []
    floor, floor_seen = None, 0
    while len(boards) < views:
        left = deadline - clock()
        if left <= 0:
            break
        try:
            frame = source.read(timeout_s=min(1.0, left))
        except DeadlineError:
            continue
        except EndOfStream:
            break
        grey = grey_of(frame)
        pts = board_points(grey, spec)
        if pts is not None:
            sig = _view_signature(spec, *pts)
            far = min_change * grey.shape[1]
            if sig is not None and all(np.abs(sig - k).max() > far for k in kept):
                boards.append(frame)
                kept.append(sig)
        _, _, seen = marker_points(grey, dictionary, markers)
        if len(seen) > floor_seen:
            floor, floor_seen = frame, len(seen)
    return boards, [] if floor is None else [floor]


def intrinsics(
    views: Sequence[tuple[np.ndarray, np.ndarray]], image_size: tuple[int, int], model: str = "pinhole"
) -> tuple[np.ndarray, np.ndarray, float]:
    """``(camera matrix (3, 3), distortion coefficients, RMS reprojection error px)`` from board
    views ``(object (N, 3), image (N, 2))``; ``image_size`` ``(width, height)``. The pinhole
    model fits ``k1, k2, p1, p2`` (``k3`` fixed at 0: an overhead lens of a few per cent
    needs no sixth-order term, and fitting one over a few views bends the corners)."""
    import cv2

    if len(views) < 4:
        raise InputError(f"camera calibration: {len(views)} usable board views, at least 4 needed (10-20 is usual)")
    obj = [o.reshape(-1, 1, 3).astype(np.float32 if model == "pinhole" else np.float64) for o, _ in views]
    img = [i.reshape(-1, 1, 2).astype(np.float32 if model == "pinhole" else np.float64) for _, i in views]
    if model == "fisheye":
        flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-9)
        rms, k, d, _, _ = cv2.fisheye.calibrate(obj, img, image_size, None, None, flags=flags, criteria=crit)
        return np.asarray(k, np.float64), np.asarray(d, np.float64).reshape(-1), float(rms)
    rms, k, d, _, _ = cv2.calibrateCamera(obj, img, image_size, None, None, flags=cv2.CALIB_FIX_K3)
    return np.asarray(k, np.float64), np.asarray(d, np.float64).reshape(-1)[:5], float(rms)


def plane(
    image_px: np.ndarray, arena_m: np.ndarray, camera_matrix: np.ndarray, distortion: np.ndarray, model: str
) -> tuple[np.ndarray, np.ndarray]:
    """``(homography (3, 3) from undistorted px to arena m, residuals (M,) m)``: the
    least-squares fit over every marker corner."""
    import cv2

    if image_px.shape[0] < 8:
        raise InputError(
            f"arena plane: {image_px.shape[0]} points on the floor (marker or board corners), at least 8 "
            "needed (four or more markers spread out)"
        )
    und = undistort_px(image_px, camera_matrix, model, distortion)
    h, _ = cv2.findHomography(und, arena_m, 0)
    if h is None:
        raise InputError("arena plane: the floor markers' corners do not define a plane (collinear?)")
    h = h / h[2, 2]
    p = np.concatenate([und, np.ones((und.shape[0], 1))], axis=1) @ h.T
    res = np.hypot(*(p[:, :2] / p[:, 2:] - arena_m).T)
    return h, res


def camera_height_m(homography: np.ndarray, camera_matrix: np.ndarray) -> float:
    """The camera's height above the arena's plane (m): ``H^-1 ~ K [r1 r2 t]``."""
    m = np.linalg.solve(camera_matrix, np.linalg.inv(homography))
    lam = 0.5 * (np.linalg.norm(m[:, 0]) + np.linalg.norm(m[:, 1]))
    r1, r2, t = m[:, 0] / lam, m[:, 1] / lam, m[:, 2] / lam
    r3 = np.cross(r1, r2)
    centre = -np.stack([r1, r2, r3]) @ t  # R^T t with R = [r1 r2 r3]
    return float(abs(centre[2]))


def board_on_floor_m(obj: np.ndarray, placement: tuple[float, float, float]) -> np.ndarray:
    """``(N, 2)`` arena points (m) of board points ``obj`` (``(N, 3)``, the board's frame: origin
    at the printed top-left corner, x along the top edge, y down the print) for a board lying
    face up with that corner at arena ``(x_m, y_m)`` and its top edge turned ``angle_deg``
    counter-clockwise from the arena's +x (``placement = (x_m, y_m, angle_deg)``)."""
    x, y, angle = placement
    a = math.radians(angle)
    along, down = np.array([math.cos(a), math.sin(a)]), np.array([math.sin(a), -math.cos(a)])
    return np.array([x, y]) + obj[:, :1] * along + obj[:, 1:2] * down


def calibrate_camera(
    board_frames: Sequence[Frame],
    floor_frames: Sequence[Frame],
    spec: BoardSpec,
    markers: Sequence[FloorMarker],
    model: str = "pinhole",
    floor_board: tuple[float, float, float] | None = None,
) -> tuple[AdminConfig, dict[str, Any]]:
    """The calibration from frames: ``(AdminConfig`` with the calibration and vision's principal
    point and camera height, ``report)``. The plane comes from the ``markers`` seen in the
    floor frames and, with ``floor_board`` (see :func:`board_on_floor_m`), from the board lying
    on the floor in them."""
    if not board_frames or not floor_frames:
        raise InputError("camera calibration: needs board frames and at least one floor frame")
    shape = board_frames[0].image.shape[:2]
    views = []
    for f in board_frames:
        if f.image.shape[:2] != shape:
            raise InputError(f"board frame {f.frame_id}: {f.image.shape[:2]}, the first was {shape}")
        pts = board_points(grey_of(f), spec)
        if pts is not None:
            views.append(pts)
    k, d, rms = intrinsics(views, (shape[1], shape[0]), model)
    dictionary = spec.aruco_dictionary()
    img, arena, seen = [], [], set()
    floor_corners = 0
    for f in floor_frames:
        grey = grey_of(f)
        i, a, s = marker_points(grey, dictionary, markers)
        img.append(i)
        arena.append(a)
        seen.update(s)
        if floor_board is not None:
            pts = board_points(grey, spec)
            if pts is not None:
                img.append(pts[1])
                arena.append(board_on_floor_m(pts[0], floor_board))
                floor_corners += pts[1].shape[0]
    h, res = plane(np.concatenate(img), np.concatenate(arena), k, d, model)
    height = camera_height_m(h, k)
    cal = CalibrationConfig(
        mode="plane",
        homography=tuple(tuple(float(v) for v in row) for row in h),
        camera_matrix=tuple(tuple(float(v) for v in row) for row in k),
        distortion=tuple(float(v) for v in d),
        lens_model=model,
    )
    base = AdminConfig()
    vision = dataclasses.replace(
        base.vision, principal_point_px=(float(k[0, 2]), float(k[1, 2])), camera_height_m=round(height, 4)
    )
    report = {
        "views": len(views),
        "board_frames": len(board_frames),
        "corners": int(sum(v[0].shape[0] for v in views)),
        "reprojection_rms_px": rms,
        "camera_matrix": k.tolist(),
        "distortion": d.tolist(),
        "lens_model": model,
        "markers_seen": sorted(seen),
        "floor_board_corners": floor_corners,
        "plane_residual_mm": {"median": 1e3 * float(np.median(res)), "max": 1e3 * float(res.max())},
        "camera_height_m": height,
    }
    return dataclasses.replace(base, calibration=cal, vision=vision), report


def calibration_toml(admin: AdminConfig) -> str:
    """The ``[admin.calibration]`` and ``[admin.vision]`` keys a calibration sets, as TOML."""
    c = admin.calibration
    cal: dict[str, Any] = {"mode": c.mode}
    if c.mode == "plane":
        cal["homography"] = [list(r) for r in c.homography]
    if c.camera_matrix:
        cal["camera_matrix"] = [list(r) for r in c.camera_matrix]
        cal["distortion"] = list(c.distortion)
        cal["lens_model"] = c.lens_model
    v = admin.vision
    vision = {"principal_point_px": list(v.principal_point_px), "camera_height_m": v.camera_height_m}
    head = "# written by flock calibrate camera: the lens, the arena's plane and vision's parallax\n"
    return head + tomli_w.dumps({"admin": {"calibration": cal, "vision": vision}})


def write_calibration(path: str | Path, admin: AdminConfig) -> None:
    Path(path).write_text(calibration_toml(admin), encoding="utf-8")


# ----------------------------------------------------------------- the emulated rig


def simulated_frames(
    render_cfg: RenderConfig,
    spec: BoardSpec,
    markers: Sequence[FloorMarker],
    placement: CameraPlacement,
    views: int,
    seed: int,
    floor_board: tuple[float, float, float] | None = None,
) -> tuple[list[Frame], list[Frame]]:
    """``(board frames, floor frames)`` of the simulated camera (raw RG10): the board at
    ``views`` hand-held poses, then the markers on the floor, then (``floor_board``, see
    :func:`board_on_floor_m`) the board lying on the floor."""
    rng = np.random.default_rng([seed, 0xCA11B])
    renderer = TargetRenderer(render_cfg)
    boards = []
    for k, pose in enumerate(calibration_poses(spec, placement, renderer, views, rng)):
        renderer.show_board(spec, pose, placement)
        boards.append(Frame(renderer.render_raw([], rng), 0.0, k))
    renderer.show_markers(markers, spec.aruco_dictionary(), placement)
    floor = [Frame(renderer.render_raw([], rng), 0.0, views)]
    if floor_board is not None:
        if not placement.y_up:
            raise ConfigError("floor_board: the simulated placement must have y up")
        bw, bh = spec.size_m
        centre = board_on_floor_m(np.array([[bw / 2, bh / 2, 0.0]]), floor_board)
        px, _ = placement.to_image(centre, np.zeros(1))
        renderer.show_board(spec, BoardPose(float(px[0, 0]), float(px[0, 1]), 0.0, -floor_board[2]), placement)
        floor.append(Frame(renderer.render_raw([], rng), 0.0, views + 1))
    return boards, floor


def arena_error(
    render_cfg: RenderConfig,
    admin: AdminConfig,
    placement: CameraPlacement,
    robots: int = 10,
    frames: int = 6,
    seed: int = 0,
) -> dict[str, Any]:
    """Vision's robots in arena metres against the truth on the simulated camera: ``robots``
    per frame (30 % in touching pairs) anywhere in the view; errors of the robots found with
    their right identity. ``{"median_mm", "p95_mm", "max_mm", "heading_median_deg",
    "heading_p95_deg", "found", "truth"}``."""
    if placement.y_up is not True:
        raise ConfigError("arena_error: the placement must have y up (the scale calibration's default)")
    rng = np.random.default_rng([seed, 0xE44])
    pal = PaletteConfig(robots=robots)
    renderer = Renderer(render_cfg, pal)
    vision_admin = Administrator(dataclasses.replace(admin, palette=pal))
    cal = vision_admin.calibration
    errs, herrs, truth = [], [], 0
    for k in range(frames):
        poses = random_scene(robots, rng, radius_px=renderer.cfg.appearance.radius_px, contact_fraction=0.3)
        det = vision_admin.vision.detect(Frame(renderer.render_raw(poses, rng), 0.0, k))
        truth += len(poses)
        for p in poses:
            hit = np.flatnonzero(det.identity == p.id)
            if hit.size == 0:
                continue
            j = hit[np.argmax(det.identity_confidence[hit])]
            xy, th = cal.poses_px_to_arena(det.xy_px[j : j + 1], det.heading_rad[j : j + 1])
            xy_m, th_m = xy[0], th[0]
            true_m = (
                np.array([(p.x_px - placement.origin_px[0]), -(p.y_px - placement.origin_px[1])])
                * placement.metres_per_px
            )
            errs.append(float(np.hypot(*(xy_m - true_m))))
            herrs.append(abs(math.degrees((th_m + p.heading_rad + math.pi) % (2 * math.pi) - math.pi)))
    e, he = np.asarray(errs), np.asarray(herrs)
    if e.size == 0:
        raise InputError("arena error: vision found no robot")
    return {
        "median_mm": 1e3 * float(np.median(e)),
        "p95_mm": 1e3 * float(np.percentile(e, 95)),
        "max_mm": 1e3 * float(e.max()),
        "heading_median_deg": float(np.median(he)),
        "heading_p95_deg": float(np.percentile(he, 95)),
        "found": int(e.size),
        "truth": truth,
    }


def homography_only(
    floor_frames: Sequence[Frame], spec: BoardSpec, markers: Sequence[FloorMarker], four: bool = False
) -> AdminConfig:
    """A plane homography alone from the same floor markers, no lens model: the
    least-squares one over every marker corner as seen, or (``four``) today's
    ``mode = "homography"`` from the centres of the four outermost markers."""
    import cv2

    dictionary = spec.aruco_dictionary()
    parts = [marker_points(grey_of(f), dictionary, markers) for f in floor_frames]
    img = np.concatenate([p[0] for p in parts])
    arena = np.concatenate([p[1] for p in parts])
    if four:
        centres_px = img.reshape(-1, 4, 2).mean(axis=1)
        centres_m = arena.reshape(-1, 4, 2).mean(axis=1)
        s, d = centres_m.sum(axis=1), centres_m[:, 0] - centres_m[:, 1]
        pick = [int(np.argmax(d)), int(np.argmax(s)), int(np.argmin(d)), int(np.argmin(s))]
        if len(set(pick)) != 4:
            raise InputError("homography: the floor markers have no four outermost corners")
        cal = CalibrationConfig(
            mode="homography",
            image_points=tuple(tuple(float(v) for v in centres_px[i]) for i in pick),
            arena_points=tuple(tuple(float(v) for v in centres_m[i]) for i in pick),
        )
        return dataclasses.replace(AdminConfig(), calibration=cal)
    h, _ = cv2.findHomography(img, arena, 0)
    if h is None:
        raise InputError("homography: the floor markers do not define a plane")
    h = h / h[2, 2]
    cal = CalibrationConfig(mode="plane", homography=tuple(tuple(float(v) for v in r) for r in h))
    return dataclasses.replace(AdminConfig(), calibration=cal)


def calibrate_camera_sim(
    render_cfg: RenderConfig | None = None,
    views: int = 16,
    seed: int = 0,
    model: str = "pinhole",
    spec: BoardSpec | None = None,
    markers: Sequence[FloorMarker] | None = None,
    evaluate_frames: int = 6,
    floor_board: tuple[float, float, float] | None = None,
) -> tuple[AdminConfig, dict[str, Any]]:
    """The camera calibration on the emulated rig's simulated camera (its lens as
    ``render_cfg.lens`` says), and vision's arena error with it, with the default scale
    calibration and with homographies alone (``report["arena_error"]``; ``evaluate_frames``
    0 skips it): the lens model, a least-squares homography over every marker corner, today's
    four-mark homography and the default scale calibration. ``floor_board``: the board also
    lies on the floor there (its corners join the plane's points). The camera hangs at the default placement (the default scale calibration's)."""
    render_cfg = render_cfg or RenderConfig()
    spec = spec or BoardSpec()
    markers = list(markers) if markers is not None else default_floor_markers()
    placement = CameraPlacement()
    boards, floor = simulated_frames(render_cfg, spec, markers, placement, views, seed, floor_board)
    admin, report = calibrate_camera(boards, floor, spec, markers, model, floor_board)
    lens = render_cfg.lens
    report["true_lens"] = {"model": lens.model, "coefficients": list(lens.coefficients), "roll_deg": lens.roll_deg}
    if evaluate_frames > 0:
        report["arena_error"] = {
            "camera calibration": arena_error(render_cfg, admin, placement, frames=evaluate_frames, seed=seed),
            "homography, all marks": arena_error(
                render_cfg, homography_only(floor, spec, markers), placement, frames=evaluate_frames, seed=seed
            ),
            "homography, 4 marks": arena_error(
                render_cfg, homography_only(floor, spec, markers, True), placement, frames=evaluate_frames, seed=seed
            ),
            "scale (default)": arena_error(render_cfg, AdminConfig(), placement, frames=evaluate_frames, seed=seed),
        }
    return admin, report


def load_markers(path: str | Path) -> tuple[str, list[FloorMarker]]:
    """``(dictionary name, markers)`` from a TOML file: ``dictionary = "DICT_4X4_100"`` and
    ``[[markers]]`` tables of ``id``, ``x_m``, ``y_m`` (the centre in the arena) and optional
    ``side_m`` (0.15) and ``angle_deg`` (0: the printed top towards the arena's +y)."""
    data = read_toml(path, "markers file")
    unknown = sorted(set(data) - {"dictionary", "markers"})
    if unknown:
        raise ConfigError(f"{path}: unknown key {unknown[0]!r} (known: dictionary, markers)")
    out = []
    for i, m in enumerate(data.get("markers", [])):
        if not isinstance(m, dict) or not {"id", "x_m", "y_m"} <= set(m) or set(m) - set(FLOOR_MARKER_KEYS):
            raise ConfigError(f"{path}: markers[{i}] needs id, x_m, y_m (and may give side_m, angle_deg)")
        try:
            out.append(FloorMarker(int(m["id"]), *(float(m[k]) for k in ("x_m", "y_m")), **_marker_extras(m)))
        except (TypeError, ValueError):
            raise ConfigError(f"{path}: markers[{i}] = {m!r}: numbers expected") from None
    if len(out) < 2:
        raise ConfigError(f"{path}: at least two [[markers]] (four or more spread over the arena)")
    if len({m.id for m in out}) != len(out):
        raise ConfigError(f"{path}: a marker id appears twice")
    return str(data.get("dictionary", BoardSpec().dictionary)), out


FLOOR_MARKER_KEYS = ("id", "x_m", "y_m", "side_m", "angle_deg")


def _marker_extras(m: dict) -> dict[str, float]:
    return {k: float(m[k]) for k in ("side_m", "angle_deg") if k in m}


def markers_toml(dictionary: str, markers: Sequence[FloorMarker]) -> str:
    """The markers file :func:`load_markers` reads."""
    rows = [{"id": m.id, "x_m": m.x_m, "y_m": m.y_m, "side_m": m.side_m, "angle_deg": m.angle_deg} for m in markers]
    return tomli_w.dumps({"dictionary": dictionary, "markers": rows})


def print_targets(folder: str | Path, spec: BoardSpec, markers: Sequence[FloorMarker], dpi: int = 150) -> list[Path]:
    """The printable targets into ``folder``: ``board.png`` (the ChArUco board at ``dpi``, a
    one-square white margin), ``marker-<id>.png`` (each floor marker with a quiet zone of a
    quarter of its side) and ``markers.toml`` (their planned arena places: edit them to the
    places measured on the floor). Returns the files written."""
    import cv2

    if not 30 <= dpi <= 1200:
        raise InputError(f"dpi {dpi}: expected 30..1200")
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    px_per_m = dpi / 0.0254
    w, h = (int(round((v + 2 * spec.square_m) * px_per_m)) for v in spec.size_m)
    margin = int(round(spec.square_m * px_per_m))
    written = [out / "board.png"]
    cv2.imwrite(str(written[0]), spec.board().generateImage((w, h), marginSize=margin, borderBits=1))
    dictionary = spec.aruco_dictionary()
    for m in markers:
        side = int(round(m.side_m * px_per_m))
        img = cv2.aruco.generateImageMarker(dictionary, m.id, side, borderBits=1)
        written.append(out / f"marker-{m.id}.png")
        cv2.imwrite(str(written[-1]), np.pad(img, side // 4, constant_values=255))
    written.append(out / "markers.toml")
    written[-1].write_text(markers_toml(spec.dictionary, markers), encoding="utf-8")
    return written
