"""``flock calibrate delay``: the loop's perception-to-action delay, measured as the paper
measured it (median 600 ms, so tau = 2.4): the time between a commanded heading change and
the change the camera sees.

On the emulated rig (``--sim``): a realtime world of emulated BOLTs behind spherov2's TCP
relay, driven through the real robot link (:class:`pyrobot.link.SpheroLink`: spherov2's BOLT
client and the latest-wins mailbox), seen through the simulated camera and the
administrator's vision. Every robot holds still (speed 0) and is commanded a series of
heading steps (random sign, 60 to 150 degrees, one step every ``period_s``). The links live in
their own process (as a worker's do: in the camera's process the renderer would hold the GIL
and delay spherov2's sender), which hands every robot's current target to its link once per
frame period of the loop (25 ms), as a worker does, so a step meets the mailbox at a random
phase of spherov2's 75 ms command interval, exactly as in the loop; a new target is handed
over at once.

Per step the delay is ``onset - commanded``: ``commanded`` is the world's scene time when the
step was handed to the link; ``onset`` is where a straight line through the seen heading during
the turn (between 15 % and 85 % of the step, where the BOLT slews at its constant rate) crosses
the heading before the step. Fitting the slew rather than thresholding the first frame that
moved keeps the estimate independent of the frame rate the renderer allows (about 10 frames
per second on a 2-core machine) and of the vision's heading noise (about 1 degree).

The result: every step's delay, per robot and overall (median, p10, p90), against the
configured delay of the emulated rig. On a fleet's own robots (``--fleet FLEET --source
SPEC``, :class:`~deploy.calibrate.rigs.FleetRig`) the same steps are driven through one host's adapters and watched
through its camera; only the rig differs (``frame``, ``now``, ``send``). With ``out`` either
writes its run folder there (:mod:`deploy.calibrate.record`: the run's files and
``calibration.json``).
"""

from __future__ import annotations

import contextlib
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from deploy.calibrate.record import emulated_recorder, fleet_recorder
from deploy.calibrate.rigs import EmulatedRig, FleetRig
from deploy.run.config import read_run_config
from shared.errors import DeadlineError, InputError

NS = 1_000_000_000


def onset_time(t_s, seen_rad, t_cmd_s: float, start_rad: float, step_rad: float) -> float | None:
    """Where the turn toward ``start + step`` began, from samples ``(t_s, seen_rad)`` after
    ``t_cmd_s``: a least-squares line through the samples between 15 % and 85 % of the step,
    extrapolated back to the start heading. ``None`` if fewer than two samples lie in the turn."""
    t = np.asarray(t_s, dtype=float)
    moved = np.angle(np.exp(1j * (np.asarray(seen_rad, dtype=float) - start_rad))) / step_rad  # 0 -> 1
    keep = (t >= t_cmd_s) & (moved > 0.15) & (moved < 0.85)
    if keep.sum() < 2:
        return None
    slope, intercept = np.polyfit(t[keep], moved[keep], 1)
    if slope <= 0:
        return None
    return float(-intercept / slope)


def measure_delay_sim(
    robots: int = 3,
    steps: int = 12,
    delay_s: float = 0.6,
    period_s: float = 2.0,
    seed: int = 0,
    timeout_s: float = 600.0,
    progress=None,
    out: str | Path | None = None,
    cfg=None,
) -> dict[str, Any]:
    """Heading steps on ``robots`` emulated BOLTs whose rig delay is ``delay_s``; ``steps``
    per robot. Returns the report (see the module docstring); ``out``: its run folder.
    ``cfg``: the emulated rig's resolved :class:`~deploy.run.config.RunConfig` instead (an
    emulated fleet's: its robots, palette, arena, loop; realtime), ``robots`` and ``delay_s``
    then its own."""
    robots = robots if cfg is None else cfg.run.robots
    _check_steps(robots, steps, period_s)
    if cfg is None:
        cfg = read_run_config(None, {"robots": robots, "delay_s": delay_s, "clock": "realtime", "seed": seed})
    rng = np.random.default_rng([seed, 0xDE1A])
    target = rng.integers(0, 360, robots)
    rig = EmulatedRig(cfg, list(target), seed, "delay measurement")
    with contextlib.ExitStack() as es:
        rig.record = None if out is None else es.enter_context(emulated_recorder(out, cfg, "delay"))
        with rig:
            trials = step_trials(rig, target, steps, period_s, rng, timeout_s, progress)
        report = _report(
            trials,
            robots,
            steps,
            {
                "configured_delay_s": cfg.run.delay_s,
                "command_interval_s": cfg.worker.link.command_interval_s,
                "actuation_latency_s": cfg.world.dynamics.actuation_latency_s,
            },
        )
        if rig.record is not None:
            report["run_folder"] = str(out)
            rig.record.finish(report)
    return report


