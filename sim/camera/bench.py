"""``flock sim render-bench``: the simulated camera's cost per 1920x1200 RG10 frame.

The software camera shares the machine with the loop it feeds (``flock run``): in lockstep
every frame waits for it, in realtime its CPU is the loop's contention. Measured on one
thread: the robots' light (``signal``: shells, LEDs, glow, spill, blur, through the colour
filters and vignetting onto the floor) and the sensor (noise codes, electrons, noise,
rounding), median and p99 over ``frames`` frames of a random scene.
"""

from __future__ import annotations

import json
import os
import platform
import time

import numpy as np

from shared.benchmarks import cpu_model, percentiles
from shared.errors import InputError
from sim.camera.render import Renderer
from sim.camera.scenes import random_scene


def render_bench(robots: int = 10, frames: int = 30, seed: int = 0) -> dict:
    """``{"robots", "frames", "signal_ms": {"p50", "p99"}, "frame_ms": {...}, "fps"}``."""
    if robots < 1 or frames < 1:
        raise InputError(f"--robots {robots} / --frames {frames}: need robots >= 1 and frames >= 1")
    rng = np.random.default_rng(seed)
    renderer = Renderer()
    poses = random_scene(robots, rng)
    renderer.render_raw(poses, rng)  # compile or load the kernels, build the floor
    signal, frame = [], []
    for _ in range(frames):
        t0 = time.perf_counter()
        renderer.render_signal(poses)
        t1 = time.perf_counter()
        renderer.render_raw(poses, rng)
        t2 = time.perf_counter()
        signal.append((t1 - t0) * 1e3)
        frame.append((t2 - t1) * 1e3)

    out = {"robots": robots, "frames": frames, "signal_ms": percentiles(signal), "frame_ms": percentiles(frame)}
    out["fps"] = 1e3 / out["frame_ms"]["p50"]
    return out


def render_bench_command(robots: int, frames: int, as_json: bool) -> int:
    result = render_bench(robots, frames)
    if as_json:
        print(json.dumps(result))
        return 0
    print(
        f"machine: {cpu_model()} ({os.cpu_count()} cores), Python {platform.python_version()}, numpy {np.__version__}"
    )
    print(f"simulated camera, 1920x1200 RG10, {robots} robots, {frames} frames, one thread:")
    print(
        f"  robots' light (signal)  p50 {result['signal_ms']['p50']:6.2f} ms  p99 {result['signal_ms']['p99']:6.2f} ms"
    )
    print(
        f"  whole frame (+ sensor)  p50 {result['frame_ms']['p50']:6.2f} ms  p99 {result['frame_ms']['p99']:6.2f} ms"
        f"  ({result['fps']:.1f} frames/s)"
    )
    return 0
