"""The fault scenarios of ``flock faults`` on real processes (network namespaces where the
machine allows, else loopback): world, CURVE administrator and two host agents with their
workers and spherov2 links. Each scenario must stop every affected robot within the goal
(300 ms) plus a stated margin for this shared 2-core machine, act on no stale frame, and
recover without a person. Also checked here: the host agent connects one robot at a time
per adapter and reports its health to the administrator."""

from __future__ import annotations

import pytest

from deploy.faults import SCENARIOS, STOP_GOAL_MS, run_scenario
from deploy.lab import Lab
from loophelp import lock_dir  # noqa: F401 (autouse fixture)

MARGIN_MS = 150.0   # scheduling on a loaded 2-core machine (the goal itself is 300 ms)


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    with Lab(tmp_path_factory.mktemp("faults"), hosts=2, robots_per_host=2) as lab:
        lab.wait_driving(timeout_s=90)
        yield lab


@pytest.mark.parametrize("name", SCENARIOS)
def test_scenario(lab, name) -> None:
    r = run_scenario(lab, name)
    if "skipped" in r:
        pytest.skip(r["skipped"])
    assert "error" not in r, r
    assert r["stop_ms"] <= STOP_GOAL_MS + MARGIN_MS, r
    assert r["detect_ms"] is not None and r["detect_ms"] <= r["stop_ms"] + 1.0, r
    assert r["stale_acted"] == 0, r
    assert r["recover_ms"] is not None, r
    assert not r.get("moved_during_fault", False), r


def test_agent_connects_one_robot_at_a_time_per_adapter(lab) -> None:
    for h in lab.host_names:
        evs = [e for e in lab.events_of(f"agent-{h}") if e["event"] in ("started", "running")]
        first = [e for e in evs if e["event"] == "started"][:2]
        running = [e for e in evs if e["event"] == "running"]
        assert len(first) == 2 and running, evs
        # the second worker of the adapter started only after the first one had connected
        first_running = next(e for e in running if e["robot"] == first[0]["robot"])
        assert first[1]["at_ns"] >= first_running["at_ns"], evs


def test_agents_report_health_and_the_authenticator_saw_only_known_keys(lab) -> None:
    stats = lab.events_of("admin", "stats")[-1]
    assert set(stats["hosts"]) == set(lab.host_names) and set(stats["hosts"].values()) == {"up"}
    assert stats["auth"]["accepted"] >= 2 * lab.n and stats["auth"]["unknown_key"] == 0
    assert stats["topics"]["refused_user"] == 0 and stats["topics"]["applied"] >= lab.n
