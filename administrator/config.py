"""The administrator's settings: camera, vision, tracking, calibration and panoramas.

Read from the ``[admin]`` table of a TOML file (``[admin.vision]``, ``[admin.palette]``, ...)
with :func:`load_admin_config`; unknown keys and out-of-range values raise ``ConfigError``
naming the key. Lengths in the image are pixels (``_px``), in the arena metres (``_m``); the
robot's own geometry is in robot radii (``_r``); brightness in 10-bit digital numbers (``_dn``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from shared.config import from_mapping, read_toml, setting, validate
from shared.errors import ConfigError
from shared.lens import LENS_MODELS, check_coefficients
from shared.palette import PaletteConfig, with_palette_file

PixelFormat = Literal["BayerRG10", "BayerRG8", "BGR8"]
PIXEL_FORMATS: tuple[str, ...] = ("BayerRG10", "BayerRG8", "BGR8")


@dataclass(frozen=True)
class CameraConfig:
    """The frame source's expected image and, for an industrial camera, its settings.

    Defaults are the paper's (Table "Camera settings"): 1920x1200, Bayer RG10, 168 fps, 25 ms
    shutter, 5 dB gain. ``read_timeout_s``: the longest wait for one frame before a read
    raises ``DeadlineError``; ``max_timeouts``: consecutive timeouts after which the camera
    counts as stopped (``HardwareError``).
    """

    width_px: int = setting(1920, lo=16, hi=16384)
    height_px: int = setting(1200, lo=16, hi=16384)
    pixel_format: PixelFormat = setting("BayerRG10", choices=PIXEL_FORMATS)
    frame_rate_hz: float = setting(168.0, lo=0.1, hi=10000.0)
    shutter_s: float = setting(0.025, lo=1e-6, hi=10.0)
    gain_db: float = setting(5.0, lo=0.0, hi=48.0)
    balance_ratios: tuple[float, float, float] = (1.0, 1.0, 1.0)
    device_index: int = setting(1, lo=1, hi=64, doc="gxipy counts devices from 1")
    serial: str = ""
    gentl_producer: str = setting("", doc="path of a GenTL producer (.cti) for the harvesters backend")
    read_timeout_s: float = setting(0.5, lo=0.001, hi=60.0)
    max_timeouts: int = setting(10, lo=1, hi=100000)

    def __post_init__(self) -> None:
        validate(self, "camera.")
        if any(not 0.0 < r <= 16.0 for r in self.balance_ratios):
            raise ConfigError(f"camera.balance_ratios = {self.balance_ratios!r}: each must be in (0, 16]")

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height_px, self.width_px)


@dataclass(frozen=True)
class VisionConfig:
    """Detection, segmentation and identification.

    The robot's *design* geometry (``led_offset_r``, ``matrix_side_r``) is used only to group a
    crop's lights into robots, never to place them: centres and headings come from the
    measured LED centroids. The lights are ``light_height_m`` above the floor and the camera
    ``camera_height_m`` above it, so they image further from the ``principal_point_px`` than
    the robot's ground point; vision scales them back (parallax). ``centre_offset_r``
    corrects a robot whose LED midpoint is not over its centre (measure it once on the rig).

    Thresholds are in 10-bit DN above the black level after white balance; the floor's level
    is estimated from the coarse image every ``background_every`` frames, and the crop
    thresholds adapt to each crop (see :func:`administrator.kernels.segment.segment_crops`).
    ``measured_hues_deg``: the hue the camera actually sees for each palette colour (empty:
    the colours' nominal hues); measure them with ``flock admin palette --measure`` on a rig
    whose filters and LEDs shift hues. ``colour_model``: a file written by ``flock calibrate
    colours`` (each colour as the camera saw each robot show it, a Gaussian in rg
    chromaticity); when set, identity comes from it and the hues are not used.
    """

    robot_radius_px: float = setting(15.5, lo=2.0, hi=500.0)
    led_offset_r: float = setting(0.70, lo=0.1, hi=0.95)
    matrix_side_r: float = setting(0.80, lo=0.1, hi=1.4)
    centre_offset_r: float = setting(0.0, lo=-0.5, hi=0.5)
    camera_height_m: float = setting(2.3, lo=0.1, hi=1000.0, doc="lens above the floor")
    light_height_m: float = setting(0.047, lo=0.0, hi=1.0, doc="the LED board above the floor")
    principal_point_px: tuple[float, float] = (959.5, 599.5)
    black_level_dn: float = setting(4.0, lo=0.0, hi=256.0)
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    coarse_stride: int = setting(4, choices=(2, 4, 8))
    coarse_threshold_dn: float = setting(60.0, lo=1.0, hi=1e5, doc="R+G of a coarse sample above the floor")
    coarse_sigmas: float = setting(8.0, lo=0.0, hi=1000.0, doc="... or this many floor noise sigmas, if more")
    background_every: int = setting(32, lo=1, hi=1_000_000, doc="frames between floor-level estimates")
    coarse_min_count: int = setting(2, lo=1, hi=10000, doc="coarse pixels a candidate needs")
    cluster_gap_r: float = setting(0.8, lo=0.0, hi=5.0)
    crop_margin_r: float = setting(
        0.35, lo=0.0, hi=3.0, doc="crop margin beyond the coarse blob, besides one stride (less truncates dim LEDs)"
    )
    max_crop_r: float = setting(12.0, lo=2.0, hi=100.0, doc="longest side of one crop")
    white_dn: float = setting(30.0, lo=1.0, hi=1e5, doc="a white pixel's min channel above the floor, at least")
    white_rel: float = setting(0.4, lo=0.0, hi=1.0, doc="... and above this fraction of the crop's brightest white")
    chroma_dn: float = setting(30.0, lo=1.0, hi=1e5, doc="an LED pixel's chroma, at least")
    chroma_rel: float = setting(0.2, lo=0.0, hi=1.0, doc="... and above this fraction of the crop's strongest chroma")
    saturation: float = setting(0.45, lo=0.05, hi=0.99)
    clip_dn: float = setting(1000.0, lo=16.0, hi=1e5, doc="pixels at or above are clipped")
    min_component_px: int = setting(4, lo=1, hi=10000)
    hue_join_deg: float = setting(35.0, lo=0.0, hi=180.0, doc="an LED grows only through hues this close (0: off)")
    split_r: float = setting(0.38, lo=0.05, hi=2.0, doc="an LED blob whose halves are this far apart is two")
    min_white_px: int = setting(12, lo=1, hi=100000)
    min_led_px: int = setting(4, lo=1, hi=100000)
    hue_sigma_deg: float = setting(9.0, lo=0.5, hi=90.0)
    hue_outlier: float = setting(1e-3, lo=0.0, hi=1.0, doc="likelihood floor: a hue far from every colour")
    measured_hues_deg: tuple[float, ...] = ()
    colour_model: str = setting(
        "",
        doc="a measured colour model file (flock calibrate colours; relative to this configuration's folder): "
        "identity from it, not from hues",
    )
    contact_margin_px: float = setting(3.0, lo=0.0, hi=100.0)
    max_candidates: int = setting(512, lo=1, hi=100000)
    strict: bool = setting(False, doc="raise InputError on bad frames instead of counting a drop")

    def __post_init__(self) -> None:
        validate(self, "vision.")
        if any(not 0.0 < g <= 16.0 for g in self.white_balance):
            raise ConfigError(f"vision.white_balance = {self.white_balance!r}: each gain must be in (0, 16]")
        if any(not 0.0 <= h < 360.0 for h in self.measured_hues_deg):
            raise ConfigError(f"vision.measured_hues_deg = {self.measured_hues_deg!r}: hues in [0, 360)")


@dataclass(frozen=True)
class TrackerConfig:
    """Identity keeping across frames.

    Costs are negative log-likelihoods: motion ``|innovation|^2 / (2 sigma^2)`` with
    ``sigma = sigma_px + accel_px_s2 * dt^2 / 2``, identity ``-log p(identity | colours)``
    (relative to the detection's best identity) times ``colour_weight``. A detection may stay
    unassigned at ``unassigned_cost``. A robot unseen for ``lost_after_s`` is lost; it is found
    again by a detection whose colours say it is that robot with confidence at least
    ``reacquire_confidence``.

    Front and back: a robot cannot turn faster than ``max_turn_deg_s``, so a reading whose
    heading is more than a quarter turn from the track's, when the turn bound (plus
    ``heading_tolerance_deg``) allows less, has front and back swapped (a highlight taken for
    the half matrix) and is turned back; its LEDs' colours are read swapped too. A new track's
    orientation is *settled* when its frame's half-matrix contrast reaches
    ``orientation_settle``, or when it has travelled ``settle_frames`` frames faster than
    ``settle_speed_px_s`` (BOLTs drive forwards: travel backwards turns an unsettled track
    round); until then ``TrackState.heading_settled`` says so.
    """

    sigma_px: float = setting(1.5, lo=0.01, hi=1000.0)
    accel_px_s2: float = setting(2000.0, lo=0.0, hi=1e7)
    gate_px: float = setting(12.0, lo=0.1, hi=10000.0)
    max_speed_px_s: float = setting(900.0, lo=0.0, hi=1e6, doc="a BOLT rolls at up to 2 m/s")
    colour_weight: float = setting(1.0, lo=0.0, hi=1000.0)
    unassigned_cost: float = setting(25.0, lo=0.0, hi=1e6)
    reacquire_cost: float = setting(6.0, lo=0.0, hi=1e6)
    reacquire_confidence: float = setting(0.6, lo=0.0, hi=1.0)
    lost_after_s: float = setting(0.5, lo=0.0, hi=3600.0)
    velocity_gain: float = setting(0.4, lo=0.0, hi=1.0, doc="how fast the velocity estimate follows")
    confidence_tau_s: float = setting(0.25, lo=1e-3, hi=3600.0)
    identity_memory: float = setting(0.8, lo=0.0, hi=0.999, doc="weight of past identity evidence")
    max_turn_deg_s: float = setting(720.0, lo=1.0, hi=1e5, doc="the fastest a robot turns")
    heading_tolerance_deg: float = setting(20.0, lo=0.0, hi=80.0, doc="a heading reading's error, besides the turn")
    orientation_settle: float = setting(
        0.45, lo=0.0, hi=1.0, doc="a frame's half-matrix contrast that settles front from back on its own"
    )
    settle_speed_px_s: float = setting(
        40.0, lo=0.0, hi=1e5, doc="moving faster, the direction of travel settles front from back (0: off)"
    )
    settle_frames: int = setting(6, lo=1, hi=10000, doc="frames of travel that settle it")

    def __post_init__(self) -> None:
        validate(self, "tracker.")


@dataclass(frozen=True)
class CalibrationConfig:
    """Pixel to arena coordinates.

    ``mode = "scale"``: ``x_m = (x_px - origin_px[0]) * metres_per_px``, and ``y_m`` the same
    with the sign flipped when ``y_up`` (the arena's y points up the image, making the arena
    frame counter-clockwise-positive seen from above, as the panoramas assume).
    ``mode = "homography"``: four marked floor points, ``image_points`` (px) and the same
    points' ``arena_points`` (m), define a plane homography (handles a tilted camera).
    ``mode = "plane"``: ``homography``, the ``(3, 3)`` map from undistorted pixels to arena
    metres, as ``flock calibrate camera`` writes it.

    The lens: ``camera_matrix`` (``(3, 3)``, px; empty: a perfect lens), ``distortion``
    (OpenCV's coefficients: ``(k1, k2, p1, p2, k3)`` for ``lens_model = "pinhole"``,
    ``(k1, k2, k3, k4)`` for ``"fisheye"``). With a lens, detected points are undistorted
    before the plane mapping; ``origin_px`` and ``image_points`` stay pixels as seen, and
    ``metres_per_px`` applies to undistorted pixels.
    """

    mode: Literal["scale", "homography", "plane"] = setting("scale", choices=("scale", "homography", "plane"))
    metres_per_px: float = setting(2.7 / 1200.0, lo=1e-7, hi=10.0)
    origin_px: tuple[float, float] = (959.5, 599.5)
    y_up: bool = True
    image_points: tuple[tuple[float, float], ...] = ()
    arena_points: tuple[tuple[float, float], ...] = ()
    homography: tuple[tuple[float, float, float], ...] = ()
    camera_matrix: tuple[tuple[float, float, float], ...] = ()
    distortion: tuple[float, ...] = ()
    lens_model: Literal["pinhole", "fisheye"] = setting("pinhole", choices=LENS_MODELS)

    def __post_init__(self) -> None:
        validate(self, "calibration.")
        if self.mode == "homography":
            if len(self.image_points) != 4 or len(self.arena_points) != 4:
                raise ConfigError("calibration: mode = 'homography' needs four image_points and four arena_points")
        if self.mode == "plane" and len(self.homography) != 3:
            raise ConfigError("calibration: mode = 'plane' needs a 3 x 3 homography")
        if self.camera_matrix and len(self.camera_matrix) != 3:
            raise ConfigError("calibration.camera_matrix: expected 3 x 3")
        if self.distortion and not self.camera_matrix:
            raise ConfigError("calibration.distortion needs the camera_matrix it was measured with")
        if self.camera_matrix:
            check_coefficients(self.lens_model, self.distortion)


@dataclass(frozen=True)
class PanoramaConfig:
    """Panorama reconstruction: robots are discs of ``robot_radius_m`` in the arena; the
    anchor is a disc at ``anchor_px`` in the image (None: no anchor), of ``anchor_radius_m``."""

    robot_radius_m: float = setting(0.035, lo=1e-4, hi=10.0)
    anchor_px: tuple[float, float] | None = (959.5, 599.5)
    anchor_radius_m: float = setting(0.035, lo=1e-4, hi=100.0)
    include_coasting: bool = setting(
        True, doc="robots briefly unseen (contact, occlusion) stay visible at their prediction"
    )

    def __post_init__(self) -> None:
        validate(self, "panorama.")


@dataclass(frozen=True)
class AdminConfig:
    palette: PaletteConfig = field(default_factory=PaletteConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    panorama: PanoramaConfig = field(default_factory=PanoramaConfig)


# the [admin] keys that name a file: (table, key)
FILE_KEYS = (("vision", "colour_model"),)


def files_beside(admin_table: dict[str, Any], folder: str | Path) -> dict[str, Any]:
    """``admin_table`` (an ``[admin]`` table as read from a file in ``folder``) with every
    relative file it names (:data:`FILE_KEYS`) made absolute against ``folder``: a
    configuration means the files beside it, wherever the command runs and wherever a run
    folder's copy of it is read. A palette file (``[admin.palette] file``) is also read: its
    colours become the table's ``colours`` (:func:`shared.palette.with_palette_file`)."""
    out = dict(admin_table)
    for table, key in FILE_KEYS:
        sub = out.get(table)
        if isinstance(sub, dict) and isinstance(sub.get(key), str) and sub[key]:
            named = Path(sub[key]).expanduser()
            out[table] = {**sub, key: str(named if named.is_absolute() else (Path(folder) / named).resolve())}
    if isinstance(out.get("palette"), dict):
        out["palette"] = with_palette_file(out["palette"], folder)
    return out


def load_admin_config(path: str | Path | None) -> AdminConfig:
    """The ``[admin]`` table of a TOML file (defaults for whatever it leaves out; the files it
    names relative to its folder, :func:`files_beside`); ``None`` gives the defaults."""
    if path is None:
        return AdminConfig()
    path = Path(path)
    data = read_toml(path)
    return from_mapping(AdminConfig, files_beside(data.get("admin", {}), path.parent), prefix="admin.")
