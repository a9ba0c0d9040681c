"""The fault scenarios of ``flock faults`` on real processes (network namespaces where the
machine allows, else loopback): world, CURVE administrator and two host agents with their
workers and spherov2 links, the second host's data plane through the lab's data tap (the
frame scenarios' impostor publisher). Each scenario must stop every affected robot within the
goal (300 ms) and drive again within the goal (3 s) after the fault ends, plus stated margins
for this shared 2-core machine; act on no stale frame; end no process the fault did not kill;
and recover without a person. Also checked here: the host agent connects one robot at a time
per adapter and reports its health to the administrator; the scenario table's rows."""

from __future__ import annotations

import pytest

from deploy.stress.faults import RESUME_GOAL_MS, SCENARIOS, STOP_GOAL_MS, TABLE, faults_lab, main, run_scenario
from shared.errors import InputError

pytestmark = pytest.mark.rig

MARGIN_MS = 150.0  # scheduling on a loaded 2-core machine (the goal itself is 300 ms)
RESUME_MARGIN_MS = 3000.0  # likewise for driving again (the goal itself is 3 s)
# Found by these scenarios and not fixed yet (reported): a result beyond the margins there is
# an expected failure, and passes as soon as the fix lands.
KNOWN: dict[str, str] = {}  # scenario -> what is known to be wrong there (none now)


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    with faults_lab(tmp_path_factory.mktemp("faults"), hosts=2, robots_per_host=2) as lab:
        lab.wait_driving(timeout_s=90)
        yield lab


@pytest.mark.parametrize("name", SCENARIOS)
def test_scenario(lab, name) -> None:
    r = run_scenario(lab, name)
    if "skipped" in r:
        pytest.skip(r["skipped"])
    if name == "robot-asleep" and "never fell asleep" in r.get("error", ""):
        pytest.skip("the world's BOLTs do not sleep yet on the TCP link: " + r["error"])
    assert "error" not in r, r
    assert r["stale_acted"] == 0, r
    assert r["ended"] == [], r
    assert not r.get("moved_during_fault", False), r
    if TABLE[name].no_worker_lost:  # a stalled administrator, a bad frame, a stranger: no worker's fault
        assert r["admin_lost"] == 0, r
    if TABLE[name].affected == "none":
        assert not r["disturbed"] and not r.get("bystander_killed"), r
        return
    assert r["stop_ms"] <= STOP_GOAL_MS + MARGIN_MS, r
    assert r["detect_ms"] is not None and r["detect_ms"] <= r["stop_ms"] + 1.0, r
    if name in KNOWN and r["resume_ms"] > RESUME_GOAL_MS + RESUME_MARGIN_MS:
        pytest.xfail(f"{KNOWN[name]}: {r}")
    assert r["resume_ms"] is not None and r["resume_ms"] <= RESUME_GOAL_MS + RESUME_MARGIN_MS, r
    if "tap" in TABLE[name].needs:  # the bad frame really went out to the victim's worker
        assert r["injected_ms"] is not None, r
    if name == "kill-worker-held":
        assert r["link_held"] and r["held_ms"] is not None, r


def test_agent_connects_one_robot_at_a_time_per_adapter(lab) -> None:
    checked = 0
    for h in lab.host_names:
        evs = [e for e in lab.events_of(f"agent-{h}") if e["event"] in ("started", "running")]
        for adapter in {e["adapter"] for e in evs if e["event"] == "started"}:
            first = [e for e in evs if e["event"] == "started" and e["adapter"] == adapter][:2]
            if len({e["robot"] for e in first}) < 2:
                continue  # one robot on this adapter (the relay's)
            running = [e for e in evs if e["event"] == "running"]
            # the second worker of the adapter started only after the first one had connected
            first_running = next(e for e in running if e["robot"] == first[0]["robot"])
            assert first[1]["at_ns"] >= first_running["at_ns"], evs
            checked += 1
    assert checked >= 1


def test_agents_report_health_and_the_authenticator_saw_only_known_keys(lab) -> None:
    stats = lab.events_of("admin", "stats")[-1]
    assert set(stats["hosts"]) == set(lab.host_names) and set(stats["hosts"].values()) == {"up"}
    assert stats["auth"]["accepted"] >= 2 * lab.n and stats["auth"]["unknown_key"] == 0
    assert stats["topics"]["refused_user"] == 0 and stats["topics"]["applied"] >= lab.n


def test_every_scenario_is_a_row_of_the_table_and_unknown_names_are_refused() -> None:
    assert len(set(SCENARIOS)) == len(SCENARIOS) == len(TABLE)
    for name, sc in TABLE.items():
        row = sc.row()
        assert (
            row["scenario"] == name and row["doc"] and row["affected"] in ("robot", "relay", "host", "all", "none")
        ), row
        assert row["evidence"] in ("world", "worker"), row
        assert (sc.heal is None) == (sc.hold_s == 0.0), row  # a lasting fault is held, then healed
    for needed in (
        "sigstop-admin",
        "kill-worker-held",
        "robot-asleep",
        "oversized-frame",
        "future-frame",
        "foreign-control",
    ):
        assert needed in TABLE

    class Args:
        only = ["no-such-fault"]

    with pytest.raises(InputError, match="no-such-fault"):
        main(Args())
