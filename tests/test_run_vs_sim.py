"""The closed loop on the simulated feed against the pure simulation.

Each ``flock run`` here is the emulated rig end to end (lockstep: world, simulated camera,
vision, tracking, panoramas, workers, spherov2, emulated BOLTs with the paper's 600 ms delay).
Its phase must be the phase :func:`sim.batch.simulate` gives at the same point, with the same
model parameters (the loop's own, read back from its run folder) and a delay ``tau`` equal to
the loop's measured effective delay, the same number of robots, time step (one frame),
horizon and averaging window. The expected phase is computed here from the current default
interpretation of the model, never written down, so the test stays right when the
reproduction study changes the default.

The full version (``--runslow``, 52 minutes here) runs 10 robots, three seeds per point, 480 s
(1920 a/U) at the milling point, long enough for the default reading's mills to form (one
such run measured 2026-12-15: the loop mills, P 0.24, M 0.93; the simulation mills in 16 of 20
seeds), and 240 s at the swarming point, and asks for agreement in most seeds.

CI runs one seed per point with 6 robots for 40 time units (both points at once). That is too
short for mills (the milling point swarms there, in the loop and in most of the simulation's
seeds), so matching phase names at those two points passes with both points swarming. CI
therefore runs a point that orders within 40 a/U instead (``k_par`` 1: the simulation is
schooling, milling or bistable in 96 % of its seeds there) against the swarming point (82 %
swarming) and asks the loop to be ordered at the first and disordered at the second, as the
simulation's majority is: a loop that swarms (or orders) everywhere fails.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from runhelp import FlockRun, write_config

POINTS = {"milling point": (0.07, 0.16), "swarming point": (0.25, 0.04)}
CI_POINTS = {"ordered point": (0.0, 1.0), "swarming point": (0.25, 0.04)}


def sim_phase(folder: Path, runs: int = 20) -> dict:
    """The pure simulation's phase at the run's point: the majority over ``runs`` seeded
    runs of :func:`sim.batch.simulate` with the loop's model, ``tau`` = the loop's measured
    effective delay (whole steps), the loop's robots, step, horizon and window."""
    from deploy.run.config import read_run_config
    from shared.bolt import TIME_UNIT_S
    from shared.metrics import majority_phase
    from sim.batch import simulate
    from sim.config import SimConfig
    from sim.run import summarise

    cfg = read_run_config(folder / "config.toml")
    summary = json.loads((folder / "summary.json").read_text())
    dt = cfg.run.frame_period_s / TIME_UNIT_S
    tau = round(summary["effective_delay"]["measured_tu"] / dt) * dt
    params = cfg.loop.model.replace(delay_tu=tau)
    duration = summary["frames"] * dt
    window = summary["window_frames"] * dt
    sim_cfg = SimConfig(n_agents=cfg.run.robots, dt_tu=dt, duration_tu=duration, window_tu=window, sample_every_tu=dt)
    res = simulate(params, sim_cfg, seed=0, run_ids=list(range(runs)), window_only=True)
    phases = [summarise(res, i, sim_cfg)["phase"] for i in range(runs)]
    return {"phase": majority_phase(phases), "phases": phases, "tau_tu": tau, "params": params}


def loop_runs(tmp_path: Path, jobs: list[tuple], robots: int, duration_s: float) -> dict:
    """Run the ``(name, k_att, k_par, seed[, duration_s])`` jobs as ``flock run`` processes, two
    at a time (lockstep leaves the machine idle while it waits for answers); returns name ->
    folder."""
    out: dict[str, Path] = {}
    pending = list(jobs)
    while pending:
        batch, pending = pending[:2], pending[2:]
        running = []
        for name, k_att, k_par, seed, *own in batch:
            folder = tmp_path / name
            seconds = own[0] if own else duration_s
            cfg = write_config(
                tmp_path / f"{name}.toml",
                robots=robots,
                k_att=k_att,
                k_par=k_par,
                seed=seed,
                duration_s=seconds,
                clock="lockstep",
                record_every=0,
                video_every=0,
            )
            running.append((name, folder, FlockRun(folder, cfg, tmp_path), seconds))
        try:
            for name, folder, run, seconds in running:
                assert run.wait(600 + 30 * seconds) == 0, (name, run.lines[-10:])
                out[name] = folder
        finally:
            for _, _, run, _ in running:
                run.kill()
    return out


def compare(folders: dict, name_of: dict) -> dict[str, list[tuple]]:
    """Each run checked for a clean loop, then ``point -> [(loop phase, simulation's majority
    phase, loop P, loop M, tau (a/U), seeds of the simulation in its majority phase), ...]``."""
    by_point: dict[str, list] = {}
    for name, folder in folders.items():
        summary = json.loads((folder / "summary.json").read_text())
        assert summary["complete"] and summary["all_stopped"]
        delay = summary["effective_delay"]
        assert abs(delay["measured_s"] - 0.6) < 0.1, delay  # the emulated rig's delay, measured
        assert summary["frames_missing_answers"] == 0 and summary["invalid_dropped"] == 0
        sim = sim_phase(folder)
        by_point.setdefault(name_of[name], []).append(
            (
                summary["phase"],
                sim["phase"],
                summary["P"],
                summary["M"],
                sim["tau_tu"],
                sim["phases"].count(sim["phase"]),
            )
        )
    return by_point


def check(folders: dict, name_of: dict, min_agree: float) -> None:
    by_point = compare(folders, name_of)
    for point, results in by_point.items():
        agree = sum(loop == sim for loop, sim, *_ in results)
        assert agree >= math.ceil(min_agree * len(results)), (point, results)


def test_closed_loop_orders_where_the_pure_simulation_does_and_swarms_where_it_swarms(tmp_path):
    jobs = [(f"ci-{i}", *k, 0) for i, k in enumerate(CI_POINTS.values())]
    folders = loop_runs(tmp_path, jobs, robots=6, duration_s=10.0)
    by_point = compare(folders, {f"ci-{i}": p for i, p in enumerate(CI_POINTS)})
    (ordered,), (swarming,) = by_point["ordered point"], by_point["swarming point"]
    # the points tell order from disorder in the simulation (else this test could not)...
    assert ordered[1] != "swarming" and swarming[1] == "swarming", by_point
    # ...and in the loop
    assert ordered[0] != "swarming" and swarming[0] == "swarming", by_point


@pytest.mark.slow
@pytest.mark.timeout(3 * 3600)  # 52 minutes measured on 2 cores
def test_closed_loop_phase_matches_the_pure_simulation_full(tmp_path):
    seconds = {"milling point": 480.0, "swarming point": 240.0}
    jobs = [(f"full-{i}-{seed}", *k, seed, seconds[p]) for i, (p, k) in enumerate(POINTS.items()) for seed in range(3)]
    folders = loop_runs(tmp_path, jobs, robots=10, duration_s=240.0)
    check(folders, {f"full-{i}-{seed}": p for i, p in enumerate(POINTS) for seed in range(3)}, min_agree=0.6)
