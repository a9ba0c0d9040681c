"""One configuration schema for either rig: the emulated rig is a fleet whose hosts are this
machine and whose adapters are the emulated world's relay (``relay = "world"``). A fleet file
of that kind (``--fleet``, ``[run] fleet``, a ``[fleet]`` table, or the fleet's tables beside
the run's in one ``--config`` file) runs the emulated rig as its short form (``--robots N``)
does: the same resolved configuration, run folder and, in lockstep, the same trajectories bit
for bit. What the emulated rig cannot be is refused naming the key."""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path

import pytest
import tomli_w
from test_fleet_run import EMULATED_FOLDER

from deploy.fleet.plan import dump_fleet, load_fleet
from deploy.fleet.remote import fleet_op
from deploy.fleet.run import run_fleet_copy
from deploy.run.config import configured_fleet, emulated_fleet, read_run_config, run_fleet
from deploy.run.log import read_log
from shared.config import dump_toml
from shared.errors import ConfigError

from runhelp import FlockRun

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "deploy" / "examples" / "fleet-emulated.toml"


def fleet_tables(path: Path = EXAMPLE) -> dict:
    """The example's fleet tables alone (a fleet file)."""
    return {k: v for k, v in tomllib.loads(path.read_text(encoding="utf-8")).items() if k != "run"}


def test_the_example_is_the_short_form(tmp_path) -> None:
    """The example (a run and its emulated fleet in one file) resolves to exactly what
    ``flock run --robots 4 --duration 30`` does; the fleet's tables alone as ``--fleet`` or
    ``[run] fleet`` too; none of them is a fleet for host agents (``run_fleet``)."""
    short = read_run_config(None, {"robots": 4, "duration_s": 30.0})
    assert read_run_config(EXAMPLE) == short
    fleet = tmp_path / "emu.toml"
    fleet.write_text(tomli_w.dumps(fleet_tables()), encoding="utf-8")
    assert read_run_config(None, {"fleet": str(fleet), "duration_s": 30.0}) == short
    run = tmp_path / "run.toml"
    run.write_text('[run]\nfleet = "emu.toml"\nduration_s = 30.0\n', encoding="utf-8")
    assert read_run_config(run) == short
    inline = tmp_path / "inline.toml"
    inline.write_text(dump_toml({"run": {"duration_s": 30.0}, "fleet": fleet_tables()}), encoding="utf-8")
    assert read_run_config(inline) == short
    for path in (EXAMPLE, run, inline):
        assert run_fleet(path) is None and configured_fleet(path).on_world
    assert run_fleet(None, {"fleet": str(fleet)}) is None


def test_the_short_form_is_a_fleet(tmp_path) -> None:
    """``emulated_fleet(n)`` is the fleet ``--robots n`` stands for: written out and run
    from, the configuration is the short form's (and its run folder's ``config.toml`` reads
    back to it: the resolved run names no fleet)."""
    path = tmp_path / "f.toml"
    path.write_text(dump_fleet(emulated_fleet(3)), encoding="utf-8")
    cfg = read_run_config(None, {"fleet": str(path), "seed": 7, "clock": "realtime"})
    assert cfg == read_run_config(None, {"robots": 3, "seed": 7, "clock": "realtime"})
    assert cfg.run.fleet == "" and load_fleet(path).on_world
    back = tmp_path / "config.toml"
    back.write_text(cfg.to_toml(), encoding="utf-8")
    assert read_run_config(back) == cfg


def test_what_the_fleet_says_reaches_the_emulated_rig(tmp_path) -> None:
    """Robots' names (the world's prefix), colours, the loop's frame period, seed and gains,
    the arena, the link, the agent's FIFO priority and the live view come from the fleet; the
    command line's seed and gains win; the run's own ``[live]`` wins over the fleet's."""
    d = fleet_tables()
    d["robots"] = [{"name": f"LAB-{i:03d}"} for i in range(3)]
    d["palette"] = {"colours": [[255, 0, 0], [0, 255, 0], [0, 0, 255]]}
    d["loop"] = {"frame_period_s": 0.05, "seed": 3, "model": {"k_att": 0.2, "k_par": 0.05}}
    d["arena"] = {"half_m": 1.0, "radius_m": 0.03}
    d["link"] = {"command_interval_s": 0.1}
    d["agent"] = {"worker_fifo_priority": 0}
    d["live"] = {"enabled": False, "update_hz": 4.0}
    path = tmp_path / "f.toml"
    path.write_text(tomli_w.dumps(d), encoding="utf-8")
    cfg = read_run_config(None, {"fleet": str(path)})
    r = cfg.run
    assert (r.robots, r.frame_period_s, r.seed, r.k_att, r.k_par, r.clock) == (3, 0.05, 3, 0.2, 0.05, "lockstep")
    assert cfg.world.name(2) == "LAB-002" and (cfg.world.arena_half_m, cfg.world.radius_m) == (1.0, 0.03)
    assert cfg.admin.palette.colours == ((255, 0, 0), (0, 255, 0), (0, 0, 255)) and cfg.admin.palette.robots == 3
    assert cfg.admin.panorama.robot_radius_m == 0.03 and cfg.worker.link.command_interval_s == 0.1
    assert (cfg.loop.model.k_att, cfg.loop.frame_period_s, cfg.world.frame_period_s) == (0.2, 0.05, 0.05)
    assert cfg.live.update_hz == 4.0 and not cfg.live.enabled
    again = read_run_config(None, {"fleet": str(path), "seed": 9, "k_att": 0.1})
    assert (again.run.seed, again.loop.seed, again.loop.model.k_att) == (9, 9, 0.1)
    own = tmp_path / "run.toml"
    own.write_text('[run]\nfleet = "f.toml"\n[live]\nupdate_hz = 2.0\n', encoding="utf-8")
    assert read_run_config(own).live.update_hz == 2.0


