"""Identity patterns: which colours each robot shows the overhead camera.

Every robot lights its front LED and its back LED in a colour of the palette and the back half
of its 8x8 matrix in white at ``matrix_level`` (the paper: 50 %). The white half joins front
and back into one blob and tells front from back; the two LED colours tell robots apart. With
``C`` colours there are ``C * C`` ordered (front, back) pairs (the paper: 4 colours, 16 robots).

Identity ``k`` gets ``front = k mod C`` and ``back = (k // C + k) mod C``: every block of ``C``
consecutive identities differs pairwise in *both* LEDs, so a fleet of at most ``C`` robots
still tells every robot apart when one of its two LEDs is misread.

The palette is configuration shared by the administrator (vision), the simulated camera (what
it renders) and the workers (what they set on their robot), so it lives here, free of I/O.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass

from shared.config import setting, validate
from shared.errors import ConfigError, InputError

Rgb = tuple[int, int, int]

# LED commands (0..255 per channel) of the default colours: six hues 60 degrees apart, the
# widest spacing six fully saturated colours allow, so the hue classifier has +-30 degrees.
DEFAULT_COLOURS: tuple[Rgb, ...] = (
    (255, 0, 0),
    (255, 255, 0),
    (0, 255, 0),
    (0, 255, 255),
    (0, 0, 255),
    (255, 0, 255),
)
_NAMES = (
    (0, "red"),
    (30, "orange"),
    (60, "yellow"),
    (90, "chartreuse"),
    (120, "green"),
    (150, "spring"),
    (180, "cyan"),
    (210, "azure"),
    (240, "blue"),
    (270, "violet"),
    (300, "magenta"),
    (330, "rose"),
)
MIN_HUE_SEPARATION_DEG = 20.0


def rgb_hue_deg(rgb: Rgb) -> float:
    """Hue (degrees in ``[0, 360)``) of an RGB triple; ``InputError`` for a grey (no hue)."""
    r, g, b = (c / 255.0 for c in rgb)
    if max(r, g, b) - min(r, g, b) <= 1e-9:
        raise InputError(f"colour {tuple(rgb)!r}: grey has no hue; palette colours must be saturated")
    return (colorsys.rgb_to_hsv(r, g, b)[0] * 360.0) % 360.0


def hue_rgb(hue_deg: float) -> Rgb:
    """The fully saturated LED command (0..255) of a hue in degrees."""
    r, g, b = colorsys.hsv_to_rgb((hue_deg % 360.0) / 360.0, 1.0, 1.0)
    return (int(round(255 * r)), int(round(255 * g)), int(round(255 * b)))


def colour_name(rgb: Rgb) -> str:
    """A readable name: the nearest of twelve named hues (``red``, ``orange``, ...)."""
    h = rgb_hue_deg(rgb)
    best = min(_NAMES, key=lambda item: abs((h - item[0] + 180.0) % 360.0 - 180.0))
    return best[1]


def hue_distance_deg(a: float, b: float) -> float:
    """Unsigned angular distance between two hues, in ``[0, 180]``."""
    return abs((a - b + 180.0) % 360.0 - 180.0)


@dataclass(frozen=True)
class Pattern:
    """What robot ``id`` shows: LED commands (0..255), their nominal hues and names."""

    id: int
    front_index: int
    back_index: int
    front_rgb: Rgb
    back_rgb: Rgb
    front_hue_deg: float
    back_hue_deg: float
    matrix_level: float

    def to_json(self) -> dict:
        return {
            "id": self.id,
            "front": {
                "index": self.front_index,
                "name": colour_name(self.front_rgb),
                "rgb": list(self.front_rgb),
                "hue_deg": round(self.front_hue_deg, 3),
            },
            "back": {
                "index": self.back_index,
                "name": colour_name(self.back_rgb),
                "rgb": list(self.back_rgb),
                "hue_deg": round(self.back_hue_deg, 3),
            },
            "matrix": {"half": "back", "white_level": self.matrix_level},
        }


@dataclass(frozen=True)
class PaletteConfig:
    """The colours in use and how many robots carry a pattern.

    ``colours``: LED commands (R, G, B in 0..255), saturated and at least
    ``MIN_HUE_SEPARATION_DEG`` apart in hue; ``robots``: identities ``0 .. robots - 1`` are in
    play (at most ``len(colours) ** 2``); ``matrix_level``: white level of the back half matrix.
    """

    colours: tuple[tuple[int, int, int], ...] = DEFAULT_COLOURS
    robots: int = setting(10, lo=1, hi=4096)
    matrix_level: float = setting(0.5, lo=0.05, hi=1.0)

    def __post_init__(self) -> None:
        validate(self, "palette.")
        if len(self.colours) < 2:
            raise ConfigError(f"palette.colours: need at least 2 colours, got {len(self.colours)}")
        hues = []
        for i, rgb in enumerate(self.colours):
            if len(rgb) != 3 or any(isinstance(c, bool) or not isinstance(c, int) or not 0 <= c <= 255 for c in rgb):
                raise ConfigError(f"palette.colours[{i}] = {rgb!r}: expected three integers 0..255")
            try:
                hues.append(rgb_hue_deg(rgb))
            except InputError as exc:
                raise ConfigError(f"palette.colours[{i}]: {exc}") from None
        for i in range(len(hues)):
            for j in range(i):
                if hue_distance_deg(hues[i], hues[j]) < MIN_HUE_SEPARATION_DEG:
                    raise ConfigError(
                        f"palette.colours[{i}] = {self.colours[i]!r}: hue {hues[i]:.0f} deg is within "
                        f"{MIN_HUE_SEPARATION_DEG:g} deg of colours[{j}] ({hues[j]:.0f} deg)"
                    )
        capacity = len(self.colours) ** 2
        if self.robots > capacity:
            raise ConfigError(
                f"palette.robots = {self.robots}: {len(self.colours)} colours give only "
                f"{capacity} patterns; add colours"
            )

    @property
    def capacity(self) -> int:
        return len(self.colours) ** 2

    @property
    def hues_deg(self) -> tuple[float, ...]:
        return tuple(rgb_hue_deg(c) for c in self.colours)

    def indices(self, identity: int) -> tuple[int, int]:
        """``(front, back)`` colour indices of ``identity``."""
        c = len(self.colours)
        if not 0 <= identity < self.capacity:
            raise InputError(f"identity {identity}: must be in [0, {self.capacity - 1}]")
        front = identity % c
        back = (identity // c + identity) % c
        return front, back

    def pattern(self, identity: int) -> Pattern:
        f, b = self.indices(identity)
        hues = self.hues_deg
        return Pattern(
            identity, f, b, tuple(self.colours[f]), tuple(self.colours[b]), hues[f], hues[b], self.matrix_level
        )

    def patterns(self) -> list[Pattern]:
        """The patterns of identities ``0 .. robots - 1``."""
        return [self.pattern(k) for k in range(self.robots)]


def evenly_spaced(n_colours: int, robots: int, start_deg: float = 0.0) -> PaletteConfig:
    """A palette of ``n_colours`` hues spread evenly round the circle (for fleets above 36)."""
    if n_colours < 2 or 360.0 / n_colours < MIN_HUE_SEPARATION_DEG:
        raise InputError(f"n_colours {n_colours}: must be in [2, {int(360 // MIN_HUE_SEPARATION_DEG)}]")
    colours = tuple(hue_rgb(start_deg + k * 360.0 / n_colours) for k in range(n_colours))
    return PaletteConfig(colours=colours, robots=robots)


def colours_needed(robots: int) -> int:
    """The fewest colours whose ordered pairs cover ``robots`` identities."""
    return max(2, math.ceil(math.sqrt(robots)))
