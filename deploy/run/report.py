"""A run folder completed from its log: metric time series, summary, effective delay, plots.

Everything here reads the run log (:mod:`deploy.run.log`), so a run whose administrator
crashed still gets its figures up to the last complete record.

- **Metrics** per frame, from the world's true poses: polarization ``P``, milling ``M``,
  collisions (robots touching another: centres closer than ``2 a`` plus ``CONTACT_TOL_M``,
  since the emulated robots are pushed apart and rest exactly at contact), and opacity ``O``,
  the mean coverage of the panoramas the robots were sent (what they saw); ``P_seen`` and
  ``M_seen`` from vision's poses.
- **Phase**: :func:`shared.metrics.classify` over the last ``window_fraction`` of the run,
  the rule the simulator's runs are named by.
- **Latency**: capture (the simulated camera delivered the frame) to the command written to
  the robot link (the worker's ``queued_ns``), over every command; the same from the world's
  snapshot time; and per stage.
- **Effective delay** (:func:`effective_delay`): how long after a frame was captured the
  robots' true headings follow the heading the workers computed from it, measured as the lag
  that best aligns the two series (see the function). This is the ``tau`` a pure simulation
  must use to be compared with the run.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from administrator.truth import latency_summary
from deploy.run.clock import run_seconds
from deploy.run.export import write_tables
from deploy.run.log import FRAMES_DIR, LOG_NAME, Ack, LogReader, acks_of
from shared.bolt import RADIUS_M, TIME_UNIT_S
from shared.config import to_mapping
from shared.errors import InputError
from shared.health import lost_reason, rate_reason, skipped_reason, tracked_reason
from shared.metrics import classify, collision_agents, collision_stats, milling, polarization
from shared.wire import STATE_DRIVING

CONTACT_TOL_M = 0.001


def _arr(blob: bytes, shape: tuple[int, ...]) -> np.ndarray:
    return np.frombuffer(blob, "<f8").reshape(shape)


@dataclass
class RunData:
    """The log of one run as arrays (``F`` frames, ``N`` robots): ``scene_ns`` ``(F,)``;
    ``true_xy`` ``(F, N, 2)`` m; ``true_h`` ``(F, N)`` rad; ``seen_xy``, ``seen_h`` likewise
    (NaN where vision had no pose); ``seen_px`` ``(F, N, 2)``, ``status`` ``(F, N)`` codes;
    ``coverage`` ``(F, N)`` (NaN for robots sent no panorama); ``times`` per frame (ns,
    monotonic); ``acks``: every distinct worker answer by ``(robot, seq)``; ``seq`` ``(F,)``."""

    start: dict
    frames: list[dict]
    scene_ns: np.ndarray
    seq: np.ndarray
    true_xy: np.ndarray
    true_h: np.ndarray
    seen_xy: np.ndarray
    seen_h: np.ndarray
    seen_px: np.ndarray
    status: np.ndarray
    coverage: np.ndarray
    acks: dict[tuple[int, int], Ack]
    events: list[dict] = field(default_factory=list)
    stop: dict | None = None
    end: dict | None = None
    tail_bytes: int = 0
    tail_reason: str = ""

    @property
    def n(self) -> int:
        return int(self.true_h.shape[1]) if self.true_h.ndim == 2 else 0


def load_run(folder: str | Path) -> RunData:
    """Read ``folder/log.bin`` (a torn last record is skipped and reported)."""
    reader = LogReader(Path(folder) / LOG_NAME)
    start, stop, end = None, None, None
    frames, events = [], []
    acks: dict[tuple[int, int], Ack] = {}
    for rec in reader:
        kind = rec.get("k")
        if kind == "start":
            start = rec
        elif kind == "frame":
            frames.append(rec)
            for a in acks_of(rec):
                acks.setdefault((a.robot, a.seq), a)  # a re-sent frame is answered again: keep the first
        elif kind == "event":
            events.append(rec)
        elif kind == "stop":
            stop = rec
            for a in acks_of(rec):
                acks.setdefault((a.robot, a.seq), a)
        elif kind == "end":
            end = rec
    if start is None:
        raise InputError(f"{folder}: the run log has no start record")
    n = int(start["robots"])
    f = len(frames)
    true_xy = np.array([_arr(x["true_xy"], (n, 2)) for x in frames]).reshape(f, n, 2)
    true_h = np.array([_arr(x["true_h"], (n,)) for x in frames]).reshape(f, n)
    seen_xy = np.array([_arr(x["seen_xy"], (n, 2)) for x in frames]).reshape(f, n, 2)
    seen_h = np.array([_arr(x["seen_h"], (n,)) for x in frames]).reshape(f, n)
    seen_px = np.array([_arr(x["seen_px"], (n, 2)) for x in frames]).reshape(f, n, 2)
    status = np.array([np.frombuffer(x["status"], np.uint8) for x in frames]).reshape(f, n)
    coverage = np.full((f, n), np.nan)
    for i, x in enumerate(frames):
        for robot, blob in zip(x["published"], x["pano"]):
            e = _arr(blob, (-1, 2))
            coverage[i, robot] = min(1.0, float((e[:, 1] - e[:, 0]).sum()) / (2 * math.pi))
    return RunData(
        start,
        frames,
        np.array([x["scene_ns"] for x in frames], np.int64),
        np.array([x["seq"] for x in frames], np.int64),
        true_xy,
        true_h,
        seen_xy,
        seen_h,
        seen_px,
        status,
        coverage,
        acks,
        events,
        stop,
        end,
        reader.tail_bytes,
        reader.tail_reason,
    )


def collision_agents_m(positions_m: np.ndarray, radius_m: float = RADIUS_M, tol_m: float = CONTACT_TOL_M) -> np.ndarray:
    """Robots touching another: ``(..., N, 2)`` m -> ``(...)`` counts."""
    return collision_agents(np.asarray(positions_m) / radius_m, radius=1.0 + tol_m / (2 * radius_m))


def metric_series(run: RunData) -> dict[str, np.ndarray]:
    """Per-frame metrics (see the module docstring); ``t_s`` on the run's clock (seconds from the first frame)."""
    t = run_seconds(run.scene_ns)
    out = {"t_s": t, "t_tu": t / TIME_UNIT_S}
    if run.scene_ns.size == 0:
        for k in ("P", "M", "O", "collision_agents", "P_seen", "M_seen"):
            out[k] = np.zeros(0)
        return out
    out["P"] = polarization(run.true_h)
    out["M"] = milling(run.true_xy, run.true_h)
    # mean over the robots that were sent a panorama (0 for a frame where none was)
    sent = np.isfinite(run.coverage)
    out["O"] = np.where(sent, run.coverage, 0.0).sum(axis=1) / np.maximum(sent.sum(axis=1), 1)
    out["collision_agents"] = collision_agents_m(run.true_xy)
    ps, ms = np.full(len(t), np.nan), np.full(len(t), np.nan)
    for i in range(len(t)):
        ok = np.isfinite(run.seen_h[i])
        if ok.sum() >= 2:
            ps[i] = polarization(run.seen_h[i, ok])
            ms[i] = milling(run.seen_xy[i, ok], run.seen_h[i, ok])
    out["P_seen"], out["M_seen"] = ps, ms
    if not has_truth(run):
        # a real camera: no true poses; the order metrics and contacts are vision's
        out["P"], out["M"] = np.nan_to_num(ps, nan=0.0), np.nan_to_num(ms, nan=0.0)
        out["collision_agents"] = collision_agents_m(run.seen_xy)  # an unseen robot (NaN) touches nobody
    return out


