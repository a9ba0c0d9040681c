"""Benchmarks of the administrator's vision on simulated frames (``flock admin bench``).

Accuracy: for N = 10, 20, 40 robots, random scenes with about 30 % of the robots in touching
pairs, rolling at the paper's speed (so blurred over the 25 ms shutter), rendered with the
simulated camera's default realism (shot and read noise, optics, vignetting, crosstalk,
bleeding, perspective, per-robot differences), plus one stressed setting; vision alone, one
frame at a time, scored against the poses the frames were rendered from.

Identity keeping: a sequence in which two robots orbit each other while touching and two
brush past each other, tracked frame to frame.

Speed: per stage, median over repeated runs on a short moving sequence (1920x1200, Bayer
RG10), on one core (OpenCV held to one thread; the compiled kernels are single-threaded), for
N = 10 and 40; and a naive pipeline on the same frames (full-frame demosaic, full-frame colour
thresholds and connected components), for the ratio.
"""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import time
from typing import Any

import cv2
import numpy as np

from administrator.config import AdminConfig
from administrator.evaluate import Score, TrackScore
from administrator.frames import Frame
from administrator.pipeline import STAGES, Administrator
from shared.benchmarks import cpu_model
from shared.palette import PaletteConfig, colours_needed, evenly_spaced
from sim.camera.config import RenderConfig
from sim.camera.render import Renderer, RobotPose
from sim.camera.scenes import contact_sequence, random_scene

GOALS = {
    "position_median_px": 0.5,
    "heading_median_deg": 2.0,
    "heading_p99_deg": 5.0,
    "identity_no_contact": 1.0,
    "time_n10_ms": 2.0,
    "time_n40_ms": 4.0,
}
PAPER_SPEED_PX_S = 0.14 / (2.7 / 1200.0)  # 0.14 m/s at 2.25 mm/px


def palette_for(n: int) -> PaletteConfig:
    """The default six colours up to 36 robots, more evenly spaced hues beyond."""
    if n <= PaletteConfig().capacity:
        return PaletteConfig(robots=n)
    return evenly_spaced(max(7, colours_needed(n)), n)


def _machine() -> dict[str, str]:
    import numba

    return {
        "cpu": cpu_model(),
        "cores": str(os.cpu_count()),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "numba": numba.__version__,
        "platform": platform.platform(),
    }


def _stressed():
    base = RenderConfig()
    return dataclasses.replace(
        base,
        sensor=dataclasses.replace(base.sensor, noise_scale=3.0),
        optics=dataclasses.replace(base.optics, blur_sigma_px=1.6, halo_fraction=0.06),
        exposure=dataclasses.replace(base.exposure, shutter_s=0.0375),
        appearance=dataclasses.replace(base.appearance, bleed_fraction=0.06),
    )


def accuracy(
    n: int,
    frames: int,
    rng: np.random.Generator,
    render_cfg=None,
    speed_px_s: float = PAPER_SPEED_PX_S,
    contact_fraction: float = 0.3,
) -> dict[str, Any]:
    pal = palette_for(n)
    renderer = Renderer(render_cfg, pal)
    radius = renderer.cfg.appearance.radius_px
    admin = Administrator(AdminConfig(palette=pal))
    score = Score()
    for k in range(frames):
        poses = random_scene(n, rng, radius_px=radius, contact_fraction=contact_fraction, speed_px_s=speed_px_s)
        raw = renderer.render_raw(poses, rng)
        score.add_detections(admin.vision.detect(Frame(raw, 0.0, k)), poses, radius)
    out = score.summary()
    out["colours"] = len(pal.colours)
    return out


