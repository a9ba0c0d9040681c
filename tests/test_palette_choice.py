"""Palette colours re-chosen from measured separations (``flock calibrate colours --choose``):
the robots show candidate colours, the best separated are kept as the palette, written to a
palette file (``[admin.palette] file``) that the workers' patterns, the simulated camera and
vision all take their colours from; the default palette is unchanged without a file."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

from administrator.config import AdminConfig, load_admin_config
from administrator.evaluate import Score
from administrator.frames import Frame
from administrator.vision import Vision
from deploy.calibrate.colours import (
    candidate_colours,
    choose_and_write,
    choose_palette,
    measure_colours,
    separation_matrix,
    write_colour_model,
    write_palette,
)
from deploy.run.config import read_run_config
from shared.bolt import identity_pattern
from shared.errors import ConfigError
from shared.palette import DEFAULT_COLOURS, PaletteConfig, read_palette_file
from sim.camera.config import AppearanceConfig, RenderConfig
from sim.camera.render import Renderer
from sim.camera.scenes import random_scene

from rendered_rig import RenderedRig

RADIUS = 15.56
# a strong imbalance: red die 30 % up, blue 55 % down (the white matrix looks yellow), 8 % apart
STRONG = ((1.3, 0.08, 0.03), (0.06, 1.0, 0.08), (0.03, 0.1, 0.45))
RENDER = RenderConfig(appearance=AppearanceConfig(led_mixing=STRONG, led_mixing_jitter=0.08))


def _identified(palette: PaletteConfig, model_path: Path, frames: int = 10, seed: int = 11) -> float:
    """Robot-frames found and given their own identity, of all robot-frames: the robots show
    ``palette``'s patterns to the simulated camera (moving, some touching)."""
    renderer = Renderer(RENDER, palette)
    vision = Vision(
        AdminConfig(palette=palette, vision=dataclasses.replace(AdminConfig().vision, colour_model=str(model_path)))
    )
    score = Score()
    rng = np.random.default_rng(seed)
    truth = 0
    for k in range(frames):
        poses = random_scene(10, rng, radius_px=RADIUS, speed_px_s=62.0)
        truth += len(poses)
        score.add_detections(vision.detect(Frame(renderer.render_raw(poses, rng), 0.0, k)), poses, RADIUS)
    return (score.id_correct_free + score.id_correct_contact) / truth


@pytest.fixture(scope="module")
def chosen(tmp_path_factory):
    folder = tmp_path_factory.mktemp("choice")
    pal = PaletteConfig(robots=10)
    poses = random_scene(10, np.random.default_rng(3), radius_px=RADIUS, contact_fraction=0.0)
    rig = RenderedRig(Renderer(RENDER, pal), AdminConfig(palette=pal), poses)
    model, report = measure_colours(rig, pal, frames=2, settle_s=0.0, timeout_s=120.0, candidates=candidate_colours(12))
    chosen_model, choice = choose_and_write(model, report, folder / "palette.json")
    write_colour_model(folder / "colours.json", chosen_model)
    # the nominal palette's own model, from the same measurement (its six colours are candidates)
    own = [model.colours.index(tuple(c)) for c in pal.colours]
    write_colour_model(folder / "nominal.json", model.subset(own))
    return folder, pal, model, report, choice


def test_the_rechosen_palette_identifies_where_the_nominal_one_does_not(chosen):
    folder, pal, _, report, choice = chosen
    # the weak blue die turns the white matrix yellow: a yellow LED beside it is not found
    yellow = report["colours"].index([255, 255, 0])
    assert report["seen"][yellow] < 0.9 and [255, 255, 0] in choice["unusable"]
    assert [255, 255, 0] not in choice["chosen"] and len(choice["chosen"]) == len(pal.colours)
    assert choice["chosen_worst"]["bhattacharyya"] > 2 * choice["palette_worst"]["bhattacharyya"]
    cfg = folder / "vision.toml"
    cfg.write_text('[admin.palette]\nfile = "palette.json"\nrobots = 10\n')
    rechosen = load_admin_config(cfg).palette
    assert [list(c) for c in rechosen.colours] == choice["chosen"]
    before = _identified(pal, folder / "nominal.json")
    after = _identified(rechosen, folder / "colours.json")
    assert before < 0.95  # the yellow robots (ids 1 and 7) are lost or misread
    assert after >= 0.995


