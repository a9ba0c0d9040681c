"""``flock campaign``: the paper's robot experiments over a gain grid, and their comparison with
the simulator.

The paper ran five 240-second experiments per gain point, built the robots' phase diagram and
compared it with the simulated one (image MSE 2.48 %). A campaign does the same on the emulated
rig (``--sim``: world, simulated camera, vision, workers, spherov2, emulated BOLTs): one
``flock run`` per (point, repeat), each in its own run folder under ``runs/``, then

- the experimental diagram: per point the runs' window averages of P, M, O and their phases,
  stored like a sweep (``experiment.npz``, grids ``(n_att, n_par, repeats)``);
- the simulated diagram for the same settings: :func:`sim.sweep.run_sweep` with the loop's own
  model, robots, time step (one frame), horizon and window, and ``tau`` equal to the median
  effective delay measured over the campaign's runs (``simulated/``);
- the comparison: ``mse`` is the mean squared difference of the two diagrams' colour images
  (red = P, green = O / 0.5, blue = M, each in [0, 1]: the images the figures show), in percent
  like the paper's; ``phase_agreement`` the share of grid points whose majority phase agrees.

Resumable: a run folder with a complete summary is kept; an incomplete one (the campaign was
killed during it) is cleared and run again. Between runs the emulated robots are repositioned
by starting the next run's world from its seed: repeat ``r`` uses seed ``seed + r`` at every
point (the same start positions across the grid, as in a sweep).
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from shared.errors import ConfigError, InputError

CAMPAIGN_FILE = "campaign.json"


@dataclass(frozen=True)
class CampaignSpec:
    """What determines a campaign's runs: the grid, ``repeats`` runs per point of
    ``duration_s`` scene seconds with ``robots`` robots, the base ``seed``, the run
    configuration file's text (``config_toml``, may be empty) and the simulated diagram's
    ``sim_repeats``."""

    k_att: tuple[float, ...]
    k_par: tuple[float, ...]
    repeats: int
    duration_s: float
    robots: int
    seed: int
    sim_repeats: int
    config_toml: str = ""
    keep_video: bool = False

    def __post_init__(self) -> None:
        if self.repeats < 1:
            raise InputError(f"--repeats {self.repeats}: must be >= 1")
        if self.sim_repeats < 1:
            raise InputError(f"--sim-repeats {self.sim_repeats}: must be >= 1")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise InputError(f"--duration {self.duration_s!r}: must be > 0 seconds")

    def to_json(self) -> dict[str, Any]:
        return {"k_att": list(self.k_att), "k_par": list(self.k_par), "repeats": self.repeats,
                "duration_s": self.duration_s, "robots": self.robots, "seed": self.seed,
                "sim_repeats": self.sim_repeats, "config_toml": self.config_toml, "keep_video": self.keep_video}

    def runs(self) -> list[tuple[int, int, int]]:
        """``(i, j, r)`` in the order they run: repeat by repeat over the grid, so a campaign
        stopped early still covers every point."""
        return [(i, j, r) for r in range(self.repeats) for i in range(len(self.k_att)) for j in range(len(self.k_par))]

    def run_name(self, i: int, j: int, r: int) -> str:
        return f"{i:02d}_{j:02d}_r{r}"


def run_config(spec: CampaignSpec, i: int, j: int, r: int):
    """The resolved :class:`~deploy.runconfig.RunConfig` of one run of the campaign."""
    import tomllib

    from deploy.runconfig import load_run_config, resolve

    data = tomllib.loads(spec.config_toml) if spec.config_toml else {}
    run = dict(data.get("run", {}))
    run.update(robots=spec.robots, k_att=spec.k_att[i], k_par=spec.k_par[j], duration_s=spec.duration_s,
               seed=spec.seed + r)
    if not spec.keep_video:
        run.setdefault("video_every", 0)
        run.setdefault("record_every", 0)
    return resolve(load_run_config({**data, "run": run}))


def _complete(folder: Path) -> dict | None:
    try:
        summary = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError):
        return None
    return summary if summary.get("complete") and summary.get("all_stopped") else None


def _prepare(out: Path, spec: CampaignSpec) -> None:
    out.mkdir(parents=True, exist_ok=True)
    path = out / CAMPAIGN_FILE
    if path.exists():
        previous = json.loads(path.read_text(encoding="utf-8"))
        if previous != spec.to_json():
            changed = sorted(k for k in spec.to_json() if previous.get(k) != spec.to_json()[k])
            raise InputError(f"{out}: holds a different campaign (differs in {', '.join(changed)}); "
                             "use a new --out or the same options")
    else:
        path.write_text(json.dumps(spec.to_json(), indent=2) + "\n", encoding="utf-8")


def run_campaign(spec: CampaignSpec, out: Path, progress: Callable[[int, int, str], None] | None = None,
                 stop: Callable[[], bool] = lambda: False) -> dict[str, Any]:
    """Run every missing run of ``spec`` in ``out``, then build and compare the diagrams.

    ``progress(done, total, text)`` after every run; ``stop()`` is asked between runs (a
    campaign stopped there resumes with the same command). Returns the comparison (see the
    module docstring), also written to ``out/comparison.json``.
    """
    from deploy.run import Supervisor

    out = Path(out)
    _prepare(out, spec)
    runs = spec.runs()
    summaries: dict[tuple[int, int, int], dict] = {}
    failed: list[str] = []
    for n, (i, j, r) in enumerate(runs):
        folder = out / "runs" / spec.run_name(i, j, r)
        summary = _complete(folder)
        if summary is None:
            if stop():
                break
            if folder.exists():
                shutil.rmtree(folder)  # killed during this run: run it again from the start
            cfg = run_config(spec, i, j, r)
            log = out / "runs" / f"{spec.run_name(i, j, r)}.log"
            log.parent.mkdir(parents=True, exist_ok=True)
            with open(log, "w", encoding="utf-8") as fh:
                def say(text: str) -> None:
                    fh.write(text + "\n")
                    fh.flush()

                say(f"repositioning: the world starts the robots from seed {cfg.run.seed}")
                summary = Supervisor(cfg, folder, say).run()
            if not (summary.get("complete") and summary.get("all_stopped")):
                failed.append(spec.run_name(i, j, r))
                summary = None
        if summary is not None:
            summaries[(i, j, r)] = summary
        if progress:
            text = "" if summary is None else f"{summary.get('phase')} at ({spec.k_att[i]:g}, {spec.k_par[j]:g})"
            progress(n + 1, len(runs), text)
    if len(summaries) < len(runs):
        missing = len(runs) - len(summaries)
        raise InputError(f"{missing} of {len(runs)} runs are not complete"
                         + (f" (failed: {', '.join(failed)}; logs in {out / 'runs'})" if failed else "")
                         + "; run the same command again to continue")
    return compare(out, spec, summaries)


def experiment_arrays(spec: CampaignSpec, summaries: dict) -> dict:
    """The runs' window figures as sweep-shaped grids ``(n_att, n_par, repeats)``."""
    import numpy as np
    from shared.metrics import PHASES

    codes = {p: k for k, p in enumerate(PHASES)}
    shape = (len(spec.k_att), len(spec.k_par), spec.repeats)
    arrays = {name: np.zeros(shape) for name in ("P", "M", "O", "collision_fraction")}
    arrays["phase"] = np.zeros(shape, dtype=np.int64)
    for (i, j, r), s in summaries.items():
        arrays["P"][i, j, r], arrays["M"][i, j, r], arrays["O"][i, j, r] = s["P"], s["M"], s["O"]
        arrays["collision_fraction"][i, j, r] = s["collisions"]
        arrays["phase"][i, j, r] = codes[s["phase"]]
    arrays.update(k_att=np.array(spec.k_att), k_par=np.array(spec.k_par), phase_names=np.array(PHASES))
    return arrays


