"""Phase-diagram sweeps over the gain plane: resumable, parallel, reproducible.

A sweep is a grid of ``(k_att, k_par)`` points, each simulated ``repeats`` times. One task
is one point (its repeats batched together); its result is written to
``DIR/points/<i>_<j>.npz`` as soon as it completes, atomically, so a killed sweep restarted
with the same command recomputes only the missing points and ends with the same numbers.

Repeat ``r`` of every point starts from and is driven by the generator
:func:`sim.batch.run_rng` ``(seed, r)``: the same initial state and noise at every point
(common random numbers, which keeps neighbouring points comparable), and a result that does
not depend on which process or cluster worker computed it.

Data are NPZ (numpy only, no extra dependency; a labelled grid of a few arrays does not need
netCDF), with every parameter and the seed stored as JSON inside (``spec_json``). The same
numbers are also a long-form table, one row per run (:data:`RUN_COLUMNS`), as ``runs.csv``
and ``runs.parquet`` beside ``results.npz``: ``pandas.read_parquet(DIR / "runs.parquet")``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import multiprocessing
import os
import tempfile
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from shared.config import from_mapping, to_mapping
from shared.errors import ConfigError, InputError
from shared.lifetime import die_with_parent
from shared.metrics import PHASES, PhaseRule, classify, collision_stats
from shared.model.params import ModelParams
from sim.batch import simulate
from sim.config import SimConfig

REFERENCE_POINTS = {"swarming": (0.25, 0.04), "bistable": (0.20, 0.25), "milling": (0.07, 0.16)}
PHASE_CODES = {name: i for i, name in enumerate(PHASES)}


def parse_axis(name: str, text: str) -> tuple[float, ...]:
    """``LO:HI:N`` (N evenly spaced values, ends included) or a single value."""
    parts = text.split(":")
    if len(parts) not in (1, 3):
        raise InputError(f"{name} {text!r}: expected LO:HI:N or a single number")
    try:
        numbers = [float(p) for p in parts[:2]] + ([int(parts[2])] if len(parts) == 3 else [])
    except ValueError:
        raise InputError(f"{name} {text!r}: expected LO:HI:N or a single number") from None
    if len(parts) == 1:
        values: tuple[float, ...] = (numbers[0],)
    else:
        lo, hi, n = numbers
        if n < 1:
            raise InputError(f"{name} {text}: needs at least one value")
        if n > 1 and not hi > lo:
            raise InputError(f"{name} {text}: empty or inverted range (HI must exceed LO)")
        values = tuple(float(v) for v in np.linspace(lo, hi, int(n)))
    if not all(math.isfinite(v) for v in values):
        raise InputError(f"{name} {text}: values must be finite")
    return values


@dataclass(frozen=True)
class SweepSpec:
    """Everything that determines a sweep's numbers."""

    k_att: tuple[float, ...]
    k_par: tuple[float, ...]
    repeats: int
    seed: int
    params: ModelParams
    sim: SimConfig
    labels: dict = field(default_factory=dict, compare=False, hash=False)

    def __post_init__(self) -> None:
        if not self.k_att or not self.k_par:
            raise InputError("--k-att/--k-par: the grid is empty")
        if self.repeats < 1:
            raise InputError(f"--repeats {self.repeats}: must be >= 1")

    def to_json(self) -> dict[str, Any]:
        return {
            "k_att": list(self.k_att),
            "k_par": list(self.k_par),
            "repeats": self.repeats,
            "seed": self.seed,
            "model": to_mapping(self.params),
            "sim": to_mapping(self.sim),
            "labels": self.labels,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> SweepSpec:
        return cls(
            tuple(data["k_att"]),
            tuple(data["k_par"]),
            int(data["repeats"]),
            int(data["seed"]),
            from_mapping(ModelParams, data["model"]),
            from_mapping(SimConfig, data["sim"]),
            dict(data.get("labels", {})),
        )

    def identity(self) -> dict[str, Any]:
        """What must match for a restart to continue this sweep (labels excluded)."""
        data = self.to_json()
        data.pop("labels")
        return data

    def point_params(self, i: int, j: int) -> ModelParams:
        return self.params.replace(k_att=self.k_att[i], k_par=self.k_par[j])

    def points(self) -> list[tuple[int, int]]:
        return [(i, j) for i in range(len(self.k_att)) for j in range(len(self.k_par))]

    @property
    def agent_steps(self) -> int:
        return len(self.k_att) * len(self.k_par) * self.repeats * self.sim.steps * self.sim.n_agents


POINT_FIELDS = (
    "P",
    "M",
    "O",
    "collision_fraction",
    "collision_agents",
    "phase",
    "schooling_fraction",
    "milling_fraction",
)


def run_point(spec_json: dict[str, Any], i: int, j: int) -> dict[str, np.ndarray]:
    """Simulate every repeat of grid point ``(i, j)``; per-run window summaries ``(R,)``.

    Takes the spec as JSON so it can be shipped to a process pool or a Dask worker as is.
    """
    spec = SweepSpec.from_json(spec_json)
    cfg = spec.sim
    result = simulate(spec.point_params(i, j), cfg, spec.seed, range(spec.repeats), window_only=True)
    w = slice(-cfg.window_samples, None)
    out: dict[str, list] = {name: [] for name in POINT_FIELDS}
    rule = PhaseRule()
    for r in range(spec.repeats):
        phase = classify(result.P[r, w], result.M[r, w], cfg.sample_every_tu, rule)
        coll = collision_stats(result.collision_agents[r, w])
        out["P"].append(phase.P)
        out["M"].append(phase.M)
        out["O"].append(float(result.O[r, w].mean()))
        out["collision_fraction"].append(coll.time_fraction)
        out["collision_agents"].append(coll.mean_agents_when_colliding)
        out["phase"].append(PHASE_CODES[phase.phase])
        out["schooling_fraction"].append(phase.schooling_fraction)
        out["milling_fraction"].append(phase.milling_fraction)
    return {k: np.asarray(v) for k, v in out.items()}


def atomic_savez(path: Path, **arrays: np.ndarray) -> None:
    """``np.savez`` to ``path`` through a temporary file in the same folder and a rename, so
    a killed sweep never leaves a half-written file; the file gets the mode an ordinary
    ``open`` would (``mkstemp`` makes it 0600: lab-mates could not read the results)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp.npz")
    os.close(fd)
    try:
        np.savez(tmp, **arrays)
        umask = os.umask(0o022)  # read it the only way POSIX offers, and put it back at once
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def point_path(out: Path, i: int, j: int) -> Path:
    return out / "points" / f"{i:03d}_{j:03d}.npz"


def prepare(out: Path, spec: SweepSpec) -> list[tuple[int, int]]:
    """Create or reopen a sweep folder; return the points still to compute."""
    (out / "points").mkdir(parents=True, exist_ok=True)
    spec_file = out / "sweep.json"
    if spec_file.exists():
        previous = json.loads(spec_file.read_text(encoding="utf-8"))
        prev_spec = SweepSpec.from_json(previous)
        if prev_spec.identity() != spec.identity():
            raise InputError(f"--out {out}: holds a different sweep (see {spec_file}); use another folder")
    else:
        spec_file.write_text(json.dumps(spec.to_json(), indent=2) + "\n", encoding="utf-8")
    return [(i, j) for i, j in spec.points() if not point_path(out, i, j).exists()]


def run_sweep(
    spec: SweepSpec,
    out: Path,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, np.ndarray]:
    """Compute every missing point of ``spec`` into ``out`` and assemble ``results.npz``.

    ``workers``: processes on this machine (default: all cores); ``scheduler``: address of a
    Dask distributed scheduler to run the tasks on instead. ``progress(done, total)`` is
    called as points complete (``done`` counts points already on disk too).
    """
    todo = prepare(out, spec)
    total = len(spec.points())
    done = total - len(todo)
    if progress:
        progress(done, total)
    spec_json = spec.to_json()

    def store(ij: tuple[int, int], arrays: dict[str, np.ndarray]) -> None:
        nonlocal done
        atomic_savez(point_path(out, *ij), **arrays)
        done += 1
        if progress:
            progress(done, total)

    if todo:
        if scheduler:
            _run_dask(scheduler, spec_json, todo, store)
        else:
            # more processes than points would only start and compile for nothing
            workers = min(workers or os.cpu_count() or 1, len(todo))
            if workers > 1:
                warm_kernels(spec, *todo[0])
            _run_local(spec_json, todo, store, workers)
    return assemble(out, spec)


def warm_kernels(spec: SweepSpec, i: int, j: int) -> None:
    """Compile (or load from the disk cache) the kernels point ``(i, j)`` needs, in this
    process, by simulating two samples of it: the pool's workers then load them from the
    shared cache instead of each compiling the same code at once (a cold start's compile
    once, with its one progress line, where two workers spent both cores on it twice)."""
    cfg = spec.sim
    short = 2 * cfg.sample_every_tu
    try:
        cfg = dataclasses.replace(cfg, duration_tu=short, window_tu=short)
    except ConfigError:  # a configuration that cannot be shortened: the workers compile
        return
    simulate(spec.point_params(i, j), cfg, spec.seed, [0], window_only=True)


def _pool_worker_start(parent_pid: int) -> None:
    """Pool worker initialiser: SIGTERM when the sweep's process dies, so a killed sweep
    leaves no worker computing for nobody (orphans held both cores for minutes). Workers draw
    no progress of their own: the parent's bar is the one line."""
    os.environ["VISFLOCK_PROGRESS"] = "off"
    die_with_parent(parent_pid)


def _run_local(spec_json: dict, todo: list[tuple[int, int]], store: Callable, workers: int) -> None:
    if workers == 1:
        for ij in todo:
            store(ij, run_point(spec_json, *ij))
        return

    # Spawned workers do not inherit a half-initialised numba or thread state from the parent.
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        max_workers=workers, mp_context=ctx, initializer=_pool_worker_start, initargs=(os.getpid(),)
    ) as pool:
        pending = {}
        queue = list(todo)
        # Keep a short queue so that a kill loses little and results land in order.
        while queue or pending:
            while queue and len(pending) < 2 * workers:
                ij = queue.pop(0)
                pending[pool.submit(run_point, spec_json, *ij)] = ij
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                store(pending.pop(fut), fut.result())


