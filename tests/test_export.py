"""A run folder's data in open formats: ``trajectories.parquet`` and ``timeseries.parquet``
(deploy/run/export.py), written by a real ``flock run`` (lockstep, 5 s of scene) and again by
``flock export`` from its log.

The rows are checked against the log's records read here with the log's own reader (not
through the report's loader the export uses), so a frame or robot put in the wrong row, a
true pose swapped with a seen one or a command given to the wrong frame fails.
"""

from __future__ import annotations

import csv
import json
import math
import time
import urllib.request

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from administrator.tracking import STATUS_NAMES
from deploy.run.log import acks_of, read_log

from clihelp import flock
from runhelp import FlockRun, write_config

ROBOTS = 3
PERIOD_S = 0.025
VIDEO_EVERY = 3
DELAY_S = 0.6
RUN = dict(
    robots=ROBOTS,
    duration_s=5.0,
    clock="lockstep",
    seed=2,
    frame_period_s=PERIOD_S,
    delay_s=DELAY_S,
    record_every=0,
    video_every=VIDEO_EVERY,
    progress_s=0.5,
)

# the file's contract: a column renamed, retyped or dropped is a change for every reader
SCHEMA = {
    "frame": pa.int64(),
    "seq": pa.int64(),
    "t_s": pa.float64(),
    "robot": pa.int32(),
    "x_true_m": pa.float64(),
    "y_true_m": pa.float64(),
    "heading_true_rad": pa.float64(),
    "speed_true_m_s": pa.float64(),
    "x_seen_m": pa.float64(),
    "y_seen_m": pa.float64(),
    "heading_seen_rad": pa.float64(),
    "status": pa.string(),
    "confidence": pa.float64(),
    "published": pa.bool_(),
    "command_heading_deg": pa.int16(),
    "command_heading_rad": pa.float64(),
    "command_speed": pa.int16(),
    "command_latency_s": pa.float64(),
    "worker_state": pa.string(),
    "worker_reason": pa.string(),
}
UNITS = ("_m", "_rad", "_s", "_m_s", "_deg")
UNITLESS = {
    "frame",
    "seq",
    "robot",
    "status",
    "confidence",
    "published",
    "command_speed",
    "worker_state",
    "worker_reason",
}


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    """A finished run folder, and the live page's states polled while it ran."""
    tmp = tmp_path_factory.mktemp("export")
    out = tmp / "run"
    run = FlockRun(out, write_config(tmp / "run.toml", **RUN), tmp)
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
        assert run.wait(240) == 0, run.lines[-20:]
    finally:
        run.kill()
    return out, states


@pytest.fixture(scope="module")
def folder(ran):
    return ran[0]


@pytest.fixture(scope="module")
def table(folder):
    return pq.read_table(folder / "trajectories.parquet")


@pytest.fixture(scope="module")
def frames(folder):
    return [x for x in read_log(folder / "log.bin") if x["k"] == "frame"]


def test_the_schema_names_types_and_units(table):
    assert {f.name: f.type for f in table.schema} == SCHEMA
    assert list(table.schema.names) == list(SCHEMA)  # and in this order
    for name in SCHEMA:
        assert name in UNITLESS or name.endswith(UNITS), f"{name}: no unit in its name"
        assert table.schema.field(name).metadata[b"description"], f"{name}: no description"


def test_one_row_per_frame_and_robot_on_the_run_clock(table, frames, folder):
    assert table.num_rows == len(frames) * ROBOTS
    assert len(frames) == round(RUN["duration_s"] / PERIOD_S)
    d = table.to_pydict()
    assert d["robot"] == list(range(ROBOTS)) * len(frames)
    assert d["frame"] == [x["frame"] for x in frames for _ in range(ROBOTS)]
    t = np.array(d["t_s"]).reshape(len(frames), ROBOTS)
    assert (t == t[:, :1]).all()
    assert t[0, 0] == 0.0
    np.testing.assert_allclose(t[:, 0], np.arange(len(frames)) * PERIOD_S, atol=1e-9)  # lockstep: one step a frame
    with (folder / "timeseries.csv").open(encoding="utf-8") as fh:
        csv_t = [float(row["t_s"]) for row in csv.DictReader(fh)]
    np.testing.assert_allclose(t[:, 0], csv_t, rtol=1e-5, atol=1e-6)  # the same clock, the same origin