def simulated_spec(spec: CampaignSpec, summaries: dict, sim_setup: tuple | None = None):
    """The :class:`~sim.sweep.SweepSpec` of the simulated diagram for the campaign's settings.

    ``sim_setup``: ``(model, frame_period_s, tau_tu, why)`` for a fleet campaign (the fleet's
    model at its frame period, ``tau`` given); default: the emulated rig's run configuration
    with ``tau`` the median delay measured on the runs."""
    import numpy as np
    from shared.bolt import TIME_UNIT_S
    from sim.config import SimConfig
    from sim.sweep import SweepSpec

    if sim_setup is not None:
        model, period_s, tau_tu, why = sim_setup
        dt = period_s / TIME_UNIT_S
        steps = max(2, int(round(spec.duration_s / period_s)))
        sim = SimConfig(n_agents=spec.robots, dt_tu=dt, duration_tu=steps * dt, window_tu=(steps // 2) * dt,
                        sample_every_tu=dt)
        params = model.replace(delay_tu=round(tau_tu / dt) * dt)
        return SweepSpec(spec.k_att, spec.k_par, spec.sim_repeats, spec.seed, params, sim,
                         {"variant": "campaign", "tau_from": why})
    cfg = run_config(spec, 0, 0, 0)
    dt = cfg.run.frame_period_s / TIME_UNIT_S
    delays = [s["effective_delay"]["measured_tu"] for s in summaries.values()
              if math.isfinite(s.get("effective_delay", {}).get("measured_tu", float("nan")))]
    if not delays:
        raise InputError("no run measured its effective delay (the flocks never turned): cannot set the "
                         "simulator's tau")
    tau = round(float(np.median(delays)) / dt) * dt
    any_summary = next(iter(summaries.values()))
    frames, window = any_summary["frames"], any_summary["window_frames"]
    sim = SimConfig(n_agents=spec.robots, dt_tu=dt, duration_tu=frames * dt, window_tu=window * dt,
                    sample_every_tu=dt)
    params = cfg.loop.model.replace(delay_tu=tau)
    return SweepSpec(spec.k_att, spec.k_par, spec.sim_repeats, spec.seed, params, sim,
                     {"variant": "campaign", "tau_from": "median effective delay of the campaign's runs"})


def majority_grid(phases):
    """``(n_att, n_par, R)`` phase codes -> ``(n_att, n_par)`` most common code (ties: lowest)."""
    import numpy as np
    from sim.sweep import point_phase_counts

    return np.argmax(point_phase_counts(phases), axis=-1)


def compare(out: Path, spec: CampaignSpec, summaries: dict, sim_setup: tuple | None = None,
            rig_label: str = "emulated rig") -> dict[str, Any]:
    """Build both diagrams, compare them, draw them side by side; writes ``experiment.npz``,
    ``simulated/``, ``comparison.png`` and ``comparison.json`` (``sim_setup``: see
    :func:`simulated_spec`)."""
    import numpy as np
    from shared.metrics import PHASES
    from sim.figures import phase_colours, sweep_figure
    from sim.sweep import run_sweep

    exp = experiment_arrays(spec, summaries)
    np.savez(out / "experiment.npz", **exp)
    sim_spec = simulated_spec(spec, summaries, sim_setup)
    sim = run_sweep(sim_spec, out / "simulated")
    img_exp = phase_colours(*(exp[k].mean(axis=-1) for k in ("P", "M", "O")))
    img_sim = phase_colours(*(sim[k].mean(axis=-1) for k in ("P", "M", "O")))
    mse = float(np.mean((img_exp - img_sim) ** 2))
    maj_exp, maj_sim = majority_grid(exp["phase"]), majority_grid(sim["phase"])
    agreement = float(np.mean(maj_exp == maj_sim))
    def runs(n: int) -> str:
        return f"{n} run{'' if n == 1 else 's'}"

    sweep_figure(out / "comparison.png", [(f"{rig_label} ({runs(spec.repeats)} per point)", exp),
                                          (f"simulation ({runs(spec.sim_repeats)}, tau = {sim_spec.params.delay_tu:g})", sim)])
    points = [{"k_att": spec.k_att[i], "k_par": spec.k_par[j], "experiment": PHASES[maj_exp[i, j]],
               "simulation": PHASES[maj_sim[i, j]],
               "experiment_phases": [PHASES[c] for c in exp["phase"][i, j]],
               "P": float(exp["P"][i, j].mean()), "M": float(exp["M"][i, j].mean()), "O": float(exp["O"][i, j].mean()),
               "sim_P": float(sim["P"][i, j].mean()), "sim_M": float(sim["M"][i, j].mean()),
               "sim_O": float(sim["O"][i, j].mean())}
              for i in range(len(spec.k_att)) for j in range(len(spec.k_par))]
    delays = [d for d in (s["effective_delay"]["measured_s"] for s in summaries.values()) if math.isfinite(d)]
    report = {"mse": 100.0 * mse, "mse_unit": "percent (mean squared difference of the colour images in [0, 1])",
              "phase_agreement": agreement, "runs": len(summaries), "points": points,
              "tau_tu": sim_spec.params.delay_tu,
              "effective_delay_s": None if not delays else {"median": float(np.median(delays)),
                                                            "min": float(np.min(delays)), "max": float(np.max(delays))},
              "sim_repeats": spec.sim_repeats}
    (out / "comparison.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return report


def campaign_command(args) -> int:
    """``flock campaign`` (see :func:`register`)."""
    from tqdm import tqdm

    from sim.sweep import parse_axis

    if args.sim == (args.fleet is not None):
        raise ConfigError("flock campaign: give exactly one of --sim (the emulated rig) and --fleet FLEET")
    if args.fleet is not None:
        return _fleet_campaign(args)
    if args.robots < 2:
        raise InputError(f"--robots {args.robots}: a flock needs at least 2 robots")
    text = ""
    if args.config is not None:
        try:
            text = Path(args.config).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ConfigError(f"{args.config}: no such configuration file") from None
    spec = CampaignSpec(parse_axis("--k-att", args.k_att), parse_axis("--k-par", args.k_par), args.repeats,
                        args.duration, args.robots, args.seed, args.sim_repeats, text, args.video)
    run_config(spec, 0, 0, 0)  # configuration errors now, not after the first run
    with tqdm(total=len(spec.runs()), unit="run", desc="campaign", dynamic_ncols=True) as bar:
        def progress(done: int, total: int, what: str) -> None:
            bar.n = done
            bar.set_postfix_str(what)
            bar.refresh()

        report = run_campaign(spec, args.out, progress)
    return _print_report(report, args)


def _print_report(report: dict, args) -> int:
    if args.json:
        print(json.dumps(report))
    else:
        print(f"image MSE {report['mse']:.2f} %, phase agreement {100 * report['phase_agreement']:.0f} % over "
              f"{len(report['points'])} points ({report['runs']} runs; simulated tau = {report['tau_tu']:g})")
        print(f"figure: {Path(args.out) / 'comparison.png'}")
    return 0


def _fleet_campaign(args) -> int:
    from tqdm import tqdm

    from deploy.fleet import load_fleet
    from deploy.fleetcampaign import check_rig, run_fleet_campaign
    from sim.sweep import parse_axis

    rig = check_rig(args)
    fleet = load_fleet(rig.fleet_path)
    if len(fleet.robots) < 2:
        raise InputError(f"{rig.fleet_path}: a flock needs at least 2 robots")
    # the campaign is its fleet and its rig: a changed fleet file or source is another campaign
    text = json.dumps({"fleet": rig.fleet_path.read_text(encoding="utf-8"), "source": rig.source,
                       "vision": None if rig.vision is None else Path(rig.vision).read_text(encoding="utf-8"),
                       "tau_tu": rig.tau_tu})
    spec = CampaignSpec(parse_axis("--k-att", args.k_att), parse_axis("--k-par", args.k_par), args.repeats,
                        args.duration, len(fleet.robots), args.seed, args.sim_repeats, text)
    with tqdm(total=len(spec.runs()), unit="run", desc="campaign", dynamic_ncols=True) as bar:
        def progress(done: int, total: int, what: str) -> None:
            bar.n = done
            bar.set_postfix_str(what)
            bar.refresh()

        def ask(prompt: str) -> str:
            bar.clear()
            return input(prompt)

        report = run_fleet_campaign(spec, rig, args.out, progress, ask)
    return _print_report(report, args)


def register(sub) -> None:
    p = sub.add_parser("campaign", help="the closed loop over a gain grid; the experimental phase diagram "
                                        "compared with the simulated one")
    p.add_argument("--k-att", default="0.05:0.25:3", help="LO:HI:N or one value (default 0.05:0.25:3)")
    p.add_argument("--k-par", default="0.04:0.24:3", help="LO:HI:N or one value (default 0.04:0.24:3)")
    p.add_argument("--repeats", type=int, default=5, help="runs per point (default 5, as the paper)")
    p.add_argument("--duration", type=float, default=240.0, help="scene seconds per run (default 240, as the paper)")
    p.add_argument("--robots", type=int, default=10, help="robots (default 10)")
    p.add_argument("--seed", type=int, default=0, help="repeat r starts from seed + r")
    p.add_argument("--sim-repeats", type=int, default=10, help="simulated runs per point (default 10)")
    p.add_argument("--config", type=Path, default=None, help="run configuration TOML (as flock run --config)")
    p.add_argument("--video", action="store_true", help="keep each run's video and recorded frames")
    p.add_argument("--sim", action="store_true", help="on the emulated rig (world, simulated camera, vision)")
    f = p.add_argument_group("a fleet's campaign (--fleet FLEET): its robots, host agents, a camera")
    f.add_argument("--fleet", type=Path, default=None, help="fleet file: run on its robots")
    f.add_argument("--source", default=None, help="frame source of the administrator (as flock loop admin --source)")
    f.add_argument("--vision", type=Path, default=None, help="TOML with the [admin] table for vision")
    f.add_argument("--world-control", default=None, help="an emulated world: repositions its robots between runs")
    f.add_argument("--world-poses", default=None, help="the emulated world's snapshots (--source world)")
    f.add_argument("--no-pause", action="store_true", help="do not wait for the robots to be repositioned")
    f.add_argument("--tau", type=float, default=2.4,
                   help="the rig's delay in a/U for the simulated diagram (flock calibrate delay; default 2.4)")
    p.add_argument("--out", type=Path, required=True, help="campaign folder (reused to resume)")
    p.add_argument("--json", action="store_true", help="print the comparison as JSON")
    p.set_defaults(handler=campaign_command)