def has_truth(run: RunData) -> bool:
    """Whether the log has true poses (the emulated world's): a fleet on a real camera has none."""
    return bool(run.true_h.size and np.isfinite(run.true_h).any())


def on_fleet(run: RunData) -> bool:
    """Whether the run was on a fleet (``flock run --fleet``), not the emulated rig."""
    return (run.start.get("world") or {}).get("rig") == "fleet"


def rig_statement(run: RunData) -> dict[str, Any]:
    """``summary.json`` ``rig``: which rig the run was on and what of the folder exists only
    on one rig: true poses, true yaw offsets and the BOLTs' final state are the emulated
    world's (a fleet has them only when its frames and control are an emulated world's), host
    agents only a fleet's."""
    truth = has_truth(run)
    yaw = bool(np.isfinite(np.asarray(run.start.get("yaw_offset_rad") or [np.nan], dtype=np.float64)).all())
    final = bool((run.end or {}).get("robots_final"))
    missing = []
    if not truth:
        missing.append(
            "true poses: P, M and collisions are from vision's poses, no vision_accuracy, "
            "trajectories' true columns NaN"
        )
    if not yaw:
        missing.append("true yaw offsets: no effective_delay (flock calibrate delay measures the rig's)")
    if not final:
        missing.append("the BOLTs' final state: robots_final empty, all_stopped from the STOP acknowledgements")
    if not on_fleet(run):
        return {
            "kind": "emulated",
            "true_poses": truth,
            "true_yaw_offsets": yaw,
            "bolts_final_state": final,
            "not_on_this_rig": ["host agents (a fleet's processes.json rows and summary hosts)"],
        }
    w = run.start["world"]
    return {
        "kind": "fleet",
        "fleet": w.get("fleet"),
        "source": w.get("source"),
        "robot_ids": w.get("robot_ids"),
        "true_poses": truth,
        "true_yaw_offsets": yaw,
        "bolts_final_state": final,
        "metrics_from": "true poses" if truth else "vision's poses",
        "only_on_the_emulated_rig": missing,
        "only_on_this_rig": ["host agents and their workers: processes.json (host, pid, robot), summary hosts"],
    }


