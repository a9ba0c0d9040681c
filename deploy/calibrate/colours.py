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

With candidates (``--choose``), the colour rounds show a candidate set of colours instead
(evenly spaced hues, more than the palette needs), and :func:`choose_palette` keeps the
palette's number of them whose worst separation, over every pair of robots and both LEDs,
is largest (:func:`separation_matrix`); the palette file it writes (:func:`write_palette`)
and the colour model of those colours are what the rig then shows and identifies by.

The robots are commanded through their links (a link shows its pattern on every connect;
:meth:`deploy.calibrate.rigs._Rig.show` reconnects them showing new patterns), on the
emulated rig (``--sim``) or on a fleet's own robots on one host (``--fleet --source``).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from administrator.vision import Detections
from deploy.calibrate.record import emulated_recorder, fleet_recorder
from deploy.calibrate.rigs import EmulatedRig, FleetRig
from deploy.run.config import read_run_config
from shared.bolt import IdentityPattern, identity_pattern
from shared.errors import ConfigError, DeadlineError, InputError
from shared.palette import (
    ChromaGaussian,
    ColourModel,
    PaletteConfig,
    Rgb,
    bhattacharyya,
    evenly_spaced,
    palette_json,
)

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
        # per colour: robot-frames where a located robot was found, and where it was not
        self.seen = [0] * len(palette.colours)
        self.missed = [0] * len(palette.colours)

    def add(self, det: Detections, xy_px: np.ndarray, identities: list[int], colour: int, reach_px: float) -> int:
        """Robot ``identities[i]`` stood at ``xy_px[i]`` (image px) showing ``colour`` on both
        LEDs: its detection is the nearest one within ``reach_px``. Returns how many robots
        were measured; the others count as misses."""
        xy = np.asarray(xy_px, float).reshape(-1, 2)
        found = 0
        for i, ident in enumerate(identities):
            if not np.all(np.isfinite(xy[i])):
                self.misses += 1  # never located: says nothing about this colour
                continue
            if len(det) == 0:
                self.misses += 1
                self.missed[colour] += 1
                continue
            d = np.hypot(det.xy_px[:, 0] - xy[i, 0], det.xy_px[:, 1] - xy[i, 1])
            j = int(np.argmin(d))
            if d[j] > reach_px:
                self.misses += 1
                self.missed[colour] += 1
                continue
            self.seen[colour] += 1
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


def candidate_colours(count: int) -> tuple[Rgb, ...]:
    """``count`` fully saturated hues evenly spaced from red (12: every 30 degrees, the
    default six among them)."""
    if count < 2:
        raise InputError(f"--candidates {count}: must be >= 2")
    try:
        return evenly_spaced(count, 1).colours
    except InputError as exc:
        raise InputError(f"--candidates {count}: {exc}") from None


def separation_matrix(model: ColourModel, identities: list[int]) -> np.ndarray:
    """``(C, C)``: for colours ``i != j`` of ``model``, the smallest Bhattacharyya distance
    between a robot's LED showing ``i`` and any robot's same LED showing ``j`` (itself
    included), over ``identities`` and both LEDs: how close vision's decision between a robot
    showing ``i`` and an identity showing ``j`` comes (the diagonal is ``inf``)."""
    c = len(model.colours)
    ids = list(identities) or [-1]  # no robot measured: the pooled model only
    out = np.full((c, c), np.inf)
    measured = [g is not None for g in model.pooled]
    for led in (0, 1):
        g = [[model.gaussian(k, led, i) if measured[i] else None for i in range(c)] for k in ids]
        for i in range(c):
            for j in range(i):
                if measured[i] and measured[j]:
                    d = min(bhattacharyya(ga[i], gb[j]) for ga in g for gb in g)
                    out[i, j] = out[j, i] = min(out[i, j], d)
    return out


