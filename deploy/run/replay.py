"""``flock replay DIR``: run the administrator's vision again on a run's recorded camera frames.

The run recorded every ``record_every``-th raw frame (``DIR/camera``): raw ``.npy`` chunks and
``frames.csv`` (:class:`deploy.run.outputs.ChunkRecorder`), or, in runs recorded before,
lossless 16-bit PNGs of the RG10 mosaic and ``frames.csv``
(:class:`administrator.sources.FrameRecorder`); :class:`RecordedFrames` reads either. The
replay feeds them through a fresh :class:`~administrator.pipeline.Administrator` with the
run's ``[admin]`` configuration, in order, and compares every robot's pose with the pose the
live administrator logged for the same frame, and both with the world's truth.

Agreement per robot-frame: vision tracked the robot in both, the positions differ by less
than ``tol_px`` and the headings by less than ``tol_deg``. The replay sees only the recorded
frames, so its tracker lacks the frames in between: where the live one coasted a robot through
a contact, the replay may not have it (counted as ``live_only``), and its floor-level estimates
come from other frames (differences of hundredths of a pixel).
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from administrator.frames import EndOfStream, Frame, FrameSource
from administrator.pipeline import Administrator
from deploy.run.config import read_run_config
from deploy.run.log import FRAMES_DIR
from deploy.run.outputs import INDEX_FIELDS, INDEX_NAME, read_npy_header
from deploy.run.report import load_run
from shared.errors import DeadlineError, HardwareError, InputError

PNG_FIELDS = INDEX_FIELDS[:4]  # the PNG layout's frames.csv: no slot, ``file`` is the frame's PNG


class RecordedFrames(FrameSource):
    """A run's recorded frames in order, with their capture times and ids, in either layout
    (see the module docstring). ``folder``: the run folder or its ``camera/``.

    ``len()`` and ``[i]`` (a :class:`~administrator.frames.Frame`, the ``i``-th recorded) read
    any frame: ``RecordedFrames("runs/run-x")[0].image``; ``read``/iteration give them in
    order, at their original rate with ``pace`` (on ``clock``: a read that would wait past its
    deadline raises ``DeadlineError``). A frame whose file or slot is missing or unreadable
    (a crash while it was written) is an empty frame, which the pipeline counts as a drop."""

    name = "replay"

    def __init__(
        self,
        folder: str | Path,
        pace: bool = False,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        folder = Path(folder)
        if (folder / FRAMES_DIR / INDEX_NAME).is_file():
            folder = folder / FRAMES_DIR
        index = folder / INDEX_NAME
        if not index.is_file():
            raise HardwareError(f"replay {folder}: no {INDEX_NAME} (no recorded frames: record_every = 0?)")
        self.folder = folder
        with index.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            if reader.fieldnames not in (INDEX_FIELDS, PNG_FIELDS):
                raise InputError(
                    f"replay {index}: expected columns {INDEX_FIELDS} or {PNG_FIELDS}, got {reader.fieldnames}"
                )
            self.chunked = reader.fieldnames == INDEX_FIELDS
            self.rows: list[tuple[int, float, str, str, int]] = []
            for n, row in enumerate(reader, start=2):
                try:
                    slot = int(row["slot"]) if self.chunked else -1
                    self.rows.append(
                        (int(row["frame_id"]), float(row["capture_time_s"]), row["pixel_format"], row["file"], slot)
                    )
                except (TypeError, ValueError):
                    raise InputError(f"replay {index}, line {n}: malformed row {row!r}") from None
        self.pace, self.clock, self.sleep = pace, clock, sleep
        self.pos = 0
        self._start: tuple[float, float] | None = None
        self._chunk: tuple[str, np.ndarray | None] = ("", None)  # the open chunk, memory-mapped

    @property
    def frame_ids(self) -> list[int]:
        return [r[0] for r in self.rows]

    def __len__(self) -> int:
        return len(self.rows)

    def _image(self, name: str, slot: int) -> np.ndarray:
        if not self.chunked:
            img = cv2.imread(str(self.folder / name), cv2.IMREAD_UNCHANGED)
            return np.zeros((0, 0), np.uint16) if img is None else img
        if self._chunk[0] != name:
            path = self.folder / name
            try:
                dtype, shape, offset = read_npy_header(path)
                slots = min(
                    shape[0], max(0, (path.stat().st_size - offset) // max(1, dtype.itemsize * math.prod(shape[1:])))
                )
                data = np.memmap(path, dtype, "r", offset, (slots, *shape[1:])) if slots else None
            except (OSError, ValueError, InputError):
                data = None
            self._chunk = (name, data)
        data = self._chunk[1]
        if data is None or not 0 <= slot < data.shape[0]:
            return np.zeros((0, 0), np.uint16)
        return np.array(data[slot])

    def __getitem__(self, i: int) -> Frame:
        fid, t, fmt, name, slot = self.rows[i]
        return Frame(self._image(name, slot), t, fid, fmt, {"source": str(self.folder / name), "slot": slot})

    def read(self, timeout_s: float | None = None) -> Frame:
        if self.pos >= len(self.rows):
            raise EndOfStream(f"replay {self.folder}: end after {len(self.rows)} frames")
        t = self.rows[self.pos][1]
        if self.pace:
            if self._start is None:
                self._start = (self.clock(), t)
            wait = self._start[0] + (t - self._start[1]) - self.clock()
            if timeout_s is not None and wait > timeout_s:
                self.sleep(timeout_s)
                raise DeadlineError(f"replay: next frame due in {wait:.3g} s, past the deadline")
            if wait > 0:
                self.sleep(wait)
        self.pos += 1
        return self[self.pos - 1]

    def close(self) -> None:
        self._chunk = ("", None)


def replay(folder: str | Path, tol_px: float = 0.5, tol_deg: float = 1.0) -> dict[str, Any]:
    """Replay ``folder``'s recording; returns the report (also written to ``replay.json``)."""
    folder = Path(folder)
    cfg = read_run_config(folder / "config.toml")

    if not (folder / FRAMES_DIR / INDEX_NAME).is_file():
        raise InputError(f"{folder}: no recorded frames (the run had record_every = 0?)")
    run = load_run(folder)
    by_frame = {int(x["frame"]): i for i, x in enumerate(run.frames)}
    admin = Administrator(cfg.admin)
    n = run.n
    # vision knows a robot by its pattern's index: robot r's on a fleet is the start record's
    ident = list((run.start.get("world") or {}).get("identities") or range(n))
    pos_diff, head_diff, err_live, err_replay = [], [], [], []
    agree = both = live_only = replay_only = compared_frames = 0
    unknown = 0
    with RecordedFrames(folder / FRAMES_DIR) as src:
        for frame in src:
            i = by_frame.get(int(frame.frame_id))
            res = admin.process(frame)
            if i is None:
                unknown += 1  # recorded after the last complete log record (a crash)
                continue
            compared_frames += 1
            st = res.state
            rep_tracked = (st.status[ident] == 1) if st is not None else np.zeros(n, bool)
            live_tracked = run.status[i] == 1
            for r in range(n):
                if live_tracked[r] and rep_tracked[r]:
                    both += 1
                    v = ident[r]
                    d = float(np.hypot(*(st.xy_px[v] - run.seen_px[i, r])))
                    dh = math.degrees(
                        abs(
                            math.remainder(
                                float(st.heading_rad[v] - np.frombuffer(run.frames[i]["seen_h_px"], "<f8")[r]),
                                2 * math.pi,
                            )
                        )
                    )
                    pos_diff.append(d)
                    head_diff.append(dh)
                    agree += d < tol_px and dh < tol_deg
                    err_live.append(1000 * float(np.hypot(*(run.seen_xy[i, r] - run.true_xy[i, r]))))
                    err_replay.append(1000 * float(np.hypot(*(res.xy_m[v] - run.true_xy[i, r]))))
                elif live_tracked[r]:
                    live_only += 1
                elif rep_tracked[r]:
                    replay_only += 1

    def stats(v: list[float]) -> dict[str, float]:
        if not v:
            return {"p50": float("nan"), "p99": float("nan"), "max": float("nan")}
        a = np.asarray(v)
        return {"p50": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}

    live_total = both + live_only
    report = {
        "frames": compared_frames,
        "frames_not_in_log": unknown,
        "robot_frames_live": live_total,
        "robot_frames_both": both,
        "live_only": live_only,
        "replay_only": replay_only,
        "agreement": agree / live_total if live_total else float("nan"),
        "tolerance": {"px": tol_px, "deg": tol_deg},
        "position_difference_px": stats(pos_diff),
        "heading_difference_deg": stats(head_diff),
        "error_vs_truth_mm": {"live": stats(err_live), "replay": stats(err_replay)},
        "vision_drops": dict(admin.stats.drops),
    }
    (folder / "replay.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return report
