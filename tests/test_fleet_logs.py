"""A fleet run's workers' log lines into ``run.log`` (:mod:`deploy.fleet.workerlogs`), on
loopback: the lines a host's workers write during the run, and only those, reach the run's
log named by robot and host, as they are written; a chatty worker's are capped and counted,
never blocking it; a host that cannot be reached is said, not waited for."""

from __future__ import annotations

import shutil
import threading
import time
from pathlib import Path

import pytest

from deploy.fleet.plan import fleet_from_mapping
from deploy.fleet.workerlogs import WorkerLogs, relabel, worker_log_path
from deploy.run.log import TextLog, child_line
from shared.logs import format_line, parse_line


def lab(tmp_path: Path, extra_hosts: list[dict] | None = None):
    hosts = [
        {"name": "a", "address": "127.0.0.1", "runner": "local", "state_dir": str(tmp_path / "st-a")},
        {"name": "b", "address": "127.0.0.1", "runner": "local", "state_dir": str(tmp_path / "st-b")},
        *(extra_hosts or []),
    ]
    robots = [
        {"name": "SB-0001", "host": "a"},
        {"name": "SB-0002", "id": 7, "host": "b"},
        {"name": "SB-0003", "host": "a"},
    ]
    robots += [{"name": f"SB-X{i}", "host": h["name"]} for i, h in enumerate(extra_hosts or [])]
    return fleet_from_mapping(
        {
            "administrator": {"host": "a", "address": "127.0.0.1"},
            "limits": {"camera_host": 10},
            "hosts": hosts,
            "robots": robots,
        }
    )


def append(path: str, text: str) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(text)


def wait_for(cond, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def test_workers_lines_reach_the_run_log_named_by_robot_and_host(tmp_path) -> None:
    fleet = lab(tmp_path)
    p0, p7, p2 = (worker_log_path(fleet.host(h).state_dir, r) for h, r in (("a", 0), ("b", 7), ("a", 2)))
    append(p0, format_line("flock-worker", "INFO", "pyrobot.worker", "an earlier run's line") + "\n")
    text_log = TextLog(tmp_path / "run.log")
    said: list[str] = []
    logs = WorkerLogs(fleet, lambda name, line: child_line(text_log, said.append, 20, name, line), max_bytes=2000)
    logs.mark()
    # lines written before the copying starts are copied all the same (the mark is before them)
    append(p0, format_line("flock-worker", "INFO", "pyrobot.worker", "robot 0: link up") + "\n")
    logs.start()
    append(p7, format_line("flock-worker", "WARNING", "pyrobot.worker", "robot 7: stale") + "\n")  # a new file
    append(p0, "Traceback (most recent call last):\n")
    chatty = format_line("flock-worker", "DEBUG", "pyrobot.link", "x" * 100) + "\n"
    writer = threading.Thread(target=lambda: [append(p2, chatty) for _ in range(100)])
    writer.start()
    writer.join(5)
    run_log = tmp_path / "run.log"
    wait_for(lambda: all(x in run_log.read_text() for x in ("robot 7: stale", "Traceback", "worker-02@a")))
    report = logs.stop(quiet_s=0.3)
    text_log.close()
    lines = run_log.read_text().splitlines()
    recs = [parse_line(x) for x in lines]
    assert all(recs), lines  # every line a record
    assert not any("earlier run" in x for x in lines)
    by = {}
    for r in recs:
        by.setdefault(r["process"], []).append(r)
    assert [r["message"] for r in by["worker-00@a"]] == ["robot 0: link up", "Traceback (most recent call last):"]
    assert by["worker-00@a"][1]["level"] == "STDERR"
    assert [(r["level"], r["message"]) for r in by["worker-01@b"]] == [("WARNING", "robot 7: stale")]
    assert said[0] == "worker-01@b: warning: robot 7: stale"  # warnings to the terminal too
    assert len(said) == 2 and said[1].startswith("worker-02@a: warning: ") and "not copied" in said[1]
    # the chatty one: capped at 2000 bytes, the rest counted and said
    w2 = report["workers"]["worker-02@a"]
    assert w2["copied_bytes"] <= 2000 and w2["copied_lines"] + w2["dropped_lines"] == 100 and w2["dropped_lines"] > 0
    assert len(by["worker-02@a"]) == w2["copied_lines"] + 1 and "not copied" in by["worker-02@a"][-1]["message"]
    assert report["workers"]["worker-01@b"]["robot"] == 7 and report["errors"] == {}


def test_an_unreachable_host_is_said_and_not_waited_for(tmp_path) -> None:
    if shutil.which("ssh") is None:
        pytest.skip("no ssh client")
    bad = {"name": "c", "address": "127.0.0.1", "ssh_port": 1, "state_dir": "/nonexistent"}
    fleet = lab(tmp_path, [bad])
    got: list[tuple[str, str]] = []
    logs = WorkerLogs(fleet, lambda name, line: got.append((name, line)), timeout_s=5.0)
    t0 = time.monotonic()
    logs.mark()
    logs.start()
    append(worker_log_path(fleet.host("b").state_dir, 7), "plain text\n")
    wait_for(lambda: got)
    report = logs.stop(quiet_s=0.2)
    assert time.monotonic() - t0 < 8.0
    assert "c" in report["errors"] and set(report["errors"]) == {"c"}
    assert got[0][0] == "worker-01@b" and got[0][1] == "plain text"


def test_relabel_keeps_a_record_and_renames_its_process() -> None:
    line = format_line("flock-worker", "ERROR", "pyrobot.worker", "robot 3: lost", t_s=0.0)
    assert relabel(line, "worker-03@h") == "1970-01-01T00:00:00.000Z worker-03@h ERROR pyrobot.worker: robot 3: lost"
    assert relabel("not a record", "worker-03@h") == "not a record"
