"""Identity patterns: which colours each robot shows the overhead camera.

Every robot lights its front LED and its back LED in a colour of the palette and the back half
of its 8x8 matrix in white at ``matrix_level`` (the paper: 50 %). The white half joins front
and back into one blob and tells front from back; the two LED colours tell robots apart. With
``C`` colours there are ``C * C`` ordered (front, back) pairs (the paper: 4 colours, 16 robots).

Identity ``k`` gets ``front = k mod C`` and ``back = (k // C + k) mod C``: every block of ``C``
consecutive identities differs pairwise in *both* LEDs, so a fleet of at most ``C`` robots
still tells every robot apart when one of its two LEDs is misread.

The palette is configuration shared by the administrator (vision), the simulated camera (what
it renders) and the workers (what they set on their robot), so it lives here; its only I/O is
reading a palette file (:func:`read_palette_file`) when a configuration names one.
"""

from __future__ import annotations

import colorsys
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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
    ``file``: a palette file (``flock calibrate colours --choose`` writes one,
    :func:`read_palette_file`), read when the configuration is loaded: its colours are the
    palette's (:func:`with_palette_file`), so the workers, the simulated camera and vision
    all take them from it.
    """

    colours: tuple[tuple[int, int, int], ...] = DEFAULT_COLOURS
    robots: int = setting(10, lo=1, hi=4096)
    matrix_level: float = setting(0.5, lo=0.05, hi=1.0)
    file: str = setting(
        "",
        doc="a palette file (flock calibrate colours --choose; relative to this configuration's folder): "
        "the colours from it",
    )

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


# ---------------------------------------------------------------- palette files

PALETTE_FORMAT = "visflock-palette"
PALETTE_KEYS = ("format", "version", "colours", "measured")


def palette_json(colours: tuple[Rgb, ...], measured: dict[str, Any] | None = None) -> dict[str, Any]:
    """A palette file's content: ``colours`` (LED commands 0..255, in palette order) and
    ``measured``, free-form notes of how they were chosen (not read back)."""
    out: dict[str, Any] = {"format": PALETTE_FORMAT, "version": 1, "colours": [list(map(int, c)) for c in colours]}
    if measured is not None:
        out["measured"] = measured
    return out


def palette_file_colours(data: object, where: str = "palette.file") -> tuple[Rgb, ...]:
    """The colours of a parsed palette file (:func:`palette_json`); ``ConfigError`` naming
    ``where`` and the key for an unknown key, another format or version, fewer than two
    colours, a colour that is not three integers 0..255, or a colour given twice."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a JSON object, got {type(data).__name__}")
    unknown = sorted(set(data) - set(PALETTE_KEYS))
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(PALETTE_KEYS)})")
    if data.get("format") != PALETTE_FORMAT:
        raise ConfigError(f"{where}: format = {data.get('format')!r}, expected {PALETTE_FORMAT!r}")
    if data.get("version") != 1:
        raise ConfigError(f"{where}: version = {data.get('version')!r}, this code reads version 1")
    colours = data.get("colours")
    if not isinstance(colours, list) or len(colours) < 2:
        n = len(colours) if isinstance(colours, list) else colours
        raise ConfigError(f"{where}: colours: need a list of at least 2 colours, got {n!r}")
    out: list[Rgb] = []
    for i, c in enumerate(colours):
        if (
            not isinstance(c, list)
            or len(c) != 3
            or any(isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 255 for v in c)
        ):
            raise ConfigError(f"{where}: colours[{i}] = {c!r}: expected three integers 0..255")
        rgb = (c[0], c[1], c[2])
        if rgb in out:
            raise ConfigError(f"{where}: colours[{i}] = {c!r} is colours[{out.index(rgb)}] again")
        out.append(rgb)
    return tuple(out)


def read_palette_file(path: str | Path, where: str = "palette.file") -> tuple[Rgb, ...]:
    """The colours of the palette file at ``path`` (:func:`palette_file_colours`)."""
    p = Path(path)
    label = f"{where} = {str(p)!r}"
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{label}: cannot read it ({exc})") from None
    return palette_file_colours(data, label)


