"""``flock record-bench``: can the run's recorder keep every frame at a camera's rate?

A stand-in for the administrator's loop offers frames to :class:`deploy.run.outputs.Recording`
at ``rate_hz`` for ``seconds``, as ``flock run`` and ``flock run --fleet`` do (never waiting
for room: a frame the queue cannot take is dropped and counted). Each frame the loop also
runs vision on (``vision``: :class:`administrator.pipeline.Administrator` on the simulated
1920x1200 RG10 frame, N = 10), so the recorder competes with the loop for the cores and the
GIL; ``busy`` processes spin beside it (the rest of a rig: workers, a camera driver).

Frames: ``rg10`` (the simulated camera's 1920x1200 Bayer RG10 mosaic, uint16), ``mono8``
(1920x1200 uint8) or ``bgr8`` (1920x1200x3 uint8, a colour camera's picture), pre-rendered (8
frames of a moving scene, each offered as a fresh array as a camera gives). ``layout``: ``raw``
(the run's recorder), ``png`` (the layout before: :class:`administrator.sources.FrameRecorder`)
or ``none`` (the loop alone, for how late it is without a recorder).

Reported: frames offered, written and dropped, frames/s written, MB written per minute, the
time an offer took (p50/p99/max: the loop must never wait), how late the loop started its
frames (p99: a recorder stalling the loop shows here), the writer's time per frame written
and the time to close (what the queue held at the end).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import multiprocessing
import os
import platform
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from administrator.config import AdminConfig, PaletteConfig
from administrator.frames import Frame
from administrator.pipeline import Administrator
from deploy.run.outputs import Background, Recording
from shared.benchmarks import cpu_model, percentiles
from shared.errors import InputError
from sim.camera.render import Renderer
from sim.camera.scenes import random_scene

FORMATS = {"rg10": "BayerRG10", "mono8": "BayerRG8", "bgr8": "BGR8"}
LAYOUTS = ("raw", "png", "none")


def _spin(stop) -> None:
    while not stop.is_set():
        sum(range(10_000))


def scene_frames(count: int, seed: int = 0) -> list[np.ndarray]:
    """``count`` simulated 1920x1200 RG10 frames (uint16) of 10 robots moving (N = 10)."""
    rng = np.random.default_rng(seed)
    renderer = Renderer(None, PaletteConfig(robots=10))
    poses = random_scene(10, rng, radius_px=renderer.cfg.appearance.radius_px)
    out = []
    for k in range(count):
        moved = [dataclasses.replace(p, x_px=p.x_px + 3.0 * k) for p in poses]  # 3 px a frame
        out.append(renderer.render_raw(moved, rng))
    return out


def as_format(raw: np.ndarray, fmt: str) -> np.ndarray:
    """The RG10 mosaic ``raw`` as the frame of ``fmt`` (see :data:`FORMATS`)."""
    if fmt == "rg10":
        return raw
    mono = (raw >> 2).astype(np.uint8)
    return mono if fmt == "mono8" else cv2.cvtColor(mono, cv2.COLOR_BayerRG2BGR)


class _NoRecording:
    """The loop alone (``layout`` ``none``): every offer taken, nothing written."""

    def __init__(self) -> None:
        self.thread = Background("recorder", lambda _item: None)

    def offer(self, k: int, raw: np.ndarray, scene_ns: int, pixel_format: str) -> None:
        pass


def record_bench(
    fmt: str = "rg10",
    rate_hz: float = 40.0,
    seconds: float = 10.0,
    layout: str = "raw",
    vision: bool = True,
    busy: int = 0,
    out: Path | None = None,
) -> dict:
    """One measurement (see the module docstring); ``out``: where the recording goes (a
    temporary folder, removed after, by default)."""
    if fmt not in FORMATS:
        raise InputError(f"--format {fmt!r}: one of {', '.join(FORMATS)}")
    if layout not in LAYOUTS:
        raise InputError(f"--layout {layout!r}: one of {', '.join(LAYOUTS)}")
    if not (rate_hz > 0 and seconds > 0 and busy >= 0):
        raise InputError("--rate and --seconds must be > 0, --busy >= 0")
    raws = scene_frames(8)
    frames = [as_format(r, fmt) for r in raws]
    pixel_format = FORMATS[fmt]
    admin = Administrator(AdminConfig(palette=PaletteConfig(robots=10))) if vision else None
    if admin is not None:
        admin.process(Frame(raws[0], 0.0, 0))  # compiled before the clock starts
    n = max(1, int(round(rate_hz * seconds)))
    period = 1.0 / rate_hz
    ctx = multiprocessing.get_context("spawn")
    stop = ctx.Event()
    spinners = [ctx.Process(target=_spin, args=(stop,), daemon=True) for _ in range(busy)]
    for p in spinners:
        p.start()
    offer_ms, late_ms = [], []
    try:
        with contextlib.ExitStack() as es:
            folder = Path(out) if out is not None else Path(es.enter_context(tempfile.TemporaryDirectory()))
            folder = folder / "camera"
            with contextlib.ExitStack() as rec_es:
                rec = _NoRecording() if layout == "none" else Recording(rec_es, folder, 1, 0.0, layout=layout)
                cpu0 = os.times()
                t0 = time.monotonic()
                for k in range(n):
                    due = t0 + k * period
                    now = time.monotonic()
                    if due > now:
                        time.sleep(due - now)
                    late_ms.append(max(0.0, time.monotonic() - due) * 1e3)
                    img = frames[k % len(frames)].copy()  # a camera hands over a fresh buffer
                    if admin is not None:
                        admin.process(Frame(raws[k % len(raws)], k * period, k))
                    a = time.perf_counter()
                    rec.offer(k, img, int(k * period * 1e9), pixel_format)
                    offer_ms.append((time.perf_counter() - a) * 1e3)
                elapsed = time.monotonic() - t0
                c0 = time.monotonic()
                report = rec.thread.report(60.0)
                close_s = time.monotonic() - c0
                cpu1 = os.times()
            written = sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())
    finally:
        stop.set()
        for p in spinners:
            p.join(5.0)
            if p.is_alive():
                p.terminate()
    minutes = elapsed / 60.0
    return {
        "format": fmt,
        "pixel_format": pixel_format,
        "shape": list(frames[0].shape),
        "frame_mb": frames[0].nbytes / 1e6,
        "layout": layout,
        "rate_hz": rate_hz,
        "seconds": elapsed,
        "vision": vision,
        "busy": busy,
        "offered": n,
        "written": report["done"],
        "dropped": report["skipped"],
        "error": report["error"],
        "written_fps": report["done"] / elapsed,
        "mb_per_minute": written / 1e6 / minutes,
        "offer_ms": percentiles(offer_ms),
        "late_ms": percentiles(late_ms),
        "write_ms": 1e3 * report["busy_s"] / report["done"] if report["done"] else float("nan"),
        "close_s": close_s,
        # this process (loop, vision, recorder), user and kernel: what the cores paid per frame offered
        "cpu_ms_per_frame": 1e3 * (cpu1.user - cpu0.user + cpu1.system - cpu0.system) / n,
        "load_1min": os.getloadavg()[0],
    }


def record_bench_command(
    formats: list[str], rate_hz: float, seconds: float, layout: str, vision: bool, busy: int, as_json: bool
) -> int:
    results = [record_bench(f, rate_hz, seconds, layout, vision, busy) for f in formats]
    if as_json:
        print(json.dumps(results))
        return 0
    print(
        f"machine: {cpu_model()} ({os.cpu_count()} cores), Python {platform.python_version()}, numpy {np.__version__}"
    )
    print(
        f"recorder ({layout}), every frame offered at {rate_hz:g} frames/s for {seconds:g} s, "
        f"vision {'on' if vision else 'off'}, {busy} busy processes:"
    )
    for r in results:
        print(
            f"  {r['format']:>5} {'x'.join(map(str, r['shape']))} ({r['frame_mb']:.1f} MB): "
            f"written {r['written']}/{r['offered']} ({r['written_fps']:.1f} frames/s), dropped {r['dropped']}, "
            f"{r['mb_per_minute']:,.0f} MB/min; offer p99 {r['offer_ms']['p99']:.2f} ms "
            f"(max {r['offer_ms']['max']:.2f}), loop late p99 {r['late_ms']['p99']:.2f} ms, "
            f"write {r['write_ms']:.1f} ms a frame, CPU {r['cpu_ms_per_frame']:.1f} ms a frame, "
            f"close {r['close_s']:.2f} s, load {r['load_1min']:.1f}" + (f"; error: {r['error']}" if r["error"] else "")
        )
    return 0