def test_choose_palette_maximises_the_worst_pair():
    # four colours on a line, 0-1 close; choosing 3 must drop 0 or 1, and keep the far ones
    pos = np.array([0.0, 0.5, 3.0, 6.0])
    sep = np.abs(pos[:, None] - pos[None, :])
    np.fill_diagonal(sep, np.inf)
    assert choose_palette(sep, 3) == (0, 2, 3)
    assert choose_palette(sep, 3, usable=[False, True, True, True]) == (1, 2, 3)
    assert choose_palette(sep, 2) == (0, 3)


def test_separations_cover_other_robots(chosen):
    _, _, model, _, _ = chosen
    ids = [k for k, _, _ in model.robots]
    sep = separation_matrix(model, ids)
    assert sep.shape == (12, 12) and np.all(np.isinf(np.diag(sep)))
    np.testing.assert_allclose(sep, sep.T)
    # over more robots the worst case can only get closer
    assert np.all(sep <= separation_matrix(model, ids[:1]) + 1e-12)


def test_every_part_of_the_emulated_rig_takes_the_palette_file(tmp_path):
    colours = ((255, 0, 0), (255, 128, 0), (0, 255, 0), (0, 128, 255), (0, 0, 255), (128, 0, 255))
    write_palette(tmp_path / "palette.json", colours, {"note": "test"})
    run = tmp_path / "run.toml"
    run.write_text('[admin.palette]\nfile = "palette.json"\n')
    cfg = read_run_config(run, {"robots": 8})
    assert cfg.admin.palette.colours == colours and cfg.admin.palette.file == str(tmp_path / "palette.json")
    # the worker's LED commands (the supervisor's identity_pattern), the simulated camera and vision
    for k in range(8):
        f, b = cfg.admin.palette.indices(k)
        assert identity_pattern(k, cfg.admin.palette).front == colours[f]
        assert identity_pattern(k, cfg.admin.palette).back == colours[b]
    assert (
        Renderer(cfg.render, cfg.admin.palette).palette.pattern(7).back_rgb == colours[cfg.admin.palette.indices(7)[1]]
    )
    assert tuple(Vision(cfg.admin).hues) == cfg.admin.palette.hues_deg
    # the run folder's resolved copy reads back to the same palette
    again = tmp_path / "folder" / "config.toml"
    again.parent.mkdir()
    again.write_text(cfg.to_toml())
    assert read_run_config(again).admin.palette == cfg.admin.palette


def test_without_a_file_the_default_palette_is_bit_identical(tmp_path):
    assert PaletteConfig().colours == DEFAULT_COLOURS and PaletteConfig().file == ""
    assert identity_pattern(7).front == (255, 255, 0) and identity_pattern(7).back == (0, 255, 0)
    cfg = tmp_path / "plain.toml"
    cfg.write_text("[admin.palette]\nrobots = 10\n")
    assert load_admin_config(cfg).palette == PaletteConfig(robots=10)
    assert read_run_config(None, {"robots": 10}).admin.palette == PaletteConfig(robots=10)


@pytest.mark.parametrize(
    "content, match",
    [
        ({"colours": [[255, 0, 0]]}, "at least 2 colours"),
        ({"colours": [[255, 0, 0], [0, 255, 0], [255, 0, 0]]}, r"colours\[2\].*colours\[0\] again"),
        ({"colors": [[255, 0, 0], [0, 255, 0]]}, "unknown key 'colors'"),
        ({"colours": [[255, 0, 0], [0, 256, 0]]}, r"colours\[1\].*three integers"),
        ({"format": "other", "colours": [[255, 0, 0], [0, 255, 0]]}, "format"),
    ],
)
def test_a_bad_palette_file_is_named_with_its_key(tmp_path, content, match):
    data = {"format": "visflock-palette", "version": 1, **content}
    (tmp_path / "p.json").write_text(json.dumps(data))
    (tmp_path / "vision.toml").write_text('[admin.palette]\nfile = "p.json"\n')
    with pytest.raises(ConfigError, match="admin.palette.file") as err:
        load_admin_config(tmp_path / "vision.toml")
    assert re.search(match, str(err.value))


