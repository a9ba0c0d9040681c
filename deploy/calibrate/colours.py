"""``flock calibrate colours``: how the camera sees each palette colour on each robot, measured
by making the robots show them, and written as the colour model vision identifies with
(``vision.colour_model``, :class:`shared.palette.ColourModel`).

Real RGB LEDs are not their nominal colour: one die is stronger than another, and colour
filters overlap, so a magenta LED may look half way to red. Hue distance to the nominal hues
then misreads identities; a measured model does not. The routine:

1. *Locate* each robot: robot ``k`` alone shows its identity pattern, the others are dark,
   so whatever vision finds is robot ``k`` (one round per robot; robots stand still).
2. *Colours*: in round ``c`` every robot shows colour ``c`` on both LEDs (the back half of the
   matrix white, as always, so vision finds it and tells front from back); each robot's
   detection, the one nearest where it stood, gives its front and back LED's rg
   chromaticity, over ``frames`` frames.
3. *Fit*: per robot, LED and colour the mean of its measurements, and per colour the pooled
   mean and covariance over robots and LEDs. A still robot under one light varies far less
   than a robot in the loop does (neighbours' light, contact, motion, other positions), so
   every covariance gets a floor: ``CHROMA_FLOOR`` across the direction to white and
   ``WHITE_SPREAD`` along it (white light from the matrix or a highlight desaturates an LED).

The robots are commanded through their links (a link shows its pattern on every connect;
:meth:`deploy.calibrate.rigs._Rig.show` reconnects them showing new patterns), on the
emulated rig (``--sim``) or on a fleet's own robots on one host (``--fleet --source``).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from administrator.vision import Detections
from deploy.calibrate.rigs import EmulatedRig, FleetRig
from deploy.run.config import read_run_config
from shared.bolt import IdentityPattern, identity_pattern
from shared.errors import ConfigError, DeadlineError, InputError
from shared.palette import ChromaGaussian, ColourModel, PaletteConfig

# rg chromaticity: the spread of one robot's LED in the loop beyond what a still robot shows
CHROMA_FLOOR = 0.02
WHITE_SPREAD = 0.04
WHITE_POINT = (1.0 / 3.0, 1.0 / 3.0)
DARK = IdentityPattern(front=(0, 0, 0), back=(0, 0, 0), matrix_level=0)


def colour_pattern(palette: PaletteConfig, colour: int) -> IdentityPattern:
    """Both LEDs in colour ``colour`` of ``palette``, the back half of the matrix white."""
    rgb = tuple(palette.colours[colour])
    return IdentityPattern(front=rgb, back=rgb, matrix_level=int(round(255 * palette.matrix_level)))


def floored_cov(mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """``cov`` ``(2, 2)`` plus the floor: ``CHROMA_FLOOR^2`` across the direction from the
    white point to ``mean``, ``WHITE_SPREAD^2`` along it."""
    u = np.asarray(mean, float) - np.asarray(WHITE_POINT)
    norm = float(np.hypot(*u))
    u = u / norm if norm > 1e-9 else np.array([1.0, 0.0])
    v = np.array([-u[1], u[0]])
    return np.asarray(cov, float) + WHITE_SPREAD**2 * np.outer(u, u) + CHROMA_FLOOR**2 * np.outer(v, v)


def _gaussian(samples: np.ndarray) -> ChromaGaussian:
    mean = samples.mean(axis=0)
    cov = np.cov(samples.T) if len(samples) > 1 else np.zeros((2, 2))
    cov = floored_cov(mean, cov)
    cov = 0.5 * (cov + cov.T)
    return ChromaGaussian(
        (float(mean[0]), float(mean[1])),
        ((float(cov[0, 0]), float(cov[0, 1])), (float(cov[0, 1]), float(cov[1, 1]))),
        int(len(samples)),
    )


class ColourSamples:
    """Chromaticities of each (identity, LED, colour), gathered frame by frame."""

    def __init__(self, palette: PaletteConfig) -> None:
        self.palette = palette
        self.samples: dict[tuple[int, int, int], list[tuple[float, float]]] = {}
        self.misses = 0

    def add(self, det: Detections, xy_px: np.ndarray, identities: list[int], colour: int, reach_px: float) -> int:
        """Robot ``identities[i]`` stood at ``xy_px[i]`` (image px) showing ``colour`` on both
        LEDs: its detection is the nearest one within ``reach_px``. Returns how many robots
        were measured; the others count as misses."""
        xy = np.asarray(xy_px, float).reshape(-1, 2)
        found = 0
        for i, ident in enumerate(identities):
            if len(det) == 0 or not np.all(np.isfinite(xy[i])):
                self.misses += 1
                continue
            d = np.hypot(det.xy_px[:, 0] - xy[i, 0], det.xy_px[:, 1] - xy[i, 1])
            j = int(np.argmin(d))
            if d[j] > reach_px:
                self.misses += 1
                continue
            for led in (0, 1):
                ch = det.chroma[j, led]
                if np.all(np.isfinite(ch)):
                    self.samples.setdefault((int(ident), led, colour), []).append((float(ch[0]), float(ch[1])))
            found += 1
        return found

    def fit(self) -> ColourModel:
        """The colour model of what was gathered (per robot and LED, and pooled per colour)."""
        c = len(self.palette.colours)
        pooled: list[ChromaGaussian | None] = []
        for colour in range(c):
            rows = [s for (_, _, cc), xs in self.samples.items() if cc == colour for s in xs]
            pooled.append(_gaussian(np.asarray(rows)) if rows else None)
        robots = []
        for ident in sorted({k for k, _, _ in self.samples}):
            leds = []
            for led in (0, 1):
                leds.append(
                    tuple(
                        _gaussian(np.asarray(self.samples[(ident, led, colour)]))
                        if (ident, led, colour) in self.samples
                        else None
                        for colour in range(c)
                    )
                )
            robots.append((ident, leds[0], leds[1]))
        return ColourModel(tuple(tuple(x) for x in self.palette.colours), tuple(pooled), tuple(robots))


def separations(model: ColourModel) -> list[dict[str, Any]]:
    """Per pair of colours, how far apart the camera sees them (pooled means), in units of
    their spread (``sigmas``: distance over the larger of the two standard deviations along the
    line between them): the smallest is the palette's weakest pair."""
    out = []
    for i, gi in enumerate(model.pooled):
        for j in range(i):
            gj = model.pooled[j]
            if gi is None or gj is None:
                continue
            d = np.subtract(gi.mean, gj.mean)
            dist = float(np.hypot(*d))
            u = d / dist if dist > 0 else np.array([1.0, 0.0])
            sd = max(math.sqrt(float(u @ np.asarray(g.cov) @ u)) for g in (gi, gj))
            out.append({"colours": [j, i], "distance": round(dist, 4), "sigmas": round(dist / sd, 2)})
    return sorted(out, key=lambda s: s["sigmas"])