def _run_dask(address: str, spec_json: dict, todo: list[tuple[int, int]], store: Callable) -> None:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise InputError(
            "--scheduler: Dask is not installed here (pip install 'visflock[cluster]', the same "
            "version as on the cluster's workers)"
        ) from None

    with Client(address, timeout="30s") as client:
        futures = {client.submit(run_point, spec_json, i, j, pure=False): (i, j) for i, j in todo}
        for fut in as_completed(futures):
            store(futures[fut], fut.result())


def assemble(out: Path, spec: SweepSpec) -> dict[str, np.ndarray]:
    """Stack the per-point files into grids ``(n_att, n_par, R)`` and write ``results.npz``
    and the long-form table (:func:`write_runs_table`)."""
    n_att, n_par = len(spec.k_att), len(spec.k_par)
    grids = {name: np.zeros((n_att, n_par, spec.repeats)) for name in POINT_FIELDS}
    for i, j in spec.points():
        with np.load(point_path(out, i, j)) as data:
            for name in POINT_FIELDS:
                grids[name][i, j] = data[name]
    grids["phase"] = grids["phase"].astype(np.int64)
    arrays = dict(
        grids,
        k_att=np.array(spec.k_att),
        k_par=np.array(spec.k_par),
        phase_names=np.array(PHASES),
        spec_json=np.array(json.dumps(spec.to_json())),
    )
    atomic_savez(out / "results.npz", **arrays)
    write_runs_table(out, spec, grids)
    return arrays


