"""The live view's additions: trails, frame rate and skipped frames, the latency plot, lost
robots, the arena's outline with a scale bar, the flock's phase apart from the run's state.

``flock run``'s feed (:class:`deploy.run.liveview.LiveFeed`) is driven directly with frames
of known poses on a real server on a loopback port; the page is then checked in headless
Chromium (skipped without it unless ``VISFLOCK_REQUIRE_BROWSER=1``).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import socket
import time
import urllib.request
from types import SimpleNamespace

import numpy as np
import pytest
from test_live import CHROMIUM, CHROMIUM_ARGS

from administrator.live import TRAIL_POINTS, TRAIL_S, LiveState, snapshot
from deploy.run.config import load_run_config, resolve
from deploy.run.liveview import LiveFeed

pytestmark = pytest.mark.rig

N = 6
PERIOD_S = 0.1  # scene seconds between the frames fed


def run_config(clock: str = "realtime"):
    return resolve(
        load_run_config(
            {
                "run": {"robots": N, "video_every": 0, "clock": clock, "frame_period_s": PERIOD_S},
                "live": {"update_hz": 100.0},
            }
        )
    )


def vision():
    # the camera's 1920 x 1200 px onto 2.4 m x 1.5 m centred on the arena
    def px_to_arena(px):
        px = np.asarray(px, float)
        return np.column_stack([px[:, 0] / 1920 * 2.4 - 1.2, 0.75 - px[:, 1] / 1200 * 1.5])

    return SimpleNamespace(calibration=SimpleNamespace(px_to_arena=px_to_arena), anchor_m=None)


def milling_poses(k: int) -> tuple[np.ndarray, np.ndarray]:
    """Robots on a 0.3 m circle turning round it: M near 1, P near 0."""
    a = 2 * math.pi * np.arange(N) / N + 0.05 * k
    return 0.3 * np.column_stack([np.cos(a), np.sin(a)]), a + math.pi / 2


def schooling_poses(k: int) -> tuple[np.ndarray, np.ndarray]:
    """Robots in two rows all heading +x, moving along: P = 1, M near 0."""
    xy = np.column_stack([np.arange(N) % 3 * 0.15 - 0.5 + 0.02 * k, np.arange(N) // 3 * 0.15])
    return xy, np.zeros(N)


def health_row(robot: int) -> dict:
    """One robot's row as :func:`administrator.live.health_table` gives it, a ready local
    worker whose capture -> command latency is ``20 + robot`` ms."""
    return {
        "robot": robot,
        "state": "ready",
        "host": "here",
        "pid": 1000 + robot,
        "heard_ms": 5.0,
        "latency_ms": 20.0 + robot,
        "link": "up",
        "reason": "ok",
        "yaw_deg": 0.0,
        "stale_dropped": 0,
        "invalid_dropped": 0,
        "battery_v": 4.1,
        "battery": "ok",
    }


class Feed:
    """A LiveFeed on its own server; ``health`` rows as the control plane would give them."""

    def __init__(self, tmp_path, clock: str = "realtime") -> None:
        self.es = contextlib.ExitStack()
        self.rows = {r: health_row(r) for r in range(N)}
        self.feed = LiveFeed(
            self.es,
            run_config(clock),
            tmp_path,
            vision(),
            lambda _source: None,
            lambda: {"robots": [dict(v) for v in self.rows.values()], "hosts": []},
            lambda _line: None,
        )
        self.feed.set_phase("running")
        self.world_frame = 0

    def frames(self, poses, count: int, inactive: set[int] = frozenset(), unseen=(), skip_at: int = -1) -> None:
        for k in range(count):
            xy, h = poses(k)
            xy, h = xy.copy(), h.copy()
            for r in unseen:
                xy[r], h[r] = np.nan, np.nan
            if k == skip_at:
                self.world_frame += 2  # two of the world's frames the pipeline was too slow for
            snap = SimpleNamespace(scene_ns=int(round(self.world_frame * PERIOD_S * 1e9)), frame=self.world_frame)
            res = SimpleNamespace(xy_m=xy, heading_m=h)
            pans = [SimpleNamespace(edges=np.array([[-0.2, 0.2]]), anchor=None) for _ in range(N)]
            self.feed.hold(self.world_frame, snap, res, list(range(N)), pans, None, None)
            time.sleep(1.05 / self.feed.cfg.live.update_hz)  # every frame is due on the page
            self.feed.flush(set(inactive))
            self.world_frame += 1

    def state(self) -> dict:
        with urllib.request.urlopen(f"{self.feed.server.url}state.json", timeout=5) as r:
            return json.loads(r.read())

    def close(self) -> None:
        self.es.close()


@pytest.fixture
def feed(tmp_path):
    f = Feed(tmp_path)
    yield f
    f.close()


def test_the_state_carries_rate_skipped_latency_trails_and_the_arena(feed):
    feed.frames(milling_poses, 40, skip_at=20)
    s = feed.state()
    rate = s["rate"]
    assert rate["frames"] == 40 and rate["skipped_frames"] == 2
    assert rate["skipped_fraction"] == pytest.approx(2 / 42, abs=1e-4)
    assert rate["designed_fps"] == pytest.approx(1 / PERIOD_S)
    assert rate["achieved_per"] == "wall second" and 0 < rate["achieved_fps"] < 100
    assert rate["tracked_fraction"] == 1.0
    # 2 of 42 frames skipped (4.8 %) is within health.max_skipped_fraction (5 %)
    assert not any("skipped" in d for d in s["run_health"]["degraded"])
    assert s["info"]["arena_outline_m"] == [[-1.35, -1.35], [1.35, 1.35]]
    # one clock: the run's seconds, frame 0 at 0 s (the skip moves the scene on)
    assert s["scene_s"] == pytest.approx(41 * PERIOD_S)
    # the latency: one p50/p99 bin per second of the run's clock, of the rows' 20 ... 25 ms
    bins = s["latency_history"]
    assert [b[0] for b in bins] == [0, 1, 2, 3]
    assert all(20.0 <= b[1] <= b[2] <= 25.0 and b[3] > 0 for b in bins)
    # a trail per robot, its newest point the robot's position now, at most TRAIL_S seconds long
    xy, _ = milling_poses(39)
    for r in range(N):
        trail = s["trails"][str(r)]
        assert trail[-1][1:] == pytest.approx(xy[r].tolist(), abs=1e-4)
        assert trail[-1][0] - trail[0][0] <= TRAIL_S
    assert s["lost"] == [] and s["phase"] == "running"


def test_the_flock_phase_is_named_apart_from_the_runs_state(tmp_path):
    labels = {}
    for name, poses in (("milling", milling_poses), ("schooling", schooling_poses)):
        (tmp_path / name).mkdir()
        f = Feed(tmp_path / name)
        try:
            f.frames(poses, 20)
            s = f.state()
            labels[name] = s["flock_phase"]["label"]
            assert s["phase"] == "running"
        finally:
            f.close()
    assert labels == {"milling": "milling", "schooling": "schooling"}


def test_lost_robots_are_marked_by_kind_at_their_last_position(feed):
    feed.frames(schooling_poses, 10)
    last, _ = schooling_poses(9)
    feed.rows[2]["link"] = "down"
    feed.frames(schooling_poses, 5, inactive={3}, unseen=(1, 3))
    s = feed.state()
    lost = {m["id"]: m for m in s["lost"]}
    assert {r: m["kind"] for r, m in lost.items()} == {1: "unseen", 2: "link", 3: "worker"}
    assert [lost[1]["x_m"], lost[1]["y_m"]] == pytest.approx(last[1].tolist(), abs=1e-4)  # last seen
    assert lost[3]["since_s"] == pytest.approx(10 * PERIOD_S)
    assert s["run_health"]["lost_robots"] == [3]
    assert any("robot 3 lost" in d for d in s["run_health"]["degraded"])
    feed.feed.ended()
    s = feed.state()
    assert s["phase"] == "ended" and s["run_health"]["final"] is True


def test_trails_are_bounded_in_points_and_seconds():
    state = LiveState({"robots": 1}, 50)
    for k in range(3 * TRAIL_POINTS):
        robots = [{"id": 0, "x_m": 0.001 * k, "y_m": 0.0, "heading_rad": 0.0, "status": "seen"}]
        state.update(snapshot(k, 0.001 * k, 0.0, robots, None, None, {}, {"P": 1.0}, {"robots": [], "hosts": []}))
    s = json.loads(state.state_json(None))
    assert len(s["trails"]["0"]) == TRAIL_POINTS and len(s["history"]) == 50
    for k in range(10):  # then far apart in time: only the last TRAIL_S seconds stay
        robots = [{"id": 0, "x_m": 0.0, "y_m": 0.0, "heading_rad": 0.0, "status": "seen"}]
        state.update(snapshot(k, 10.0 + k, 0.0, robots, None, None, {}, {"P": 1.0}, {"robots": [], "hosts": []}))
    trail = json.loads(state.state_json(None))["trails"]["0"]
    assert [p[0] for p in trail] == [14.0, 15.0, 16.0, 17.0, 18.0, 19.0]


def test_the_fleet_administrators_feed_gives_the_same_keys():
    """``flock loop admin``'s feed (the world's true poses): rate, skipped, lost robots by
    kind (a lost worker, a link down), latency, phase."""
    from administrator.live import LiveServer, LiveSettings
    from deploy.fleet.admin import _FleetLive

    fleet = SimpleNamespace(
        identity_indices=list(range(N)),
        loop=SimpleNamespace(frame_period_s=PERIOD_S, model=SimpleNamespace(anchor=False)),
        live=SimpleNamespace(update_hz=100.0),
        arena=SimpleNamespace(radius_m=0.036, anchor_m=(0.0, 0.0)),
    )
    here = socket.gethostname()

    def worker(r: int, state: str = "ready", link: str = "up"):
        return SimpleNamespace(
            state=state,
            host=here,
            pid=100 + r,
            last_heard_ns=time.monotonic_ns(),
            telemetry=SimpleNamespace(link=link, counters={}),
            reason="ok",
        )

    workers = {r: worker(r) for r in range(N)}
    workers[1] = worker(1, link="down")
    workers[2] = worker(2, state="lost")
    hub = SimpleNamespace(control=SimpleNamespace(workers=workers, hosts={}))
    info = {"robots": N, "arena_m": [[-1.35, -1.35], [1.35, 1.35]], "history_points": 100}
    with LiveServer(LiveSettings(), LiveState(info, 100), lambda _s: None) as server:
        live = _FleetLive(fleet, list(range(N)), server)
        live.latency_ms.update({r: 30.0 for r in range(N)})
        world_frame = 0
        for k in range(20):
            xy, h = milling_poses(k)
            world_frame += 3 if k == 10 else 1  # two frames the loop was too slow for
            pans = [SimpleNamespace(edges=np.array([[-0.2, 0.2]]), anchor=None) for _ in range(N)]
            frame = SimpleNamespace(robots=list(range(N)), panoramas=pans, scene_ns=int(world_frame * PERIOD_S * 1e9))
            res = SimpleNamespace(frame=frame, snapshot=SimpleNamespace(positions=xy, headings=h, frame=world_frame))
            live.frame(k + 1, res, hub)
            time.sleep(0.0105)
        live.ended(hub)
        with urllib.request.urlopen(f"{server.url}state.json", timeout=5) as r:
            s = json.loads(r.read())
    assert s["rate"]["frames"] == 20 and s["rate"]["skipped_frames"] == 2
    assert {m["id"]: m["kind"] for m in s["lost"]} == {1: "link", 2: "worker"}
    assert s["run_health"] == {
        "degraded": [
            "2 frames skipped, 9.1 % of the source's (health.max_skipped_fraction 0.05)",
            "robot 2 lost (health.max_robots_lost 0)",
        ],
        "lost_robots": [2],
        "final": True,
    }
    assert s["phase"] == "ended" and s["flock_phase"]["label"] == "milling"
    assert s["latency_history"] and all(b[1] == b[2] == 30.0 for b in s["latency_history"])


def browser_or_skip():
    """playwright driving Debian's Chromium, as tests/test_live.py's browser test."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        sync_playwright = None
    if sync_playwright is None or CHROMIUM is None:
        why = "the live view's browser test needs playwright and Debian's chromium (apt-get install chromium)"
        if os.environ.get("VISFLOCK_REQUIRE_BROWSER") == "1":
            pytest.fail(why)
        pytest.skip(why)
    return sync_playwright


def test_the_page_draws_the_scale_bar_phase_rate_and_lost_marks_in_chromium(feed):
    sync_playwright = browser_or_skip()
    feed.frames(milling_poses, 15)
    feed.frames(milling_poses, 5, inactive={4}, unseen=(4,))
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_context(bypass_csp=True).new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.goto(feed.feed.server.url)
            page.wait_for_function("document.getElementById('flock-phase').textContent === 'milling'", timeout=20_000)
            assert page.text_content("#phase") == "running"
            # 2.7 m of arena on the 640 px canvas: the bar is the longest 1-2-5 length under a fifth
            assert page.text_content("#scale") == "0.5 m"
            assert page.get_attribute("#overhead", "data-lost") == "4:worker"
            assert int(page.get_attribute("#latency", "data-bins")) >= 1
            assert page.text_content("#fps-designed") == "10.0"
            assert page.text_content("#skipped").startswith("0 ")
            bar = page.text_content("#health-bar")
            assert "DEGRADED" in bar and "robot 4 lost" in bar
            assert errors == []
        finally:
            browser.close()