def with_palette_file(table: dict[str, Any], folder: str | Path, where: str = "admin.palette") -> dict[str, Any]:
    """A ``[palette]`` table as read from a file in ``folder``, its ``file`` (if any) made
    absolute against ``folder`` and read: the table's ``colours`` are the file's. A table that
    names both must give the same colours (a run folder's resolved copy does)."""
    name = table.get("file")
    if not isinstance(name, str) or not name:
        return table
    named = Path(name).expanduser()
    path = named if named.is_absolute() else (Path(folder) / named).resolve()
    colours = read_palette_file(path, f"{where}.file")
    given = table.get("colours")
    if given is not None and [list(c) for c in given] != [list(c) for c in colours]:
        raise ConfigError(
            f"{where}.colours = {given!r} and {where}.file = {str(path)!r} ({[list(c) for c in colours]}) "
            "disagree: give one of them"
        )
    return {**table, "file": str(path), "colours": [list(c) for c in colours]}


# ---------------------------------------------------------------- measured colour models

COLOUR_MODEL_FORMAT = "visflock-colour-model"
LEDS = ("front", "back")


@dataclass(frozen=True)
class ChromaGaussian:
    """How the camera sees one LED colour: a Gaussian in rg chromaticity
    (``r = R / (R + G + B)``, ``g = G / (R + G + B)``, both in [0, 1]): ``mean`` ``(r, g)``,
    ``cov`` the 2x2 covariance (symmetric, positive definite), from ``n`` measurements."""

    mean: tuple[float, float]
    cov: tuple[tuple[float, float], tuple[float, float]]
    n: int = 0

    def __post_init__(self) -> None:
        (a, b), (b2, c) = self.cov
        if not all(math.isfinite(v) for v in (*self.mean, a, b, b2, c)) or abs(b - b2) > 1e-12:
            raise ConfigError(f"colour model: covariance {self.cov!r} is not a finite symmetric matrix")
        if a <= 0 or c <= 0 or a * c - b * b <= 0:
            raise ConfigError(f"colour model: covariance {self.cov!r} is not positive definite")

    def precision(self) -> tuple[float, float, float]:
        """``(P_xx, P_xy, P_yy)`` of the inverse covariance."""
        (a, b), (_, c) = self.cov
        det = a * c - b * b
        return (c / det, -b / det, a / det)

    def to_json(self) -> dict:
        return {
            "mean": [round(v, 6) for v in self.mean],
            "cov": [[float(f"{v:.6g}") for v in r] for r in self.cov],
            "n": self.n,
        }

    @classmethod
    def from_json(cls, data: object, where: str) -> ChromaGaussian:
        try:
            mean = tuple(float(v) for v in data["mean"])
            cov = tuple(tuple(float(v) for v in row) for row in data["cov"])
            n = int(data.get("n", 0))
        except (TypeError, KeyError, ValueError) as exc:
            raise ConfigError(f"{where}: expected {{'mean': [r, g], 'cov': [[..], [..]], 'n'}} ({exc})") from None
        if len(mean) != 2 or len(cov) != 2 or any(len(r) != 2 for r in cov):
            raise ConfigError(f"{where}: mean must have 2 values and cov be 2x2")
        try:
            return cls(mean, cov, n)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None


def bhattacharyya(a: ChromaGaussian, b: ChromaGaussian) -> float:
    """Bhattacharyya distance between two chromaticity Gaussians (0 for the same one; the
    chance a Bayes decision between them errs is at most ``exp(-distance) / 2``)."""
    (a00, a01), (_, a11) = a.cov
    (b00, b01), (_, b11) = b.cov
    s00, s01, s11 = (a00 + b00) / 2, (a01 + b01) / 2, (a11 + b11) / 2
    det = s00 * s11 - s01 * s01
    dx, dy = a.mean[0] - b.mean[0], a.mean[1] - b.mean[1]
    maha = (s11 * dx * dx - 2 * s01 * dx * dy + s00 * dy * dy) / det
    det_a, det_b = a00 * a11 - a01 * a01, b00 * b11 - b01 * b01
    return maha / 8 + 0.5 * math.log(det / math.sqrt(det_a * det_b))


