"""The flock command line: panorama output, run folders, bad input as one-line errors."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from deploy.cli import main

from clihelp import flock, flock_child


def test_panorama_json(capsys) -> None:
    rc = main(
        [
            "panorama",
            "--positions",
            "[[0,0],[3,0],[-3,0.1]]",
            "--headings",
            "[0,0,0]",
            "--observer",
            "0",
            "--anchor",
            "0,5",
            "--json",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"edges", "anchor", "apparent_distance", "coverage"}
    assert len(out["edges"]) == 2
    rise, fall = out["edges"][1]
    assert -math.pi <= rise < math.pi and fall > math.pi  # the object behind, across the seam
    assert out["edges"][0] == pytest.approx([-math.asin(1 / 3), math.asin(1 / 3)])
    assert out["apparent_distance"][0] == pytest.approx(3.0)
    assert out["anchor"][0] == pytest.approx(math.pi / 2 - math.asin(0.2))


def test_panorama_without_neighbours_or_anchor(capsys) -> None:
    assert main(["panorama", "--positions", "[[0,0]]", "--headings", "[0]", "--observer", "0", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == {
        "edges": [],
        "anchor": None,
        "apparent_distance": [],
        "coverage": 0.0,
    }


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--positions", "[[0,0],[1,NaN]]", "--headings", "[0,0]", "--observer", "0"], "positions"),
        (["--positions", "[[0,0],[1,1]]", "--headings", "[0]", "--observer", "0"], "headings"),
        (["--positions", "[[0,0],[1,1]]", "--headings", "[0,0]", "--observer", "5"], "--observer"),
        (["--positions", "[[0,0],[1,1]]", "--headings", "[0,0]", "--observer", "0", "--radius", "-1"], "radius"),
        (["--positions", "not json", "--headings", "[0]", "--observer", "0"], "positions"),
    ],
)
def test_panorama_bad_input_is_one_line_and_non_zero(args, fragment) -> None:
    proc = flock("panorama", *args, "--json")
    assert proc.returncode != 0
    lines = [line for line in proc.stderr.strip().splitlines() if line.strip()]
    assert fragment in lines[-1]
    assert "Traceback" not in proc.stderr


def test_sim_run_writes_a_run_folder(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = flock(
        "sim",
        "run",
        "--k-att",
        "0.07",
        "--k-par",
        "0.16",
        "--time",
        "60",
        "--window",
        "30",
        "--seed",
        "3",
        "--out",
        str(out),
        "--json",
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    for key in ("P", "M", "O", "collisions", "phase"):
        assert key in summary
    assert summary["phase"] in ("schooling", "milling", "swarming", "bistable")
    for name in ("config.toml", "timeseries.csv", "summary.json", "trajectory.png", "trajectory.npz"):
        assert (out / name).stat().st_size > 0
    assert json.loads((out / "summary.json").read_text())["P"] == summary["P"]
    again = flock(
        "sim",
        "run",
        "--k-att",
        "0.07",
        "--k-par",
        "0.16",
        "--time",
        "60",
        "--window",
        "30",
        "--seed",
        "3",
        "--out",
        str(tmp_path / "again"),
        "--json",
    )
    assert json.loads(again.stdout)["P"] == summary["P"]  # same seed, same run
    before = (out / "summary.json").read_bytes()
    refused = flock(
        "sim", "run", "--k-att", "0.2", "--k-par", "0.02", "--time", "60", "--window", "30", "--out", str(out)
    )
    assert refused.returncode != 0
    assert "--out" in refused.stderr and "not empty" in refused.stderr
    assert (out / "summary.json").read_bytes() == before  # the earlier result is untouched
    forced = flock(
        "sim",
        "run",
        "--k-att",
        "0.2",
        "--k-par",
        "0.02",
        "--time",
        "60",
        "--window",
        "30",
        "--out",
        str(out),
        "--force",
        "--json",
    )
    assert forced.returncode == 0, forced.stderr
    assert json.loads((out / "summary.json").read_text())["P"] == json.loads(forced.stdout)["P"]


@pytest.mark.parametrize(
    "command",
    [
        ["sim", "anchor", "--radii", "1", "--taus", "0", "--seeds", "1"],
        ["sim", "scenes", "--only", "static", "--seeds", "1"],
    ],
)
def test_study_commands_refuse_a_folder_that_holds_a_result(tmp_path: Path, command) -> None:
    out = tmp_path / "earlier"
    out.mkdir()
    (out / "scenes.json").write_text("{}")
    proc = flock(*command, "--out", str(out))
    assert proc.returncode != 0
    assert "not empty" in proc.stderr.strip().splitlines()[-1]
    assert (out / "scenes.json").read_text() == "{}"


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--time", "-5"], "--time"),
        (["--time", "100", "--window", "200"], "--window"),
        (["--variant", "bogus"], "--variant"),
        (["--dt", "0.07", "--time", "7", "--window", "3.5"], "--tau"),
        (["--set", "average=median"], "average"),
    ],
)
def test_sim_run_bad_arguments(tmp_path: Path, args, fragment) -> None:
    proc = flock("sim", "run", "--k-att", "0.1", "--k-par", "0.1", "--out", str(tmp_path / "x"), *args)
    assert proc.returncode != 0
    assert fragment in proc.stderr.strip().splitlines()[-1]


def test_nested_configuration_errors_name_the_full_key_once(tmp_path: Path) -> None:
    from shared.config import load_toml
    from shared.errors import ConfigError
    from sim.config import SimConfig

    path = tmp_path / "run.toml"
    path.write_text("[sim]\nn_agents = 10\n[sim.init]\ndisc_radius_a = -2.0\n")
    with pytest.raises(ConfigError, match=r"^sim\.init\.disc_radius_a = -2\.0: must be > 0"):
        load_toml(path, SimConfig, table="sim")
    path.write_text("[sim]\nbogus = 1\n")
    with pytest.raises(ConfigError, match=r"unknown key sim\.bogus"):
        load_toml(path, SimConfig, table="sim")


@pytest.mark.parametrize(
    "argv, usage, fragment",
    [
        (
            ["sim", "run", "--k-att", "0.1", "--k-parr", "0.2", "--out", "x"],
            "usage: flock sim run",
            "unrecognized argument --k-parr (did you mean --k-par?)",
        ),
        (["run", "--robots", "3", "--bogus", "1", "--out", "x"], "usage: flock run", "unrecognized argument --bogus"),
    ],
)
def test_a_mistyped_flag_is_named_under_its_subcommand(argv, usage, fragment, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(usage)
    assert err.strip().splitlines()[-1].endswith(fragment)


def test_version(capsys) -> None:
    from importlib.metadata import version

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"flock {version('visflock')}"


def test_the_installed_entry_point_runs_and_a_failing_command_exits_non_zero() -> None:
    """The ``flock`` script pip installed (next to this interpreter), once: it starts, and a
    command's error is its exit status as a shell sees it."""
    script = Path(sys.executable).with_name("flock")
    if not script.exists():
        script = Path(shutil.which("flock") or script)
    if not script.exists():
        pytest.skip("no installed flock script (pip install -e . puts one next to the interpreter)")
    ok = subprocess.run([str(script), "--version"], capture_output=True, text=True, timeout=60, check=False)
    assert ok.returncode == 0 and ok.stdout.startswith("flock "), ok
    bad = subprocess.run(
        [str(script), "panorama", "--positions", "[[0,0]]", "--headings", "[0]", "--observer", "3"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert bad.returncode == 2 and "--observer" in bad.stderr and "Traceback" not in bad.stderr, bad
    # and as python -m deploy.cli, which the tests' other children run
    assert flock_child("--version").stdout == ok.stdout