def _bad(tmp_path, change) -> Path:
    d = fleet_tables()
    change(d)
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(d), encoding="utf-8")
    return path


@pytest.mark.parametrize(
    "change, given, message",
    [
        (lambda d: d["robots"][1].update(name="SB-X"), {}, r"robots\[1\]\.name = 'SB-X': .*here 'SB-E001'"),
        (lambda d: d["robots"][2].update(identity=7), {}, r"robots\[2\]\.identity = 7: on the emulated rig"),
        (lambda d: d["robots"][0].update(yaw_offset_deg=5.0), {}, r"robots\[0\]\.yaw_offset_deg = 5\.0"),
        (lambda d: d["hosts"][0].update(runner="ssh"), {}, r"hosts\[0\]\.runner = 'ssh': the emulated rig's"),
        (
            lambda d: d["hosts"][0]["adapters"].append({"name": "hci1"}),
            {},
            r"hosts\[0\]\.adapters\[1\]\.relay = '': a fleet's robots are all the emulated world's",
        ),
        (lambda d: None, {"robots": 3}, r"run\.robots = 3: on a fleet it is the fleet's \[\[robots\]\]"),
        (lambda d: None, {"source": "daheng"}, r"run\.source = 'daheng': the fleet's robots are the emulated"),
    ],
)
def test_what_the_emulated_rig_cannot_be_is_refused_naming_the_key(tmp_path, change, given, message) -> None:
    path = _bad(tmp_path, change)
    with pytest.raises(ConfigError, match=message):
        read_run_config(None, {"fleet": str(path), **given})