def effective_delay(
    run: RunData, frame_period_s: float, slew_rate_deg_s: float | None = None, max_lag_s: float = 2.0
) -> dict[str, Any]:
    """The rig's perception-to-action delay, measured from the run.

    For every frame ``f`` a worker acted on while driving, its answer says which BOLT
    heading it commanded from that frame; through the robot's true yaw offset (the world's)
    that is the world heading ``d(t_f)`` the robot was told to take, computed from perception
    at the frame's scene time ``t_f``. The robot's true heading ``h(t)`` follows it some time
    ``L`` later; the delay is the ``L`` (in steps of one frame period, refined between steps
    by a parabola through the three best) minimising the median absolute wrapped difference
    ``|h(t_f + L) - d(t_f)|`` over every robot and frame, with ``h`` interpolated between
    frames (realtime runs skip frames). While the flock turns, a wrong lag shows as an
    offset of turn rate x lag error, so the minimum is sharp; a flock that never turns gives
    no measurement (``measured_s`` NaN). Commands are whole degrees, so a slowly turning
    flock gives a plateau of equal medians: its centre is taken.

    The median, not the mean, because a BOLT turns at most ``slew_rate_deg_s``: when the
    model asks for faster turns the heading falls behind by more than any dead time, and a
    mean would count those episodes as delay. ``slew_limited`` is the share of robot-frames
    in which the commanded heading moved faster than the robot can turn (where the rig
    cannot be a pure delay of the simulation); ``p90_error_deg_at_best`` shows how well a
    pure delay describes the rest.
    """
    yaw = np.asarray(run.start["yaw_offset_rad"], dtype=np.float64)
    f, n = run.true_h.shape
    index = {int(s): i for i, s in enumerate(run.seq.tolist())}
    desired = np.full((f, n), np.nan)
    for (robot, seq), a in run.acks.items():
        i = index.get(int(seq))
        if i is None or a.state != STATE_DRIVING or a.reason != "ok":
            continue
        desired[i, robot] = yaw[robot] - math.radians(a.heading_deg)
    out: dict[str, Any] = {
        "method": "lag minimising the median |true heading - commanded heading|",
        "samples": int(np.isfinite(desired).sum()),
        "measured_s": float("nan"),
    }
    if f < 3:
        return out
    t = run_seconds(run.scene_ns)
    if slew_rate_deg_s is not None:
        dt = np.diff(t)[:, None]
        turn = np.abs(np.angle(np.exp(1j * np.diff(desired, axis=0)))) / np.where(dt > 0, dt, np.nan)
        ok = np.isfinite(turn)
        out["slew_limited"] = float((turn[ok] > math.radians(slew_rate_deg_s)).mean()) if ok.any() else float("nan")
    unwrapped = np.unwrap(run.true_h, axis=0)
    lags = np.arange(0, int(math.ceil(max_lag_s / frame_period_s)) + 1) * frame_period_s
    med = np.full(lags.shape, np.nan)
    p90 = np.full(lags.shape, np.nan)
    for j, lag in enumerate(lags):
        ok = np.isfinite(desired) & ((t + lag) <= t[-1])[:, None]
        if ok.sum() < 20:
            continue
        err = np.concatenate(
            [
                np.abs(np.angle(np.exp(1j * (np.interp(t[ok[:, c]] + lag, t, unwrapped[:, c]) - desired[ok[:, c], c]))))
                for c in range(n)
            ]
        )
        med[j], p90[j] = float(np.median(err)), float(np.percentile(err, 90))
    if not np.isfinite(med).any():
        return out
    j = int(np.nanargmin(med))
    # BOLT headings are whole degrees: a flock turning less than a degree per frame gives a
    # plateau of equal medians around the true lag, and its first step would bias the
    # estimate early. Take the plateau's centre.
    flat = np.isfinite(med) & (med <= med[j] + 1e-9)
    lo = hi = j
    while lo > 0 and flat[lo - 1]:
        lo -= 1
    while hi < len(lags) - 1 and flat[hi + 1]:
        hi += 1
    lag = float(0.5 * (lags[lo] + lags[hi]))
    if lo == hi and 0 < j < len(lags) - 1 and np.all(np.isfinite(med[j - 1 : j + 2])):
        a, b, c = med[j - 1], med[j], med[j + 1]
        denom = a - 2 * b + c
        if denom > 0:
            lag += float(np.clip(0.5 * (a - c) / denom, -0.5, 0.5)) * frame_period_s
    out.update(
        {
            "measured_s": lag,
            "measured_tu": lag / TIME_UNIT_S,
            "median_error_deg_at_best": math.degrees(med[j]),
            "p90_error_deg_at_best": math.degrees(p90[j]),
            "lag_step_s": frame_period_s,
            "median_error_by_lag_deg": [None if not np.isfinite(e) else round(math.degrees(e), 3) for e in med],
        }
    )
    return out


