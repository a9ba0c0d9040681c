"""``flock sim render`` -> ``flock admin detect`` round trips, ``flock admin palette``, errors."""

from __future__ import annotations

import json
import math

import pytest

from clihelp import flock

POSES = [
    {"id": 0, "x_px": 400.3, "y_px": 300.7, "heading_rad": 0.4},
    {"id": 3, "x_px": 1500.0, "y_px": 900.2, "heading_rad": -2.5},
    {"id": 5, "x_px": 960.0, "y_px": 600.0, "heading_rad": 1.57},
    {"id": 6, "x_px": 991.6, "y_px": 600.0, "heading_rad": 3.0},  # touching robot 5
]


@pytest.mark.parametrize("bayer", [True, False])
def test_render_then_detect_round_trip(tmp_path, bayer):
    png = tmp_path / "frame.png"
    args = ["sim", "render", "--poses", json.dumps(POSES), "--out", str(png), "--seed", "4"]
    code, out, _ = flock(*(args + (["--bayer"] if bayer else [])))
    assert code == 0
    info = json.loads(out)
    assert info["format"] == ("BayerRG10" if bayer else "BGR8") and info["width"] == 1920
    code, out, _ = flock("admin", "detect", str(png), "--json")
    assert code == 0
    found = json.loads(out)
    assert [d["id"] for d in found] == [0, 3, 5, 6]
    for d, truth in zip(found, POSES):
        assert set(d) == {"id", "x_px", "y_px", "heading_rad", "confidence"}
        assert math.hypot(d["x_px"] - truth["x_px"], d["y_px"] - truth["y_px"]) < 1.0
        dh = (d["heading_rad"] - truth["heading_rad"] + math.pi) % (2 * math.pi) - math.pi
        assert abs(dh) < math.radians(4)
        assert 0.5 < d["confidence"] <= 1.0


def test_render_reads_poses_from_a_file_and_is_deterministic(tmp_path):
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps(POSES[:2]), encoding="utf-8")
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    for out in (a, b):
        assert flock("sim", "render", "--poses", f"@{poses}", "--out", str(out), "--bayer")[0] == 0
    assert a.read_bytes() == b.read_bytes()


def test_palette_json():
    code, out, _ = flock("admin", "palette", "--json")
    pats = json.loads(out)
    assert code == 0 and len(pats) == 10
    assert pats[0]["front"]["name"] == "red" and pats[0]["matrix"]["white_level"] == 0.5


def test_palette_from_a_config_file(tmp_path):
    cfg = tmp_path / "fleet.toml"
    cfg.write_text(
        "[admin.palette]\nrobots = 16\ncolours = [[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0]]\n",
        encoding="utf-8",
    )
    code, out, _ = flock("admin", "palette", "--config", str(cfg), "--json")
    pats = json.loads(out)
    assert code == 0 and len(pats) == 16
    assert {p["front"]["name"] for p in pats} == {"red", "green", "blue", "yellow"}


@pytest.mark.parametrize(
    "argv, message",
    [
        (["sim", "render", "--poses", "[{]", "--out", "x.png"], "not valid JSON"),
        (["sim", "render", "--poses", '[{"id": 0}]', "--out", "x.png"], "missing 'x_px'"),
        (
            ["sim", "render", "--poses", '[{"id": 99, "x_px": 1, "y_px": 1, "heading_rad": 0}]', "--out", "x.png"],
            "ids 0..35",
        ),
        (["admin", "detect", "/nonexistent.png", "--json"], "no such file"),
    ],
)
def test_errors_are_one_line_messages(tmp_path, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    code, _, err = flock(*argv)
    assert code == 2 and message in err and err.startswith("flock: error:")


def test_detect_rejects_a_corrupted_mosaic(tmp_path):
    import cv2
    import numpy as np

    bad = tmp_path / "bad.png"
    cv2.imwrite(str(bad), np.full((120, 160), 5000, np.uint16))
    code, _, err = flock("admin", "detect", str(bad), "--json")
    assert code == 2 and "corrupt" in err


def test_palette_measure_reports_the_hues_the_camera_sees(tmp_path):
    poses = [{"id": k, "x_px": 300.0 + 220 * k, "y_px": 600.0, "heading_rad": 0.5 * k} for k in range(6)]
    png = tmp_path / "six.png"
    assert flock("sim", "render", "--poses", json.dumps(poses), "--out", str(png), "--bayer")[0] == 0
    code, out, _ = flock("admin", "palette", "--measure", str(png), "--json")
    res = json.loads(out)
    assert code == 0 and res["robots"] == [6]
    # every colour seen; the camera's filters shift them from nominal, but not by half a gap
    for measured, nominal in zip(res["measured_hues_deg"], res["nominal_hues_deg"]):
        gap = abs((measured - nominal + 180) % 360 - 180)
        assert gap < 25
    assert any(abs((m - n + 180) % 360 - 180) > 2 for m, n in zip(res["measured_hues_deg"], res["nominal_hues_deg"]))


def test_bench_quick_runs_and_reports_every_figure(monkeypatch):
    # a smoke test of the benchmark itself, tiny: one frame, few repeats
    import deploy.bench.vision as bench

    monkeypatch.setattr(
        bench,
        "identity_keeping",
        lambda frames, rng: {
            "frames": 0,
            "identity_kept": 1.0,
            "identity_kept_in_contact": 1.0,
            "contact_robot_frames": 0,
            "swaps": 0,
            "contact_events": 0,
            "frame_rate_hz": 42.0,
        },
    )
    rep = bench.run_bench(frames=1, repeats=3, seed=1)
    for n in ("10", "20", "40"):
        a = rep["accuracy"][n]
        assert a["recall"] > 0.9 and a["position_error_px"]["median"] < 0.5
    for n in ("10", "40"):
        sp = rep["speed"][n]
        assert set(sp["stages_ms"]) == {"detect", "demosaic", "identify", "track", "panoramas"}
        assert sp["naive_over_ours_vision"] > 1.0 and sp["detected"] == int(n)
    assert "goals_met" in rep and "goals:" in bench.format_report(rep)


def test_render_config_file(tmp_path):
    cfg = tmp_path / "cam.toml"
    cfg.write_text(
        "[render.sensor]\nwidth_px = 640\nheight_px = 480\n[render.scene]\nprincipal_point_px = [320.0, 240.0]\n",
        encoding="utf-8",
    )
    out = tmp_path / "small.png"
    code, text, _ = flock(
        "sim", "render", "--poses", json.dumps(POSES[:1]), "--out", str(out), "--config", str(cfg), "--bayer"
    )
    assert code == 0 and json.loads(text)["width"] == 640
    cfg.write_text("[render.sensor]\nwidht_px = 640\n", encoding="utf-8")
    code, _, err = flock("sim", "render", "--poses", json.dumps(POSES[:1]), "--out", str(out), "--config", str(cfg))
    assert code == 2 and "unknown key render.sensor.widht_px" in err
