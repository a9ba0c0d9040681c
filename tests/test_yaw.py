"""Yaw-offset calibration: the fit, the fleet file edit, and ``flock calibrate yaw --sim
--fleet`` on the emulated rig (real world process, spherov2's client through the robot link,
the simulated camera and vision), which must recover the emulated BOLTs' offsets and write
them into the fleet file."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from deploy.calibrate.yaw import circular_mean, leg_direction, write_yaw_offsets
from deploy.fleet.plan import load_fleet
from shared.errors import ConfigError

from clihelp import flock, flock_child

pytestmark = pytest.mark.rig

FLEET = """# the lab's fleet
name = "lab"
[administrator]
host = "cam"
address = "10.0.0.1"
[[hosts]]
name = "cam"
address = "10.0.0.1"
adapters = [{ name = "hci0" }]

[[robots]]   # the red one
name = "SB-0001"
yaw_offset_deg = 12.5   # measured last week

[[robots]]
name = "SB-0002"
address = "AA:BB:CC:DD:EE:02"
"""


def test_leg_direction_recovers_a_noisy_straight_line():
    rng = np.random.default_rng(1)
    t = np.linspace(0, 1, 20)
    direction = math.radians(-130)
    xy = 0.14 * t[:, None] * [math.cos(direction), math.sin(direction)] + rng.normal(0, 3e-4, (20, 2))
    got, speed, rms = leg_direction(t, xy + [0.3, -0.2])
    assert math.degrees(abs(math.remainder(got - direction, 2 * math.pi))) < 0.5
    assert speed == pytest.approx(0.14, rel=0.02) and rms < 1e-3
    assert leg_direction(t[:2], xy[:2]) is None


def test_circular_mean_across_the_wrap():
    mean, spread = circular_mean([math.pi - 0.01, -math.pi + 0.03])
    assert abs(math.remainder(mean - (math.pi + 0.01), 2 * math.pi)) < 1e-9
    assert spread == pytest.approx(0.02, abs=1e-9)


def test_offsets_are_written_in_place_keeping_the_file(tmp_path):
    path = tmp_path / "fleet.toml"
    path.write_text(FLEET, encoding="utf-8")
    write_yaw_offsets(path, {0: -33.333, 1: 170.0})
    text = path.read_text(encoding="utf-8")
    assert "# the lab's fleet" in text and "# the red one" in text
    assert "yaw_offset_deg = -33.33\n" in text and "measured last week" not in text  # the old line replaced
    fleet = load_fleet(path)
    assert [r.yaw_offset_deg for r in fleet.robots] == [-33.33, 170.0]
    assert fleet.robots[1].address == "AA:BB:CC:DD:EE:02"
    write_yaw_offsets(path, {1: 5.0})  # again: replaced, not added twice
    assert [r.yaw_offset_deg for r in load_fleet(path).robots] == [-33.33, 5.0]
    assert path.read_text().count("yaw_offset_deg") == 2
    with pytest.raises(ConfigError, match="robot #2"):
        write_yaw_offsets(path, {2: 1.0})
    with pytest.raises(ConfigError, match="-360..360"):  # refused before anything is written
        write_yaw_offsets(path, {0: 400.0})
    assert [r.yaw_offset_deg for r in load_fleet(path).robots] == [-33.33, 5.0]


def test_inline_robots_cannot_be_edited(tmp_path):
    path = tmp_path / "fleet.toml"
    path.write_text('robots = [{ name = "SB-0001" }]\n' + FLEET.split("[[robots]]")[0], encoding="utf-8")
    with pytest.raises(ConfigError, match="inline"):
        write_yaw_offsets(path, {0: 1.0})


def test_calibrate_yaw_on_the_emulated_rig_recovers_the_offsets_into_the_fleet_file(tmp_path):
    path = tmp_path / "fleet.toml"
    path.write_text(FLEET, encoding="utf-8")
    # as a child: the emulated rig's world, link and camera processes are its children
    # legs of 1.6 s (the default is 2.5), 1.1 s settling (the rig's 0.6 s delay and a half turn):
    # a line through 0.5 s of steady driving, errors within 0.05 degrees as with 1.8 s legs
    # (1.0 s settling, inside the turn: 0.7 degrees)
    r = flock_child(
        "calibrate", "yaw", "--sim", "--fleet", str(path), "--seed", "4", "--leg", "1.6", "--settle", "1.1", "--json"
    )
    assert r.returncode == 0, r.stderr[-2000:]
    report = json.loads(r.stdout)
    assert report["written"]["robots"] == [0, 1]
    for row in report["robots"].values():
        assert row["accepted"] >= 3, row
        # the emulated BOLT drives straight: what is left is vision's position noise
        assert abs(row["error_deg"]) < 1.0, row
        assert abs(row["seen_heading_yaw_offset_deg"] - row["true_yaw_offset_deg"]) < 5.0, row
    fleet = load_fleet(path)
    for k, spec in enumerate(fleet.robots):
        assert spec.yaw_offset_deg == pytest.approx(report["robots"][str(k)]["yaw_offset_deg"], abs=0.006)
    assert "# the red one" in path.read_text()


def test_calibrate_yaw_refuses_what_it_cannot_do(tmp_path):
    def run(*args):
        return flock("calibrate", "yaw", *args)

    r = run("--robots", "2")
    assert r.returncode == 2 and "--sim (the emulated rig), or --fleet FLEET --source SPEC" in r.stderr
    r = run("--fleet", str(tmp_path / "f.toml"))  # a fleet's own robots need a camera
    assert r.returncode == 2 and "--source" in r.stderr
    r = run("--sim", "--robots", "0")
    assert r.returncode == 2 and "--robots" in r.stderr
    r = run("--sim", "--leg", "1.0", "--settle", "1.4")
    assert r.returncode == 2 and "--settle" in r.stderr
    r = run("--sim", "--fleet", str(tmp_path / "missing.toml"))
    assert r.returncode == 2 and "no such fleet file" in r.stderr