def latency(run: RunData) -> dict[str, Any]:
    """Capture -> command written to the robot link (ms), and per stage, over every command."""
    by_seq = {int(x["seq"]): x for x in run.frames}
    total, from_snap, vision, publish, transport, worker = [], [], [], [], [], []
    for (_robot, seq), a in run.acks.items():
        capture, recv, queued = a.capture_ns, a.recv_ns, a.queued_ns
        if not queued:
            continue
        total.append((queued - capture) / 1e6)
        x = by_seq.get(int(seq))
        if x is None:
            continue
        t = x["t"]
        from_snap.append((queued - t["snap"]) / 1e6)
        vision.append((t["vision"] - t["capture"]) / 1e6)
        # the messages go out one robot after another: the one for this robot may arrive
        # before the last is sent, so transport counts from the end of vision
        publish.append((t["publish"] - t["vision"]) / 1e6)
        transport.append((recv - t["vision"]) / 1e6)
        worker.append((queued - recv) / 1e6)
    out = latency_summary(np.array(total))
    out["stages"] = {
        k: latency_summary(np.array(v))
        for k, v in (
            ("capture->vision done", vision),
            ("vision done->worker received", transport),
            ("worker received->command in link", worker),
            ("publish, all robots", publish),
            ("snapshot->command in link", from_snap),
        )
    }
    return out


def vision_accuracy(run: RunData) -> dict[str, Any]:
    """Vision against the truth over the robot-frames vision tracked."""
    tracked = run.status == 1
    if not tracked.any():
        return {"robot_frames": 0}
    if not has_truth(run):  # a real camera: nothing to compare vision with
        return {"robot_frames": int(tracked.sum()), "tracked_fraction": float(tracked.mean()), "truth": False}
    d = np.hypot(*(run.seen_xy - run.true_xy)[tracked].T) * 1000.0
    dh = np.degrees(np.abs(np.angle(np.exp(1j * (run.seen_h - run.true_h)[tracked]))))
    return {
        "robot_frames": int(tracked.sum()),
        "tracked_fraction": float(tracked.mean()),
        "position_error_mm": {"p50": float(np.median(d)), "p99": float(np.percentile(d, 99)), "max": float(d.max())},
        "heading_error_deg": {"p50": float(np.median(dh)), "p99": float(np.percentile(dh, 99)), "max": float(dh.max())},
    }


def robots_lost(run: RunData) -> dict[str, list[int]]:
    """Robots whose worker was lost (fell silent, hung, died, or said goodbye) while the run
    went on, before the robots were told to stop: ``lost`` every one, ``returned`` those that
    came back after their last loss, ``lost_for_good`` the others (a killed worker never
    returns)."""
    stop_ns = (run.stop or {}).get("at_ns")
    last: dict[int, str] = {}
    lost: set[int] = set()
    for e in run.events:
        robot = e.get("robot")
        if not isinstance(robot, int) or (stop_ns is not None and e.get("at_ns") is not None and e["at_ns"] >= stop_ns):
            continue
        kind = e.get("kind")
        if kind in ("lost", "killed"):
            lost.add(robot)
            last[robot] = "lost"
        elif kind in ("returned", "joined") and robot in lost and last.get(robot) == "lost":
            last[robot] = "returned"
        elif kind == "bye":  # left before the end (an error): its robot no longer takes part
            lost.add(robot)
            last[robot] = "lost"
    return {
        "lost": sorted(lost),
        "returned": sorted(r for r in lost if last[r] == "returned"),
        "lost_for_good": sorted(r for r in lost if last[r] == "lost"),
    }


