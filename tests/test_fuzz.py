"""Fuzzing in CI (a thousand cases; ``flock fuzz --cases 100000`` is the benchmark run):
every decoder and the fleet loader either accept or reject with their own error, every
rejection is counted, and a real worker fed every case never moves its emulated BOLT."""

from __future__ import annotations

import pytest

from deploy.stress.fuzz import WorkerSink, fuzz

from loophelp import world_process

pytestmark = pytest.mark.rig


def test_fuzz_no_crash_no_motion(tmp_path) -> None:
    with world_process(1, "realtime") as (_, info, world):
        sink = WorkerSink(info, str(tmp_path))
        try:
            report = fuzz(1000, seed=1, worker_sink=sink)
        finally:
            sink.close()
        bolt = world.state()["robots"][0]
    assert report["total_crashes"] == 0, report
    for name in ("panorama", "control", "world_request", "world_reply", "world_poses", "subscription", "fleet"):
        r = report[name]
        assert r["cases"] == r["accepted"] + r["rejected"] and r["rejected"] > 0, (name, r)
    assert report["fleet"]["accepted"] > 0  # some mutations leave a valid fleet: the loader is not refusing all
    assert sink.enabled_by_fuzz == 0
    assert not [e for e in bolt["events"] if e[0] == "go"], bolt["events"]
    assert sink.worker.counts["invalid_dropped"] > 0 and sink.worker.counts["acted"] == 0
