"""Identity patterns: capacity, the ordering that keeps small fleets robust, validation."""

from __future__ import annotations

import pytest

from shared.errors import ConfigError, InputError
from shared.palette import (
    PaletteConfig,
    colour_name,
    colours_needed,
    evenly_spaced,
    hue_distance_deg,
    hue_rgb,
    rgb_hue_deg,
)


def test_default_palette_has_36_distinct_patterns():
    pal = PaletteConfig(robots=36)
    pairs = [pal.indices(k) for k in range(36)]
    assert len(set(pairs)) == 36
    assert pal.capacity == 36


def test_blocks_of_c_identities_differ_in_both_leds():
    pal = PaletteConfig(robots=36)
    c = len(pal.colours)
    for block in range(c):
        ids = range(block * c, (block + 1) * c)
        fronts = [pal.indices(k)[0] for k in ids]
        backs = [pal.indices(k)[1] for k in ids]
        assert len(set(fronts)) == c and len(set(backs)) == c


def test_pattern_carries_led_commands_and_matrix_level():
    p = PaletteConfig().pattern(7).to_json()
    assert p["id"] == 7
    assert p["front"]["rgb"] != p["back"]["rgb"] or p["front"]["index"] == p["back"]["index"]
    assert p["matrix"] == {"half": "back", "white_level": 0.5}


def test_hues_and_names():
    assert rgb_hue_deg((255, 0, 0)) == 0.0
    assert rgb_hue_deg((0, 0, 255)) == pytest.approx(240.0)
    assert colour_name((0, 255, 255)) == "cyan"
    assert hue_distance_deg(350, 10) == pytest.approx(20)
    assert rgb_hue_deg(hue_rgb(200)) == pytest.approx(200, abs=1.0)
    with pytest.raises(InputError, match="grey"):
        rgb_hue_deg((10, 10, 10))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"robots": 37}, "only 36 patterns"),
        ({"colours": ((255, 0, 0), (255, 20, 0))}, "within 20 deg"),
        ({"colours": ((255, 0, 0), (128, 128, 128))}, "grey has no hue"),
        ({"colours": ((255, 0, 0), (0, 300, 0))}, r"colours\[1\]"),
        ({"robots": 0}, "palette.robots"),
    ],
)
def test_invalid_palettes_name_the_problem(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        PaletteConfig(**kwargs)


def test_evenly_spaced_covers_larger_fleets():
    assert colours_needed(40) == 7
    pal = evenly_spaced(7, 40)
    assert pal.capacity == 49 and len(pal.patterns()) == 40
    hues = sorted(pal.hues_deg)
    assert min(b - a for a, b in zip(hues, hues[1:])) > 50