def identity_keeping(frames: int, rng: np.random.Generator, frame_rate_hz: float = 42.0) -> dict[str, Any]:
    pal = PaletteConfig(robots=10)
    renderer = Renderer(None, pal)
    radius = renderer.cfg.appearance.radius_px
    admin = Administrator(AdminConfig(palette=pal))
    score = TrackScore()
    seq = contact_sequence(rng, frames, frame_rate_hz=frame_rate_hz, n_free=6, radius_px=radius)
    contact_events = 0
    for k, poses in enumerate(seq):
        res = admin.process(Frame(renderer.render_raw(poses, rng), k / frame_rate_hz, k))
        score.add(res.state, poses, radius)
        contact_events += sum(1 for e in res.state.events if e[0] == "contact")
    out = score.summary()
    out["contact_events"] = contact_events // 2
    out["frame_rate_hz"] = frame_rate_hz
    return out


def _moving_frames(n: int, count: int, rng: np.random.Generator) -> list[Frame]:
    """``count`` consecutive 168 fps frames of ``n`` robots rolling at the paper's speed."""
    pal = palette_for(n)
    renderer = Renderer(None, pal)
    poses = random_scene(n, rng, contact_fraction=0.3, speed_px_s=PAPER_SPEED_PX_S)
    dt = 1.0 / 168.0
    frames = []
    for k in range(count):
        moved = [
            RobotPose(
                p.id, p.x_px + p.vx_px_s * k * dt, p.y_px + p.vy_px_s * k * dt, p.heading_rad, p.vx_px_s, p.vy_px_s
            )
            for p in poses
        ]
        frames.append(Frame(renderer.render_raw(moved, rng), k * dt, k))
    return frames


def naive_pipeline(raw: np.ndarray) -> dict[str, float]:
    """The obvious full-frame approach, timed per step: demosaic the whole frame, convert to
    HSV, threshold it for coloured and white pixels, label both masks. (It stops where ours
    starts grouping lights into robots: it is already slower by then.)"""
    t0 = time.perf_counter()
    bgr16 = cv2.cvtColor(raw, cv2.COLOR_BayerBG2BGR)
    bgr = cv2.convertScaleAbs(bgr16, alpha=255.0 / 1023.0)
    t1 = time.perf_counter()
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    coloured = cv2.inRange(hsv, (0, 110, 20), (180, 255, 255))
    white = cv2.inRange(hsv, (0, 0, 30), (180, 109, 255))
    cv2.connectedComponentsWithStats(coloured, connectivity=8)
    cv2.connectedComponentsWithStats(white, connectivity=8)
    t2 = time.perf_counter()
    return {"demosaic": t1 - t0, "detect": t2 - t1, "total": t2 - t0}