def choose_palette(sep: np.ndarray, n_colours: int, usable: list[bool] | None = None) -> tuple[int, ...]:
    """The ``n_colours`` of the ``(C, C)`` separations ``sep`` (:func:`separation_matrix`)
    whose worst pair is the best separated (ties: the next worst pair, and so on), as
    indices in increasing order; only colours ``usable[i]`` (default: all) are chosen."""
    pool = [i for i in range(sep.shape[0]) if usable is None or usable[i]]
    if not 2 <= n_colours <= len(pool):
        raise InputError(
            f"--colours {n_colours}: must be in [2, {len(pool)}] (the candidates the camera saw on every robot)"
        )
    best, best_key = None, None
    for subset in itertools.combinations(pool, n_colours):
        key = sorted(sep[i, j] for i, j in itertools.combinations(subset, 2))
        if best_key is None or key > best_key:
            best, best_key = subset, key
    return tuple(best)


def worst_pair(sep: np.ndarray, subset: tuple[int, ...]) -> dict[str, Any]:
    """The closest pair of ``subset`` in ``sep``: ``{"colours": [i, j], "bhattacharyya": d}``
    (indices into ``subset``'s order)."""
    pairs = [(sep[a, b], ia, ib) for (ia, a), (ib, b) in itertools.combinations(enumerate(subset), 2)]
    d, ia, ib = min(pairs)
    return {"colours": [ia, ib], "bhattacharyya": round(float(d), 3)}


def measure_colours(
    rig,
    palette: PaletteConfig,
    frames: int,
    settle_s: float,
    timeout_s: float,
    progress=None,
    candidates: tuple[Rgb, ...] | None = None,
):
    """Run the routine (module docstring) on an entered rig (:mod:`deploy.calibrate.rigs`)
    whose robot ``k`` carries identity ``rig.identities[k]``; returns ``(model, report)``.
    ``candidates``: the colours the colour rounds show (default: ``palette``'s); the model is
    of those colours (choose from it with :func:`separation_matrix`, :func:`choose_palette`)."""
    if frames < 1:
        raise InputError(f"--frames {frames}: must be >= 1")
    n = rig.robots
    identities = list(rig.identities)
    deadline = time.monotonic() + timeout_s
    shown = palette
    if candidates is not None:
        try:
            shown = PaletteConfig(colours=tuple(candidates), robots=1, matrix_level=palette.matrix_level)
        except ConfigError as exc:
            raise InputError(f"colour candidates: {exc}") from None
    total = n + len(shown.colours)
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
    samples = ColourSamples(shown)
    for colour in range(len(shown.colours)):
        rig.show([colour_pattern(shown, colour)] * n)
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
        "palette": {"colours": [list(c) for c in palette.colours], "robots": palette.robots},
        "colours": [list(c) for c in shown.colours],
        # per colour shown: the fraction of robot-frames vision found the robot in
        "seen": [round(a / max(1, a + b), 4) for a, b in zip(samples.seen, samples.missed)],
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
    candidates: tuple[Rgb, ...] | None = None,
    cfg=None,
    out: str | Path | None = None,
):
    """The routine on the emulated rig (``config_path``: a run configuration, e.g. with the
    simulated camera's ``[render.appearance] led_mixing``); returns ``(model, report)``;
    ``out``: its run folder (:mod:`deploy.calibrate.record`).
    ``cfg``: the emulated rig's resolved :class:`~deploy.run.config.RunConfig` instead (an
    emulated fleet's: its robots, palette, arena, loop; realtime)."""
    if cfg is None:
        if robots < 1:
            raise InputError(f"--robots {robots}: must be >= 1")
        cfg = read_run_config(config_path, {"robots": robots, "clock": "realtime", "seed": seed})
    robots = cfg.run.robots
    # the links connect showing the first round's lights (robot 0 alone): one reconnect less
    first = [identity_pattern(0, cfg.admin.palette) if j == 0 else DARK for j in range(robots)]
    rig = EmulatedRig(cfg, [0] * robots, seed, "colour calibration", first)
    with contextlib.ExitStack() as es:
        rig.record = None if out is None else es.enter_context(emulated_recorder(out, cfg, "colours"))
        with rig:
            model, report = measure_colours(rig, cfg.admin.palette, frames, settle_s, timeout_s, progress, candidates)
        if rig.record is not None:
            report["run_folder"] = str(out)
            rig.record.finish(report)
    return model, report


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
    candidates: tuple[Rgb, ...] | None = None,
    out: str | Path | None = None,
):
    """The routine on a fleet's robots on one host (:class:`deploy.calibrate.rigs.FleetRig`);
    ``out``: its run folder (:mod:`deploy.calibrate.record`)."""
    rig = FleetRig(fleet, source, vision_path, world_poses, host, seed, "colour calibration")
    with contextlib.ExitStack() as es:
        if out is not None:
            rig.record = es.enter_context(fleet_recorder(out, fleet, source, vision_path, "colours", rig.host))
        with rig:
            model, report = measure_colours(
                rig, rig.vision.cfg.palette, frames, settle_s, timeout_s, progress, candidates
            )
        if rig.record is not None:
            report["run_folder"] = str(out)
            rig.record.finish(report)
    return model, report


