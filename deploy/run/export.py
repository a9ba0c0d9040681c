"""A run folder's data in open formats: ``trajectories.parquet`` and ``timeseries.parquet``,
written from the run log (:func:`deploy.run.report.load_run`'s :class:`~deploy.run.report.RunData`),
so ``pandas.read_parquet("runs/x/trajectories.parquet")`` is all a researcher needs.

``trajectories.parquet``: one row per (frame, robot), frames in the log's order, robots 0..N-1
(:data:`TRAJECTORY_COLUMNS`, names carry units). ``t_s`` is the run's one clock
(:mod:`deploy.run.clock`: seconds since the first frame's scene time), the same as
``timeseries.csv``'s. True poses are the emulated world's; seen poses are vision's (NaN where it
had none); the command is the worker's answer to that frame (null where the robot did not
answer or sent no command: a dropped frame, a stop rule). ``command_heading_deg`` is in the
robot's own frame (what the BOLT was sent); ``command_heading_rad`` is the same command in the
arena's frame through the robot's true yaw offset (the emulated rig knows it), comparable with
``heading_true_rad``.

``timeseries.parquet``: ``timeseries.csv``'s columns (one row per frame).

Files are written whole to a temporary name then renamed, so a reader never sees half a table.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from administrator.tracking import STATUS_NAMES
from deploy.run.clock import run_seconds
from shared.errors import InputError
from shared.wire import STATE_CALIBRATING, STATE_DRIVING, STATE_DROPPED, STATE_STOPPED

TRAJECTORIES_NAME = "trajectories.parquet"
TIMESERIES_NAME = "timeseries.parquet"

WORKER_STATES = {
    STATE_DRIVING: "driving",
    STATE_STOPPED: "stopped",
    STATE_CALIBRATING: "calibrating",
    STATE_DROPPED: "dropped",
}

# name -> (arrow type, what it is); the order is the file's
TRAJECTORY_COLUMNS: dict[str, tuple[pa.DataType, str]] = {
    "frame": (pa.int64(), "frame index of the run (0 = the first frame processed)"),
    "seq": (pa.int64(), "the published frame's sequence number (the workers' answers name it)"),
    "t_s": (pa.float64(), "seconds since the run's start (the first frame's scene time)"),
    "robot": (pa.int32(), "robot id, 0..N-1"),
    "x_true_m": (pa.float64(), "true position, arena metres (the emulated world)"),
    "y_true_m": (pa.float64(), "true position, arena metres"),
    "heading_true_rad": (pa.float64(), "true heading, arena frame, radians CCW from +x"),
    "speed_true_m_s": (pa.float64(), "true speed, m/s"),
    "x_seen_m": (pa.float64(), "vision's position, arena metres (NaN: not seen)"),
    "y_seen_m": (pa.float64(), "vision's position, arena metres (NaN: not seen)"),
    "heading_seen_rad": (pa.float64(), "vision's heading, arena frame, radians (NaN: not seen)"),
    "status": (pa.string(), "vision's tracker: " + ", ".join(STATUS_NAMES)),
    "confidence": (pa.float64(), "vision's identity confidence, 0..1"),
    "published": (pa.bool_(), "the robot was sent a panorama of this frame"),
    "command_heading_deg": (pa.int16(), "heading commanded, the robot's own frame, whole degrees 0..359 (null: none)"),
    "command_heading_rad": (
        pa.float64(),
        "the same command in the arena frame through the true yaw offset, radians in (-pi, pi] (null: none)",
    ),
    "command_speed": (pa.int16(), "speed commanded, BOLT units 0..255 (null: none)"),
    "command_latency_s": (pa.float64(), "capture to the command handed to the robot link, seconds (null: none)"),
    "worker_state": (
        pa.string(),
        "the worker's state answering this frame: " + ", ".join(WORKER_STATES.values()) + " (null: no answer)",
    ),
    "worker_reason": (pa.string(), "the stop rule that held, or ok (null: no answer)"),
}

TIMESERIES_COLUMNS = ("t_s", "t_tu", "P", "M", "O", "collision_agents", "P_seen", "M_seen")


def trajectories_table(run) -> pa.Table:
    """The ``(F * N)``-row table of ``run`` (a :class:`deploy.run.report.RunData`), see
    :data:`TRAJECTORY_COLUMNS`; column descriptions in the schema's field metadata."""
    f, n = run.true_h.shape if run.true_h.ndim == 2 else (0, int(run.start["robots"]))
    frame = np.array([int(x["frame"]) for x in run.frames], np.int64)
    seq = np.asarray(run.seq, np.int64)
    published = np.zeros((f, n), bool)
    for i, x in enumerate(run.frames):
        published[i, list(x["published"])] = True
    yaw = np.asarray(run.start.get("yaw_offset_rad") or [0.0] * n, np.float64)
    cmd_deg = np.zeros((f, n), np.int16)
    cmd_speed = np.zeros((f, n), np.int16)
    cmd_latency = np.zeros((f, n))
    has_cmd = np.zeros((f, n), bool)
    answered = np.zeros((f, n), bool)
    state = np.full((f, n), None, object)
    reason = np.full((f, n), None, object)
    row_of = {int(s): i for i, s in enumerate(seq.tolist())}
    for (robot, s), a in run.acks.items():
        i = row_of.get(int(s))
        if i is None or not 0 <= robot < n:
            continue
        answered[i, robot] = True
        state[i, robot] = WORKER_STATES.get(int(a.state), str(a.state))
        reason[i, robot] = a.reason
        if a.queued_ns:  # a command reached the robot link
            has_cmd[i, robot] = True
            cmd_deg[i, robot], cmd_speed[i, robot] = a.heading_deg, a.speed
            cmd_latency[i, robot] = (a.queued_ns - a.capture_ns) / 1e9
    cmd_rad = np.angle(np.exp(1j * (yaw[None, :] - np.radians(cmd_deg.astype(np.float64)))))
    names = np.array(STATUS_NAMES + ("?",), object)
    status = names[np.minimum(np.asarray(run.status, np.int64), len(STATUS_NAMES))]
    t = np.repeat(run_seconds(run.scene_ns), n)
    missing = ~_flat(has_cmd, f, n)
    data = {
        "frame": np.repeat(frame, n),
        "seq": np.repeat(seq, n),
        "t_s": t,
        "robot": np.tile(np.arange(n, dtype=np.int32), f),
        "x_true_m": _flat(run.true_xy[..., 0], f, n),
        "y_true_m": _flat(run.true_xy[..., 1], f, n),
        "heading_true_rad": _flat(run.true_h, f, n),
        "speed_true_m_s": _flat(_speeds(run, f, n), f, n),
        "x_seen_m": _flat(run.seen_xy[..., 0], f, n),
        "y_seen_m": _flat(run.seen_xy[..., 1], f, n),
        "heading_seen_rad": _flat(run.seen_h, f, n),
        "status": _flat(status, f, n),
        "confidence": _flat(_confidence(run, f, n), f, n),
        "published": _flat(published, f, n),
    }
    arrays = {k: pa.array(v, type=TRAJECTORY_COLUMNS[k][0], from_pandas=False) for k, v in data.items()}
    for k, v in (
        ("command_heading_deg", cmd_deg),
        ("command_heading_rad", cmd_rad),
        ("command_speed", cmd_speed),
        ("command_latency_s", cmd_latency),
    ):
        arrays[k] = pa.array(_flat(v, f, n), type=TRAJECTORY_COLUMNS[k][0], mask=missing)
    for k, v in (("worker_state", state), ("worker_reason", reason)):
        arrays[k] = pa.array(list(_flat(v, f, n)), type=TRAJECTORY_COLUMNS[k][0])
    fields = [pa.field(k, typ, metadata={"description": what}) for k, (typ, what) in TRAJECTORY_COLUMNS.items()]
    return pa.Table.from_arrays(
        [arrays[k] for k in TRAJECTORY_COLUMNS],
        schema=pa.schema(
            fields,
            metadata={
                "clock": "t_s: seconds since the run's first frame",
                "robots": str(n),
                "run_clock": str(run.start.get("clock", "")),
            },
        ),
    )