def test_a_palette_file_too_close_in_hue_or_disagreeing_is_refused(tmp_path):
    write_palette(tmp_path / "p.json", ((255, 0, 0), (255, 20, 0)))
    (tmp_path / "a.toml").write_text('[admin.palette]\nfile = "p.json"\n')
    with pytest.raises(ConfigError, match="admin.palette.colours.*within 20 deg"):
        load_admin_config(tmp_path / "a.toml")
    write_palette(tmp_path / "q.json", ((255, 0, 0), (0, 0, 255)))
    (tmp_path / "b.toml").write_text('[admin.palette]\nfile = "q.json"\ncolours = [[255, 0, 0], [0, 255, 0]]\n')
    with pytest.raises(ConfigError, match="disagree"):
        load_admin_config(tmp_path / "b.toml")
    with pytest.raises(ConfigError, match="cannot read"):
        read_palette_file(tmp_path / "missing.json")


@pytest.mark.slow
def test_calibrate_colours_choose_on_the_emulated_rig(tmp_path):
    import subprocess
    import sys

    rig = tmp_path / "rig.toml"
    rig.write_text(
        "[render.appearance]\nled_mixing = " + json.dumps([list(r) for r in STRONG]) + "\nled_mixing_jitter = 0.08\n"
    )
    cmd = [sys.executable, "-m", "deploy.cli", "calibrate", "colours", "--sim", "--robots", "3", "--config", str(rig)]
    proc = subprocess.run(
        cmd + ["--choose", str(tmp_path / "palette.json"), "--out", str(tmp_path / "colours.json"), "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.stdout, proc.stderr[-2000:]
    report = json.loads(proc.stdout)
    # robot 1 shows yellow, which this camera loses beside the matrix: not every robot located
    assert proc.returncode == (0 if report["located"] == report["robots"] else 1)
    assert {0, 2} <= set(report["located"])
    chosen = read_palette_file(tmp_path / "palette.json")
    assert [list(c) for c in chosen] == report["choice"]["chosen"] and (255, 255, 0) not in chosen
    run = tmp_path / "run.toml"
    run.write_text(
        rig.read_text() + '[admin.palette]\nfile = "palette.json"\n[admin.vision]\ncolour_model = "colours.json"\n'
    )
    cfg = read_run_config(run, {"robots": 3})
    assert cfg.admin.palette.colours == chosen
    Vision(cfg.admin)  # the model is of the palette's colours


FLEET = """
name = "chosen"
[administrator]
host = "cam"
address = "10.0.0.1"
[[hosts]]
name = "cam"
address = "10.0.0.1"
adapters = [{ name = "hci0" }]
[palette]
file = "palette.json"
""" + "".join(f'[[robots]]\nname = "SB-{i:04X}"\n' for i in range(4))


def test_a_fleet_takes_its_colours_from_the_palette_file(tmp_path):
    from deploy.fleet.plan import dump_fleet, load_fleet, parse_fleet
    from deploy.fleet.vision import fleet_admin_config

    colours = ((255, 0, 0), (255, 128, 0), (0, 255, 0), (0, 128, 255), (0, 0, 255), (128, 0, 255))
    write_palette(tmp_path / "palette.json", colours)
    (tmp_path / "fleet.toml").write_text(FLEET)
    fleet = load_fleet(tmp_path / "fleet.toml")
    assert fleet.palette.colours == colours
    # what each worker sets on its robot and what vision decodes
    assert fleet.identity(3).front == colours[fleet.palette.config.indices(fleet.identity_index(3))[0]]
    assert fleet_admin_config(fleet, AdminConfig()).palette.colours == colours
    # the fleet's copy in a run folder reads back (the file and its colours agree)
    assert parse_fleet(dump_fleet(fleet), base=str(tmp_path)).palette == fleet.palette
    (tmp_path / "bad.json").write_text('{"format": "visflock-palette", "version": 1, "colours": [[255, 0, 0]]}')
    (tmp_path / "bad.toml").write_text(FLEET.replace("palette.json", "bad.json"))
    with pytest.raises(ConfigError, match="palette.file.*at least 2 colours"):
        load_fleet(tmp_path / "bad.toml")
