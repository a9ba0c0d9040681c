"""``flock calibrate yaw``: every robot's yaw offset, measured by driving it straight and
watching it with the camera, and written into the fleet file.

A BOLT's heading command is relative to its own yaw frame, which is wherever the robot
faced when it woke (or last reset its yaw): its *yaw offset* is the world heading (rad, CCW)
of BOLT heading 0, so ``world = offset - radians(bolt)`` (:func:`shared.bolt.bolt_deg_to_world`).
A worker that knows the offset drives from its first panorama; one that does not holds its
robot still for a while to measure it (``pyrobot.controller.YawCalibrator``).

The routine drives one robot at a time (the others stand still, so nothing else moves in
its way) along four legs at BOLT headings ``b, b + 180, b + 90, b + 270`` (``b`` random), so
it ends near where it started. On each leg, once the turn and the rig's delay are over
(``settle_s``), a least-squares line through the camera's positions gives the direction of
travel, and ``direction + radians(bolt)`` is one estimate of the offset. A leg is refused
when the robot covered less than 70 % of the commanded distance (it touched a wall or a
robot) or the positions stray from the line. The robot's offset is the circular mean of its
accepted legs; the spread of the legs is its quality. The heading vision reads off the LED
pattern during the same legs gives a second, independent estimate, reported beside it.

On the emulated rig the world's true offsets are known, so the report gives each robot's
error. With ``--fleet FLEET`` the emulated rig stands in for that fleet's robots (one
emulated BOLT per robot of the file, in its order) and each measured offset is written into
the file as that robot's ``yaw_offset_deg`` (the file's text is edited in place: comments
and layout stay). Without ``--sim``, ``--fleet FLEET --source SPEC`` drives the fleet's own
robots on one host (:class:`deploy.calibrate.rigs.FleetRig`: that host's adapters, the camera through
vision) and writes their offsets into the file. With ``out`` either writes its run folder there
(:mod:`deploy.calibrate.record`: the run's files and ``calibration.json``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import re
import time
from pathlib import Path
from typing import Any

import numpy as np

from deploy.calibrate.record import emulated_recorder, fleet_recorder
from deploy.calibrate.rigs import EmulatedRig, FleetRig
from deploy.fleet.plan import load_fleet, parse_fleet
from deploy.run.config import read_run_config
from shared.bolt import speed_to_byte
from shared.errors import ConfigError, DeadlineError, InputError

NS = 1_000_000_000
LOCK_FRAMES = 3  # frames in a row seeing every robot before the first leg (at most 1 s)


def leg_direction(t_s, xy_m) -> tuple[float, float, float] | None:
    """Direction of travel (rad, CCW), speed (m/s) and the RMS distance (m) of the positions
    from the fitted line, from samples ``t_s`` ``(T,)``, ``xy_m`` ``(T, 2)``; ``None`` with
    fewer than three samples."""
    t = np.asarray(t_s, dtype=float)
    xy = np.asarray(xy_m, dtype=float)
    if t.size < 3:
        return None
    tc = t - t.mean()
    vx, vy = (np.polyfit(tc, xy[:, k], 1)[0] for k in (0, 1))
    direction = math.atan2(vy, vx)
    e = np.array([-math.sin(direction), math.cos(direction)])
    across = (xy - xy.mean(axis=0)) @ e
    return direction, float(math.hypot(vx, vy)), float(np.sqrt(np.mean(across**2)))


def circular_mean(angles_rad) -> tuple[float, float]:
    """Mean (rad, in ``[-pi, pi)``) and largest deviation from it (rad) of ``angles_rad``."""
    a = np.asarray(angles_rad, dtype=float)
    mean = math.atan2(float(np.sin(a).mean()), float(np.cos(a).mean()))
    spread = float(np.abs(np.angle(np.exp(1j * (a - mean)))).max())
    return mean, spread


def _check_legs(robots: int, leg_s: float, settle_s: float, speed_m_s: float) -> None:
    if robots < 1:
        raise InputError(f"--robots {robots}: must be >= 1")
    if not 0.5 <= settle_s < leg_s <= 30:
        raise InputError(f"--leg {leg_s!r} / --settle {settle_s!r}: need 0.5 <= settle < leg <= 30 s")
    if not 0.02 <= speed_m_s <= 1.0:
        raise InputError(f"--speed {speed_m_s!r}: must be in [0.02, 1] m/s")


def measure_yaw_sim(
    robots: int = 3,
    seed: int = 0,
    leg_s: float = 2.5,
    settle_s: float = 1.4,
    speed_m_s: float = 0.14,
    timeout_s: float = 600.0,
    progress=None,
    out: str | Path | None = None,
    cfg=None,
) -> dict[str, Any]:
    """Four straight legs per robot on ``robots`` emulated BOLTs with random yaw offsets;
    returns the report (see the module docstring); ``out``: its run folder. ``cfg``: the
    emulated rig's resolved :class:`~deploy.run.config.RunConfig` instead (an emulated
    fleet's; realtime), ``robots`` then its own."""
    robots = robots if cfg is None else cfg.run.robots
    _check_legs(robots, leg_s, settle_s, speed_m_s)
    if cfg is None:
        cfg = read_run_config(None, {"robots": robots, "clock": "realtime", "seed": seed})
    # spread the robots out: a robot driving a 0.3 m leg must not meet a standing one
    world_cfg = cfg.world
    cfg = dataclasses.replace(
        cfg, world=dataclasses.replace(world_cfg, init_disc_radius_m=min(1.0, world_cfg.arena_half_m - 0.35))
    )
    rig = EmulatedRig(cfg, [0] * robots, seed, "yaw calibration")
    with contextlib.ExitStack() as es:
        rig.record = None if out is None else es.enter_context(emulated_recorder(out, cfg, "yaw"))
        with rig:
            truth = rig.truth_yaw_rad()  # after the links connected (no yaw reset since)
            max_speed = cfg.world.dynamics.max_speed_m_s
            legs = drive_legs(rig, max_speed, seed, leg_s, settle_s, speed_m_s, timeout_s, progress)
        report = _report(legs, truth, robots, speed_m_s)
        if rig.record is not None:
            report["run_folder"] = str(out)
            rig.record.finish(report)
    return report