def health(run: RunData, cfg) -> dict[str, Any]:
    """Whether the run went as designed: frame rate, skipped frames, tracked robot-frames,
    lost robots, each against ``cfg.health``'s threshold; ``degraded`` lists one sentence
    per threshold crossed (empty: a healthy run)."""
    r, h = cfg.run, cfg.health
    designed = 1.0 / r.frame_period_s
    f = len(run.frames)
    out: dict[str, Any] = {"clock": r.clock, "designed_fps": designed, "frames": f}
    degraded: list[str | None] = []
    capture = np.array([x["t"]["capture"] for x in run.frames], np.int64) if f else np.zeros(0, np.int64)
    wall_span_s = float(capture[-1] - capture[0]) / 1e9 if f >= 2 else 0.0
    scene_span_s = float(run.scene_ns[-1] - run.scene_ns[0]) / 1e9 if f >= 2 else 0.0
    wall_fps = (f - 1) / wall_span_s if wall_span_s > 0 else float("nan")
    if r.clock == "lockstep":
        achieved, per = ((f - 1) / scene_span_s if scene_span_s > 0 else float("nan")), "scene second"
    else:
        achieved, per = wall_fps, "wall second"
    skipped = int((run.end or {}).get("counts", {}).get("skipped", 0))
    tracked = float((run.status == 1).mean()) if run.status.size else float("nan")
    lost = robots_lost(run)
    out.update(
        {
            "achieved_fps": achieved,
            "achieved_per": per,
            "rate_fraction": achieved / designed,
            "wall_fps": wall_fps,
            "wall_fraction": wall_fps / designed,
            "skipped_frames": skipped,
            "skipped_fraction": skipped / (f + skipped) if f + skipped else 0.0,
            "tracked_fraction": tracked,
            "robots_lost": lost["lost"],
            "robots_returned": lost["returned"],
            "robots_lost_for_good": lost["lost_for_good"],
            "thresholds": to_mapping(h),
        }
    )
    if f < 2:
        degraded.append(f"{f} frame{'s' if f != 1 else ''} logged: no frame rate, no run to judge")
    else:
        degraded.append(rate_reason(achieved, per, designed, h.min_rate_fraction, "health.min_rate_fraction"))
        if r.clock == "lockstep" and h.min_lockstep_wall_fraction > 0:
            key = "health.min_lockstep_wall_fraction"
            degraded.append(rate_reason(wall_fps, "wall second", designed, h.min_lockstep_wall_fraction, key))
        degraded.append(skipped_reason(skipped, out["skipped_fraction"], "the world's", h.max_skipped_fraction))
        degraded.append(tracked_reason(tracked, h.min_tracked_fraction))
    degraded.append(lost_reason(lost["lost_for_good"], "lost for good", h.max_robots_lost))
    out["degraded"] = [x for x in degraded if x is not None]
    return out


def health_line(h: dict | None) -> str:
    """The terminal's line for ``summary.json`` ``health``."""
    if not h:
        return "health: unknown (no health in the summary)"
    if "achieved_fps" not in h:
        return "health: DEGRADED: " + "; ".join(h.get("degraded", []))
    lost = h.get("robots_lost", [])
    text = (
        f"{h['achieved_fps']:.1f} of {h['designed_fps']:g} frames per {h['achieved_per']}"
        + (f" ({h['wall_fps']:.1f} per wall second)" if h["clock"] == "lockstep" else "")
        + f", {h['skipped_frames']} skipped, tracked {100 * h['tracked_fraction']:.1f} %, "
        + (f"robots lost {lost} (returned {h['robots_returned']})" if lost else "no robot lost")
    )
    if h.get("degraded"):
        return "health: DEGRADED: " + "; ".join(h["degraded"]) + f"  [{text}]"
    return f"health: ok ({text})"