# The long-form table's columns: (name, pyarrow type, meaning). A run is repeat ``run`` of
# grid point (k_att, k_par), driven by the generator (seed, run) (sim.batch.run_rng).
RUN_COLUMNS = (
    ("variant", pa.string(), "the paper's panel (labels)"),
    ("interpretation", pa.string(), "reading of the model's equations (labels)"),
    ("tau", pa.float64(), "delay, a/U"),
    ("n_agents", pa.int64(), "agents per run"),
    ("k_att", pa.float64(), "attraction gain"),
    ("k_par", pa.float64(), "alignment gain"),
    ("i_att", pa.int64(), "index of k_att on the grid's first axis"),
    ("j_par", pa.int64(), "index of k_par on the grid's second axis"),
    ("seed", pa.int64(), "the sweep's seed"),
    ("run", pa.int64(), "repeat index r: the run's generator is (seed, r)"),
    ("P", pa.float64(), "polarisation, window mean"),
    ("M", pa.float64(), "milling, window mean"),
    ("O", pa.float64(), "opacity, window mean"),
    ("collisions", pa.float64(), "fraction of the window's samples with a collision"),
    ("collision_agents", pa.float64(), "mean agents in contact when colliding"),
    ("phase", pa.string(), "phase by the window's rule (shared.metrics.PHASES)"),
    ("schooling_fraction", pa.float64(), "fraction of the window classified schooling"),
    ("milling_fraction", pa.float64(), "fraction of the window classified milling"),
)
_GRID_OF_COLUMN = {"collisions": "collision_fraction"}