def test_a_run_value_the_fleet_decides_otherwise_is_refused(tmp_path) -> None:
    """In one file, ``[run] frame_period_s`` against the fleet's ``[loop]`` is refused, not
    ignored; a ``[loop]`` of the run's own beside a fleet file's too; a fleet file holding a
    run's tables is a ``--config``, not a ``--fleet``; a relay of ``"world"`` is no address a
    host agent can use."""
    text = EXAMPLE.read_text(encoding="utf-8")
    one = tmp_path / "one.toml"
    one.write_text(text.replace("duration_s = 30.0", "duration_s = 30.0\nframe_period_s = 0.05"), encoding="utf-8")
    with pytest.raises(
        ConfigError, match=r"run\.frame_period_s = 0\.05: on a fleet it is loop\.frame_period_s \(0\.025\)"
    ):
        read_run_config(one)
    fleet = tmp_path / "emu.toml"
    fleet.write_text(tomli_w.dumps(fleet_tables()), encoding="utf-8")
    two = tmp_path / "two.toml"
    two.write_text('[run]\nfleet = "emu.toml"\n[loop]\nliveness = 5\n', encoding="utf-8")
    with pytest.raises(ConfigError, match=r"\[loop\]: on a fleet the loop is the fleet's \[loop\]"):
        read_run_config(two)
    with pytest.raises(ConfigError, match=r"\[run\] is a run's table: give this file as --config"):
        read_run_config(None, {"fleet": str(EXAMPLE)})
    host = load_fleet(fleet).hosts[0]
    with pytest.raises(ConfigError, match=r"relay = 'world': the emulated world's relay"):
        host.adapters[0].relay_host_port()
    with pytest.raises(ConfigError, match=r"its robots are the emulated world's .* no host agents"):
        fleet_op(load_fleet(fleet), fleet, "up")
    typo = tmp_path / "typo.toml"  # a fleet's table without the fleet: a misplaced [admin.palette]
    typo.write_text("[run]\nrobots = 2\n[palette]\ncolours = [[255, 0, 0]]\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"palette: a fleet file's key, but this file has no \[\[hosts\]\]"):
        read_run_config(typo)


RUN = {"record_every": 4, "video_every": 1, "duration_s": 0.5}


def _one_file(tmp_path: Path) -> Path:
    """A run and its emulated fleet of two robots in one file, lockstep."""
    fleet = fleet_tables()
    fleet["robots"] = fleet["robots"][:2]
    one = tmp_path / "one.toml"
    one.write_text(tomli_w.dumps({**fleet, "run": {**RUN, "clock": "lockstep"}}), encoding="utf-8")
    return one


def _run(runs: dict[str, FlockRun]) -> None:
    try:
        for run in runs.values():
            assert run.wait(240) == 0, run.lines[-10:]
    finally:
        for run in runs.values():
            run.kill()


def test_the_fleet_form_runs_the_emulated_rig(tmp_path) -> None:
    """``flock run --config`` of a run with its emulated fleet in one file writes the folder
    the short form writes (:data:`test_fleet_run.EMULATED_FOLDER`), whose ``config.toml`` is
    the short form's (so, in lockstep, the same run: ``test_run``'s determinism; with
    ``--runslow`` both side by side)."""
    _run({"fleet": FlockRun(tmp_path / "fleet", _one_file(tmp_path), tmp_path)})
    folder = tmp_path / "fleet"
    assert {p.name for p in folder.iterdir()} == EMULATED_FOLDER
    assert read_run_config(folder / "config.toml") == read_run_config(None, {**RUN, "robots": 2})
    frames = [f for f in read_log(folder / "log.bin") if f["k"] == "frame"]
    summary = json.loads((folder / "summary.json").read_text())
    assert len(frames) == summary["frames"] == 20 and not summary["health"]["degraded"]


@pytest.mark.slow
def test_the_fleet_form_and_the_short_form_run_the_same(tmp_path) -> None:
    """The same run from the fleet form and from ``--robots 2``, side by side in lockstep:
    the same files, the same config.toml, the same trajectories bit for bit, the same P, M, O."""
    short = tmp_path / "short.toml"
    short.write_text(dump_toml({"run": {**RUN, "robots": 2}}), encoding="utf-8")
    one = _one_file(tmp_path)
    _run({"fleet": FlockRun(tmp_path / "fleet", one, tmp_path), "short": FlockRun(tmp_path / "short", short, tmp_path)})
    a, b = tmp_path / "fleet", tmp_path / "short"
    assert sorted(p.name for p in a.iterdir()) == sorted(p.name for p in b.iterdir())
    assert (a / "config.toml").read_text() == (b / "config.toml").read_text()
    xy = [[f["true_xy"] for f in read_log(x / "log.bin") if f["k"] == "frame"] for x in (a, b)]
    assert len(xy[0]) == 20 and xy[0] == xy[1]
    sa, sb = (json.loads((x / "summary.json").read_text()) for x in (a, b))
    assert [sa[k] for k in ("P", "M", "O", "frames")] == [sb[k] for k in ("P", "M", "O", "frames")]


FLEET = """
name = "lab"
[administrator]
host = "cam"
address = "127.0.0.1"
[[hosts]]
name = "cam"
address = "127.0.0.1"
runner = "local"
[live]
update_hz = 5.0
token_file = "token"
[[robots]]
name = "SB-0001"
"""


def test_a_fleet_runs_live_view_follows_the_runs_live_table(tmp_path) -> None:
    """On a real fleet the run's ``[live]`` is the live view when its TOML has one (the fleet
    administrator serves what the run folder's fleet copy says), else the fleet file's (its
    token file's path made absolute); the run folder's ``config.toml`` reads back to it."""
    lab = tmp_path / "lab"
    lab.mkdir()
    (lab / "fleet.toml").write_text(FLEET, encoding="utf-8")
    run = lab / "run.toml"
    run.write_text('[run]\nfleet = "fleet.toml"\nsource = "daheng"\n', encoding="utf-8")
    cfg = read_run_config(run)
    assert cfg.live.update_hz == 5.0 and cfg.live.token_file == str(lab / "token")
    run.write_text(run.read_text() + "[live]\nupdate_hz = 2.0\nenabled = false\n", encoding="utf-8")
    cfg = read_run_config(run)
    assert (cfg.live.update_hz, cfg.live.enabled, cfg.live.token_file) == (2.0, False, "")
    folder = tmp_path / "folder"
    folder.mkdir()
    run_fleet_copy(load_fleet(lab / "fleet.toml"), folder / "fleet.toml", cfg)
    assert load_fleet(folder / "fleet.toml").live == cfg.live
    ran = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, fleet="fleet.toml"))
    (folder / "config.toml").write_text(ran.to_toml(), encoding="utf-8")
    assert read_run_config(folder / "config.toml") == ran