def measure_yaw_fleet(
    fleet,
    source: str,
    vision_path=None,
    world_poses: str | None = None,
    host: str = "",
    seed: int = 0,
    leg_s: float = 2.5,
    settle_s: float = 1.4,
    speed_m_s: float = 0.14,
    timeout_s: float = 600.0,
    progress=None,
    out: str | Path | None = None,
) -> dict[str, Any]:
    """The same legs on a fleet's robots on one host (:class:`deploy.calibrate.rigs.FleetRig`); the
    report's robots are numbered by their position in the fleet file; ``out``: its run folder."""
    rig = FleetRig(fleet, source, vision_path, world_poses, host, seed, "yaw calibration")
    _check_legs(rig.robots, leg_s, settle_s, speed_m_s)
    max_speed = fleet.link_config(rig.fleet_indices[0], "x", "").max_speed_m_s
    with contextlib.ExitStack() as es:
        if out is not None:
            rig.record = es.enter_context(fleet_recorder(out, fleet, source, vision_path, "yaw", rig.host))
        with rig:
            legs = drive_legs(rig, max_speed, seed, leg_s, settle_s, speed_m_s, timeout_s, progress)
        report = _report(legs, None, rig.robots, speed_m_s)
        report["robots"] = {str(rig.fleet_indices[int(k)]): v for k, v in report["robots"].items()}
        report["host"], report["source"] = rig.host, source
        if rig.record is not None:
            report["run_folder"] = str(out)
            rig.record.finish(report)
    return report


def drive_legs(
    rig,
    max_speed_m_s: float,
    seed: int,
    leg_s: float,
    settle_s: float,
    speed_m_s: float,
    timeout_s: float,
    progress=None,
) -> list[dict]:
    """Drive every robot of ``rig`` along its four legs, one robot at a time, and fit each
    leg (see the module docstring)."""
    speed_byte = speed_to_byte(speed_m_s, max_speed_m_s)
    rng = np.random.default_rng([seed, 0x7A3])
    robots = rig.robots
    legs: list[dict] = []
    deadline = time.monotonic() + timeout_s
    plan = [(r, k) for r in range(robots) for k in range(4)]
    base = {r: int(rng.integers(0, 360)) for r in range(robots)}
    current: dict | None = None
    t_start = None
    locked = 0  # frames in a row in which vision saw every robot
    while plan or current is not None:
        if time.monotonic() > deadline:
            raise DeadlineError(f"yaw calibration: not finished within {timeout_s:g} s")
        rig.check()
        t, res, _ = rig.frame()
        if t_start is None:
            t_start = t + 1.0  # at the latest: vision locks on to every robot first
        if current is None:
            if t < t_start:
                # a fixed second only while vision misses a robot: seen in LOCK_FRAMES frames
                # in a row, the legs start
                seen = res.state is not None and all(_seen(rig, res, k) for k in range(robots))
                locked = locked + 1 if seen else 0
                if locked < LOCK_FRAMES:
                    continue
            r, k = plan.pop(0)
            bolt = (base[r] + (0, 180, 90, 270)[k]) % 360
            t_cmd = rig.now()
            rig.send((r, bolt, speed_byte))
            current = {"robot": r, "leg": k, "bolt_deg": bolt, "t_cmd": t_cmd, "t": [], "xy": [], "h": []}
            continue
        r = current["robot"]
        if t >= current["t_cmd"] + settle_s and res.state is not None:
            xy, h = rig.position(res, r), rig.heading(res, r)
            if np.all(np.isfinite(xy)) and math.isfinite(h):
                current["t"].append(t)
                current["xy"].append([float(xy[0]), float(xy[1])])
                current["h"].append(float(h))
        if t >= current["t_cmd"] + leg_s:
            legs.append(_leg_result(current, speed_m_s, leg_s - settle_s))
            if current["leg"] == 3:
                rig.send((r, current["bolt_deg"], 0))  # this robot is done: stand still
            current = None
            if progress:
                progress(len(legs), robots * 4)
    return legs