# a candidate the camera missed on more robot-frames than this is not chosen (too dim to find)
MIN_SEEN = 0.98


def choose_from_measured(
    model: ColourModel,
    identities: list[int],
    palette: PaletteConfig,
    n_colours: int | None = None,
    seen: list[float] | None = None,
) -> tuple[ColourModel, dict[str, Any]]:
    """From ``model`` measured over candidate colours, the palette of ``n_colours`` (default:
    as many as ``palette`` has) whose worst separation over robots ``identities`` and both LEDs
    is largest, among the candidates vision found the robots in (``seen[i]``, the fraction of
    robot-frames, at least ``MIN_SEEN``; :func:`measure_colours`'s report):
    ``(model of the chosen colours, in candidate order, report)``; the report names the
    chosen colours and their worst pair, and ``palette``'s own worst pair when its colours are
    among the candidates (what re-choosing gained)."""
    n_colours = len(palette.colours) if n_colours is None else n_colours
    if n_colours * n_colours < palette.robots:
        raise InputError(
            f"--colours {n_colours}: {n_colours} colours give only {n_colours**2} of {palette.robots} patterns"
        )
    sep = separation_matrix(model, identities)
    usable = [g is not None and (seen is None or seen[i] >= MIN_SEEN) for i, g in enumerate(model.pooled)]
    chosen = choose_palette(sep, n_colours, usable)
    report: dict[str, Any] = {
        "candidates": [list(c) for c in model.colours],
        "unusable": [list(c) for c, ok in zip(model.colours, usable) if not ok],
        "chosen": [list(model.colours[i]) for i in chosen],
        "chosen_worst": worst_pair(sep, chosen),
    }
    own = [model.colours.index(tuple(c)) for c in palette.colours if tuple(c) in model.colours]
    if len(own) == len(palette.colours):
        report["palette_worst"] = worst_pair(sep, tuple(own))
    return model.subset(chosen), report


def choose_and_write(
    model: ColourModel, report: dict[str, Any], palette_path: Path, n_colours: int | None = None
) -> tuple[ColourModel, dict[str, Any]]:
    """``flock calibrate colours --choose``: from :func:`measure_colours`'s ``model`` and
    ``report`` over candidates, the chosen palette (:func:`choose_from_measured`, over the
    robots measured) written to ``palette_path``; returns the chosen colours' model (to write
    as the colour model) and the choice's report."""
    palette = PaletteConfig(
        colours=tuple(tuple(c) for c in report["palette"]["colours"]), robots=report["palette"]["robots"]
    )
    identities = [k for k, _, _ in model.robots]
    chosen, choice = choose_from_measured(model, identities, palette, n_colours, report.get("seen"))
    write_palette(palette_path, chosen.colours, {k: v for k, v in choice.items() if k != "candidates"})
    choice["palette_file"] = str(palette_path)
    return chosen, choice


def write_palette(path: Path, colours: tuple[Rgb, ...], measured: dict[str, Any] | None = None) -> None:
    """Write the palette file ``path`` (``[admin.palette] file`` reads it)."""
    try:
        data = palette_json(colours, measured)
        # one key a line, a colour a list: a file to read and edit by hand
        text = "{\n" + ",\n".join(f" {json.dumps(k)}: {json.dumps(v)}" for k, v in data.items()) + "\n}\n"
        Path(path).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot write the palette ({exc})") from None


def write_colour_model(path: Path, model: ColourModel) -> None:
    """Write ``model`` as JSON to ``path`` (``vision.colour_model`` reads it)."""
    try:
        Path(path).write_text(json.dumps(model.to_json(), indent=1) + "\n", encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot write the colour model ({exc})") from None