def summarise(run: RunData, cfg, extra: dict | None = None) -> dict[str, Any]:
    """The run's ``summary.json`` (see docs/getting-started/emulated-rig.md for every key)."""
    r = cfg.run
    series = metric_series(run)
    frames = len(run.frames)
    out: dict[str, Any] = {
        "robots": r.robots,
        "k_att": r.k_att,
        "k_par": r.k_par,
        "clock": r.clock,
        "seed": r.seed,
        "frame_period_s": r.frame_period_s,
        "frames": frames,
        "scene_s": float(series["t_s"][-1] + r.frame_period_s) if frames else 0.0,
    }
    if frames >= 2:
        w = max(2, int(round(r.window_fraction * frames)))
        phase = classify(series["P"][-w:], series["M"][-w:], r.frame_period_s / TIME_UNIT_S)
        coll = collision_stats(series["collision_agents"][-w:])
        out.update(
            {
                "phase": phase.phase,
                "P": phase.P,
                "M": phase.M,
                "O": float(np.mean(series["O"][-w:])),
                "collisions": coll.time_fraction,
                "collision_stats": coll.to_json(),
                "schooling_fraction": phase.schooling_fraction,
                "milling_fraction": phase.milling_fraction,
                "window_frames": w,
                "window_tu": w * r.frame_period_s / TIME_UNIT_S,
            }
        )
    else:
        out.update({"phase": None, "P": float("nan"), "M": float("nan"), "O": float("nan"), "collisions": float("nan")})
    end = run.end or {}
    workers = end.get("workers", {})
    counters = [w.get("counters", {}) for w in workers.values()]
    control = end.get("control", {})
    out["stale_dropped"] = int(sum(c.get("stale_dropped", 0) for c in counters))
    out["invalid_dropped"] = int(
        sum(c.get("invalid_dropped", 0) + c.get("control_invalid", 0) for c in counters) + control.get("invalid", 0)
    )
    out["drops"] = {
        k: int(sum(c.get(k, 0) for c in counters))
        for k in (
            "stale_dropped",
            "invalid_dropped",
            "control_invalid",
            "out_of_sequence",
            "epoch_dropped",
            "unconfigured_dropped",
            "duplicates",
            "paced_out",
            "undelivered",
        )
    }
    out["drops"]["admin_control_invalid"] = int(control.get("invalid", 0))
    out["vision_dropped"] = (
        int(sum(end.get("vision", {}).get("drops", {}).values()))
        if end
        else int(sum(1 for x in run.frames if x.get("dropped")))
    )
    # front/back readings the tracker turned back (corrected) or could not settle (unsettled,
    # taken as read): a run with unsettled ones had robots whose heading vision could not tell
    out["heading_flips"] = (end.get("vision", {}) if end else {}).get("heading_flips")
    out["frames_missing_answers"] = int(sum(len(x.get("missing", [])) for x in run.frames))
    out["latency_ms"] = latency(run)
    delay = effective_delay(run, r.frame_period_s, cfg.world.dynamics.slew_rate_deg_s)
    delay.update(
        {
            "configured_s": r.delay_s,
            "actuation_latency_s": run.start.get("actuation_latency_s"),
            "command_interval_s": run.start.get("command_interval_s"),
        }
    )
    out["effective_delay"] = delay
    out["vision_accuracy"] = vision_accuracy(run)
    out["health"] = health(run, cfg)
    out["events"] = [{k: e.get(k) for k in ("kind", "robot", "killed")} for e in run.events]
    robots_final = end.get("robots_final", [])
    stopped = [
        bool(x.get("last_received") is not None and x["last_received"]["speed"] == 0 and x["drive"]["speed"] == 0)
        or (not x.get("connected") and x["drive"]["speed"] == 0)
        for x in robots_final
    ]
    out["robots_final"] = [
        {
            "robot": i,
            "connected": x.get("connected"),
            "speed_in_effect": x["drive"]["speed"],
            "last_commanded_speed": None if x.get("last_received") is None else x["last_received"]["speed"],
            "stopped": s,
        }
        for i, (x, s) in enumerate(zip(robots_final, stopped))
    ]
    out["complete"] = bool(run.end is not None and end.get("reason") == "done")
    out["end_reason"] = end.get("reason", "no end record (the administrator did not finish)")
    out["log"] = {
        "records": len(run.frames)
        + len(run.events)
        + (run.start is not None)
        + (run.stop is not None)
        + (run.end is not None),
        "tail_bytes": run.tail_bytes,
        "tail_reason": run.tail_reason,
    }
    out["outputs"] = end.get("outputs", {})
    out["rig"] = rig_statement(run)
    if extra:
        out.update(extra)
    after = out.get("world_after_workers")
    after_ok = isinstance(after, list) and len(after) == r.robots and all(x["speed"] == 0 for x in after)
    # a fleet without an emulated world: what is known is which robots acknowledged STOP
    acked_ok = on_fleet(run) and not robots_final and sorted((run.stop or {}).get("acked", [])) == list(range(r.robots))
    out["all_stopped"] = bool((len(stopped) == r.robots and all(stopped)) or after_ok or acked_ok)
    return out


