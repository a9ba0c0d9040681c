"""``flock warm``: compile every kernel family a first command calls, on every core at once.

numba compiles a kernel the first time it is called with new argument types and keeps the
result in the shared disk cache (:func:`shared.compile.cache_root`). Left to the first run,
that compile happens where a person is waiting: the first ``flock run`` spent minutes
compiling vision's kernels before its first frame. ``make`` runs ``flock warm`` at install
instead, and runs the families side by side, one process each, because the compiler is
single-threaded and the families share no kernel:

- ``simulator``: the vectorised simulator (``flock sim ...``, the emulated world's virtual
  agents), by simulating a few steps of the commands' default model;
- ``vision``: the simulated camera's sensor and the administrator's stages, by rendering and
  seeing two frames of ``flock run``'s default rig (its camera, palette and robots);
- ``worker``: the model core a compiled worker runs (:func:`pyrobot.controller.warm_up_kernels`).

Each family warms what the defaults call; a configuration that changes a kernel's argument
types (another camera format, say) compiles that signature on its first use, as before.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np

from administrator.frames import Frame
from administrator.pipeline import Administrator
from deploy.run.config import read_run_config
from pyrobot.controller import warm_up_kernels
from shared.compile import COMPILE_TIMES_S
from sim.camera.render import Renderer
from sim.camera.scenes import random_scene
from sim.run import warm_kernels


def warm_vision() -> None:
    """Render and see two frames of ``flock run``'s default rig (its camera, palette, robots)."""
    cfg = read_run_config(None)
    sensor = cfg.render.sensor
    renderer = Renderer(cfg.render, cfg.admin.palette)
    rng = np.random.default_rng(0)
    poses = random_scene(
        cfg.run.robots, rng, width_px=sensor.width_px, height_px=sensor.height_px, ids=list(range(cfg.run.robots))
    )
    admin = Administrator(cfg.admin)
    for k in range(2):
        raw = renderer.render_raw(poses, rng)
        admin.process(Frame(raw, k * cfg.run.frame_period_s, k, "BayerRG10"))


FAMILIES: dict[str, Callable[[], None]] = {
    "simulator": warm_kernels,
    "vision": warm_vision,
    "worker": warm_up_kernels,
}


def _timed(name: str) -> tuple[str, float, dict[str, float]]:
    before = dict(COMPILE_TIMES_S)  # a pool process may have warmed another family already
    start = time.perf_counter()
    FAMILIES[name]()
    compiled = {k: s for k, s in COMPILE_TIMES_S.items() if s != before.get(k)}
    return name, time.perf_counter() - start, compiled


def warm(names: list[str] | None = None, workers: int | None = None) -> dict[str, dict]:
    """Warm the families ``names`` (default all), ``workers`` processes at a time (default one
    per core); returns, per family, its wall time ``"s"`` and the kernels it had to compile
    (``"compiled"``: name -> s; empty when the cache held everything)."""
    names = list(FAMILIES) if names is None else names
    unknown = [n for n in names if n not in FAMILIES]
    if unknown:
        raise ValueError(f"unknown kernel families {unknown}: expected some of {', '.join(FAMILIES)}")
    workers = max(1, min(len(names), workers or os.cpu_count() or 1))
    # a fresh interpreter per family ("spawn"): numba's compiler state is not fork-safe, and
    # the parent may have loaded kernels already
    env_progress = os.environ.get("VISFLOCK_PROGRESS")
    os.environ["VISFLOCK_PROGRESS"] = "off"  # children's compile lines would interleave
    try:
        with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
            done = list(pool.map(_timed, names))
    finally:
        if env_progress is None:
            os.environ.pop("VISFLOCK_PROGRESS", None)
        else:
            os.environ["VISFLOCK_PROGRESS"] = env_progress
    return {name: {"s": seconds, "compiled": compiled} for name, seconds, compiled in done}
