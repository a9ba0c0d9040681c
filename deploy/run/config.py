"""The configuration of one ``flock run``: every process's settings in one TOML file.

Tables: ``[run]`` (:class:`RunSettings`: the knobs of the experiment), ``[loop]`` (the
:class:`~shared.loop_settings.LoopSettings` sent to every worker, with ``[loop.model]``), ``[world]``
(the emulated robots, :class:`~sim.world.config.WorldConfig`), ``[admin]`` (vision,
tracking, calibration, panoramas, palette), ``[render]`` (the simulated camera),
``[placement]`` (where that camera really hangs), ``[worker]`` (the template every worker
starts from) and ``[anchor]`` (:class:`~sim.config.AnchorScene`: a moving anchor, ``circle``
or ``path`` in robot radii and time units relative to the configured anchor
``admin.panorama.anchor_px``, or ``guard``, a guard dog patrolling around the flock the camera
sees; ``seen_as`` the paper's channel, an individual among the neighbours, or both) and ``[virtual]``
(:class:`~sim.virtual.VirtualAgents`: simulated individuals the robots see and that see the
robots, mixed reality), ``[live]`` (:class:`~administrator.live.LiveSettings`: the web page the
administrator serves during the run) and ``[health]`` (:class:`HealthSettings`: when a run
counts as degraded). The ``world`` and ``worker`` tables are the ones ``flock world --config`` and
``flock worker --config`` read, so each process reads the same file.

:func:`resolve` makes the tables agree with ``[run]`` (robots, clock, frame period, seed,
gains, the emulated delay, the palette, the camera size); the run folder keeps the resolved
file, i.e. what actually ran.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from administrator.calibration import Calibration
from administrator.config import AdminConfig, files_beside
from administrator.live import LiveSettings
from deploy.fleet.plan import WORLD_RELAY, Fleet, fleet_from_mapping, load_fleet
from deploy.fleet.vision import fleet_admin_config
from pyrobot.link import LinkConfig
from pyrobot.worker import WorkerConfig
from shared.bolt import COMMAND_INTERVAL_S, TIME_UNIT_S
from shared.config import dump_toml, from_mapping, read_toml, setting, to_mapping, validate
from shared.errors import ConfigError
from shared.loop_settings import CLOCKS, LoopSettings
from shared.model.params import PAPER_DELAY_TU
from sim.camera.config import RenderConfig
from sim.camera.feed import CameraPlacement
from sim.config import AnchorScene
from sim.virtual import VirtualAgents
from sim.world.config import WorldConfig

# how a run keeps its recorded frames (deploy.run.outputs.Recording's layouts)
RECORD_FORMATS = ("raw", "png")


def _lazy_types():
    # The configuration pulls in every part's settings; imported here so ``flock --help``
    # stays fast and importing this module has no cost beyond its own.

    return AdminConfig, WorkerConfig, RenderConfig, CameraPlacement, WorldConfig


def _anchor_type():
    return AnchorScene


def _virtual_type():
    return VirtualAgents


def _live_type():
    return LiveSettings


@dataclass(frozen=True)
class RunSettings:
    """The experiment.

    - ``robots``, ``k_att``, ``k_par``, ``seed``: the flock, the model's two gains, the seed of
      everything random (start positions, yaw offsets, camera noise);
    - ``duration_s``: scene time (s) of the run (``120`` s = 480 time units);
    - ``clock``: ``lockstep`` (the world waits for every robot's answer: deterministic) or
      ``realtime`` (free-running);
    - ``frame_period_s``: scene time between frames (25 ms: see docs/getting-started/emulated-rig.md for why);
    - ``delay_s``: the emulated rig's perception-to-action delay (the paper's measured
      median, 600 ms = 2.4 a/U). The emulated BOLTs act ``delay_s - command interval / 2``
      after a command arrives (the other half-interval is the wait for the next command);
      the effective delay is measured and recorded in ``summary.json``;
    - ``record_every``: keep every ``record_every``-th raw camera frame for ``flock replay``
      (0: none); ``record_format``: how they are kept, ``raw`` (``camera/chunks/*.npy``, a
      copy per frame: a camera's full rate) or ``png`` (one PNG per frame, about 45 ms of a
      core each, about a quarter of the disk of a raw RG10 frame: for slow strides and small
      folders); ``flock replay`` reads either; ``video_every``: one video frame every
      ``video_every`` frames (0: none);
      ``video_scale``: video size relative to the camera; ``video_robot``: the robot whose
      panorama strip the video shows (-1: none);
    - ``window_fraction``: the share of the run (its end) whose P, M decide the phase;
    - ``ready_timeout_s``, ``ack_timeout_s``, ``stop_timeout_s``: deadlines for every worker
      to be ready, for one frame's answers (lockstep), and for the shutdown;
    - ``progress_s``: seconds between progress lines; ``kill_lost_workers``: SIGKILL a
      worker that stays silent ``kill_grace_s`` after it was noticed (it may be hung with its
      link up; once it is killed its robot is released at the world, which, as BlueZ, keeps
      a dead client's link up);
    - ``camera_nice``: scheduling niceness of the simulated camera's process (a real camera
      is hardware and takes no CPU from the loop; on a small machine a niced renderer keeps
      the loop's latency its own; lockstep results do not depend on it); ``world_nice``
      likewise for the emulated BOLTs' world (real BOLTs are hardware too);
    - ``camera_idle``, ``world_idle``: run that process under Linux's SCHED_IDLE policy
      instead (it gets a CPU only when no other process wants one, and gives it up the
      moment one wakes; a niced process finishes its slice first, which shows in the
      loop's latency tail). Either replaces the niceness; the world's from the moment every
      worker is ready (idle while they start, it could starve their connections);
    - ``loop_fifo_priority``: 0 leaves the administrator and the workers under the ordinary
      policy; 1-99 runs them under Linux's SCHED_FIFO at that priority (:mod:`shared.priority`:
      each runs until it waits, so N workers woken by one frame answer one after the other
      instead of preempting each other; needs root, CAP_SYS_NICE or ``ulimit -r``; checked
      before anything starts). Their bulk threads (video, recorder, live view) stay ordinary;
    - ``fleet``, ``source``: a fleet file (relative to this configuration's folder; or the
      fleet file's tables in this one under ``[fleet]``): the run is on that fleet's robots and host agents instead of the emulated rig (``flock run
      --fleet``), with frames from ``source`` (``daheng``, ``harvesters``, ``camera:INDEX``,
      ``video:PATH``, ``replay:DIR``, or ``world``: the emulated world drawn by the simulated
      camera). The
      fleet file decides the robots and the loop (``[loop]``, ``[link]``, the gains unless
      ``--k-att``/``--k-par`` are given); this file's ``[admin]`` is vision's, its ``[run]``
      the duration, recording, video and stop settings, its ``[health]`` the thresholds, its
      ``[live]`` (if it has one; else the fleet's) the live view. ``""``: the emulated rig, or
      a fleet whose adapters are ``relay = "world"`` (the emulated rig described as a fleet:
      docs/getting-started/emulated-rig.md).
    """

    robots: int = setting(10, lo=1, hi=36)
    k_att: float = setting(0.07, lo=-10.0, hi=10.0)
    k_par: float = setting(0.16, lo=-10.0, hi=10.0)
    duration_s: float = setting(120.0, lo=0.0, lo_open=True, hi=86400.0)
    clock: str = setting("lockstep", choices=CLOCKS)
    seed: int = setting(0, lo=0, hi=2**63 - 1)
    frame_period_s: float = setting(0.025, lo=0.005, hi=1.0)
    delay_s: float = setting(PAPER_DELAY_TU * TIME_UNIT_S, lo=0.0, hi=2.0)
    record_every: int = setting(80, lo=0, hi=1_000_000)
    record_format: str = setting("raw", choices=RECORD_FORMATS)
    video_every: int = setting(2, lo=0, hi=1_000_000)
    video_scale: float = setting(0.5, lo=0.1, hi=1.0)
    video_robot: int = setting(0, lo=-1, hi=35)
    window_fraction: float = setting(0.5, lo=0.05, hi=1.0)
    ready_timeout_s: float = setting(120.0, lo=1.0, hi=3600.0)
    ack_timeout_s: float = setting(5.0, lo=0.05, hi=600.0)
    stop_timeout_s: float = setting(10.0, lo=0.5, hi=600.0)
    progress_s: float = setting(2.0, lo=0.05, hi=3600.0)
    kill_lost_workers: bool = True
    # a worker killed by mistake (starved of CPU, not hung) loses its robot for the rest of
    # the run; a second more of rolling for a truly hung one is the lesser harm
    kill_grace_s: float = setting(1.0, lo=0.0, hi=60.0)
    camera_nice: int = setting(0, lo=0, hi=19)
    world_nice: int = setting(0, lo=0, hi=19)
    camera_idle: bool = False
    world_idle: bool = False
    loop_fifo_priority: int = setting(0, lo=0, hi=99)
    fleet: str = ""
    source: str = ""

    def __post_init__(self) -> None:
        validate(self, "run.")

    @property
    def frames(self) -> int:
        return max(1, int(round(self.duration_s / self.frame_period_s)))

    def actuation_latency_s(self, command_interval_s: float = COMMAND_INTERVAL_S) -> float:
        """What the emulated BOLTs add between a command's arrival and its effect so that the
        rig's delay is ``delay_s``: a command is replaced after one command interval, so the
        information it carries is on average half an interval older when it is replaced."""
        return max(0.0, self.delay_s - command_interval_s / 2)


@dataclass(frozen=True)
class HealthSettings:
    """When a run counts as degraded (``summary.json`` ``health``; ``flock run`` then exits
    with :data:`deploy.run.supervisor.EXIT_DEGRADED`). A run is degraded when any holds:

    - ``min_rate_fraction``: the achieved frame rate is below this share of the designed one
      (``1 / run.frame_period_s``; frames per scene second in lockstep, per wall second in
      realtime);
    - ``max_skipped_fraction``: more than this share of the world's frames were skipped
      (realtime: the pipeline was too slow for them);
    - ``min_tracked_fraction``: vision saw fewer than this share of the robot-frames;
    - ``max_robots_lost``: more than this many robots were lost and never returned (their
      worker fell silent, hung or died before the end of the run);
    - ``min_lockstep_wall_fraction``: in lockstep, frames per wall second below this share of
      the designed rate (0: never; a lockstep run slower than real time is still exact).
    """

    min_rate_fraction: float = setting(0.8, lo=0.0, hi=1.0)
    max_skipped_fraction: float = setting(0.05, lo=0.0, hi=1.0)
    min_tracked_fraction: float = setting(0.9, lo=0.0, hi=1.0)
    max_robots_lost: int = setting(0, lo=0, hi=36)
    min_lockstep_wall_fraction: float = setting(0.0, lo=0.0, hi=1.0)

    def __post_init__(self) -> None:
        validate(self, "health.")


@dataclass(frozen=True)
class RunConfig:
    """Every table of a run's configuration (see the module docstring)."""

    run: RunSettings = field(default_factory=RunSettings)
    loop: LoopSettings = field(default_factory=LoopSettings)
    world: Any = None
    admin: Any = None
    render: Any = None
    placement: Any = None
    worker: Any = None
    anchor: Any = None
    virtual: Any = None
    live: Any = None
    health: HealthSettings = field(default_factory=HealthSettings)

    def __post_init__(self) -> None:
        AdminConfig, WorkerConfig, RenderConfig, CameraPlacement, WorldConfig = _lazy_types()
        for name, cls in (
            ("world", WorldConfig),
            ("admin", AdminConfig),
            ("render", RenderConfig),
            ("placement", CameraPlacement),
            ("worker", WorkerConfig),
            ("anchor", _anchor_type()),
            ("virtual", _virtual_type()),
            ("live", _live_type()),
        ):
            if getattr(self, name) is None:
                object.__setattr__(self, name, cls())

    def to_mapping(self) -> dict[str, Any]:
        return {
            name: to_mapping(getattr(self, name))
            for name in (
                "run",
                "loop",
                "world",
                "admin",
                "render",
                "placement",
                "worker",
                "anchor",
                "virtual",
                "live",
                "health",
            )
        }

    def to_toml(self) -> str:
        return dump_toml(self.to_mapping())


RUN_TABLES = ("run", "loop", "world", "admin", "render", "placement", "worker", "anchor", "virtual", "live", "health")


def load_run_config(data: dict[str, Any]) -> RunConfig:
    """A :class:`RunConfig` from parsed TOML (unknown tables or keys raise ``ConfigError``)."""
    AdminConfig, WorkerConfig, RenderConfig, CameraPlacement, WorldConfig = _lazy_types()
    known = {
        "run": RunSettings,
        "loop": LoopSettings,
        "world": WorldConfig,
        "admin": AdminConfig,
        "render": RenderConfig,
        "placement": CameraPlacement,
        "worker": WorkerConfig,
        "anchor": _anchor_type(),
        "virtual": _virtual_type(),
        "live": _live_type(),
        "health": HealthSettings,
    }
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(
            f"unknown table [{unknown[0]}] (known: {', '.join(known)}; a fleet's: {', '.join(FLEET_ONLY)})"
        )
    worker = dict(data.get("worker", {}))
    worker.setdefault("robot", 0)
    parts = {
        name: from_mapping(cls, data[name] if name != "worker" else worker, prefix=name + ".")
        for name, cls in known.items()
        if name in data
    }
    return RunConfig(**parts)


def _fleet_path(path: str | Path | None, data: dict[str, Any], given: dict[str, Any]) -> Path | None:
    if given.get("fleet"):
        return Path(given["fleet"])
    fleet = data.get("run", {}).get("fleet")
    if not fleet:
        return None
    fleet_path = Path(str(fleet))
    return Path(path).parent / fleet_path if path is not None and not fleet_path.is_absolute() else fleet_path


# A fleet file's top-level keys. In a run's TOML they describe the run's fleet in the same
# file (one schema): [loop] and [live] are then the run's and the fleet's at once.
FLEET_KEYS = tuple(f.name for f in dataclasses.fields(Fleet) if f.name != "base")
FLEET_ONLY = tuple(k for k in FLEET_KEYS if k not in ("loop", "live"))


def _inline_fleet(path: str | Path | None, data: dict[str, Any], named: Path | None):
    """The fleet the run's TOML holds itself, or ``None``: its ``[fleet]`` table (the fleet
    file's tables under ``fleet.``), or the fleet file's tables at its top level (``[[hosts]]``,
    ``[[robots]]``, ``[administrator]``, ... beside ``[run]``; its ``[loop]`` and ``[live]``
    the fleet's). Relative paths in it are relative to the configuration's folder."""
    base = str(Path(path).parent) if path is not None else "."
    top = [k for k in FLEET_ONLY if k in data]
    table = data.get("fleet")
    if table is None and not top:
        return None
    if table is not None and top:
        raise ConfigError(f"[fleet] and {top[0]}: a run has one fleet (the [fleet] table or the fleet's tables)")
    if named is not None:
        what = "[fleet]" if table is not None else top[0]
        raise ConfigError(f"{what} and run.fleet = {str(named)!r}: a run has one fleet (the tables or the file)")
    if table is None:
        if "hosts" not in data:
            raise ConfigError(
                f"{top[0]}: a fleet file's key, but this file has no [[hosts]] (a run's TOML holds its "
                f"fleet's tables whole; the run's own tables are {', '.join(RUN_TABLES)})"
            )
        return fleet_from_mapping({k: data[k] for k in FLEET_KEYS if k in data}, base)
    try:
        return fleet_from_mapping(table, base)
    except ConfigError as exc:
        raise ConfigError(f"[fleet]: {exc}") from None


def _load_fleet(path: Path) -> Fleet:
    """The fleet file ``path`` (:func:`deploy.fleet.plan.load_fleet`); one holding a run's
    tables too is refused naming the table (it is a ``--config``: the run and its fleet)."""
    data = read_toml(path)
    run_tables = [k for k in data if k not in FLEET_KEYS and k in RUN_TABLES]
    if run_tables:
        raise ConfigError(
            f"{path}: [{run_tables[0]}] is a run's table: give this file as --config (a run and its fleet "
            "in one file), or the fleet's tables alone as --fleet"
        )
    return load_fleet(path)


def _toml(path: str | Path | None) -> dict[str, Any]:
    return {} if path is None else read_toml(path)


def configured_fleet(path: str | Path | None, overrides: dict[str, Any] | None = None) -> Fleet | None:
    """The fleet a run's configuration describes (a :class:`deploy.fleet.plan.Fleet`):
    ``overrides["fleet"]`` (the command line's, relative to the working directory), else
    ``[run] fleet`` of ``path`` (relative to its folder), else its ``[fleet]`` table or its
    top-level fleet tables; ``None``: none (the short form of the emulated rig)."""
    data = _toml(path)
    given = {k: v for k, v in (overrides or {}).items() if v is not None}
    named = _fleet_path(path, data, given)
    inline = _inline_fleet(path, data, named)
    if inline is not None:
        return inline
    return None if named is None else _load_fleet(named)


def run_fleet(path: str | Path | None, overrides: dict[str, Any] | None = None) -> Fleet | None:
    """The fleet whose host agents run the run (:func:`configured_fleet`), or ``None``: the
    emulated rig (no fleet, or a fleet whose robots are the emulated world's)."""
    fleet = configured_fleet(path, overrides)
    return None if fleet is None or fleet.on_world else fleet


def emulated_run_config(path: str | Path | None, overrides: dict[str, Any] | None = None) -> RunConfig | None:
    """The configuration of ``path`` (a fleet file, or a run's TOML naming or holding its
    fleet; ``overrides`` as :func:`read_run_config`'s) when its fleet is the emulated rig's
    (every adapter ``relay = "world"``), resolved as the short form; ``None`` when it has no
    fleet or a fleet of real robots. Campaigns and calibrations given such a fleet run on the
    emulated rig, so one file serves either rig."""
    fleet = configured_fleet(path, overrides)
    if fleet is None or not fleet.on_world:
        return None
    return read_run_config(path, overrides)


def read_run_config(path: str | Path | None, overrides: dict[str, Any] | None = None) -> RunConfig:
    """The configuration in ``path`` (TOML; ``None``: defaults), ``overrides`` applied to its
    ``[run]`` table (the command line's options), resolved: on the emulated rig by
    :func:`resolve`, on a fleet (``[run] fleet``, relative to ``path``'s folder; an override's
    ``fleet`` relative to the working directory; a ``[fleet]`` table; the fleet's tables in
    ``path`` itself) by :func:`resolve_fleet`, on a fleet of the emulated world's robots by
    :func:`resolve_emulated` (the same as the short form)."""
    data = _toml(path)
    given = {k: v for k, v in (overrides or {}).items() if v is not None}
    fleet_path = _fleet_path(path, data, given)
    fleet = _inline_fleet(path, data, fleet_path)
    own = set(data)  # the tables the run's TOML has itself
    one_file = fleet is not None and "fleet" not in data  # the fleet's tables beside the run's
    data = {k: v for k, v in data.items() if k != "fleet" and k not in FLEET_ONLY}
    if path is not None and isinstance(data.get("admin"), dict):
        data["admin"] = files_beside(data["admin"], Path(path).parent)
    written = dict(data.get("run", {}))
    if given:
        data["run"] = {**data.get("run", {}), **given}
    cfg = load_run_config(data)
    if fleet is None and fleet_path is None:
        return resolve(cfg)
    fleet = fleet if fleet is not None else _load_fleet(fleet_path)
    # in one file, [loop] and [live] are the fleet's (a relative live.token_file: its folder's)
    own_loop, own_live = ("loop" in own and not one_file), ("live" in own and not one_file)
    if fleet.on_world:
        return resolve_emulated(cfg, fleet, given, written, own_live=own_live, own_loop=own_loop)
    return resolve_fleet(cfg, fleet, given, own_live=own_live)


# [run] keys a fleet decides itself: a command-line value for them is refused, not ignored
FLEET_DECIDES = {
    "robots": "the fleet file's [[robots]]",
    "delay_s": "the rig's own (flock calibrate delay measures it)",
    "loop_fifo_priority": "the fleet's [agent] worker_fifo_priority",
}


def resolve_fleet(cfg: RunConfig, fleet, given: dict[str, Any] | None = None, own_live: bool = False) -> RunConfig:
    """The run on ``fleet`` (a :class:`deploy.fleet.plan.Fleet`): ``[run]`` takes the fleet's
    robots, realtime clock, frame period and seed, and its model's gains unless ``given`` (the
    command line's overrides) names ``k_att``/``k_par``, which then go into the fleet's model;
    ``[loop]`` is the fleet's; ``[admin]`` is vision's made to agree with the fleet
    (:func:`deploy.fleet.vision.fleet_admin_config`); ``[placement]`` is the camera's
    calibration (where the simulated camera hangs for ``source = "world"``); ``[live]`` is the
    run's when its TOML has the table (``own_live``), else the fleet's. Idempotent, so the run
    folder's ``config.toml`` reads back to what ran."""
    given = given or {}
    r = cfg.run
    for key, why in FLEET_DECIDES.items():
        if key in given:
            raise ConfigError(f"run.{key} = {given[key]!r}: on a fleet it is {why}")
    if r.clock != "realtime" and "clock" in given:
        raise ConfigError(f"run.clock = {r.clock!r}: a fleet runs in realtime")
    if not r.source:
        raise ConfigError(
            "run.source: a fleet run needs a frame source (daheng, harvesters, camera:INDEX, "
            "video:PATH, replay:DIR, world)"
        )
    rep = dataclasses.replace
    gains = {k: given[k] for k in ("k_att", "k_par") if k in given}
    model = fleet.loop.model.replace(**gains) if gains else fleet.loop.model
    loop = rep(fleet.loop, model=model)
    n = len(fleet.robots)
    run = rep(
        r,
        robots=n,
        clock="realtime",
        frame_period_s=loop.frame_period_s,
        seed=loop.seed,
        k_att=model.k_att,
        k_par=model.k_par,
        video_robot=min(r.video_robot, n - 1),
    )
    admin = fleet_admin_config(rep(fleet, loop=loop), cfg.admin)
    c = admin.calibration
    placement = CameraPlacement(metres_per_px=c.metres_per_px, origin_px=tuple(c.origin_px), y_up=c.y_up)
    live = cfg.live if own_live else fleet_live(fleet)
    return rep(cfg, run=run, loop=loop, admin=admin, placement=placement, world=rep(cfg.world, robots=n), live=live)


def fleet_live(fleet: Fleet):
    """The fleet's ``[live]`` with its token file's path made absolute (it is relative to the
    fleet file's folder)."""
    live = fleet.live
    if live.token_file and not Path(live.token_file).is_absolute():
        live = dataclasses.replace(live, token_file=str(Path(fleet.base) / live.token_file))
    return live


# [run] keys the emulated fleet decides, with where: a value written for them in [run] that
# disagrees is refused, not ignored (the command line's --seed, --k-att, --k-par still win)
EMULATED_FLEET_DECIDES = {
    "robots": "the fleet's [[robots]]",
    "frame_period_s": "loop.frame_period_s",
    "seed": "loop.seed",
    "k_att": "loop.model.k_att",
    "k_par": "loop.model.k_par",
    "loop_fifo_priority": "agent.worker_fifo_priority",
}


def check_emulated_fleet(fleet: Fleet, name_prefix: str | None = None) -> str:
    """Refuse what the emulated rig cannot be, naming the key: every host local and every
    adapter the world's relay, robots ``i`` with id and identity ``i`` named as the world
    names its BOLTs (``<prefix>000``, ``<prefix>001``, ... in the fleet's order), no known
    yaw offsets or addresses (the world draws them from the seed). The world's name prefix."""
    for i, h in enumerate(fleet.hosts):
        for j, a in enumerate(h.adapters):
            if a.relay != WORLD_RELAY:
                raise ConfigError(
                    f"hosts[{i}].adapters[{j}].relay = {a.relay!r}: a fleet's robots are all the emulated "
                    f"world's (relay = {WORLD_RELAY!r}, the emulated rig) or none"
                )
        if h.runner != "local":
            raise ConfigError(
                f"hosts[{i}].runner = {h.runner!r}: the emulated rig's hosts are this machine (runner = 'local')"
            )
    if not fleet.robots:
        raise ConfigError("robots = []: the emulated rig needs at least one robot")
    first = fleet.robots[0].name
    prefix = first[:-3] if name_prefix is None and first.endswith("000") else name_prefix
    for i, r in enumerate(fleet.robots):
        expected = f"{prefix or 'SB-E'}{i:03d}"
        if r.name != expected:
            raise ConfigError(
                f"robots[{i}].name = {r.name!r}: the emulated world names its BOLTs <prefix>000, <prefix>001, "
                f"... in the fleet's order (here {expected!r})"
            )
        for key, value in (("id", fleet.robot_id(i)), ("identity", fleet.identity_index(i))):
            if value != i:
                raise ConfigError(f"robots[{i}].{key} = {value!r}: on the emulated rig robot {i} has {key} {i}")
        if r.yaw_offset_deg is not None:
            raise ConfigError(
                f"robots[{i}].yaw_offset_deg = {r.yaw_offset_deg!r}: the emulated world draws its yaw "
                "offsets (world.yaw_offsets, from the seed); the worker measures them"
            )
        if r.address:
            raise ConfigError(f"robots[{i}].address = {r.address!r}: the emulated world gives its BOLTs' addresses")
    return prefix or "SB-E"


def resolve_emulated(
    cfg: RunConfig,
    fleet: Fleet,
    given: dict[str, Any] | None = None,
    written: dict[str, Any] | None = None,
    own_live: bool = False,
    own_loop: bool = False,
) -> RunConfig:
    """The emulated rig described as a fleet (its hosts local, its adapters the world's relay;
    :func:`check_emulated_fleet`), resolved as the short form (:func:`resolve`) would be:

    - the fleet's ``[[robots]]`` are the world's BOLTs (their number and names);
    - the fleet's ``[loop]`` is the loop: frame period, seed and gains (the command line's
      ``--seed``, ``--k-att``, ``--k-par`` win); the clock is ``[run] clock`` (lockstep by
      default: the emulated rig's);
    - ``[palette]`` the identity colours; ``[arena]`` the world's half-width and the robots'
      radius, and the anchor (``anchor_m``, when the model has one); ``[link]`` the workers'
      link settings; ``agent.worker_fifo_priority`` the loop's FIFO priority; ``[live]`` the
      live view unless the run's TOML has its own (``own_live``);
    - the fleet's administrator, security, limits and the rest of ``[agent]`` are a real
      fleet's; the emulated rig starts its own processes and keys on this machine.

    ``given``: the command line's ``[run]`` overrides; ``written``: the ``[run]`` table as the
    TOML wrote it (a value there the fleet decides otherwise is refused, naming both keys);
    ``own_loop``: the TOML has a ``[loop]`` of its own besides the fleet's (refused)."""
    given, written = given or {}, written or {}
    prefix = check_emulated_fleet(fleet, cfg.world.name_prefix if cfg.world.name_prefix != "SB-E" else None)
    if own_loop:
        raise ConfigError("[loop]: on a fleet the loop is the fleet's [loop] (a run has one)")
    for key in ("robots", "loop_fifo_priority"):
        if key in given:
            raise ConfigError(f"run.{key} = {given[key]!r}: on a fleet it is {EMULATED_FLEET_DECIDES[key]}")
    if cfg.run.source:
        raise ConfigError(
            f"run.source = {cfg.run.source!r}: the fleet's robots are the emulated world's (relay = "
            f"{WORLD_RELAY!r}), drawn by the emulated rig's own camera"
        )
    rep = dataclasses.replace
    model = fleet.loop.model
    decided = {
        "robots": len(fleet.robots),
        "frame_period_s": fleet.loop.frame_period_s,
        "seed": given.get("seed", fleet.loop.seed),
        "k_att": given.get("k_att", model.k_att),
        "k_par": given.get("k_par", model.k_par),
        "loop_fifo_priority": fleet.agent.worker_fifo_priority,
    }
    for key, where in EMULATED_FLEET_DECIDES.items():
        if key in written and key not in given and written[key] != decided[key]:
            raise ConfigError(f"run.{key} = {written[key]!r}: on a fleet it is {where} ({decided[key]!r})")
    run = rep(cfg.run, fleet="", **decided)  # resolved, the short form: what the run folder keeps
    radius = fleet.arena.radius_m
    world = rep(cfg.world, arena_half_m=fleet.arena.half_m, radius_m=radius, name_prefix=prefix)
    admin = cfg.admin
    pano = rep(admin.panorama, robot_radius_m=radius)
    if model.anchor:
        anchor_px = tuple(float(v) for v in Calibration(admin.calibration).arena_to_px([fleet.arena.anchor_m])[0])
        # the configured anchor is kept where the fleet's lands on it up to round-off, so the
        # fleet form and the short form run bit for bit the same
        if pano.anchor_px is None or max(abs(a - b) for a, b in zip(anchor_px, pano.anchor_px)) > 1e-6:
            pano = rep(pano, anchor_px=anchor_px)
    palette = rep(admin.palette, colours=tuple(tuple(c) for c in fleet.palette.colours), robots=len(fleet.robots))
    admin = rep(admin, palette=palette, panorama=pano)
    worker = cfg.worker
    if fleet.link:
        worker = rep(worker, link=from_mapping(LinkConfig, {**to_mapping(worker.link), **fleet.link}, prefix="link."))
    live = cfg.live if own_live else fleet_live(fleet)
    return resolve(rep(cfg, run=run, loop=fleet.loop, world=world, admin=admin, worker=worker, live=live))


def emulated_fleet(robots: int, world=None) -> Fleet:
    """The fleet the short form ``flock run --robots N`` stands for: one local host whose
    adapter is the emulated world's relay, robots named as the world (``world``: a
    :class:`~sim.world.config.WorldConfig`, its ``name_prefix``) names its BOLTs."""
    world = world if world is not None else WorldConfig()
    return fleet_from_mapping(
        {
            "name": "emulated",
            "administrator": {"host": "local", "address": "127.0.0.1"},
            "hosts": [
                {
                    "name": "local",
                    "address": "127.0.0.1",
                    "runner": "local",
                    "adapters": [{"name": "world0", "relay": WORLD_RELAY}],
                }
            ],
            "robots": [{"name": world.name(i)} for i in range(robots)],
        }
    )


def resolve(cfg: RunConfig) -> RunConfig:
    """Make every table agree with ``[run]``:

    - world: robots, clock, frame period, seed, the emulated BOLTs' actuation latency;
    - loop: clock, frame period, seed, the gains; a longer silence tolerance (the simulated
      camera renders in the administrator's process, 40-140 ms per frame on a loaded 2-core
      machine, during which nothing is served; in lockstep a worker that thought the
      administrator silent would hold its robot and the run would depend on timing): at least
      10 heartbeats in lockstep, 6 in realtime; the yaw calibration hold longer than the delay;
    - admin: the palette's robots, the camera size the renderer produces, the anchor disc's
      radius from the model's ``anchor_radius_a`` (the administrator draws the anchor the
      model was tuned for, in robot radii);
    - worker: the speed calibration the world uses.
    """
    r = cfg.run
    if r.source:
        raise ConfigError(
            f"run.source = {r.source!r}: a frame source needs a fleet (run.fleet or a [fleet] table; "
            "the emulated rig has its own camera)"
        )
    rep = dataclasses.replace
    world = cfg.world
    if world.physics_dt_s > r.frame_period_s or not math.isclose(
        r.frame_period_s / world.physics_dt_s, round(r.frame_period_s / world.physics_dt_s), abs_tol=1e-6
    ):
        raise ConfigError(
            f"run.frame_period_s = {r.frame_period_s!r}: must be a whole number of "
            f"world.physics_dt_s = {world.physics_dt_s!r}"
        )
    interval = cfg.worker.link.command_interval_s
    world = rep(
        world,
        robots=r.robots,
        clock=r.clock,
        frame_period_s=r.frame_period_s,
        seed=r.seed,
        dynamics=rep(
            world.dynamics,
            actuation_latency_s=r.actuation_latency_s(interval),
            min_command_interval_s=min(world.dynamics.min_command_interval_s, interval),
        ),
    )
    loop = cfg.loop
    model = loop.model.replace(k_att=r.k_att, k_par=r.k_par)
    liveness = max(loop.liveness, 10 if r.clock == "lockstep" else 6)
    loop = rep(
        loop,
        clock=r.clock,
        frame_period_s=r.frame_period_s,
        seed=r.seed,
        model=model,
        liveness=liveness,
        calibration_min_s=max(loop.calibration_min_s, r.delay_s + 0.25),
    )
    admin = cfg.admin
    sensor = cfg.render.sensor
    pano = rep(admin.panorama, anchor_radius_m=model.anchor_radius_a * admin.panorama.robot_radius_m)
    admin = rep(
        admin,
        palette=rep(admin.palette, robots=r.robots),
        panorama=pano,
        camera=rep(admin.camera, width_px=sensor.width_px, height_px=sensor.height_px),
    )
    worker = cfg.worker
    worker = rep(worker, link=rep(worker.link, max_speed_m_s=world.dynamics.max_speed_m_s))
    if r.video_robot >= r.robots:
        raise ConfigError(f"run.video_robot = {r.video_robot}: the run has robots 0..{r.robots - 1}")
    if cfg.anchor.seen_as != "channel" and admin.panorama.anchor_px is None:
        raise ConfigError(f"anchor.seen_as = {cfg.anchor.seen_as!r}: admin.panorama.anchor_px is unset (no anchor)")
    if cfg.anchor.seen_as == "individual":
        # no channel: the workers' model has no anchor term (the anchor is among the neighbours)
        loop = rep(loop, model=loop.model.replace(anchor=False))
    if cfg.anchor.motion != "static" and admin.panorama.anchor_px is None:
        raise ConfigError(
            f"anchor.motion = {cfg.anchor.motion!r}: admin.panorama.anchor_px is unset (no anchor to move)"
        )
    return RunConfig(
        run=r,
        loop=loop,
        world=world,
        admin=admin,
        render=cfg.render,
        placement=cfg.placement,
        worker=worker,
        anchor=cfg.anchor,
        virtual=cfg.virtual,
        live=cfg.live,
        health=cfg.health,
    )