def test_rows_agree_with_the_log(table, frames):
    d = table.to_pydict()
    true_seen_differ = 0
    commands = 0
    for i, x in enumerate(frames):
        true_xy = np.frombuffer(x["true_xy"], "<f8").reshape(ROBOTS, 2)
        true_h = np.frombuffer(x["true_h"], "<f8")
        seen_xy = np.frombuffer(x["seen_xy"], "<f8").reshape(ROBOTS, 2)
        seen_h = np.frombuffer(x["seen_h"], "<f8")
        status = np.frombuffer(x["status"], np.uint8)
        acks = {a.robot: a for a in acks_of(x) if a.seq == x["seq"]}
        for rb in range(ROBOTS):
            row = i * ROBOTS + rb
            assert d["seq"][row] == x["seq"]
            assert (d["x_true_m"][row], d["y_true_m"][row]) == tuple(true_xy[rb])
            assert d["heading_true_rad"][row] == true_h[rb]
            np.testing.assert_array_equal(
                [d["x_seen_m"][row], d["y_seen_m"][row], d["heading_seen_rad"][row]],
                [seen_xy[rb, 0], seen_xy[rb, 1], seen_h[rb]],
            )
            assert d["status"][row] == STATUS_NAMES[status[rb]]
            assert d["published"][row] == (rb in x["published"])
            true_seen_differ += bool(np.isfinite(seen_h[rb]) and seen_xy[rb, 0] != true_xy[rb, 0])
            a = acks.get(rb)
            if a is None or not a.queued_ns:
                assert d["command_heading_deg"][row] is None and d["command_speed"][row] is None
                continue
            commands += 1
            assert (d["command_heading_deg"][row], d["command_speed"][row]) == (a.heading_deg, a.speed)
            assert d["worker_reason"][row] == a.reason
            assert d["command_latency_s"][row] == pytest.approx((a.queued_ns - a.capture_ns) / 1e9)
    assert true_seen_differ > len(frames)  # vision's poses are its own, not the truth copied
    assert commands > len(frames)  # the robots were driven, and their commands are in the table
    # the command in the arena frame (through the true yaw offset): the robot's true heading
    # takes it the rig's delay later, and another robot's command is nowhere near it
    h = np.array(d["heading_true_rad"], float).reshape(-1, ROBOTS)
    c = np.array([np.nan if v is None else v for v in d["command_heading_rad"]], float).reshape(-1, ROBOTS)
    c[np.array(d["worker_state"], object).reshape(-1, ROBOTS) != "driving"] = np.nan
    lag = round(DELAY_S / PERIOD_S)
    err = np.abs(np.angle(np.exp(1j * (h[lag:] - c[:-lag]))))
    other = np.abs(np.angle(np.exp(1j * (h[lag:] - np.roll(c, 1, axis=1)[:-lag]))))
    assert np.nanmedian(err) < math.radians(5) and np.nanmedian(other) > math.radians(30)


def test_the_timeseries_table_is_the_csv(folder):
    t = pq.read_table(folder / "timeseries.parquet").to_pydict()
    with (folder / "timeseries.csv").open(encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert list(t) == list(rows[0])
    for k in rows[0]:
        np.testing.assert_allclose(t[k], [float(r[k]) for r in rows], rtol=1e-5, atol=1e-6, equal_nan=True)


def test_pandas_reads_it_in_one_line(folder):
    pd = pytest.importorskip("pandas")
    df = pd.read_parquet(folder / "trajectories.parquet")
    assert len(df) == len(frames_of(folder)) * ROBOTS and df["t_s"].iloc[0] == 0.0


def frames_of(folder):
    return [x for x in read_log(folder / "log.bin") if x["k"] == "frame"]


def assert_same(a: pa.Table, b: pa.Table) -> None:
    """Same schema (with its descriptions) and values, NaN equal to NaN (``Table.equals`` has
    NaN unequal to itself, and vision's unseen robots are NaN)."""
    assert a.schema.equals(b.schema, check_metadata=True)
    for name in a.schema.names:
        x, y = a.column(name), b.column(name)
        if pa.types.is_floating(x.type):
            np.testing.assert_array_equal(x.to_numpy(zero_copy_only=False), y.to_numpy(zero_copy_only=False))
            assert x.null_count == y.null_count
            assert x.is_null().equals(y.is_null())
        else:
            assert x.to_pylist() == y.to_pylist(), name


def test_flock_export_rebuilds_the_same_tables_and_refuses_to_overwrite(folder, table, tmp_path):
    old = tmp_path / "old"
    old.mkdir()
    (old / "log.bin").write_bytes((folder / "log.bin").read_bytes())  # a folder from before the tables
    r = flock("export", str(old))
    assert r.returncode == 0, r.stderr
    assert_same(pq.read_table(old / "trajectories.parquet"), table)
    assert_same(pq.read_table(old / "timeseries.parquet"), pq.read_table(folder / "timeseries.parquet"))
    stamp = (old / "trajectories.parquet").stat().st_mtime_ns
    r = flock("export", str(old))
    assert r.returncode != 0 and "--force" in r.stderr
    assert (old / "trajectories.parquet").stat().st_mtime_ns == stamp
    r = flock("export", str(old), "--force")
    assert r.returncode == 0, r.stderr
    assert (old / "trajectories.parquet").stat().st_mtime_ns != stamp
    assert not list(old.glob("*.tmp"))
    readme = (old / "README.md").read_text(encoding="utf-8")  # the folder says what the tables are
    assert "`trajectories.parquet`" in readme and "`timeseries.parquet`" in readme


def test_flock_export_of_a_folder_without_a_log_says_so(tmp_path):
    r = flock("export", str(tmp_path))
    assert r.returncode != 0 and "no run log" in r.stderr
    assert not (tmp_path / "trajectories.parquet").exists()


def test_the_video_plays_at_the_scene_pace(folder):
    cv2 = pytest.importorskip("cv2")
    cap = cv2.VideoCapture(str(folder / "video.avi"))
    try:
        fps = cap.get(cv2.CAP_PROP_FPS)
    finally:
        cap.release()
    assert fps == pytest.approx(1.0 / (PERIOD_S * VIDEO_EVERY), rel=1e-3)  # scene seconds per video frame


def test_the_live_page_counts_from_the_run_start(ran):
    states = [s for s in ran[1] if s.get("frame", -1) >= 0]
    assert states, "the live page was never polled while the run went on"
    for s in states:  # lockstep: frame k is k steps after the run's start
        assert s["scene_s"] == pytest.approx(s["frame"] * PERIOD_S, abs=1e-3)
    assert states[0]["history"][0][0] == pytest.approx(0.0, abs=1e-3)
