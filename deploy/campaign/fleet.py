"""``flock campaign --fleet FLEET``: the campaign on a fleet: its own robots, its host agents,
the administrator on a camera through vision.

The host agents are started once (``deploy up`` with a copy of the fleet whose administrator
command is empty: the campaign runs the administrator itself, on the camera host). Then per
run (point, repeat), in the order of :meth:`CampaignSpec.runs`:

1. **repositioning**: with ``--world-control`` (an emulated world) the world puts every robot
   somewhere new, from seed ``seed + r`` (the same start positions across the grid, as in a
   sweep); otherwise the campaign waits for a person: "reposition the robots, then press
   Enter" (``--no-pause`` skips the wait);
2. the administrator (``flock loop admin RUNFLEET --source SPEC --duration D --series
   series.csv``) with the point's gains in the run's copy of the fleet; the workers, already
   running under their agents, take the new configuration from its first message, measure
   nothing again (each keeps its robot's yaw offset) and drive; the administrator records
   every frame's P, M, O and contacts from the poses it perceived, and stops every robot when
   it ends;
3. the run's ``summary.json``: the phase (:func:`shared.metrics.classify` over the last half
   of the run), window means, the share of frames with robots in contact.

At the end (or on any failure) the host agents are stopped (``deploy down``: every worker
stops its robot). The diagrams and their comparison are the emulated campaign's
(:func:`deploy.campaign.grid.compare`), the simulator run with the fleet's model at its frame
period and ``tau`` from ``--tau`` (the rig's measured delay: ``flock calibrate delay``; the
paper's 2.4 by default). Resumable like any campaign: complete runs are kept.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from deploy.campaign.grid import compare, prepare_folder
from deploy.fleet.plan import dump_fleet, load_fleet
from deploy.fleet.remote import fleet_op
from deploy.processes import flock_argv
from shared.bolt import TIME_UNIT_S
from shared.errors import ConfigError, HardwareError, InputError
from shared.metrics import classify
from sim.world.client import WorldClient

NS = 1_000_000_000


@dataclasses.dataclass(frozen=True)
class FleetCampaignRig:
    """Where a fleet campaign's frames come from and how robots are repositioned."""

    fleet_path: Path
    source: str
    vision: Path | None = None
    world_control: str | None = None
    world_poses: str | None = None
    pause: bool = True
    tau_tu: float = 2.4


def _fleet_copy(fleet, path: Path, **loop_model) -> Path:
    """The fleet written to ``path`` with no administrator command, absolute key and token
    paths (it lives in the campaign folder), and the model's ``loop_model`` changes."""
    live = fleet.live
    if live.token_file and not Path(live.token_file).is_absolute():
        live = dataclasses.replace(live, token_file=str(Path(fleet.base) / live.token_file))
    loop = dataclasses.replace(fleet.loop, model=fleet.loop.model.replace(**loop_model)) if loop_model else fleet.loop
    copy = dataclasses.replace(
        fleet,
        administrator=dataclasses.replace(fleet.administrator, command=()),
        security=dataclasses.replace(fleet.security, keys=str(fleet.keys_dir.resolve())),
        live=live,
        loop=loop,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dump_fleet(copy), encoding="utf-8")
    return path


def series_summary(path: Path, duration_s: float, window_fraction: float = 0.5) -> dict[str, Any]:
    """A run's summary from its ``series.csv``: the phase over the last ``window_fraction``
    of the frames, window means of P, M, O, the share of frames with robots in contact."""
    rows = np.genfromtxt(path, delimiter=",", names=True, filling_values=np.nan)
    rows = np.atleast_1d(rows)
    ok = np.isfinite(rows["P"]) & np.isfinite(rows["M"])
    rows = rows[ok]
    if rows.size < 10:
        raise HardwareError(f"{path}: {rows.size} frames with a flock in view: the run did not happen")
    w = max(2, int(round(window_fraction * rows.size)))
    win = rows[-w:]
    dt_tu = float(np.median(np.diff(rows["t_s"]))) / TIME_UNIT_S if rows.size > 1 else 0.1
    phase = classify(win["P"], win["M"], max(dt_tu, 1e-3))
    coll = win["collisions"]
    return {
        "complete": True,
        "all_stopped": True,
        "phase": phase.phase,
        "P": phase.P,
        "M": phase.M,
        "O": float(np.nanmean(win["O"])),
        "collisions": float(np.mean(np.nan_to_num(coll) > 0)),
        "frames": int(rows.size),
        "window_frames": int(w),
        "duration_s": duration_s,
        "frame_rate_hz": 1.0 / (dt_tu * TIME_UNIT_S) if dt_tu > 0 else math.nan,
        "effective_delay": {"measured_s": math.nan, "measured_tu": math.nan},
    }


