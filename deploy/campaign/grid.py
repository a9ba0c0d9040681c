"""What every campaign shares, on the emulated rig (:mod:`deploy.campaign.emulated`) or a
fleet (:mod:`deploy.campaign.fleet`): the grid and its runs (:class:`CampaignSpec`), the
campaign folder, and the comparison with the simulator:

- the experimental diagram: per point the runs' window averages of P, M, O and their phases,
  stored like a sweep (``experiment.npz``, grids ``(n_att, n_par, repeats)``);
- the simulated diagram for the same settings: :func:`sim.sweep.run_sweep` with the loop's own
  model, robots, time step (one frame), horizon and window, and ``tau`` equal to the median
  effective delay measured over the campaign's runs (``simulated/``; a fleet campaign gives
  its model, frame period and ``tau``);
- the comparison: ``mse`` is the mean squared difference of the two diagrams' colour images
  (red = P, green = O / 0.5, blue = M, each in [0, 1]: the images the figures show), in percent
  like the paper's; ``phase_agreement`` the share of grid points whose majority phase agrees.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from deploy.run.config import emulated_run_config, load_run_config, resolve
from shared.bolt import TIME_UNIT_S
from shared.config import dump_toml, read_toml
from shared.errors import InputError
from shared.metrics import PHASES
from sim.config import SimConfig
from sim.figures import phase_colours, sweep_figure
from sim.sweep import SweepSpec, point_phase_counts, run_sweep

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
        return {
            "k_att": list(self.k_att),
            "k_par": list(self.k_par),
            "repeats": self.repeats,
            "duration_s": self.duration_s,
            "robots": self.robots,
            "seed": self.seed,
            "sim_repeats": self.sim_repeats,
            "config_toml": self.config_toml,
            "keep_video": self.keep_video,
        }

    def runs(self) -> list[tuple[int, int, int]]:
        """``(i, j, r)`` in the order they run: repeat by repeat over the grid, so a campaign
        stopped early still covers every point."""
        return [(i, j, r) for r in range(self.repeats) for i in range(len(self.k_att)) for j in range(len(self.k_par))]

    def run_name(self, i: int, j: int, r: int) -> str:
        return f"{i:02d}_{j:02d}_r{r}"


def run_config(spec: CampaignSpec, i: int, j: int, r: int):
    """The resolved :class:`~deploy.run.config.RunConfig` of one run of the campaign."""
    data = tomllib.loads(spec.config_toml) if spec.config_toml else {}
    run = dict(data.get("run", {}))
    run.update(
        robots=spec.robots, k_att=spec.k_att[i], k_par=spec.k_par[j], duration_s=spec.duration_s, seed=spec.seed + r
    )
    if not spec.keep_video:
        run.setdefault("video_every", 0)
        run.setdefault("record_every", 0)
    return resolve(load_run_config({**data, "run": run}))


def emulated_campaign_config(path: str | Path, overrides: dict[str, Any] | None = None):
    """``(cfg, text)`` when ``path`` (a fleet file, or a run's TOML naming or holding its
    fleet; ``overrides`` as :func:`deploy.run.config.read_run_config`'s) describes the
    emulated rig as a fleet (its adapters ``relay = "world"``), else ``None``: ``cfg`` the
    resolved short form (:func:`deploy.run.config.emulated_run_config`), ``text`` its TOML as
    a campaign's ``config_toml`` (each run's ``[run]`` then takes the point's gains, the
    repeat's seed and the campaign's duration; the video and recorded frames are the
    campaign's ``--video`` unless the file's ``[run]`` sets them)."""
    cfg = emulated_run_config(path, overrides)
    if cfg is None:
        return None
    data = cfg.to_mapping()
    written = read_toml(path).get("run", {})
    for key in ("video_every", "record_every"):
        if key not in written:
            del data["run"][key]
    return cfg, dump_toml(data)


def complete_summary(folder: Path) -> dict | None:
    try:
        summary = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError):
        return None
    return summary if summary.get("complete") and summary.get("all_stopped") else None


def prepare_folder(out: Path, spec: CampaignSpec) -> None:
    out.mkdir(parents=True, exist_ok=True)
    path = out / CAMPAIGN_FILE
    if path.exists():
        previous = json.loads(path.read_text(encoding="utf-8"))
        if previous != spec.to_json():
            changed = sorted(k for k in spec.to_json() if previous.get(k) != spec.to_json()[k])
            raise InputError(
                f"{out}: holds a different campaign (differs in {', '.join(changed)}); "
                "use a new --out or the same options"
            )
    else:
        path.write_text(json.dumps(spec.to_json(), indent=2) + "\n", encoding="utf-8")


def experiment_arrays(spec: CampaignSpec, summaries: dict) -> dict:
    """The runs' window figures as sweep-shaped grids ``(n_att, n_par, repeats)``."""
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
    if sim_setup is not None:
        model, period_s, tau_tu, why = sim_setup
        dt = period_s / TIME_UNIT_S
        steps = max(2, int(round(spec.duration_s / period_s)))
        sim = SimConfig(
            n_agents=spec.robots, dt_tu=dt, duration_tu=steps * dt, window_tu=(steps // 2) * dt, sample_every_tu=dt
        )
        params = model.replace(delay_tu=round(tau_tu / dt) * dt)
        return SweepSpec(
            spec.k_att, spec.k_par, spec.sim_repeats, spec.seed, params, sim, {"variant": "campaign", "tau_from": why}
        )
    cfg = run_config(spec, 0, 0, 0)
    dt = cfg.run.frame_period_s / TIME_UNIT_S
    delays = [
        s["effective_delay"]["measured_tu"]
        for s in summaries.values()
        if math.isfinite(s.get("effective_delay", {}).get("measured_tu", float("nan")))
    ]
    if not delays:
        raise InputError(
            "no run measured its effective delay (the flocks never turned): cannot set the simulator's tau"
        )
    tau = round(float(np.median(delays)) / dt) * dt
    any_summary = next(iter(summaries.values()))
    frames, window = any_summary["frames"], any_summary["window_frames"]
    sim = SimConfig(n_agents=spec.robots, dt_tu=dt, duration_tu=frames * dt, window_tu=window * dt, sample_every_tu=dt)
    params = cfg.loop.model.replace(delay_tu=tau)
    return SweepSpec(
        spec.k_att,
        spec.k_par,
        spec.sim_repeats,
        spec.seed,
        params,
        sim,
        {"variant": "campaign", "tau_from": "median effective delay of the campaign's runs"},
    )


def majority_grid(phases):
    """``(n_att, n_par, R)`` phase codes -> ``(n_att, n_par)`` most common code (ties: lowest)."""
    return np.argmax(point_phase_counts(phases), axis=-1)


def compare(
    out: Path, spec: CampaignSpec, summaries: dict, sim_setup: tuple | None = None, rig_label: str = "emulated rig"
) -> dict[str, Any]:
    """Build both diagrams, compare them, draw them side by side; writes ``experiment.npz``,
    ``simulated/``, ``comparison.png`` and ``comparison.json`` (``sim_setup``: see
    :func:`simulated_spec`)."""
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

    sweep_figure(
        out / "comparison.png",
        [
            (f"{rig_label} ({runs(spec.repeats)} per point)", exp),
            (f"simulation ({runs(spec.sim_repeats)}, tau = {sim_spec.params.delay_tu:g})", sim),
        ],
    )
    points = [
        {
            "k_att": spec.k_att[i],
            "k_par": spec.k_par[j],
            "experiment": PHASES[maj_exp[i, j]],
            "simulation": PHASES[maj_sim[i, j]],
            "experiment_phases": [PHASES[c] for c in exp["phase"][i, j]],
            "P": float(exp["P"][i, j].mean()),
            "M": float(exp["M"][i, j].mean()),
            "O": float(exp["O"][i, j].mean()),
            "sim_P": float(sim["P"][i, j].mean()),
            "sim_M": float(sim["M"][i, j].mean()),
            "sim_O": float(sim["O"][i, j].mean()),
        }
        for i in range(len(spec.k_att))
        for j in range(len(spec.k_par))
    ]
    delays = [d for d in (s["effective_delay"]["measured_s"] for s in summaries.values()) if math.isfinite(d)]
    report = {
        "mse": 100.0 * mse,
        "mse_unit": "percent (mean squared difference of the colour images in [0, 1])",
        "phase_agreement": agreement,
        "runs": len(summaries),
        "points": points,
        "tau_tu": sim_spec.params.delay_tu,
        "effective_delay_s": None
        if not delays
        else {"median": float(np.median(delays)), "min": float(np.min(delays)), "max": float(np.max(delays))},
        "sim_repeats": spec.sim_repeats,
    }
    (out / "comparison.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return report
