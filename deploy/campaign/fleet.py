"""``flock campaign --fleet FLEET``: the campaign on a fleet: its own robots, its host agents,
the administrator on a camera through vision.

The host agents are started once (``deploy up`` with a copy of the fleet whose administrator
command is empty: the campaign runs the administrator itself, on the camera host). Then per
run (point, repeat), in the order of :meth:`CampaignSpec.runs`:

1. **repositioning**: with ``--world-control`` (an emulated world) the world puts every robot
   somewhere new, from seed ``seed + r`` (the same start positions across the grid, as in a
   sweep); otherwise the campaign waits for a person: "reposition the robots, then press
   Enter" (``--no-pause`` skips the wait);
2. the run, into its own run folder ``runs/<point>_r<repeat>/``, by ``flock run --fleet``'s
   path (:class:`deploy.fleet.run.FleetSupervisor` without ``deploy up``/``down``): the run's
   copy of the fleet with the point's gains, ``config.toml``, the administrator (``flock loop
   admin fleet.toml --source SPEC --out DIR``): the workers, already running under their
   agents, take the new configuration from its first message, measure nothing again (each
   keeps its robot's yaw offset) and drive; every frame goes into the run log, and every
   robot is stopped when the run ends;
3. the run's folder completed from its log, as ``flock run``'s (:func:`deploy.run.report.
   write_outputs`): ``summary.json`` with the phase (:func:`shared.metrics.classify` over the
   last ``window_fraction``), window means, contacts, health, which robots acknowledged STOP,
   so an emulated and a real campaign's run folders compare file by file.

At the end (or on any failure) the host agents are stopped (``deploy down``: every worker
stops its robot). The diagrams and their comparison are the emulated campaign's
(:func:`deploy.campaign.grid.compare`), the simulator run with the fleet's model at its frame
period and ``tau`` from ``--tau`` (the rig's measured delay: ``flock calibrate delay``; the
paper's 2.4 by default). Resumable like any campaign: complete runs are kept.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from administrator.config import files_beside
from deploy.campaign.grid import compare, complete_summary, prepare_folder
from deploy.fleet.plan import dump_fleet, load_fleet
from deploy.fleet.remote import fleet_op
from deploy.fleet.run import FLEET_NAME, FleetSupervisor
from deploy.run.config import FLEET_ONLY, RunConfig, load_run_config, resolve_fleet
from shared.config import read_toml
from shared.errors import ConfigError, HardwareError, InputError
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
    config: Path | None = None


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


def fleet_run_config(spec, rig: FleetCampaignRig, fleet, i: int, j: int) -> RunConfig:
    """The run configuration of the point ``(i, j)`` on the fleet, as ``flock run --config
    C --fleet F`` resolves it: the tables of ``--config`` when given (its ``[live]`` the
    runs' live view, else the fleet's), vision's ``[admin]`` from ``--vision`` when given,
    the point's gains in the fleet's model, the campaign's duration; no video or recorded
    frames unless the spec keeps them or ``[run]`` sets them (a fleet campaign's
    ``config_toml`` is what identifies it: fleet, source, vision, configuration, tau)."""
    data: dict[str, Any] = {}
    if rig.config is not None:
        config = Path(rig.config)
        data = dict(read_toml(config, "configuration"))
        fleet_tables = [k for k in data if k in FLEET_ONLY or k == "fleet"]
        if fleet_tables or data.get("run", {}).get("fleet"):
            what = fleet_tables[0] if fleet_tables else "run.fleet"
            raise ConfigError(f"{config}: {what}: a fleet campaign's fleet is --fleet's (a run has one)")
        if isinstance(data.get("admin"), dict):
            data["admin"] = files_beside(data["admin"], config.parent)
    if rig.vision is not None:
        vision = Path(rig.vision)
        data["admin"] = files_beside(read_toml(vision, "vision file").get("admin", {}), vision.parent)
    run: dict[str, Any] = {
        **data.get("run", {}),
        "duration_s": spec.duration_s,
        "fleet": FLEET_NAME,
        "source": rig.source,
    }
    if not spec.keep_video:
        run.setdefault("video_every", 0)
        run.setdefault("record_every", 0)
    cfg = load_run_config({**data, "run": run})
    gains = {"k_att": spec.k_att[i], "k_par": spec.k_par[j]}
    return resolve_fleet(cfg, fleet, gains, own_live="live" in data)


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
            summary = complete_summary(folder)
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
                # one run folder per point and repeat, through flock run --fleet's path (the
                # agents already run: the workers take the point's gains from the new CONFIG)
                cfg = fleet_run_config(spec, rig, fleet, i, j)
                with open(out / "runs" / f"{spec.run_name(i, j, r)}.log", "w", encoding="utf-8") as fh:
                    sup = FleetSupervisor(
                        cfg,
                        folder,
                        fleet,
                        rig.world_control,
                        rig.world_poses,
                        say=lambda text, fh=fh: (fh.write(text + "\n"), fh.flush()),
                        start_agents=False,
                        extra={"repeat": r},
                    )
                    summary = sup.run()
                acked = summary.get("stop_acked") or []
                if not summary.get("complete"):
                    raise HardwareError(f"{where}: the run did not complete ({summary.get('end_reason')}; {folder})")
                if sorted(acked) != sorted(ids):
                    summary["all_stopped"] = False
                if not summary["all_stopped"]:
                    raise HardwareError(f"{where}: robots {sorted(set(ids) - set(acked))} did not acknowledge STOP")
            summaries[(i, j, r)] = summary
            if progress:
                progress(n + 1, len(runs), f"{summary['phase']} at ({spec.k_att[i]:g}, {spec.k_par[j]:g})")
    finally:
        # said, not raised: an error here must not hide the one that ended the campaign
        for h in fleet_op(load_fleet(agents), agents, "down"):
            if "error" in h:
                logging.getLogger(__name__).error("deploy down: host %s: %s", h["host"], h["error"])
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
    if args.config is not None and not Path(args.config).exists():
        raise ConfigError(f"{args.config}: no such configuration file")
    return FleetCampaignRig(
        Path(args.fleet),
        args.source,
        args.vision,
        args.world_control,
        args.world_poses,
        not args.no_pause,
        args.tau,
        None if args.config is None else Path(args.config),
    )
