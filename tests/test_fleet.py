"""Fleet files, planning, keys and the deploy command line (no processes beyond the CLI)."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest

from deploy.fleet.plan import PlanError, format_plan, load_fleet, parse_fleet, plan
from shared.bolt import identity_pattern
from shared.errors import ConfigError

from clihelp import flock

ROOT = Path(__file__).resolve().parents[1]
FLEET_40 = ROOT / "deploy" / "examples" / "fleet-40.toml"

SMALL = """
name = "small"
[administrator]
host = "cam"
address = "10.0.0.1"
[[hosts]]
name = "cam"
address = "10.0.0.1"
adapters = [{ name = "hci0" }]
[[hosts]]
name = "b"
address = "10.0.0.2"
adapters = [{ name = "hci0" }, { name = "hci1", capacity = 3 }]
"""


def robots(n: int, extra: str = "") -> str:
    return "".join(f'[[robots]]\nname = "SB-{i:04X}"\n{extra}' for i in range(n))


def test_fleet_40_plans_within_the_papers_limits() -> None:
    fleet = load_fleet(FLEET_40)
    assert len(fleet.robots) == 40 and len(fleet.hosts) == 7
    p = plan(fleet)
    assert len(p.placements) == 40
    assert len(p.on_host("cam")) <= 5
    for h in fleet.hosts:
        for a in h.adapters:
            assert len(p.on_adapter(h.name, a.name)) <= 6
    pinned = next(x for x in p.placements if x.index == 0)
    assert (pinned.host, pinned.adapter) == ("cam", "hci0")
    # identity patterns: distinct, from the palette rule shared with the default palette
    idents = {fleet.identity(i) for i in range(40)}
    assert len(idents) == 40
    # the fleet numbers patterns exactly as vision and the camera do
    pal = fleet.palette.config
    assert all(fleet.identity(i) == identity_pattern(fleet.identity_index(i), pal) for i in range(40))
    assert fleet.loop.model.k_att == 0.07 and fleet.loop.model.k_par == 0.16
    assert "SB-" in format_plan(fleet, p)


def test_impossible_plans_name_what_overflows() -> None:
    fleet = parse_fleet(SMALL + robots(15))  # room: cam 5 + b (6 + 3) = 14
    with pytest.raises(PlanError, match="does not fit.*15 robots, room for 14"):
        plan(fleet)
    plan(fleet, per_adapter=7)  # overridable: 5 + 7 + 3 = 15
    with pytest.raises(PlanError, match="camera host"):
        plan(parse_fleet(SMALL + robots(15)), camera_host=4, per_adapter=7)
    pinned = SMALL + robots(4, 'host = "b"\nadapter = "hci1"\n')
    with pytest.raises(PlanError, match="b/hci1, which is full: adapter hci1 on host b takes at most 3"):
        plan(parse_fleet(pinned))


def test_deploy_plan_command_exit_codes() -> None:
    ok = flock("deploy", "plan", str(FLEET_40), "--json")
    assert ok.returncode == 0, ok.stderr
    assert len(json.loads(ok.stdout)["robots"]) == 40
    bad = flock("deploy", "plan", str(FLEET_40), "--per-adapter", "4")
    assert bad.returncode != 0 and "does not fit" in bad.stderr and "bt-a [hci0 4/4" in bad.stderr


@pytest.mark.parametrize(
    "change, message",
    [
        (("capacity = 3", "capacity = 8"), r"hosts\[1\]\.adapters\[1\]\.capacity = 8: must be <= 7"),
        (('address = "10.0.0.2"', 'address = ""'), r"hosts\[1\]\.address = ''"),
        (('host = "cam"', 'host = "nowhere"'), "administrator.host = 'nowhere'"),
        (('name = "b"', 'name = "cam"'), r"hosts\[1\]\.name = 'cam': two hosts"),
        (('[[hosts]]\nname = "b"', '[[hosts]]\nsize = 3\nname = "b"'), r"unknown key hosts\[1\]\.size"),
    ],
)
def test_errors_name_the_key_and_the_value(change, message) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_fleet((SMALL + robots(2)).replace(*change, 1))


def test_robot_errors() -> None:
    with pytest.raises(ConfigError, match=r"robots\[1\]\.name = 'SB-0000': listed twice"):
        parse_fleet(SMALL + robots(1) + '[[robots]]\nname = "SB-0000"\n')
    with pytest.raises(ConfigError, match=r"robots\[1\]\.identity = 0: robot 'SB-0000' shows the same pattern"):
        parse_fleet(SMALL + robots(1) + '[[robots]]\nname = "SB-9999"\nidentity = 0\n')
    with pytest.raises(ConfigError, match=r"robots\[36\]\.identity = 36: the palette has 36 patterns"):
        parse_fleet(SMALL + robots(37))
    with pytest.raises(ConfigError, match=r"unknown key loop\.model\.k_at"):
        parse_fleet(SMALL + "[loop.model]\nk_at = 1\n")
    with pytest.raises(ConfigError, match=r"unknown key link\.ack"):
        parse_fleet(SMALL + "[link]\nack = 1\n")
    with pytest.raises(ConfigError, match="plain ZeroMQ between hosts"):
        parse_fleet(SMALL + '[security]\nmode = "plain"\n')


def test_link_config_per_adapter() -> None:
    fleet = parse_fleet(SMALL + robots(2) + "[link]\nack_timeout_s = 0.15\n")
    ble = fleet.link_config(0, "hci1", "")
    assert (ble.transport, ble.bt_adapter, ble.ack_timeout_s, ble.name) == ("bleak", "hci1", 0.15, "SB-0000")
    relay = fleet.link_config(1, "emu0", "tcp://198.19.0.1:50004", "b")
    assert (relay.transport, relay.tcp_host, relay.tcp_port, relay.bt_adapter) == ("tcp", "198.19.0.1", 50004, "b-emu0")


def test_deploy_keys_makes_owner_only_secrets(tmp_path) -> None:
    fleet_file = tmp_path / "fleet.toml"
    fleet_file.write_text(SMALL + robots(3), encoding="utf-8")
    r = flock("deploy", "keys", str(fleet_file), "--json")
    assert r.returncode == 0, r.stderr
    made = json.loads(r.stdout)["made"]
    assert sorted(made) == sorted(["admin", "robot-0", "robot-1", "robot-2", "host-cam", "host-b"])
    keys = tmp_path / "keys"
    assert stat.S_IMODE(keys.stat().st_mode) == 0o700
    for name in made:
        assert stat.S_IMODE((keys / f"{name}.key_secret").stat().st_mode) == 0o600
    again = json.loads(flock("deploy", "keys", str(fleet_file), "--json").stdout)
    assert again["made"] == [] and len(again["kept"]) == 6


def test_the_live_token_comes_from_the_fleets_administrator_key(tmp_path) -> None:
    """``flock deploy live-token``: whoever holds the fleet's administrator key derives the
    live view's token; new keys, a new token; the file is its owner's only."""
    from administrator.live import LiveSettings, fleet_token
    from shared.curve import load_secret

    fleet_file = tmp_path / "fleet.toml"
    fleet_file.write_text(SMALL + robots(2), encoding="utf-8")
    assert flock("deploy", "live-token", str(fleet_file), "--out", str(tmp_path / "t")).returncode != 0  # no keys yet
    assert flock("deploy", "keys", str(fleet_file)).returncode == 0
    out = tmp_path / "live.token"
    r = flock("deploy", "live-token", str(fleet_file), "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert stat.S_IMODE(out.stat().st_mode) == 0o600
    token = LiveSettings(host="0.0.0.0", token_file=str(out)).token()
    assert token == fleet_token(load_secret(tmp_path / "keys" / "admin.key_secret")[1])
    assert flock("deploy", "keys", str(fleet_file), "--force").returncode == 0
    assert flock("deploy", "live-token", str(fleet_file), "--out", str(out)).returncode == 0
    assert LiveSettings(host="0.0.0.0", token_file=str(out)).token() != token


def test_a_partial_loop_model_table_keeps_the_robot_model() -> None:
    """``[loop.model] k_att = ...`` changes the loop's robot model (no simulated delay, no
    noise: the rig brings its own), not the simulator's defaults (delay 2.4, noise 0.01)."""
    from shared.loop_settings import robot_model

    fleet = parse_fleet(SMALL + "[loop.model]\nk_att = 0.1\nanchor_radius_a = 1.0\n")
    assert fleet.loop.model == robot_model().replace(k_att=0.1, anchor_radius_a=1.0)
    assert fleet.loop.model.delay_tu == 0.0 and fleet.loop.model.k_noise == 0.0


def test_the_agent_gives_its_workers_the_fleets_fifo_priority(tmp_path) -> None:
    from deploy.fleet.host import worker_config

    for extra, want in (("", None), ("[agent]\nworker_fifo_priority = 20\n", 20)):
        fleet = parse_fleet(SMALL + robots(2) + extra)
        place = plan(fleet).on_host("b")[0]
        assert worker_config(fleet, place, tmp_path)["worker"].get("fifo_priority") == want
    with pytest.raises(ConfigError, match=r"agent\.worker_fifo_priority"):
        parse_fleet(SMALL + robots(1) + "[agent]\nworker_fifo_priority = 120\n")
    with pytest.raises(ConfigError, match=r"agent\.watchdog_s"):
        parse_fleet(SMALL + robots(1) + "[agent]\nwatchdog_s = 0.001\n")