def disk_use(folder: Path, run: RunData) -> dict[str, Any]:
    """``summary.json`` ``disk``: bytes on disk (allocated blocks) of the recorded frames
    (``camera/``), the video and the log, and each per minute of the run (its frames' span on
    the capture clock); the recorder's and the video's frames written and dropped (a frame
    that found their bounded queue full: capture never waits for them)."""

    def size(path: Path) -> int:
        # the blocks on disk: a crashed run's last chunk is sparse (created at its full size)
        if path.is_file():
            return path.stat().st_blocks * 512
        return sum(p.stat().st_blocks * 512 for p in path.rglob("*") if p.is_file()) if path.is_dir() else 0

    capture = [x["t"]["capture"] for x in run.frames]
    minutes = (capture[-1] - capture[0]) / 60e9 if len(capture) >= 2 else 0.0
    out: dict[str, Any] = {"minutes": minutes}
    for key, path in (("camera", folder / FRAMES_DIR), ("video", folder / "video.avi"), ("log", folder / LOG_NAME)):
        b = size(path)
        out[f"{key}_bytes"] = b
        out[f"{key}_mb_per_minute"] = b / 1e6 / minutes if minutes > 0 else float("nan")
    outputs = (run.end or {}).get("outputs", {})
    for key in ("recorder", "video"):
        if key in outputs:
            out[f"{key}_frames"], out[f"{key}_dropped"] = outputs[key]["done"], outputs[key]["skipped"]
    return out


def write_series(path: Path, series: dict[str, np.ndarray], frame_period_s: float) -> None:
    keys = ["t_s", "t_tu", "P", "M", "O", "collision_agents", "P_seen", "M_seen"]
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["frame", *keys])
        for i in range(len(series["t_s"])):
            w.writerow([i] + [f"{series[k][i]:.6g}" for k in keys])


