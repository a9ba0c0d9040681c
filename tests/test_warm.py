"""``flock warm``: every kernel family a first command calls lands in the disk cache."""

from __future__ import annotations

import json

from deploy.warm import FAMILIES

from clihelp import flock


def test_a_second_warm_compiles_nothing_in_any_family():
    # The first call compiles whatever the cache lacks (nothing after make's install, unless a
    # kernel was edited since); the second, in fresh processes, must find every kernel cached.
    assert flock("warm").returncode == 0
    res = flock("warm", "--json")
    assert res.returncode == 0, res.stderr
    done = json.loads(res.stdout)
    assert set(done) == set(FAMILIES)
    assert {name: got["compiled"] for name, got in done.items()} == {name: {} for name in FAMILIES}
    assert "already compiled" in res.stderr


def test_warming_one_family_and_refusing_an_unknown_one():
    res = flock("warm", "--only", "worker", "--json")
    assert res.returncode == 0, res.stderr
    assert list(json.loads(res.stdout)) == ["worker"]
    res = flock("warm", "--only", "vison")
    assert res.returncode == 2
    assert "--only vison" in res.stderr and "simulator, vision, worker" in res.stderr