def speed(n: int, repeats: int, rng: np.random.Generator, n_frames: int = 8) -> dict[str, Any]:
    """Median seconds per stage for ``n`` robots (the frames played back and forth)."""
    frames = _moving_frames(n, n_frames, rng)
    order = list(range(n_frames)) + list(range(n_frames - 2, 0, -1))
    admin = Administrator(AdminConfig(palette=palette_for(n)))
    admin.process(frames[0])  # compile and warm up
    stages = {s: [] for s in STAGES}
    totals, naive, copies = [], {"demosaic": [], "detect": [], "total": []}, []
    scratch = np.empty_like(frames[0].image)
    period = 1.0 / 168.0
    for r in range(repeats):
        src = frames[order[r % len(order)]]
        frame = Frame(src.image, (r + 1) * period, r + 1, src.pixel_format)
        t0 = time.perf_counter()
        res = admin.process(frame)
        totals.append(time.perf_counter() - t0)
        for s in STAGES:
            stages[s].append(res.timings_s.get(s, 0.0))
    # afterwards, not interleaved: the naive pipeline sweeps tens of megabytes through the caches
    for r in range(max(5, repeats // 4)):
        src = frames[order[r % len(order)]]
        for key, value in naive_pipeline(src.image).items():
            naive[key].append(value)
        t0 = time.perf_counter()
        np.copyto(scratch, src.image)
        copies.append(time.perf_counter() - t0)

    def ms(values: list[float]) -> float:
        return 1e3 * float(np.median(values))

    ours = {s: ms(v) for s, v in stages.items()}
    vision = ms([sum(stages[s][i] for s in ("detect", "demosaic", "identify")) for i in range(repeats)])
    total = ms(totals)
    naive_ms = {k: ms(v) for k, v in naive.items()}
    return {
        "robots": n,
        "repeats": repeats,
        "stages_ms": ours,
        "vision_ms": vision,
        "total_ms": total,
        "total_p99_ms": 1e3 * float(np.percentile(totals, 99)),
        "frame_copy_ms": ms(copies),
        "naive_ms": naive_ms,
        "naive_over_ours_vision": naive_ms["total"] / vision if vision > 0 else math.nan,
        "detected": int((res.state.status == 1).sum()),
    }


ROBUSTNESS = {
    # name: (section, field, value, speed multiple)
    "defaults": (None, None, None, 1.0),
    "noise x4": ("sensor", "noise_scale", 4.0, 1.0),
    "blur 2 px": ("optics", "blur_sigma_px", 2.0, 1.0),
    "exposure x0.4": ("exposure", "shutter_s", 0.01, 1.0),
    "exposure x2": ("exposure", "shutter_s", 0.05, 1.0),
    "exposure x4": ("exposure", "shutter_s", 0.1, 1.0),
    "vignetting 60 %": ("optics", "vignetting", 0.6, 1.0),
    "white balance off 15 %": ("optics", "white_balance_error", 0.15, 1.0),
    "bleeding x4": ("appearance", "bleed_fraction", 0.12, 1.0),
    "halo x4": ("optics", "halo_fraction", 0.12, 1.0),
    "speed x5 (300 px/s)": (None, None, None, 5.0),
}


def robustness(frames: int, rng: np.random.Generator, n: int = 20) -> dict[str, Any]:
    """Vision accuracy for ``n`` robots with one realism control pushed well past its default."""
    base = RenderConfig()
    out = {}
    for name, (section, key, value, speed_x) in ROBUSTNESS.items():
        cfg = base
        if section is not None:
            cfg = dataclasses.replace(base, **{section: dataclasses.replace(getattr(base, section), **{key: value})})
        out[name] = accuracy(n, frames, rng, render_cfg=cfg, speed_px_s=speed_x * PAPER_SPEED_PX_S)
    return out


def run_bench(frames: int = 10, repeats: int = 200, seed: int = 0, with_robustness: bool = False) -> dict[str, Any]:
    cv2.setNumThreads(1)
    rng = np.random.default_rng(seed)
    t_start = time.perf_counter()
    acc = {str(n): accuracy(n, frames, rng) for n in (10, 20, 40)}
    stressed = accuracy(20, frames, rng, render_cfg=_stressed(), speed_px_s=4 * PAPER_SPEED_PX_S)
    keep = identity_keeping(max(24, 10 * frames), rng)
    spd = {str(n): speed(n, repeats, rng) for n in (10, 40)}
    goals = {
        "position_median_px": all(a["position_error_px"]["median"] < GOALS["position_median_px"] for a in acc.values()),
        "heading_median_deg": all(a["heading_error_deg"]["median"] < GOALS["heading_median_deg"] for a in acc.values()),
        "heading_p99_deg": all(a["heading_error_deg"]["p99"] < GOALS["heading_p99_deg"] for a in acc.values()),
        "identity_no_contact": all(
            a["identity_accuracy_no_contact"] >= GOALS["identity_no_contact"] for a in acc.values()
        ),
        "identity_through_contacts": keep["swaps"] == 0 and keep["identity_kept_in_contact"] == 1.0,
        "time_n10_ms": spd["10"]["total_ms"] <= GOALS["time_n10_ms"],
        "time_n40_ms": spd["40"]["total_ms"] <= GOALS["time_n40_ms"],
    }
    extra = {"robustness_n20": robustness(max(2, frames // 2), rng)} if with_robustness else {}
    flag = " --robustness" if with_robustness else ""
    return {
        **extra,
        "command": f"flock admin bench --frames {frames} --repeats {repeats} --seed {seed}{flag}",
        "machine": _machine(),
        "seconds": round(time.perf_counter() - t_start, 1),
        "accuracy": acc,
        "accuracy_stressed_n20": stressed,
        "identity_keeping": keep,
        "speed": spd,
        "goals": GOALS,
        "goals_met": goals,
    }


def format_report(rep: dict[str, Any]) -> str:
    lines = [
        f"$ {rep['command']}",
        f"machine: {rep['machine']['cpu']} ({rep['machine']['cores']} cores), "
        f"Python {rep['machine']['python']}, numpy {rep['machine']['numpy']}, OpenCV "
        f"{rep['machine']['opencv']}, numba {rep['machine']['numba']}",
        "",
    ]
    lines.append("accuracy (vision alone, one frame at a time; ~30% of robots touching; rolling at 62 px/s)")
    lines.append("  N   colours  recall  pos err px med/p99   heading deg med/p99   id no-contact  id contact")
    rows = list(rep["accuracy"].items()) + [("20*", rep["accuracy_stressed_n20"])]
    for n, a in rows:
        lines.append(
            f"  {n:<4s}{a['colours']:>6d}  {a['recall']:6.3f}   {a['position_error_px']['median']:6.3f} / "
            f"{a['position_error_px']['p99']:6.3f}      {a['heading_error_deg']['median']:5.2f} / "
            f"{a['heading_error_deg']['p99']:5.2f}        {a['identity_accuracy_no_contact']:6.3f}"
            f"        {a['identity_accuracy_contact']:6.3f}"
        )
    lines.append("  20*: stressed (noise x3, blur 1.6 px, halo and bleeding x2, exposure x1.5, 4x speed)")
    k = rep["identity_keeping"]
    lines.append("")
    lines.append(
        f"identity keeping ({k['frames']} frames at {k['frame_rate_hz']:g} fps, {k['contact_events']} "
        f"contacts): kept {k['identity_kept']:.4f}, in contact {k['identity_kept_in_contact']:.4f} "
        f"({k['contact_robot_frames']} robot-frames), swaps {k['swaps']}"
    )
    lines.append("")
    lines.append("speed per 1920x1200 RG10 frame, one core, median ms")
    lines.append("  N   " + "  ".join(f"{s:>9s}" for s in STAGES) + "      total   p99   naive vision  ratio  copy")
    for n, s in rep["speed"].items():
        lines.append(
            f"  {n:<4s}"
            + "  ".join(f"{s['stages_ms'][st]:9.3f}" for st in STAGES)
            + f"   {s['total_ms']:7.3f} {s['total_p99_ms']:6.2f}   {s['naive_ms']['total']:8.2f}  "
            f"{s['naive_over_ours_vision']:6.1f}x {s['frame_copy_ms']:5.2f}"
        )
    if "robustness_n20" in rep:
        lines.append("")
        lines.append("robustness, N = 20 (one control pushed past its default each)")
        lines.append(
            "  setting                   recall  pos err px med/p99   heading deg med/p99   id no-contact  id contact"
        )
        for name, a in rep["robustness_n20"].items():
            lines.append(
                f"  {name:<25s} {a['recall']:6.3f}   {a['position_error_px']['median']:6.3f} / "
                f"{a['position_error_px']['p99']:6.3f}      {a['heading_error_deg']['median']:5.2f} / "
                f"{a['heading_error_deg']['p99']:5.2f}        {a['identity_accuracy_no_contact']:6.3f}"
                f"        {a['identity_accuracy_contact']:6.3f}"
            )
    lines.append("")
    lines.append("goals: " + ", ".join(f"{g} {'met' if ok else 'MISSED'}" for g, ok in rep["goals_met"].items()))
    lines.append(f"({rep['seconds']} s)")
    return "\n".join(lines)
