"""The live page's latency plot holds every acted frame's latencies, not one sample per page
update: 40 frames a second, the page updated every 10th frame."""

from __future__ import annotations

import json

import numpy as np

from administrator.live import LiveState


def _update(state: LiveState, t: float, latency_ms: float) -> None:
    # what a page update carries: the health table's newest latency per robot (the old source)
    health = {"robots": [{"robot": r, "latency_ms": latency_ms, "state": "ready"} for r in range(3)]}
    robots = [{"id": r, "x_m": 0.0, "y_m": 0.0, "status": "ready"} for r in range(3)]
    state.update({"frame": 0, "scene_s": t, "robots": robots, "health": health})


def test_every_frames_latencies_are_binned_per_second():
    state = LiveState({}, 100)
    rng = np.random.default_rng(0)
    fed = {0: [], 1: []}
    for k in range(100):  # 2.5 s at 40 frames/s
        t = k / 40
        samples = rng.uniform(2.0, 6.0, 3)
        if int(t) in fed:
            fed[int(t)].extend(samples)
        state.add_latencies(t, samples)
        if k % 10 == 9:
            _update(state, t, 99.0)  # the health table's sample is not what the plot shows any more
    bins = json.loads(state.state_json(None))["latency_history"]
    assert [b[0] for b in bins] == [0, 1]  # second 2 is still filling
    for b in bins:
        got = np.asarray(fed[b[0]])
        assert b[3] == 120 == got.size
        assert b[1] == round(float(np.percentile(got, 50)), 3) and b[2] == round(float(np.percentile(got, 99)), 3)


def test_a_loop_that_reports_no_latencies_still_gets_the_sampled_plot():
    state = LiveState({}, 100)
    for k in range(25):
        _update(state, k / 10, 30.0)
    bins = json.loads(state.state_json(None))["latency_history"]
    assert [b[0] for b in bins] == [0, 1] and all(b[1] == b[2] == 30.0 and b[3] == 30 for b in bins)
