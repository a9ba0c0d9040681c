"""One clock for a run (deploy/run/clock.py): the live page and the video's overlay count
seconds from the run's first frame, as timeseries.csv and trajectories.parquet do, even when
the world's own clock started long before (a realtime world runs while vision compiles); the
video's frame rate is its frames' own.

The live view and the video are driven here directly, with the world's clock starting at
146 s, which a lockstep run (whose world starts at 0) could not show.
"""

from __future__ import annotations

import contextlib
import json
import time
import urllib.request
from types import SimpleNamespace

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

import deploy.run.outputs as outputs
from deploy.run.clock import RunClock, run_seconds
from deploy.run.config import read_run_config
from deploy.run.liveview import LiveFeed
from deploy.run.log import read_log
from deploy.run.outputs import VideoOutput
from deploy.run.video import VideoWriter, set_avi_rate
from shared.errors import InputError

from runhelp import FlockRun, write_config

pytestmark = pytest.mark.rig

NS = 1_000_000_000
WORLD_START_NS = 146 * NS  # where the world's clock stood at the run's first frame


def test_the_run_clock_starts_at_the_first_frame():
    clock = RunClock()
    assert clock.seconds(WORLD_START_NS) == 0.0
    assert clock.seconds(WORLD_START_NS + NS // 4) == 0.25
    assert clock.seconds(WORLD_START_NS) == 0.0  # the origin stays where the first frame put it
    np.testing.assert_allclose(run_seconds(np.array([5, 7, 12]) * NS), [0.0, 2.0, 7.0])
    assert run_seconds(np.zeros(0, np.int64)).size == 0


def video_frames(tmp_path, monkeypatch, scene_ns: list[int], every: int) -> tuple[list[str], float, int]:
    """Offer frames at ``scene_ns`` (frame indices 0, 1, ...) to a run's VideoOutput that
    keeps every ``every``-th; the overlay texts drawn, the file's rate and frame count."""
    cfg = read_run_config(None, {"clock": "lockstep", "video_every": every, "robots": 2})
    texts: list[str] = []
    draw = outputs.draw_overlay

    def spy(img, scale, seen, true_px, anchor_px, text, *rest):
        texts.append(text)
        return draw(img, scale, seen, true_px, anchor_px, text, *rest)

    monkeypatch.setattr(outputs, "draw_overlay", spy)
    raw = np.full((96, 128), 200, np.uint16)
    res = SimpleNamespace(robots=lambda: [])
    path = tmp_path / "video.avi"
    with contextlib.ExitStack() as es:
        video = VideoOutput(es, path, cfg, calibration=None)
        for k, t in enumerate(scene_ns):
            video.offer(k, raw, res, np.zeros((2, 2)), t, [], [], None, None)
    cap = cv2.VideoCapture(str(path))
    try:
        fps, count = cap.get(cv2.CAP_PROP_FPS), int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    finally:
        cap.release()
    return texts, fps, count


def test_the_video_counts_from_the_run_start_and_plays_lockstep_at_scene_pace(tmp_path, monkeypatch):
    period_ns = read_run_config(None).run.frame_period_s * NS
    every = 3
    texts, fps, count = video_frames(
        tmp_path, monkeypatch, [WORLD_START_NS + round(k * period_ns) for k in range(30)], every
    )
    assert count == 10 and len(texts) == 10
    assert texts[0].startswith("t =    0.00 s")
    assert texts[1].startswith(f"t = {every * period_ns / NS:7.2f} s")
    assert fps == pytest.approx(NS / (every * period_ns), rel=1e-3)  # 1 / scene seconds per video frame


def test_a_video_of_skipped_frames_plays_at_the_rate_they_were_recorded(tmp_path, monkeypatch):
    # realtime on a slow machine: the loop took the world's frames 0.37 s apart, not 0.025 s
    texts, fps, count = video_frames(
        tmp_path, monkeypatch, [WORLD_START_NS + round(k * 0.37 * NS) for k in range(12)], 2
    )
    assert count == 6 and texts[0].startswith("t =    0.00 s") and texts[-1].startswith("t =    3.70 s")
    assert fps == pytest.approx(1 / 0.74, rel=1e-3)
    assert (count - 1) / fps == pytest.approx(3.70, rel=1e-3)  # the video lasts what the scene did


def test_a_video_without_times_keeps_the_rate_it_opened_with(tmp_path):
    path = tmp_path / "v.avi"
    with VideoWriter(path, fps=25.0) as w:
        for i in range(4):
            w.write(np.full((48, 64, 3), 40 * i, np.uint8))
    assert w.rate == 25.0
    cap = cv2.VideoCapture(str(path))
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(25.0)
    cap.release()
    set_avi_rate(path, 7.5)
    cap = cv2.VideoCapture(str(path))
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(7.5) and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 4
    cap.release()


def test_set_avi_rate_refuses_what_is_not_an_avi(tmp_path):
    bad = tmp_path / "x.avi"
    bad.write_bytes(b"RIFF\x00\x00\x00\x00WAVEfmt ")
    with pytest.raises(InputError, match="not an AVI"):
        set_avi_rate(bad, 10.0)
    with pytest.raises(InputError, match="positive"):
        set_avi_rate(bad, float("nan"))


def test_the_live_page_counts_from_the_run_start(tmp_path):
    cfg = read_run_config(None, {"robots": 2})
    vision = SimpleNamespace(
        calibration=SimpleNamespace(px_to_arena=lambda pts: np.asarray(pts, float) * 1e-3), anchor_m=None
    )
    res = SimpleNamespace(xy_m=np.array([[0.0, 0.0], [0.1, 0.0]]), heading_m=np.array([0.0, 0.5]))
    with contextlib.ExitStack() as es:
        feed = LiveFeed(es, cfg, tmp_path, vision, lambda source: None, lambda: {}, lambda event: None)
        shown = []
        for k in range(3):
            feed.hold(k, SimpleNamespace(scene_ns=WORLD_START_NS + k * NS), res, [], [], None, None)
            feed.flush(set())
            shown.append(json.loads(feed.state.state_json(None)))
            time.sleep(1.0 / cfg.live.update_hz + 0.01)  # the page is updated at most update_hz
    assert [s["scene_s"] for s in shown] == [0.0, 1.0, 2.0]
    assert [h[0] for h in shown[-1]["history"]] == [0.0, 1.0, 2.0]


def test_a_realtime_run_shows_one_clock_from_its_first_frame(tmp_path):
    """The world runs while vision warms up, so its clock is seconds ahead at frame 0; on this
    2-core machine the loop also skips frames. The page, the table and the video count from
    frame 0, and the video lasts what the scene did."""
    duration_s = 3.0
    out = tmp_path / "run"
    run = FlockRun(
        out,
        write_config(
            tmp_path / "run.toml",
            robots=3,
            duration_s=duration_s,
            clock="realtime",
            seed=1,
            record_every=0,
            video_every=2,
            progress_s=0.5,
        ),
        tmp_path,
    )
    states = []
    try:
        deadline = time.monotonic() + 240
        while not (out / "live.json").exists():  # written once the live view serves
            assert run.popen.poll() is None and time.monotonic() < deadline, run.lines[-20:]
            time.sleep(0.05)
        url = json.loads((out / "live.json").read_text())["url"].rstrip("/") + "/state.json"
        while run.popen.poll() is None and time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(url, timeout=2) as r:
                    states.append(json.loads(r.read()))
            except OSError:  # the run ended between the check and the request
                break
            time.sleep(0.1)
        code = run.wait(240)
    finally:
        run.kill()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"], run.lines[-20:]
    assert code == 0 or summary.get("health", {}).get("degraded"), run.lines[-20:]  # a slow machine: degraded
    frames = [x for x in read_log(out / "log.bin") if x["k"] == "frame"]
    scene = np.array([x["scene_ns"] for x in frames])
    t = pq.read_table(out / "trajectories.parquet").column("t_s").to_numpy().reshape(len(frames), -1)[:, 0]
    np.testing.assert_allclose(t, (scene - scene[0]) / NS)
    shown = [s for s in states if s.get("frame", -1) >= 0]
    assert shown, "the live page was never polled while the run went on"
    assert all(0.0 <= s["scene_s"] <= duration_s + 0.5 for s in shown)
    assert shown[0]["history"][0][0] == 0.0  # the plots start at the run's start
    for s in shown:  # the page's time of a frame is the table's
        assert s["scene_s"] == pytest.approx(t[s["frame"]], abs=1e-3)
    cap = cv2.VideoCapture(str(out / "video.avi"))
    try:
        fps, count = cap.get(cv2.CAP_PROP_FPS), int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    finally:
        cap.release()
    offered = t[::2]  # frames 0, 2, 4 ... (video_every 2); the first always fits the video's queue
    skipped = summary["outputs"]["video"]["skipped"]  # realtime never waits for the video thread
    assert count == len(offered) - skipped
    # the video lasts the scene time its frames span (nominal 20 fps would give about half)
    lasts = (count - 1) / fps
    assert offered[-1 - skipped] * 0.99 <= lasts <= offered[-1] * 1.01