def metrics_figure(series: dict[str, np.ndarray], summary: dict, title: str):
    """P, M, O and contacts against seconds since the run's start (the run's one clock,
    ``series["t_s"]``), with the model's time (a/U) on a second axis above; vision's P and M
    dashed and drawn over the true ones. Returns the matplotlib figure (the caller saves and
    closes it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True, layout="constrained")
    t = series["t_s"]
    ax = axes[0]
    ax.plot(t, series["P"], label="P (true poses)", color="tab:blue", lw=1.6, zorder=2)
    ax.plot(t, series["M"], label="M (true poses)", color="tab:red", lw=1.6, zorder=2)
    ax.plot(t, series["O"], label="O (panoramas sent)", color="tab:green", lw=1.0, zorder=2)
    # vision's estimates over the truth, dashed and darker: where they agree both stay visible
    ax.plot(t, series["P_seen"], color="navy", lw=1.0, ls="--", zorder=3, label="P (vision's poses)")
    ax.plot(t, series["M_seen"], color="darkred", lw=1.0, ls="--", zorder=3, label="M (vision's poses)")
    if "window_frames" in summary and len(t):
        ax.axvspan(t[-summary["window_frames"]], t[-1], color="0.9", zorder=0, label="averaging window")
    ax.axhline(0.5, color="0.5", lw=0.5, ls=":")
    ax.set_ylim(0, 1.02)
    ax.set_ylabel("order metric (0 to 1)")
    ax.legend(loc="upper left", fontsize=7, ncol=3)
    ax.set_title(title, fontsize=9)
    top = ax.secondary_xaxis("top", functions=(lambda s: s / TIME_UNIT_S, lambda tu: tu * TIME_UNIT_S))
    top.set_xlabel(f"model time (a/U, 1 a/U = {TIME_UNIT_S:g} s)", fontsize=8)
    axes[1].plot(t, series["collision_agents"], color="k", lw=0.8)
    axes[1].set_ylabel("robots in contact")
    axes[1].set_xlabel("time since the run's start (s)")
    return fig


def plot_metrics(path: Path, series: dict[str, np.ndarray], summary: dict, title: str) -> None:
    """:func:`metrics_figure` written to ``path`` (PNG, 110 dpi)."""
    import matplotlib.pyplot as plt

    fig = metrics_figure(series, summary, title)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_trajectories(path: Path, run: RunData, window_frames: int, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6))
    paths = run.true_xy if has_truth(run) else run.seen_xy  # a real camera: vision's paths
    xy = paths[-window_frames:] if window_frames else paths
    for i in range(run.n):
        ax.plot(xy[:, i, 0], xy[:, i, 1], lw=0.6)
        ax.plot(xy[-1, i, 0], xy[-1, i, 1], "o", ms=3, color="k")
    ax.plot([0], [0], "+", color="tab:orange", ms=12, label="anchor")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(folder: str | Path, cfg, extra: dict | None = None) -> dict[str, Any]:
    """Complete ``folder`` from its log: ``timeseries.csv``, ``summary.json``,
    ``metrics.png``, ``trajectories.png``, then ``README.md`` (:func:`write_readme`); returns the summary. A folder whose log never
    started (the run failed before) gets a summary saying so."""
    folder = Path(folder)
    try:
        run = load_run(folder)
    except InputError as exc:
        summary = {"complete": False, "all_stopped": False, "end_reason": str(exc), "frames": 0, **(extra or {})}
        after = summary.get("world_after_workers")
        summary["all_stopped"] = bool(isinstance(after, list) and after and all(x["speed"] == 0 for x in after))
        summary["health"] = {
            "clock": cfg.run.clock,
            "designed_fps": 1.0 / cfg.run.frame_period_s,
            "frames": 0,
            "degraded": [f"no run to judge ({exc})"],
        }
        (folder / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
        write_readme(folder)
        return summary
    series = metric_series(run)
    write_series(folder / "timeseries.csv", series, cfg.run.frame_period_s)
    summary = summarise(run, cfg, extra)
    summary["disk"] = disk_use(folder, run)
    (folder / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default) + "\n", encoding="utf-8")
    write_tables(folder, run, series)  # trajectories.parquet, timeseries.parquet (deploy/run/export.py)
    if len(run.frames) >= 2:
        r = cfg.run
        title = (
            f"N={r.robots} k_att={r.k_att:g} k_par={r.k_par:g} {r.clock} seed {r.seed}\n{summary['phase']} "
            f"(P={summary['P']:.2f}, M={summary['M']:.2f}), effective delay "
            f"{summary['effective_delay']['measured_s']:.2f} s"
        )
        plot_metrics(folder / "metrics.png", series, summary, title)
        plot_trajectories(folder / "trajectories.png", run, summary.get("window_frames", 0), title)
    write_readme(folder)
    return summary


README_NAME = "README.md"
# what each file of a run folder is (a folder holds those its run wrote: see write_readme)
FOLDER_FILES = {
    README_NAME: "this file: what each file of the folder is",
    "summary.json": "the run's figures: phase, P, M, O, collisions, latency, effective delay, `health` (frame "
    "rate, skipped frames, tracked fraction, lost robots, why the run is degraded if it is)",
    "run.log": "every process's log records, one a line: UTC time, process, level, logger, message",
    "config.toml": "the resolved configuration that ran (every table, `flock run --config` reads it back)",
    "processes.json": "every process of the run: role, pid, host, robot, command line",
    "log.bin": "the run log: every frame's true and seen poses, panoramas, the workers' answers, events "
    "(length + CRC + msgpack records; `deploy.run.report.load_run` reads it)",
    "trajectories.parquet": "one row per frame and robot: time, true and seen pose, vision's status, the command "
    "(`pandas.read_parquet`)",
    "timeseries.parquet": "timeseries.csv as a Parquet table",
    "timeseries.csv": "per frame: time (s, a/U), P, M, O, robots in contact, P and M from vision's poses",
    "metrics.png": "P, M, O and contacts over the run",
    "trajectories.png": "the robots' true paths over the phase window",
    "video.avi": "the camera's view with vision's detections and one robot's panorama",
    "video.mp4": "the camera's view with vision's detections and one robot's panorama",
    "live.json": "the live view's address while the run went on",
    "fleet.toml": "the fleet the run was on (flock run --fleet): its copy, with the run's gains",
    "camera": "every record_every-th raw camera frame, for `flock replay`",
    "workers": "each worker's configuration (robot-NN.toml)",
    "logs": "each process's stderr (runs before run.log)",
    "replay.json": "`flock replay`'s comparison of vision run again on camera/ with the live poses",
    "bench.json": "`flock run-bench`'s latency figures per stage",
    "calibration.json": "the calibration's report (what `flock calibrate` printed as --json)",
}


def write_readme(folder: str | Path) -> Path:
    """``folder/README.md``: one line per file or folder that is in ``folder`` now (itself
    included), saying what it is; a name this module does not know is listed as such."""
    folder = Path(folder)
    path = folder / README_NAME
    names = sorted({p.name for p in folder.iterdir() if not p.name.endswith(".tmp")} | {README_NAME})
    lines = [f"# {folder.name}: a `flock run` folder", "", "| file | what it is |", "|---|---|"]
    for name in names:
        what = FOLDER_FILES.get(name, "not written by flock run (added later)")
        lines.append(f"| `{name}{'/' if (folder / name).is_dir() else ''}` | {what} |")
    tmp = folder / (README_NAME + ".tmp")
    tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    tmp.replace(path)
    return path


def _json_default(obj: object) -> object:
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