def _flat(a: np.ndarray, f: int, n: int) -> np.ndarray:
    """``(F, N)`` -> ``(F * N,)``, frame-major (the table's row order)."""
    return np.asarray(a).reshape(f * n)


def _speeds(run, f: int, n: int) -> np.ndarray:
    return np.array([np.frombuffer(x["speed"], "<f8") for x in run.frames]).reshape(f, n)


def _confidence(run, f: int, n: int) -> np.ndarray:
    return np.array([np.frombuffer(x["confidence"], "<f8") for x in run.frames]).reshape(f, n)


def timeseries_table(series: dict[str, np.ndarray]) -> pa.Table:
    """``timeseries.csv`` as a table (:func:`deploy.run.report.metric_series`'s arrays, one row
    per frame): ``frame`` then :data:`TIMESERIES_COLUMNS`."""
    f = len(series["t_s"])
    cols = {"frame": pa.array(np.arange(f, dtype=np.int64))}
    for k in TIMESERIES_COLUMNS:
        cols[k] = pa.array(np.asarray(series[k], np.float64))
    return pa.table(cols)


def _write(table: pa.Table, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def write_tables(folder: str | Path, run, series: dict[str, np.ndarray], force: bool = True) -> list[Path]:
    """Write ``trajectories.parquet`` and ``timeseries.parquet`` into ``folder`` from ``run``
    and its ``series``; the paths written. ``force=False`` refuses (``InputError``) if either
    exists, before writing anything."""
    folder = Path(folder)
    paths = [folder / TRAJECTORIES_NAME, folder / TIMESERIES_NAME]
    there = [p.name for p in paths if p.exists()]
    if there and not force:
        raise InputError(f"{folder}: {', '.join(there)} already there (--force to overwrite)")
    _write(trajectories_table(run), paths[0])
    _write(timeseries_table(series), paths[1])
    return paths