@dataclass(frozen=True)
class ColourModel:
    """The palette's colours as this camera sees them (``flock calibrate colours`` measures it):
    ``pooled[c]`` the Gaussian of colour ``c`` over every robot and LED measured (``None``:
    not measured), and ``robots``, per measured identity, ``(identity, front, back)`` with
    ``front[c]``, ``back[c]`` that robot's LED showing colour ``c`` (``None``: not measured;
    robots differ, so their own model wins over the pooled one). ``colours`` are the LED
    commands it was measured with: a model is refused for a palette of other colours."""

    colours: tuple[Rgb, ...]
    pooled: tuple[ChromaGaussian | None, ...]
    robots: tuple[tuple[int, tuple[ChromaGaussian | None, ...], tuple[ChromaGaussian | None, ...]], ...] = ()

    def __post_init__(self) -> None:
        c = len(self.colours)
        if len(self.pooled) != c:
            raise ConfigError(f"colour model: {len(self.pooled)} pooled colours for {c} palette colours")
        for ident, front, back in self.robots:
            if len(front) != c or len(back) != c:
                raise ConfigError(f"colour model: robot {ident} has {len(front)}/{len(back)} colours, expected {c}")

    def gaussian(self, identity: int, led: int, colour: int) -> ChromaGaussian:
        """Robot ``identity``'s LED ``led`` (0 front, 1 back) showing colour ``colour``: its own
        measurement, else the pooled one; ``ConfigError`` when the colour was never measured."""
        for ident, front, back in self.robots:
            if ident == identity:
                g = (front, back)[led][colour]
                if g is not None:
                    return g
        g = self.pooled[colour]
        if g is None:
            raise ConfigError(f"colour model: colour {colour} {self.colours[colour]!r} was never measured")
        return g

    def subset(self, indices: tuple[int, ...] | list[int]) -> ColourModel:
        """The model of colours ``indices`` only, in that order (the palette chosen from
        measured candidates)."""
        idx = [int(i) for i in indices]
        if not idx or any(not 0 <= i < len(self.colours) for i in idx) or len(set(idx)) != len(idx):
            raise InputError(f"colour model subset {idx}: distinct indices in [0, {len(self.colours) - 1}]")
        return ColourModel(
            tuple(self.colours[i] for i in idx),
            tuple(self.pooled[i] for i in idx),
            tuple((k, tuple(f[i] for i in idx), tuple(b[i] for i in idx)) for k, f, b in self.robots),
        )

    def identity_table(self, palette: PaletteConfig) -> list[list[tuple[float, ...]]]:
        """``[identity][led]`` = ``(mean r, mean g, P_xx, P_xy, P_yy)`` for identities ``0 ..
        palette.robots - 1`` (what vision's kernel takes); ``ConfigError`` when ``palette``'s
        colours are not those measured."""
        if tuple(tuple(c) for c in palette.colours) != tuple(tuple(c) for c in self.colours):
            raise ConfigError(
                f"colour model: measured for colours {list(map(list, self.colours))}, "
                f"but the palette has {list(map(list, palette.colours))}: measure again"
            )
        out = []
        for k in range(palette.robots):
            f, b = palette.indices(k)
            out.append(
                [(*self.gaussian(k, led, c).mean, *self.gaussian(k, led, c).precision()) for led, c in ((0, f), (1, b))]
            )
        return out

    def to_json(self) -> dict:
        def many(gs):
            return [None if g is None else g.to_json() for g in gs]

        return {
            "format": COLOUR_MODEL_FORMAT,
            "version": 1,
            "space": "rg chromaticity: r = R / (R + G + B), g = G / (R + G + B)",
            "colours": [list(c) for c in self.colours],
            "pooled": many(self.pooled),
            "robots": [{"id": i, "front": many(f), "back": many(b)} for i, f, b in self.robots],
        }

    @classmethod
    def from_json(cls, data: object) -> ColourModel:
        if not isinstance(data, dict) or data.get("format") != COLOUR_MODEL_FORMAT:
            raise ConfigError(f"colour model: not a {COLOUR_MODEL_FORMAT!r} file")
        if data.get("version") != 1:
            raise ConfigError(f"colour model: version {data.get('version')!r}, this code reads version 1")

        def many(items, where):
            if not isinstance(items, list):
                raise ConfigError(f"{where}: expected a list")
            return tuple(
                None if g is None else ChromaGaussian.from_json(g, f"{where}[{i}]") for i, g in enumerate(items)
            )

        try:
            colours = tuple(tuple(int(v) for v in c) for c in data["colours"])
            robots = tuple(
                (int(r["id"]), many(r["front"], f"robots[{j}].front"), many(r["back"], f"robots[{j}].back"))
                for j, r in enumerate(data.get("robots", []))
            )
        except (TypeError, KeyError, ValueError) as exc:
            raise ConfigError(f"colour model: malformed ({type(exc).__name__}: {exc})") from None
        return cls(colours, many(data.get("pooled"), "pooled"), robots)
