"""``flock run-bench``: closed-loop latency with vision, capture to command, per stage.

A realtime ``flock run`` (every part a separate process over loopback: the world with N
emulated BOLTs, the administrator with the simulated camera and the real vision, N workers
with spherov2's client), then the stages of every command written to a robot link, from the
run log, all on the host's monotonic clock:

- ``vision``: the frame delivered by the simulated camera -> panoramas ready (demosaic of the
  crops, detection, identification, tracking, calibration, panoramas; per frame), with its
  own sub-stages from the pipeline's timers;
- ``publish``: encoding and sending all N robots' messages (per frame);
- ``vision -> worker received``: publishing up to that robot's message, plus transport;
- ``worker``: received -> the drive command in the link's mailbox (decode, stop rules,
  model);
- ``total``: capture -> command in the link ("written to the robot link").

Rendering is excluded: it stands in for the camera's exposure and transfer (``snapshot ->
capture`` is reported separately), as is the BOLT's own 75 ms command interval, which comes
after the mailbox. Frames from before every robot drives (yaw calibration) plus ``warmup_s``
are left out.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import sys
from pathlib import Path
from typing import Any

import zmq

from deploy.run.config import RunConfig, RunSettings, resolve
from deploy.run.log import acks_of
from deploy.run.report import load_run
from deploy.run.supervisor import Supervisor
from shared.benchmarks import cpu_model, percentiles
from shared.wire import STATE_DRIVING


def machine() -> dict[str, Any]:
    return {
        "cpus": os.cpu_count(),
        "cpu": cpu_model(),
        "python": platform.python_version(),
        "pyzmq": zmq.__version__,
        "libzmq": zmq.zmq_version(),
        "load_avg_after": list(os.getloadavg()),
    }


def stages(folder: Path, warmup_s: float = 2.0, seconds: float | None = None) -> dict[str, Any]:
    """Per-stage latency of every command written to a link in the run at ``folder``, over
    ``seconds`` of scene time (default: to the end) after every robot drives plus
    ``warmup_s``."""
    run = load_run(folder)
    by_seq = {int(x["seq"]): x for x in run.frames}
    # the first frame after which every robot's answers say it drives, plus the warm-up
    driving: set[int] = set()
    start_ns = None
    for x in run.frames:
        for a in acks_of(x):
            if a.state == STATE_DRIVING:
                driving.add(a.robot)
        if len(driving) == run.n:
            start_ns = x["scene_ns"] + int(warmup_s * 1e9)
            break
    if start_ns is None:
        raise RuntimeError(f"{folder}: not every robot drove during the run")
    end_ns = start_ns + int(seconds * 1e9) if seconds is not None else None
    frames = [x for x in run.frames if x["scene_ns"] >= start_ns and (end_ns is None or x["scene_ns"] < end_ns)]
    per_frame = {"vision (all robots)": [], "publish (all robots)": [], "snapshot -> capture (camera, excluded)": []}
    sub = {k: [] for k in ("detect", "demosaic", "identify", "track", "panoramas")}
    for x in frames:
        t = x["t"]
        per_frame["vision (all robots)"].append((t["vision"] - t["capture"]) / 1e6)
        per_frame["publish (all robots)"].append((t["publish"] - t["vision"]) / 1e6)
        per_frame["snapshot -> capture (camera, excluded)"].append((t["capture"] - t["snap"]) / 1e6)
        for k in sub:
            if k in x["vision_s"]:
                sub[k].append(x["vision_s"][k] * 1000.0)
    keep = {int(x["seq"]) for x in frames}
    total, transport, worker = [], [], []
    outcomes: dict[str, int] = {}
    for (_robot, seq), a in run.acks.items():
        if seq not in keep:
            continue
        outcomes[a.reason] = outcomes.get(a.reason, 0) + 1
        if not a.queued_ns:
            continue
        t = by_seq[seq]["t"]
        total.append((a.queued_ns - a.capture_ns) / 1e6)
        transport.append((a.recv_ns - t["vision"]) / 1e6)
        worker.append((a.queued_ns - a.recv_ns) / 1e6)
    out = {k: percentiles(v) for k, v in per_frame.items()}
    out.update({f"  {k}": percentiles(v) for k, v in sub.items()})
    out["vision -> worker received (publish + transport)"] = percentiles(transport)
    out["worker (decode, stop rules, model, mailbox)"] = percentiles(worker)
    out["total: capture -> command in the link"] = percentiles(total)
    return {
        "stages_ms": out,
        "frames": len(frames),
        "scene_s": (frames[-1]["scene_ns"] - frames[0]["scene_ns"]) / 1e9 if frames else 0.0,
        "outcomes": outcomes,
    }


def bench_command(
    robots: int,
    seconds: float,
    out: Path,
    as_json: bool,
    compiled: bool = False,
    camera_nice: int = 0,
    world_nice: int = 0,
    camera_idle: bool = False,
    world_idle: bool = False,
    loop_fifo: int = 0,
) -> int:
    """``flock run-bench``: see the module docstring (``out``: the run folder, which also
    gets ``bench.json``)."""
    warmup = 2.0
    # the yaw calibration (the delay plus a hold, about 1.5 s) comes first, then the warm-up
    settings = RunSettings(
        robots=robots,
        duration_s=seconds + 8.0 + warmup,
        clock="realtime",
        record_every=0,
        video_every=0,
        progress_s=5.0,
        camera_nice=camera_nice,
        world_nice=world_nice,
        camera_idle=camera_idle,
        world_idle=world_idle,
        loop_fifo_priority=loop_fifo,
    )
    base = RunConfig(run=settings)
    cfg = resolve(dataclasses.replace(base, worker=dataclasses.replace(base.worker, compiled=compiled)))
    summary = Supervisor(cfg, out, print if not as_json else (lambda _t: None)).run()
    result = {
        "command": "flock run-bench " + " ".join(sys.argv[2:]),
        "robots": robots,
        "compiled": compiled,
        "camera_nice": camera_nice,
        "world_nice": world_nice,
        "camera_idle": camera_idle,
        "world_idle": world_idle,
        "loop_fifo_priority": loop_fifo,
        "machine": machine(),
        **stages(out, warmup, seconds),
        "run_complete": summary.get("complete"),
        "all_stopped": summary.get("all_stopped"),
        "run_folder": str(out),
    }
    fps = result["frames"] / result["scene_s"] if result["scene_s"] else float("nan")
    result["fps_processed"] = fps
    (out / "bench.json").write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    if as_json:
        print(json.dumps(result, indent=2))
        return 0
    m = result["machine"]
    print(
        f"closed loop with vision: N = {robots}, {result['frames']} frames in {result['scene_s']:.1f} s "
        f"({fps:.1f} fps processed, realtime), workers {'compiled' if compiled else 'pure Python'}"
        + (f", loop under SCHED_FIFO {loop_fifo}" if loop_fifo else "")
    )
    print(
        f"machine: {m['cpus']} CPUs, {m['cpu']}, Python {m['python']}, pyzmq {m['pyzmq']} / libzmq {m['libzmq']}, "
        f"load after {', '.join(f'{x:.2f}' for x in m['load_avg_after'])}"
    )
    print(f"{'stage':<52}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}{'n':>8}")
    for k, v in result["stages_ms"].items():
        print(f"{k:<52}{v['p50']:>9.3f}{v['p99']:>9.3f}{v['max']:>9.3f}{v['n']:>8}")
    print("frame outcomes:", ", ".join(f"{k} {v}" for k, v in sorted(result["outcomes"].items())))
    return 0
