"""Sphero BOLT conventions shared by the worker (which commands a BOLT) and the simulated world
(which emulates one): units, heading frames, speed bytes and the identity pattern.

Frames and units:

- The model and the world use radians, counter-clockwise positive, in the arena frame
  ("world heading", 0 along +x).
- A BOLT takes its heading as whole degrees 0..359, *clockwise* positive, in its own yaw frame,
  whose zero is wherever the robot pointed when its yaw was last reset (power-on or
  ``reset_yaw``). The angle of that zero in the arena frame is the robot's *yaw offset*:
  ``world = yaw_offset - radians(bolt)``.
- Speed is a byte 0..255; the BOLT's speed controller maps it roughly linearly to ground speed.
  ``max_speed_m_s`` (the speed at 255) is a calibration constant, not a published figure.
- Model units: lengths in agent radii ``a`` (3.5 cm), time in ``a/U`` with ``U = 0.14 m/s``,
  so one time unit is 0.25 s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from shared.config import setting, validate
from shared.errors import ConfigError, InputError
from shared.palette import PaletteConfig

RADIUS_M = 0.035  # a: BOLT radius
SPEED_M_S = 0.14  # U: the paper's cruise speed, 4 a/s
TIME_UNIT_S = RADIUS_M / SPEED_M_S  # 0.25 s
COMMAND_INTERVAL_S = 0.075  # spherov2's cmd_safe_interval for the BOLT
MATRIX_SIZE = 8

TWO_PI = 2.0 * math.pi


def wrap_rad(angle: float) -> float:
    """``angle`` wrapped to ``[-pi, pi)``."""
    return angle - TWO_PI * math.floor((angle + math.pi) / TWO_PI)


def world_to_bolt_deg(world_rad: float, yaw_offset_rad: float) -> int:
    """The BOLT heading command (whole degrees 0..359, clockwise) that points the robot along
    ``world_rad`` (rad, CCW) given its ``yaw_offset_rad``."""
    if not (math.isfinite(world_rad) and math.isfinite(yaw_offset_rad)):
        raise InputError(f"heading: must be finite, got {world_rad!r}, offset {yaw_offset_rad!r}")
    deg = math.degrees(yaw_offset_rad - world_rad)
    return int(round(deg)) % 360


def bolt_deg_to_world(bolt_deg: float, yaw_offset_rad: float) -> float:
    """World heading (rad, CCW, ``[-pi, pi)``) of BOLT heading ``bolt_deg`` (degrees, CW)."""
    return wrap_rad(yaw_offset_rad - math.radians(bolt_deg))


def speed_to_byte(speed_m_s: float, max_speed_m_s: float) -> int:
    """The speed byte (0..255) for ``speed_m_s`` with 255 meaning ``max_speed_m_s``."""
    if not (math.isfinite(speed_m_s) and speed_m_s >= 0):
        raise InputError(f"speed_m_s: must be a finite number >= 0, got {speed_m_s!r}")
    if not (math.isfinite(max_speed_m_s) and max_speed_m_s > 0):
        raise InputError(f"max_speed_m_s: must be > 0, got {max_speed_m_s!r}")
    return int(min(255, round(255.0 * speed_m_s / max_speed_m_s)))


def byte_to_speed(speed_byte: int, max_speed_m_s: float) -> float:
    """Ground speed (m/s) the BOLT settles to for ``speed_byte``."""
    return max_speed_m_s * max(0, min(255, int(speed_byte))) / 255.0


Rgb = tuple[int, int, int]


@dataclass(frozen=True)
class IdentityPattern:
    """What a robot shows the overhead camera so vision can tell who it is and where it points.

    ``front``, ``back``: RGB (0..255) of the front and back LEDs; the back half of the 8x8 matrix
    (``matrix_region`` = ``(x1, y1, x2, y2)`` inclusive, in the BOLT's matrix coordinates) is lit
    white at ``matrix_level`` (128 = the paper's 50 %), the rest of the matrix is dark, so the
    two LEDs join into one blob. Which matrix half faces backwards depends on the matrix
    rotation; the default assumes rows 4..7 are the back (check it on a robot).
    """

    front: Rgb = (255, 0, 0)
    back: Rgb = (0, 0, 255)
    matrix_level: int = setting(128, lo=0, hi=255)
    matrix_region: tuple[int, int, int, int] = (0, 4, 7, 7)

    def __post_init__(self) -> None:
        validate(self, "identity.")
        for name in ("front", "back"):
            rgb = getattr(self, name)
            if len(rgb) != 3 or any(isinstance(c, bool) or not isinstance(c, int) or not 0 <= c <= 255 for c in rgb):
                raise ConfigError(f"identity.{name} = {rgb!r}: expected three integers 0..255")
        x1, y1, x2, y2 = self.matrix_region
        if not (0 <= x1 <= x2 < MATRIX_SIZE and 0 <= y1 <= y2 < MATRIX_SIZE):
            raise ConfigError(f"identity.matrix_region = {self.matrix_region!r}: expected x1 <= x2, y1 <= y2 in 0..7")

    def matrix(self) -> list[list[Rgb]]:
        """The 8x8 matrix this pattern shows, indexed ``[y][x]``."""
        x1, y1, x2, y2 = self.matrix_region
        lit = (self.matrix_level,) * 3
        return [
            [lit if (x1 <= x <= x2 and y1 <= y <= y2) else (0, 0, 0) for x in range(MATRIX_SIZE)]
            for y in range(MATRIX_SIZE)
        ]


def identity_pattern(robot: int, palette: PaletteConfig | None = None) -> IdentityPattern:
    """The BOLT commands that show identity ``robot`` of ``palette`` (default: the default
    :class:`~shared.palette.PaletteConfig`): its front and back LED colours and the back half
    of the matrix at the palette's white level (0.5 -> 128, the paper's 50 %).

    :mod:`shared.palette` is the one source of identity patterns: the workers set what this
    returns, the emulated BOLT records it, the simulated camera renders what the BOLT shows,
    and vision identifies robots with the same palette.
    """
    pattern = (palette or PaletteConfig()).pattern(robot)
    return IdentityPattern(
        front=tuple(pattern.front_rgb),
        back=tuple(pattern.back_rgb),
        matrix_level=int(round(255 * pattern.matrix_level)),
    )


def default_identity(robot: int) -> IdentityPattern:
    """The identity pattern robot ``robot`` uses unless its configuration says otherwise:
    its pattern in the default palette (:func:`identity_pattern`)."""
    return identity_pattern(robot)