def _seen(rig, res, k: int) -> bool:
    return bool(np.all(np.isfinite(rig.position(res, k)))) and math.isfinite(rig.heading(res, k))


def _leg_result(leg: dict, speed_m_s: float, steady_s: float) -> dict:
    """One leg's estimate of the offset (or why it was refused)."""
    fit = leg_direction(leg["t"], leg["xy"])
    out = {"robot": leg["robot"], "leg": leg["leg"], "bolt_deg": leg["bolt_deg"], "samples": len(leg["t"])}
    if fit is None:
        return {**out, "accepted": False, "why": "fewer than 3 frames saw the robot"}
    direction, speed, rms = fit
    out.update(
        speed_m_s=speed,
        line_rms_m=rms,
        offset_rad=math.remainder(direction + math.radians(leg["bolt_deg"]), 2 * math.pi),
    )
    if leg["h"]:
        seen, _ = circular_mean(leg["h"])
        out["seen_heading_offset_rad"] = math.remainder(seen + math.radians(leg["bolt_deg"]), 2 * math.pi)
    if speed < 0.7 * speed_m_s:
        return {**out, "accepted": False, "why": f"{speed:.3f} m/s of {speed_m_s:g}: blocked (wall or robot)"}
    if rms > 0.1 * speed_m_s * steady_s:
        return {**out, "accepted": False, "why": f"not straight (RMS {1000 * rms:.1f} mm off the line)"}
    return {**out, "accepted": True}


def _report(legs: list[dict], truth_rad: list[float] | None, robots: int, speed_m_s: float) -> dict[str, Any]:
    per_robot = {}
    for r in range(robots):
        ok = [leg for leg in legs if leg["robot"] == r and leg["accepted"]]
        row: dict[str, Any] = {"legs": sum(leg["robot"] == r for leg in legs), "accepted": len(ok)}
        if ok:
            mean, spread = circular_mean([leg["offset_rad"] for leg in ok])
            row.update(yaw_offset_deg=round(math.degrees(mean), 2), spread_deg=round(math.degrees(spread), 2))
            seen = [leg["seen_heading_offset_rad"] for leg in ok if "seen_heading_offset_rad" in leg]
            if seen:
                row["seen_heading_yaw_offset_deg"] = round(math.degrees(circular_mean(seen)[0]), 2)
            if truth_rad is not None:
                row["true_yaw_offset_deg"] = round(math.degrees(truth_rad[r]), 2)
                row["error_deg"] = round(math.degrees(math.remainder(mean - truth_rad[r], 2 * math.pi)), 2)
        per_robot[str(r)] = row
    errors = [abs(v["error_deg"]) for v in per_robot.values() if "error_deg" in v]
    return {
        "method": "four straight legs per robot, direction of travel from a line through the camera's positions",
        "speed_m_s": speed_m_s,
        "robots": per_robot,
        "measured": len(errors),
        "max_abs_error_deg": max(errors) if errors else None,
        "legs": legs,
    }


_TABLE = re.compile(r"^\s*\[\[\s*robots\s*\]\]\s*(#.*)?$")
_HEADER = re.compile(r"^\s*\[")
_YAW = re.compile(r"^(\s*)yaw_offset_deg\s*=.*$")


def write_yaw_offsets(fleet_path: str | Path, offsets_deg: dict[int, float]) -> None:
    """Set ``yaw_offset_deg`` of the ``k``-th ``[[robots]]`` table of the fleet file for every
    ``k`` in ``offsets_deg``, editing the text (comments, order and layout stay); the file is
    replaced atomically and must still load as a fleet."""
    path = Path(fleet_path)
    fleet = load_fleet(path)
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    starts = [i for i, line in enumerate(lines) if _TABLE.match(line)]
    if len(starts) != len(fleet.robots):
        raise ConfigError(
            f"{path}: {len(fleet.robots)} robots but {len(starts)} [[robots]] tables "
            "(robots written inline cannot be edited in place)"
        )
    for k in sorted(offsets_deg, reverse=True):  # from the end: earlier indices stay valid
        if not 0 <= k < len(starts):
            raise ConfigError(f"robot #{k}: the fleet file has {len(starts)} robots")
        value = f"yaw_offset_deg = {float(offsets_deg[k]):.2f}\n"
        end = next((i for i in range(starts[k] + 1, len(lines)) if _HEADER.match(lines[i])), len(lines))
        for i in range(starts[k] + 1, end):
            m = _YAW.match(lines[i])
            if m:
                lines[i] = m.group(1) + value
                break
        else:
            lines.insert(starts[k] + 1, value)
    text = "".join(lines)
    parse_fleet(text, str(path.parent))  # refuse to write a file that no longer loads
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
