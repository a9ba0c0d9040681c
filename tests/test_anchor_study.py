"""``flock sim anchor``: the anchor's physics that docs/explanations/reproduction.md relies on.

A lone agent under the paper's literal anchor (a disc of radius a) stays about inside the
paper's arena, under the project's 8 a anchor it does not; the anchor's circular orbit is
neutrally stable without delay and grows with the paper's delay; bad input names its flag.
"""

from __future__ import annotations

import json

import pytest

from deploy.cli import main
from shared.errors import InputError
from shared.model.params import interpretation, with_variant
from sim.anchorstudy import ARENA_RADIUS_A, ROBOT_RUN_TU, lone_reach, orbit_growth, run_anchor_study

from clihelp import flock


@pytest.fixture(scope="module")
def base():
    return with_variant(interpretation("self-referred"), "supplemented")


def test_a_lone_agent_under_the_literal_anchor_stays_near_the_arena(base):
    rows = lone_reach(base, [1.0, 8.0], [0.0], [0.0], seeds=20, time_tu=400.0)
    literal, large = rows
    assert literal["reach_median_a"] < ARENA_RADIUS_A  # 28-31 a measured
    assert large["reach_median_a"] > 2.0 * ARENA_RADIUS_A  # about 88 a measured


def test_the_anchor_orbit_is_neutral_without_delay_and_grows_with_it(base):
    still, delayed = orbit_growth(base, [1.0], [0.0, 2.4])
    assert abs(still["amplitude_second_a"] / still["amplitude_first_a"] - 1.0) < 0.1
    assert still["closest_a"] > 0.8 * still["orbit_radius_a"]
    assert delayed["amplitude_second_a"] > 2.0 * delayed["amplitude_first_a"]
    assert delayed["closest_a"] < 2.0  # it swings through the anchor


def test_the_study_writes_its_report_and_figure(tmp_path):
    report = run_anchor_study(
        tmp_path, [1.0, 8.0], [0.0, 2.4], seeds=1, ref_time_tu=60.0, lone_time_tu=60.0, efference=True
    )
    saved = json.loads((tmp_path / "anchor.json").read_text())
    assert saved["radii_a"] == [1.0, 8.0] and saved == json.loads(json.dumps(report))
    assert len(saved["reference_points"]) == 2 * 2 * 3 and len(saved["perfect_mill"]) == 4
    assert all(sum(x["phases"].values()) == 1 for x in saved["reference_points"] + saved["efference"])
    assert len(saved["efference"]) == 2 * 3
    assert (tmp_path / "anchor.png").stat().st_size > 20_000


@pytest.mark.parametrize(
    "kwargs, flag",
    [
        (dict(radii=[], taus=[0.0]), "--radii"),
        (dict(radii=[0.0], taus=[0.0]), "--radii"),
        (dict(radii=[1.0], taus=[-1.0]), "--taus"),
        (dict(radii=[1.0], taus=[0.0], seeds=0), "--seeds"),
        (dict(radii=[1.0], taus=[0.0], ref_time_tu=-5.0), "--ref-time"),
    ],
)
def test_bad_input_names_the_flag(tmp_path, kwargs, flag):
    args = dict(seeds=1, ref_time_tu=60.0, lone_time_tu=60.0) | kwargs
    with pytest.raises(InputError, match=flag):
        run_anchor_study(tmp_path, **args)


def test_the_command_refuses_a_malformed_list(tmp_path):
    r = flock("sim", "anchor", "--radii", "1,x", "--out", str(tmp_path))
    assert r.returncode == 2 and "--radii '1,x'" in r.stderr


def test_the_lone_agents_default_run_is_the_one_the_help_names(capsys) -> None:
    # flock sim anchor reads ROBOT_RUN_TU only when it runs (not on --help): its help says
    # the number by itself and must keep saying the right one
    with pytest.raises(SystemExit):
        main(["sim", "anchor", "--help"])
    assert f"(default {ROBOT_RUN_TU:g}: the paper's 240 s)" in " ".join(capsys.readouterr().out.split())
