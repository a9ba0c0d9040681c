"""Settings of the simulated overhead camera: sensor, exposure, optics, the robots' look, the floor.

Defaults describe the paper's rig: a Daheng MER2-230-168U3C (Sony IMX174: 1920x1200, 5.86 um
pixels, about 32 ke- full well, about 7 e- read noise, 10-bit Bayer RG), 25 ms shutter, 5 dB
gain, f/11, 2.3 m above a 2.7 m wide working area, so a BOLT (radius 35 mm) is about 15.6 px.

Brightnesses are given in digital numbers (DN, 10-bit) *at the reference exposure* (25 ms,
5 dB): changing ``exposure.shutter_s`` or ``exposure.gain_db`` scales them as the camera would,
and the noise follows the electrons, not the DN.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from shared.config import setting, validate
from shared.errors import ConfigError
from sim.camera.lens import LensConfig

REFERENCE_SHUTTER_S = 0.025
REFERENCE_GAIN_DB = 5.0


@dataclass(frozen=True)
class SensorConfig:
    """The image sensor: size, bit depth, conversion gain, noise, fixed-pattern non-uniformity."""

    width_px: int = setting(1920, lo=16, hi=16384)
    height_px: int = setting(1200, lo=16, hi=16384)
    bit_depth: int = setting(10, choices=(8, 10, 12))
    e_per_dn_0db: float = setting(32.0, lo=0.01, hi=1e5, doc="electrons per DN at 0 dB gain")
    full_well_e: float = setting(32000.0, lo=100.0, hi=1e7)
    read_noise_e: float = setting(7.0, lo=0.0, hi=1e3)
    black_level_dn: float = setting(4.0, lo=0.0, hi=256.0)
    prnu: float = setting(0.01, lo=0.0, hi=0.5, doc="pixel gain non-uniformity (std, relative)")
    noise_scale: float = setting(1.0, lo=0.0, hi=100.0, doc="multiplies shot and read noise (1 = physical)")
    hot_pixels: int = setting(24, lo=0, hi=1_000_000, doc="sites with a large, fixed dark signal")

    def __post_init__(self) -> None:
        validate(self, "sensor.")
        if self.width_px % 2 or self.height_px % 2:
            raise ConfigError(f"sensor: {self.width_px}x{self.height_px}: a Bayer sensor has even dimensions")


@dataclass(frozen=True)
class ExposureConfig:
    shutter_s: float = setting(REFERENCE_SHUTTER_S, lo=1e-6, hi=1.0)
    gain_db: float = setting(REFERENCE_GAIN_DB, lo=0.0, hi=24.0)

    def __post_init__(self) -> None:
        validate(self, "exposure.")


@dataclass(frozen=True)
class OpticsConfig:
    """Lens and colour filters.

    ``blur_sigma_px``: core of the point spread function (diffraction at f/11 is about 0.5 px,
    plus defocus); ``halo_fraction`` of the light goes into a wide halo of ``halo_sigma_px``
    (veiling glare, scatter in the lens and the cover glass): this is what makes light bleed
    between close robots. ``vignetting``: illumination lost in the image corners.
    ``crosstalk``: response of the camera's R, G, B pixels (rows) to the LEDs' red, green and
    blue emitters (columns), after the camera's white balance, so rows sum to 1; real colour
    filters overlap, so a pure red LED also gives some green signal. ``white_balance_error``:
    the camera's balance is off by up to this fraction per channel (drawn per camera).
    """

    blur_sigma_px: float = setting(0.8, lo=0.0, hi=20.0)
    halo_fraction: float = setting(0.03, lo=0.0, hi=0.5)
    halo_sigma_px: float = setting(6.0, lo=0.5, hi=100.0)
    vignetting: float = setting(0.3, lo=0.0, hi=0.95)
    crosstalk: tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]] = (
        (0.82, 0.15, 0.03),
        (0.10, 0.80, 0.10),
        (0.03, 0.17, 0.80),
    )
    white_balance_error: float = setting(0.04, lo=0.0, hi=0.5)

    def __post_init__(self) -> None:
        validate(self, "optics.")
        for i, row in enumerate(self.crosstalk):
            if any(not 0.0 <= v <= 1.0 for v in row):
                raise ConfigError(f"optics.crosstalk[{i}] = {row!r}: entries must be in [0, 1]")
            if abs(sum(row) - 1.0) > 1e-6:
                raise ConfigError(f"optics.crosstalk[{i}] = {row!r}: a balanced row sums to 1")


@dataclass(frozen=True)
class AppearanceConfig:
    """How a Sphero BOLT looks from above; lengths in robot radii (``_r``), brightness in DN.

    The translucent shell (radius ``radius_px``) glows faintly from the light of its own LEDs
    (``glow_fraction`` of it, spread over ``glow_length_r``) and of its neighbours'
    (``bleed_fraction``). The front and back LEDs sit ``led_offset_r`` ahead of and behind the
    centre; the 8x8 matrix (side ``matrix_side_r``) shows its back half in white; the lights sit
    ``light_height_r`` above the floor (the shell's centre at 1 R). The glossy shell shows a
    highlight of the room light; the lights spill onto the floor around it. Real robots
    differ: each robot gets its own LED brightness, colour balance and LED position error
    (``*_jitter``), drawn once from ``variation_seed`` and its id, which vision never sees.

    ``led_mixing``: the light an RGB LED emits (rows: its red, green, blue output) per unit
    of each command channel (columns), for the two LEDs and the matrix: emitter imbalance on
    the diagonal (a red die 25 % stronger and a blue one 25 % weaker: ``1.25`` and ``0.75``),
    crosstalk off it (a red command that also lights a little green). The identity (the
    default) is the nominal LED. ``led_mixing_jitter`` makes every robot's LEDs differ: each
    entry of each LED's matrix is scaled by ``1 + jitter * U(-1, 1)``, drawn per robot.
    The highlight of the room light on the shell (``specular_dn`` at its peak, a Gaussian of
    ``specular_radius_r`` at ``specular_offset_r`` from the shell's centre in the image, the
    same for every robot as a ceiling light is) is broad and smooth when its radius is a
    quarter of the shell's or more: a real ceiling light's (450-650 DN).
    """

    radius_px: float = setting(15.56, lo=2.0, hi=500.0)
    led_offset_r: float = setting(0.70, lo=0.1, hi=0.95)
    led_radius_r: float = setting(0.16, lo=0.02, hi=0.5)
    led_dn: float = setting(1500.0, lo=0.0, hi=1e5, doc="a full-command LED channel, DN at the reference exposure")
    led_emitter_gain: tuple[float, float, float] = (1.0, 0.95, 0.85)
    led_mixing: tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]] = (
        (1.0, 0.0, 0.0),
        (0.0, 1.0, 0.0),
        (0.0, 0.0, 1.0),
    )
    led_mixing_jitter: float = setting(0.0, lo=0.0, hi=0.5, doc="per-robot spread of each led_mixing entry")
    matrix_side_r: float = setting(0.80, lo=0.1, hi=1.4)
    matrix_fill: float = setting(0.7, lo=0.1, hi=1.0, doc="lit fraction of each dot pitch (per axis)")
    matrix_dot_dn: float = setting(1100.0, lo=0.0, hi=1e5, doc="a full-white dot, DN at the reference exposure")
    diffuse_sigma_r: float = setting(0.07, lo=0.0, hi=1.0, doc="blur of the internal light by the shell")
    shell_ambient_dn: float = setting(55.0, lo=0.0, hi=1e4, doc="the unlit shell under the room light")
    glow_fraction: float = setting(0.06, lo=0.0, hi=1.0)
    glow_length_r: float = setting(0.5, lo=0.05, hi=5.0)
    bleed_fraction: float = setting(0.03, lo=0.0, hi=1.0)
    light_height_r: float = setting(1.35, lo=0.0, hi=2.0, doc="height of the LED board above the floor")
    specular_dn: float = setting(120.0, lo=0.0, hi=1e5, doc="highlight of the room light on the glossy shell")
    specular_radius_r: float = setting(0.08, lo=0.0, hi=1.0)
    specular_offset_r: tuple[float, float] = (0.25, -0.3)
    spill_fraction: float = setting(0.02, lo=0.0, hi=1.0, doc="light the robot throws on the floor around it")
    spill_length_r: float = setting(1.0, lo=0.05, hi=10.0)
    brightness_jitter: float = setting(0.10, lo=0.0, hi=0.9)
    colour_jitter: float = setting(0.04, lo=0.0, hi=0.5)
    position_jitter_r: float = setting(0.015, lo=0.0, hi=0.2)
    variation_seed: int = setting(0, lo=0, hi=2**63 - 1)

    def __post_init__(self) -> None:
        validate(self, "appearance.")
        if any(not 0.0 <= g <= 2.0 for g in self.led_emitter_gain):
            raise ConfigError(f"appearance.led_emitter_gain = {self.led_emitter_gain!r}: entries in [0, 2]")
        if len(self.led_mixing) != 3 or any(
            len(row) != 3 or any(not 0.0 <= v <= 2.0 for v in row) for row in self.led_mixing
        ):
            raise ConfigError(f"appearance.led_mixing = {self.led_mixing!r}: a 3x3 matrix, entries in [0, 2]")
        if self.led_offset_r + self.led_radius_r > 1.0:
            raise ConfigError("appearance.led_offset_r + led_radius_r: the LEDs must lie inside the shell")


@dataclass(frozen=True)
class SceneConfig:
    """The floor under room light (a grey level with a smooth, fixed texture) and where the
    camera is: ``camera_height_px`` above the floor in floor pixels (2.3 m at 2.25 mm/px),
    looking straight down, its optical axis through ``principal_point_px`` (a real lens is off
    the image centre by a few pixels)."""

    floor_dn: float = setting(45.0, lo=0.0, hi=1e4)
    floor_texture: float = setting(0.08, lo=0.0, hi=1.0, doc="relative amplitude of the floor's variation")
    floor_texture_scale_px: float = setting(150.0, lo=4.0, hi=1e5)
    scene_seed: int = setting(0, lo=0, hi=2**63 - 1, doc="floor texture and the camera's fixed patterns")
    camera_height_px: float = setting(2.3 / (2.7 / 1200.0), lo=10.0, hi=1e6)
    principal_point_px: tuple[float, float] = (961.5, 597.0)

    def __post_init__(self) -> None:
        validate(self, "scene.")


@dataclass(frozen=True)
class RenderConfig:
    sensor: SensorConfig = field(default_factory=SensorConfig)
    exposure: ExposureConfig = field(default_factory=ExposureConfig)
    optics: OpticsConfig = field(default_factory=OpticsConfig)
    appearance: AppearanceConfig = field(default_factory=AppearanceConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    lens: LensConfig = field(default_factory=LensConfig)