def runs_table(spec: SweepSpec, grids: dict[str, np.ndarray]) -> pa.Table:
    """The grids ``(n_att, n_par, R)`` as one row per run (:data:`RUN_COLUMNS`), in the order
    k_att, then k_par, then run."""
    n_att, n_par, n_runs = len(spec.k_att), len(spec.k_par), spec.repeats
    i, j, r = (a.ravel() for a in np.meshgrid(np.arange(n_att), np.arange(n_par), np.arange(n_runs), indexing="ij"))
    rows = n_att * n_par * n_runs
    columns = {
        "variant": [str(spec.labels.get("variant", ""))] * rows,
        "interpretation": [str(spec.labels.get("interpretation", ""))] * rows,
        "tau": np.full(rows, float(spec.params.delay_tu)),
        "n_agents": np.full(rows, spec.sim.n_agents, dtype=np.int64),
        "k_att": np.asarray(spec.k_att, dtype=np.float64)[i],
        "k_par": np.asarray(spec.k_par, dtype=np.float64)[j],
        "i_att": i.astype(np.int64),
        "j_par": j.astype(np.int64),
        "seed": np.full(rows, spec.seed, dtype=np.int64),
        "run": r.astype(np.int64),
        "phase": [PHASES[int(code)] for code in grids["phase"].ravel()],
    }
    for name, _, _ in RUN_COLUMNS:
        if name not in columns:
            columns[name] = np.asarray(grids[_GRID_OF_COLUMN.get(name, name)], dtype=np.float64).ravel()
    schema = pa.schema(
        [pa.field(name, kind, metadata={"description": meaning}) for name, kind, meaning in RUN_COLUMNS],
        metadata={"sweep_json": json.dumps(spec.to_json())},
    )
    return pa.table({name: pa.array(columns[name], type=kind) for name, kind, _ in RUN_COLUMNS}, schema=schema)


def write_runs_table(out: Path, spec: SweepSpec, grids: dict[str, np.ndarray]) -> pa.Table:
    """Write ``runs.parquet`` and ``runs.csv`` (the same rows, :func:`runs_table`) into
    ``out``, each atomically and with the user's umask."""
    return write_table(out, runs_table(spec, grids))


def write_table(out: Path, table: pa.Table, stem: str = "runs") -> pa.Table:
    """``table`` as ``out/STEM.parquet`` and ``out/STEM.csv``; several sweeps' tables
    (``pa.concat_tables``, the same columns) make one long-form table of them all."""
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    _atomic_bytes(out / f"{stem}.parquet", sink.getvalue().to_pybytes())
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(table.column_names)
    # repr of a float round-trips exactly, so the CSV's numbers are the NPZ's
    writer.writerows(zip(*(table.column(name).to_pylist() for name in table.column_names)))
    _atomic_bytes(out / f"{stem}.csv", text.getvalue().encode("utf-8"))
    return table


def _atomic_bytes(path: Path, data: bytes) -> None:
    """``data`` to ``path`` through a temporary file and a rename, with the mode an ordinary
    ``open`` would give (as :func:`atomic_savez`)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        umask = os.umask(0o022)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_results(path: Path) -> tuple[SweepSpec, dict[str, np.ndarray]]:
    """A sweep's ``results.npz`` (or its folder) as its spec and grids."""
    path = Path(path)
    if path.is_dir():
        path = path / "results.npz"
    if not path.exists():
        raise InputError(f"{path}: no sweep results here")
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    spec = SweepSpec.from_json(json.loads(str(arrays["spec_json"])))
    return spec, arrays


def point_phase_counts(phases: np.ndarray) -> np.ndarray:
    """``(n_att, n_par, R)`` phase codes -> ``(n_att, n_par, len(PHASES))`` counts."""
    return np.stack([(phases == code).sum(axis=-1) for code in range(len(PHASES))], axis=-1)


def nearest_index(values: Iterable[float], target: float) -> int:
    values = np.asarray(list(values))
    return int(np.argmin(np.abs(values - target)))