def measure_colours(rig, palette: PaletteConfig, frames: int, settle_s: float, timeout_s: float, progress=None):
    """Run the routine (module docstring) on an entered rig (:mod:`deploy.calibrate.rigs`)
    whose robot ``k`` carries identity ``rig.identities[k]``; returns ``(model, report)``."""
    if frames < 1:
        raise InputError(f"--frames {frames}: must be >= 1")
    n = rig.robots
    identities = list(rig.identities)
    deadline = time.monotonic() + timeout_s
    total = n + len(palette.colours)
    reach = 0.6 * rig.vision.vision.radius
    xy = np.full((n, 2), np.nan)
    done = 0
    dropped: dict[str, int] = {}

    def frames_after_show(count: int) -> list:
        # the links connected showing the patterns; frames from settle_s on show them
        t_show = rig.now()
        out = []
        while len(out) < count:
            if time.monotonic() > deadline:
                raise DeadlineError(
                    f"colour calibration: not done within {timeout_s:g} s"
                    + (f" (frames dropped: {dropped})" if dropped else "")
                )
            rig.check()
            t, res, _ = rig.frame()
            if res.dropped is not None:
                dropped[res.dropped] = dropped.get(res.dropped, 0) + 1
            elif t >= t_show + settle_s:
                out.append(res.detections)
        return out

    for k in range(n):
        rig.show([identity_pattern(identities[k], palette) if j == k else DARK for j in range(n)])
        seen = [d for d in frames_after_show(max(2, frames // 2)) if len(d) == 1]
        if seen:
            xy[k] = np.median([d.xy_px[0] for d in seen], axis=0)
        done += 1
        if progress:
            progress(done, total)
    samples = ColourSamples(palette)
    for colour in range(len(palette.colours)):
        rig.show([colour_pattern(palette, colour)] * n)
        for det in frames_after_show(frames):
            samples.add(det, xy, identities, colour, reach)
        done += 1
        if progress:
            progress(done, total)
    rig.show([identity_pattern(identities[k], palette) for k in range(n)])
    located = [identities[k] for k in range(n) if np.all(np.isfinite(xy[k]))]
    if not samples.samples:
        raise DeadlineError("colour calibration: no robot was measured (did vision find them alone?)")
    model = samples.fit()
    report = {
        "robots": identities,
        "located": located,
        "misses": samples.misses,
        "frames_per_colour": frames,
        "pooled": [None if g is None else g.to_json() for g in model.pooled],
        "separations": separations(model)[:5],
    }
    return model, report


def measure_colours_sim(
    robots: int,
    seed: int = 0,
    config_path: Path | None = None,
    frames: int = 4,
    settle_s: float = 0.3,
    timeout_s: float = 300.0,
    progress=None,
):
    """The routine on the emulated rig (``config_path``: a run configuration, e.g. with the
    simulated camera's ``[render.appearance] led_mixing``); returns ``(model, report)``."""
    if robots < 1:
        raise InputError(f"--robots {robots}: must be >= 1")
    cfg = read_run_config(config_path, {"robots": robots, "clock": "realtime", "seed": seed})
    with EmulatedRig(cfg, [0] * robots, seed, "colour calibration") as rig:
        return measure_colours(rig, cfg.admin.palette, frames, settle_s, timeout_s, progress)


def measure_colours_fleet(
    fleet,
    source: str,
    vision_path=None,
    world_poses: str | None = None,
    host: str = "",
    seed: int = 0,
    frames: int = 4,
    settle_s: float = 0.5,
    timeout_s: float = 600.0,
    progress=None,
):
    """The routine on a fleet's robots on one host (:class:`deploy.calibrate.rigs.FleetRig`)."""
    rig = FleetRig(fleet, source, vision_path, world_poses, host, seed, "colour calibration")
    with rig:
        return measure_colours(rig, rig.vision.cfg.palette, frames, settle_s, timeout_s, progress)


def write_colour_model(path: Path, model: ColourModel) -> None:
    """Write ``model`` as JSON to ``path`` (``vision.colour_model`` reads it)."""
    try:
        Path(path).write_text(json.dumps(model.to_json(), indent=1) + "\n", encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot write the colour model ({exc})") from None
