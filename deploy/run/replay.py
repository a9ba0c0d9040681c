"""``flock replay DIR``: run the administrator's vision again on a run's recorded camera frames.

The run recorded every ``record_every``-th raw frame (``DIR/camera``): raw ``.npy`` chunks and
``frames.csv`` (:class:`administrator.recording.ChunkRecorder`), or, in runs recorded before,
lossless 16-bit PNGs of the RG10 mosaic and ``frames.csv``
(:class:`administrator.sources.FrameRecorder`); :class:`administrator.recording.RecordedFrames`
reads either. The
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

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from administrator.pipeline import Administrator
from administrator.recording import INDEX_NAME, RecordedFrames
from deploy.run.config import read_run_config
from deploy.run.log import FRAMES_DIR
from deploy.run.report import load_run
from shared.errors import InputError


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