def _admin_run(
    run_fleet: Path, rig: FleetCampaignRig, duration_s: float, series: Path, log: Path, timeout_s: float
) -> dict:
    """One administrator run; returns its ``stopped`` event (which robots acknowledged STOP)."""
    argv = flock_argv(
        "loop",
        "admin",
        str(run_fleet),
        "--source",
        rig.source,
        "--duration",
        f"{duration_s:g}",
        "--series",
        str(series),
    )
    if rig.vision is not None:
        argv += ["--vision", str(rig.vision)]
    if rig.world_control:
        argv += ["--world-control", rig.world_control]
    if rig.world_poses:
        argv += ["--world-poses", rig.world_poses]
    with open(log, "wb") as err:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, text=True)
        try:
            out, _ = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.terminate()  # it stops every robot on SIGTERM
            try:
                out, _ = proc.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                out, _ = proc.communicate()
            raise HardwareError(f"the administrator did not finish within {timeout_s:g} s (log: {log})") from None
    events = [json.loads(x) for x in out.splitlines() if x.startswith("{")]
    stopped = next((e for e in events if e.get("event") == "stopped"), None)
    if proc.returncode != 0 or stopped is None:
        raise HardwareError(f"the administrator exited with {proc.returncode} (log: {log})")
    return stopped


def run_fleet_campaign(
    spec,
    rig: FleetCampaignRig,
    out: Path,
    progress: Callable[[int, int, str], None] | None = None,
    ask: Callable[[str], str] = input,
) -> dict[str, Any]:
    """Run every missing run of ``spec`` on the fleet ``rig``, then compare with the
    simulator (see the module docstring)."""
    out = Path(out)
    fleet = load_fleet(rig.fleet_path)
    prepare_folder(out, spec)
    agents = _fleet_copy(fleet, out / "fleet-agents.toml")
    ids = fleet.robot_ids
    runs = spec.runs()
    summaries: dict[tuple[int, int, int], dict] = {}
    started = fleet_op(load_fleet(agents), agents, "up")
    try:
        bad = [h for h in started if "error" in h]
        if bad:
            raise HardwareError(f"deploy up: {bad[0]['host']}: {bad[0]['error']}")
        for n, (i, j, r) in enumerate(runs):
            folder = out / "runs" / spec.run_name(i, j, r)
            try:
                summary = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
            except (FileNotFoundError, json.JSONDecodeError):
                summary = None
            if summary is None:
                if folder.exists():
                    shutil.rmtree(folder)
                folder.mkdir(parents=True)
                where = f"run {n + 1}/{len(runs)} at k_att = {spec.k_att[i]:g}, k_par = {spec.k_par[j]:g}, repeat {r}"
                if rig.world_control:
                    with WorldClient(rig.world_control, timeout_s=10) as world:
                        world.place(spec.seed + r)
                elif rig.pause:
                    ask(f"{where}: reposition the robots, then press Enter ")
                run_fleet = _fleet_copy(fleet, folder / "fleet.toml", k_att=spec.k_att[i], k_par=spec.k_par[j])
                stopped = _admin_run(
                    run_fleet,
                    rig,
                    spec.duration_s,
                    folder / "series.csv",
                    folder / "admin.log",
                    timeout_s=spec.duration_s + 120.0,
                )
                summary = series_summary(folder / "series.csv", spec.duration_s)
                summary.update(
                    k_att=spec.k_att[i],
                    k_par=spec.k_par[j],
                    repeat=r,
                    stop_acked=sorted(stopped.get("acked", [])),
                    all_stopped=sorted(stopped.get("acked", [])) == sorted(ids),
                )
                (folder / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
                if not summary["all_stopped"]:
                    raise HardwareError(
                        f"{where}: robots {sorted(set(ids) - set(summary['stop_acked']))} did not acknowledge STOP"
                    )
            summaries[(i, j, r)] = summary
            if progress:
                progress(n + 1, len(runs), f"{summary['phase']} at ({spec.k_att[i]:g}, {spec.k_par[j]:g})")
    finally:
        fleet_op(load_fleet(agents), agents, "down")
    return compare(
        out,
        spec,
        summaries,
        sim_setup=(fleet.loop.model, fleet.loop.frame_period_s, rig.tau_tu, "the rig's delay: --tau"),
    )


def check_rig(args) -> FleetCampaignRig:
    """The ``--fleet`` options of ``flock campaign``, checked."""
    if args.source is None:
        raise InputError("--fleet: needs --source (world, daheng, harvesters, camera:INDEX, video:PATH, replay:DIR)")
    if args.source == "world" and not args.world_poses:
        raise InputError("--source world: needs --world-poses (and --world-control to reposition the robots)")
    if not (math.isfinite(args.tau) and 0 <= args.tau <= 100):
        raise InputError(f"--tau {args.tau!r}: must be in [0, 100] a/U")
    if not Path(args.fleet).exists():
        raise ConfigError(f"{args.fleet}: no such fleet file")
    return FleetCampaignRig(
        Path(args.fleet), args.source, args.vision, args.world_control, args.world_poses, not args.no_pause, args.tau
    )