def measure_delay_fleet(
    fleet,
    source: str,
    vision_path=None,
    world_poses: str | None = None,
    host: str = "",
    steps: int = 12,
    period_s: float = 2.0,
    seed: int = 0,
    timeout_s: float = 600.0,
    progress=None,
    out: str | Path | None = None,
) -> dict[str, Any]:
    """The same heading steps on a fleet's robots on one host (:class:`~deploy.calibrate.rigs.FleetRig`);
    ``out``: its run folder."""
    rng = np.random.default_rng([seed, 0xDE1A])
    rig = FleetRig(fleet, source, vision_path, world_poses, host, seed, "delay measurement")
    _check_steps(rig.robots, steps, period_s)
    target = rng.integers(0, 360, rig.robots)
    rig.targets = [int(x) for x in target]
    with contextlib.ExitStack() as es:
        if out is not None:
            rig.record = es.enter_context(fleet_recorder(out, fleet, source, vision_path, "delay", rig.host))
        with rig:
            trials = step_trials(rig, target, steps, period_s, rng, timeout_s, progress)
        report = _report(trials, rig.robots, steps, {"host": rig.host, "source": source})
        report["robot_names"] = {str(k): fleet.robots[i].name for k, i in enumerate(rig.fleet_indices)}
        if rig.record is not None:
            report["run_folder"] = str(out)
            rig.record.finish(report)
    return report


def _check_steps(robots: int, steps: int, period_s: float) -> None:
    if robots < 1 or steps < 1:
        raise InputError(f"--robots {robots} / --steps {steps}: both must be >= 1")
    if not 0.1 <= period_s <= 60:
        raise InputError(f"--period {period_s!r}: must be in [0.1, 60] seconds")


def step_trials(rig, target, steps: int, period_s: float, rng, timeout_s: float, progress=None) -> list[dict]:
    """Drive the heading steps on ``rig`` and time each one (see the module docstring);
    ``target``: ``(robots,)`` the current BOLT headings, updated in place."""
    robots = rig.robots
    # Robot r steps at phase r / robots of the period, so the steps do not coincide.
    t_first = None
    next_step = np.zeros(robots)
    done = np.zeros(robots, dtype=int)
    trials: list[dict] = []
    open_trials: dict[int, dict] = {}
    deadline = time.monotonic() + timeout_s
    while done.min() < steps or open_trials:
        if time.monotonic() > deadline:
            raise DeadlineError(f"delay measurement: not finished within {timeout_s:g} s")
        rig.check()
        t, res, truth_h = rig.frame()
        if t_first is None:
            t_first = t + 1.5  # let every robot reach its first target
            next_step = t_first + period_s * np.arange(robots) / robots
        for r in range(robots):
            seen = rig.heading(res, r)
            tr = open_trials.get(r)
            if tr is not None and math.isfinite(seen):
                tr["t"].append(t)
                tr["seen"].append(seen)
                if truth_h is not None:
                    tr["truth"].append(float(truth_h[r]))
                if t - tr["t_cmd"] > period_s * 0.9:
                    onset = onset_time(tr["t"], tr["seen"], tr["t_cmd"], tr["start"], tr["step"])
                    truth = (
                        None
                        if truth_h is None
                        else onset_time(tr["t"], tr["truth"], tr["t_cmd"], tr["truth_start"], tr["step"])
                    )
                    trials.append(
                        {
                            "robot": r,
                            "step_deg": round(math.degrees(-tr["step"]), 1),
                            "delay_s": None if onset is None else onset - tr["t_cmd"],
                            "true_pose_delay_s": None if truth is None else truth - tr["t_cmd"],
                        }
                    )
                    del open_trials[r]
            if tr is None and done[r] < steps and t >= next_step[r] and math.isfinite(seen):
                step_deg = int(rng.integers(60, 151)) * (1 if rng.random() < 0.5 else -1)
                target[r] = (target[r] + step_deg) % 360
                t_cmd = rig.now()  # on the frames' clock, when the step is handed over
                rig.send((r, int(target[r])))
                # BOLT headings are clockwise: a step of +d degrees turns the world heading by -d
                open_trials[r] = {
                    "t_cmd": t_cmd,
                    "start": seen,
                    "step": -math.radians(step_deg),
                    "truth_start": None if truth_h is None else float(truth_h[r]),
                    "t": [],
                    "seen": [],
                    "truth": [],
                }
                done[r] += 1
                next_step[r] += period_s
        if progress:
            progress(len(trials), robots * steps)
    return trials


def _report(trials: list[dict], robots: int, steps: int, setup: dict) -> dict[str, Any]:
    def stats(values: list[float]) -> dict[str, Any]:
        if not values:
            return {"n": 0}
        v = np.asarray(values)
        return {
            "n": int(v.size),
            "median_s": float(np.median(v)),
            "p10_s": float(np.percentile(v, 10)),
            "p90_s": float(np.percentile(v, 90)),
            "min_s": float(v.min()),
            "max_s": float(v.max()),
        }

    ok = [t["delay_s"] for t in trials if t["delay_s"] is not None]
    per_robot = {
        str(r): stats([t["delay_s"] for t in trials if t["robot"] == r and t["delay_s"] is not None])
        for r in range(robots)
    }
    return {
        "method": "heading steps at speed 0; onset from a line through the seen slew (15-85 % of the step)",
        **setup,
        "steps": len(trials),
        "unmeasured": sum(t["delay_s"] is None for t in trials),
        "overall": stats(ok),
        "per_robot": per_robot,
        "tau_tu": None if not ok else float(np.median(ok)) / 0.25,
        "trials": trials,
    }
