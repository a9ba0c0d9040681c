"""Sweeps: resumable after a kill, the same on any number of workers or on Dask, bad input named."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from shared.errors import InputError
from shared.model.params import interpretation, with_variant
from sim.config import SimConfig
from sim.sweep import POINT_FIELDS, SweepSpec, load_results, parse_axis, point_path, run_sweep

from clihelp import flock

ROOT = Path(__file__).resolve().parents[1]


def small_spec(duration: float = 30.0, n: int = 3) -> SweepSpec:
    cfg = SimConfig(duration_tu=duration, window_tu=duration / 2)
    params = with_variant(interpretation(), "supplemented")
    return SweepSpec(
        parse_axis("--k-att", f"0.05:0.25:{n}"),
        parse_axis("--k-par", f"0.05:0.25:{n}"),
        2,
        7,
        params,
        cfg,
        {"variant": "supplemented"},
    )


def test_same_numbers_on_one_or_two_workers(tmp_path: Path) -> None:
    spec = small_spec()
    one = run_sweep(spec, tmp_path / "one", workers=1)
    two = run_sweep(spec, tmp_path / "two", workers=2)
    for name in POINT_FIELDS:
        assert np.array_equal(one[name], two[name]), name
    assert one["P"].shape == (3, 3, 2)


def test_restart_recomputes_only_missing_points(tmp_path: Path) -> None:
    spec = small_spec()
    full = run_sweep(spec, tmp_path, workers=1)
    point_path(tmp_path, 1, 2).unlink()
    before = point_path(tmp_path, 0, 0).stat().st_mtime_ns
    calls = []
    again = run_sweep(spec, tmp_path, workers=1, progress=lambda done, total: calls.append(done))
    assert calls[0] == 8  # eight points were already on disk
    assert point_path(tmp_path, 0, 0).stat().st_mtime_ns == before
    for name in POINT_FIELDS:
        assert np.array_equal(full[name], again[name])


def test_a_different_sweep_in_the_same_folder_is_refused(tmp_path: Path) -> None:
    run_sweep(small_spec(), tmp_path, workers=1)
    with pytest.raises(InputError, match="holds a different sweep"):
        run_sweep(small_spec(duration=40.0), tmp_path, workers=1)


def sweep_cmd(out: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "deploy.cli",
        "sim",
        "sweep",
        "--k-att",
        "0.05:0.25:4",
        "--k-par",
        "0.05:0.25:4",
        "--repeats",
        "2",
        "--time",
        "1500",
        "--window",
        "500",
        "--workers",
        "1",
        "--out",
        str(out),
        "--json",
    ]


def children(pid: int) -> list[int]:
    """Live child processes of ``pid`` (Linux /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def test_a_killed_sweeps_pool_workers_die_with_it(tmp_path: Path) -> None:
    cmd = sweep_cmd(tmp_path / "s")
    cmd[cmd.index("--workers") + 1] = "2"
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    workers: list[int] = []
    while len(workers) < 2 and time.monotonic() < deadline and proc.poll() is None:
        workers = children(proc.pid)  # the pool's processes (and its resource tracker)
        time.sleep(0.05)
    assert len(workers) >= 2, workers
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    deadline = time.monotonic() + 30
    while any(alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(alive(pid) for pid in workers), [pid for pid in workers if alive(pid)]


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_killed_sweep_resumes_to_the_same_result(tmp_path: Path) -> None:
    killed = tmp_path / "killed"
    proc = subprocess.Popen(sweep_cmd(killed), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 240
    while len(list((killed / "points").glob("*.npz"))) < 3 if (killed / "points").exists() else True:
        if time.monotonic() > deadline or proc.poll() is not None:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    done = len(list((killed / "points").glob("*.npz")))
    assert 0 < done < 16, f"expected a sweep killed part-way, found {done} points"
    assert not (killed / "results.npz").exists()
    # the resumed sweep (a process, as the killed one was) and the straight one (the same
    # command, in this process: no interpreter start-up) at once: one worker each, two cores
    resumed = subprocess.Popen(sweep_cmd(killed), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        straight = flock(*sweep_cmd(tmp_path / "straight")[3:])
        resumed_stdout, resumed_stderr = resumed.communicate(timeout=600)
    finally:
        resumed.kill()
        resumed.wait(30)
    assert straight.returncode == 0, straight.stderr
    assert resumed.returncode == 0, resumed_stderr
    _, a = load_results(killed)
    _, b = load_results(tmp_path / "straight")
    for name in POINT_FIELDS:
        assert np.array_equal(a[name], b[name]), name
    summary = json.loads(resumed_stdout)
    assert set(summary["reference_points"]) == {"swarming", "bistable", "milling"}
    for name in ("phase_diagram.png", "collisions.png", "reference_series.png", "summary.json", "sweep.json"):
        assert (killed / name).stat().st_size > 0


def test_dask_cluster_gives_the_same_numbers(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    spec = small_spec(n=2)
    local = run_sweep(spec, tmp_path / "local", workers=1)
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, host="127.0.0.1"
    ) as cluster:
        remote = run_sweep(spec, tmp_path / "dask", scheduler=cluster.scheduler_address)
    for name in POINT_FIELDS:
        assert np.array_equal(local[name], remote[name]), name


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--k-att", "0.3:0:5"], "--k-att 0.3:0:5: empty or inverted"),
        (["--k-par", "0:0.3:0"], "--k-par 0:0.3:0: needs at least one value"),
        (["--k-att", "a:b"], "--k-att"),
        (["--time", "-1"], "--time -1: must be > 0"),
        (["--time", "100", "--window", "200"], "--window 200"),
        (["--repeats", "0"], "--repeats 0"),
        (["--variant", "nope"], "--variant"),
        (["--robots", "0"], "--robots 0"),
    ],
)
def test_bad_sweep_arguments_are_named(tmp_path: Path, args, fragment) -> None:
    proc = flock("sim", "sweep", *args, "--out", str(tmp_path / "x"))
    assert proc.returncode != 0
    assert fragment in proc.stderr.strip().splitlines()[-1]


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_results_are_written_with_the_users_umask(tmp_path, umask, mode) -> None:
    import os

    from sim.sweep import atomic_savez

    old = os.umask(umask)
    try:
        atomic_savez(tmp_path / "results.npz", P=np.zeros((2, 2)))
    finally:
        os.umask(old)
    assert (tmp_path / "results.npz").stat().st_mode & 0o777 == mode
    assert not list(tmp_path.glob("*.tmp.npz"))
