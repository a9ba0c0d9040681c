"""A fleet file: robots spread over Bluetooth adapters and hosts, and the plan that places them.

The fleet file (TOML) is the one description of a lab's fleet: where the administrator is,
which hosts carry which Bluetooth adapters, which robots exist (Bluetooth name, identity
pattern, yaw offset), where the keys live, the loop's model and arena settings, and the
administrator's live view (``[live]``: :class:`administrator.live.LiveSettings`). It loads
into frozen dataclasses; an unknown key or a bad value raises ConfigError naming the key
(``hosts[2].adapters[0].capacity``) and the value. ``docs/getting-started/real-fleet.md`` is the reference.

Planning (:func:`plan`) follows the paper's practice: a Bluetooth controller holds at most
seven links (an adapter's ``capacity``, at most 7); in practice at most six per adapter
(``limits.per_adapter``) and five in all on the camera host (``limits.camera_host``), the
machine that also runs the camera and the administrator. Robots pinned to a host or adapter
go there; the others fill the adapter with the most room left, so connects (one at a time per
adapter) and radio load spread evenly. An impossible plan raises :class:`PlanError` naming the
host or adapter that overflows.
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from administrator.live import LiveSettings
from pyrobot.link import LinkConfig
from shared.bolt import RADIUS_M, IdentityPattern, identity_pattern
from shared.config import dump_toml, from_mapping, setting, to_mapping, validate
from shared.curve import require_loopback
from shared.errors import ConfigError
from shared.loop_settings import LoopSettings
from shared.palette import DEFAULT_COLOURS, PaletteConfig, with_palette_file

MAX_LINKS = 7  # a Linux Bluetooth controller: at most seven links per interface (the paper)
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
_BT_NAME = re.compile(r"[A-Za-z0-9 _.:-]{1,64}")
WORLD_RELAY = "world"  # an adapter's relay on the emulated rig: the world flock run starts
_RELAY = re.compile(r"tcp://([A-Za-z0-9_.:-]+|\[[0-9a-fA-F:]+\]):(\d{1,5})")


class PlanError(ConfigError):
    """The robots do not fit the hosts and adapters; the message names what overflows."""


def _name(key: str, value: str) -> None:
    if not _NAME.fullmatch(value):
        raise ConfigError(
            f"{key} = {value!r}: expected 1..64 letters, digits and _.- (starting with a letter or digit)"
        )


@dataclass(frozen=True)
class AdapterSpec:
    """One Bluetooth adapter of a host. ``name``: ``hci0``, ``hci1``, ...; ``capacity``: links
    its controller holds (at most 7); ``max_robots``: this adapter's planning limit instead of
    ``limits.per_adapter``; ``relay``: ``tcp://HOST:PORT`` when the adapter sits behind
    spherov2's TCP relay (its ``tcp_server`` on the host with the dongle) or is the simulated
    world's emulated radio at a known address; ``"world"``: the relay of the emulated world
    ``flock run`` starts itself (the emulated rig: every adapter of the fleet says so, every
    host is local); empty: bleak on this adapter, on this host."""

    name: str = "hci0"
    capacity: int = setting(MAX_LINKS, lo=1, hi=MAX_LINKS)
    max_robots: int | None = None
    relay: str = ""

    def __post_init__(self) -> None:
        validate(self)
        _name("name", self.name)
        if self.max_robots is not None and not 0 <= self.max_robots <= MAX_LINKS:
            raise ConfigError(f"max_robots = {self.max_robots!r}: must be 0..{MAX_LINKS}")
        if self.relay and self.relay != WORLD_RELAY:
            m = _RELAY.fullmatch(self.relay)
            if not m or not 1 <= int(m.group(2)) <= 65535:
                raise ConfigError(f"relay = {self.relay!r}: expected tcp://HOST:PORT")

    def relay_host_port(self) -> tuple[str, int]:
        if self.relay == WORLD_RELAY:
            raise ConfigError(
                f"relay = {WORLD_RELAY!r}: the emulated world's relay, which only flock run's emulated rig "
                "starts (its address is chosen then); a host agent needs tcp://HOST:PORT"
            )
        m = _RELAY.fullmatch(self.relay)
        assert m is not None  # checked in __post_init__
        return m.group(1).strip("[]"), int(m.group(2))


RUNNERS = ("ssh", "local")


@dataclass(frozen=True)
class HostSpec:
    """A machine that runs workers. ``address``: where ``flock deploy`` reaches it over SSH
    (``ssh_user``, ``ssh_port``; ``runner = "local"`` runs the commands on this machine
    instead); ``python``: the interpreter with visflock installed there; ``state_dir``: where
    the fleet file, this host's keys, worker configurations, the status file and logs go.
    ``max_robots``: a limit on the host's total (the camera host's default is
    ``limits.camera_host``). ``ssh_options``: extra OpenSSH arguments (``-i``, ``-o ...``);
    ``launcher``: ``process`` (a detached process whose pid the status file records) or
    ``systemd`` (the units in ``deploy/systemd``, restart on failure and watchdog)."""

    name: str = ""
    address: str = ""
    adapters: tuple[AdapterSpec, ...] = (AdapterSpec(),)
    ssh_user: str = ""
    ssh_port: int = setting(22, lo=1, hi=65535)
    runner: str = setting("ssh", choices=RUNNERS)
    python: str = "python3"
    state_dir: str = "/var/lib/visflock"
    max_robots: int | None = None
    ssh_options: tuple[str, ...] = ()
    launcher: str = setting("process", choices=("process", "systemd"))

    def __post_init__(self) -> None:
        validate(self)
        _name("name", self.name)
        if not self.address:
            raise ConfigError(f"address = {self.address!r}: every host needs an address")
        if not self.adapters:
            raise ConfigError("adapters = []: a host needs at least one Bluetooth adapter")
        seen = set()
        for i, a in enumerate(self.adapters):
            if a.name in seen:
                raise ConfigError(f"adapters[{i}].name = {a.name!r}: listed twice")
            seen.add(a.name)
        if self.max_robots is not None and self.max_robots < 0:
            raise ConfigError(f"max_robots = {self.max_robots!r}: must be >= 0")

    def adapter(self, name: str) -> AdapterSpec | None:
        return next((a for a in self.adapters if a.name == name), None)


@dataclass(frozen=True)
class RobotSpec:
    """One robot. ``name``: its Bluetooth name (``SB-1A2B``); ``id``: its robot id (panorama
    topic, key name ``robot-<id>``), default its position in the file; ``identity``: index of
    its pattern in the palette (default ``id``); ``yaw_offset_deg``: known yaw offset, else the
    worker measures it; ``address``: its Bluetooth address (skips the scan); ``host`` and
    ``adapter``: pin it."""

    name: str = ""
    id: int | None = None
    identity: int | None = None
    yaw_offset_deg: float | None = None
    address: str = ""
    host: str = ""
    adapter: str = ""

    def __post_init__(self) -> None:
        if not _BT_NAME.fullmatch(self.name):
            raise ConfigError(f"name = {self.name!r}: expected the robot's Bluetooth name (SB-XXXX)")
        for key in ("id", "identity"):
            v = getattr(self, key)
            if v is not None and not 0 <= v <= 65535:
                raise ConfigError(f"{key} = {v!r}: must be 0..65535")
        if self.yaw_offset_deg is not None and not -360.0 <= self.yaw_offset_deg <= 360.0:
            raise ConfigError(f"yaw_offset_deg = {self.yaw_offset_deg!r}: must be -360..360")
        if self.adapter and not self.host:
            raise ConfigError(f"adapter = {self.adapter!r}: pinning an adapter needs host too")


@dataclass(frozen=True)
class AdministratorSpec:
    """The administrator: the fleet ``host`` it runs on (the camera machine), the
    ``address`` workers reach it at, its two ports, and what it binds (default ``address``).
    ``command``: the ``flock`` arguments ``flock deploy up`` starts it with (``{fleet}``,
    ``{keys}`` and ``{state}`` are replaced by the paths on that host); empty: ``deploy up``
    starts the host agents only and the administrator is started by hand or by its unit."""

    host: str = ""
    address: str = ""
    control_port: int = setting(5560, lo=1, hi=65535)
    data_port: int = setting(5561, lo=1, hi=65535)
    bind: str = ""
    command: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        validate(self)
        _name("host", self.host)
        if not self.address:
            raise ConfigError(f"address = {self.address!r}: workers need the administrator's address")
        if self.control_port == self.data_port:
            raise ConfigError(f"data_port = {self.data_port!r}: must differ from control_port")

    def _ep(self, host: str, port: int) -> str:
        return f"tcp://[{host}]:{port}" if ":" in host else f"tcp://{host}:{port}"

    @property
    def control(self) -> str:
        return self._ep(self.address, self.control_port)

    @property
    def data(self) -> str:
        return self._ep(self.address, self.data_port)

    @property
    def bind_control(self) -> str:
        return self._ep(self.bind or self.address, self.control_port)

    @property
    def bind_data(self) -> str:
        return self._ep(self.bind or self.address, self.data_port)


@dataclass(frozen=True)
class SecuritySpec:
    """``mode``: ``curve`` (the default: every link encrypted, every worker key checked) or
    ``plain`` (only when asked for, and only if every endpoint is loopback); ``keys``: the
    key directory (relative to the fleet file)."""

    mode: str = setting("curve", choices=("curve", "plain"))
    keys: str = "keys"


@dataclass(frozen=True)
class LimitsSpec:
    """Planning limits (the paper's practice): robots per adapter, and in all on the camera
    host."""

    per_adapter: int = setting(6, lo=1, hi=MAX_LINKS)
    camera_host: int = setting(5, lo=0, hi=1000)


@dataclass(frozen=True)
class AgentSpec:
    """The host agent (:mod:`deploy.fleet.host`). ``watchdog_s``: a worker whose loop has not fed
    its watchdog for this long is hung and is killed (and its robot disconnected);
    ``restart_*``: exponential restart backoff, reset after ``stable_s`` of running;
    ``start_timeout_s``: how long a new worker may take to connect its robot before its
    watchdog starts counting; ``health_ivl_s``: how often the agent reports to the
    administrator; ``worker_fifo_priority``: 1-99 runs each worker's loop under SCHED_FIFO
    (``[worker] fifo_priority``; the host unit allows it up to 50 without root), 0 not;
    ``disconnect_timeout_s``: deadline of the BlueZ-level disconnect of a dead worker's robot."""

    watchdog_s: float = setting(0.25, lo=0.05, hi=60.0)
    restart_initial_s: float = setting(0.2, lo=0.0, hi=60.0)
    restart_max_s: float = setting(10.0, lo=0.0, hi=3600.0)
    stable_s: float = setting(10.0, lo=0.0, hi=3600.0)
    start_timeout_s: float = setting(90.0, lo=1.0, hi=3600.0)
    health_ivl_s: float = setting(0.5, lo=0.05, hi=60.0)
    stop_timeout_s: float = setting(5.0, lo=0.1, hi=120.0)
    worker_fifo_priority: int = setting(0, lo=0, hi=99)
    disconnect_timeout_s: float = setting(3.0, lo=0.1, hi=60.0)

    def __post_init__(self) -> None:
        validate(self, "agent.")


@dataclass(frozen=True)
class ArenaSpec:
    """The arena as the administrator sees it: ``half_m`` half-width (m), the anchor's centre
    (m) and the robots' radius (m)."""

    half_m: float = setting(1.35, lo=0.05, hi=100.0)
    anchor_m: tuple[float, float] = (0.0, 0.0)
    radius_m: float = setting(RADIUS_M, lo=0.001, hi=1.0)


@dataclass(frozen=True)
class PaletteSpec:
    """The identity colours (LED commands 0..255), numbered by :class:`shared.palette.PaletteConfig`
    (the rule vision, the simulated camera and the workers share), so ``C`` colours name ``C*C``
    robots under one camera. Default: the project's six colours (36 robots)."""

    colours: tuple[tuple[int, int, int], ...] = DEFAULT_COLOURS
    file: str = setting(
        "", doc="a palette file (flock calibrate colours --choose; relative to the fleet file): the colours from it"
    )

    def __post_init__(self) -> None:
        self.config  # noqa: B018 -- validates colours (range, saturation, hue separation) with the palette's rule

    @property
    def config(self) -> PaletteConfig:
        """The palette with every pattern in play."""
        return PaletteConfig(colours=tuple(tuple(c) for c in self.colours), robots=len(self.colours) ** 2)

    @property
    def size(self) -> int:
        return len(self.colours) ** 2


# Link settings a fleet may set for every robot (the rest is per robot or per adapter).
LINK_KEYS = (
    "scan_timeout_s",
    "connect_timeout_s",
    "lock_timeout_s",
    "ack_timeout_s",
    "max_ack_timeouts",
    "backoff_initial_s",
    "backoff_max_s",
    "command_interval_s",
    "close_timeout_s",
    "max_speed_m_s",
)


@dataclass(frozen=True)
class Fleet:
    """A whole fleet (see the module docstring). ``base``: the directory relative paths
    (``security.keys``) are read from, normally the fleet file's."""

    name: str = "fleet"
    administrator: AdministratorSpec = field(default_factory=AdministratorSpec)
    hosts: tuple[HostSpec, ...] = ()
    robots: tuple[RobotSpec, ...] = ()
    security: SecuritySpec = field(default_factory=SecuritySpec)
    limits: LimitsSpec = field(default_factory=LimitsSpec)
    agent: AgentSpec = field(default_factory=AgentSpec)
    arena: ArenaSpec = field(default_factory=ArenaSpec)
    palette: PaletteSpec = field(default_factory=PaletteSpec)
    loop: LoopSettings = field(default_factory=LoopSettings)
    live: LiveSettings = field(default_factory=LiveSettings)
    link: dict = field(default_factory=dict)
    base: str = "."

    def __post_init__(self) -> None:
        _name("name", self.name)
        if not self.hosts:
            raise ConfigError("hosts = []: a fleet needs at least one host")
        hosts = {}
        for i, h in enumerate(self.hosts):
            if h.name in hosts:
                raise ConfigError(f"hosts[{i}].name = {h.name!r}: two hosts with one name")
            hosts[h.name] = h
        if self.administrator.host not in hosts:
            raise ConfigError(
                f"administrator.host = {self.administrator.host!r}: not one of the hosts ({', '.join(hosts)})"
            )
        ids, names, identities = {}, {}, {}
        for i, r in enumerate(self.robots):
            rid = self.robot_id(i)
            if rid in ids:
                raise ConfigError(f"robots[{i}].id = {rid!r}: robot {self.robots[ids[rid]].name!r} has it too")
            ids[rid] = i
            if r.name in names:
                raise ConfigError(f"robots[{i}].name = {r.name!r}: listed twice")
            names[r.name] = i
            ident = self.identity_index(i)
            if ident >= self.palette.size:
                raise ConfigError(
                    f"robots[{i}].identity = {ident!r}: the palette has {self.palette.size} patterns "
                    f"({len(self.palette.colours)} colours); add colours under [palette]"
                )
            if ident in identities:
                other = self.robots[identities[ident]].name
                raise ConfigError(
                    f"robots[{i}].identity = {ident!r}: robot {other!r} shows the same pattern, so the "
                    "camera could not tell them apart"
                )
            identities[ident] = i
            if r.host and r.host not in hosts:
                raise ConfigError(f"robots[{i}].host = {r.host!r}: no such host")
            if r.adapter and hosts[r.host].adapter(r.adapter) is None:
                raise ConfigError(f"robots[{i}].adapter = {r.adapter!r}: host {r.host!r} has no such adapter")
        unknown = sorted(set(self.link) - set(LINK_KEYS))
        if unknown:
            raise ConfigError(f"unknown key link.{unknown[0]} (known: {', '.join(LINK_KEYS)})")
        self.link_config(0, "hci0", "")  # validates the [link] values now, not on a host later
        if self.security.mode == "plain":
            eps = [
                self.administrator.control,
                self.administrator.data,
                self.administrator.bind_control,
                self.administrator.bind_data,
            ]
            try:
                require_loopback(eps, "security.mode = 'plain'")
            except ConfigError as exc:
                raise ConfigError(
                    f"{exc} (plain ZeroMQ between hosts would let anyone on the network drive robots)"
                ) from None

    # -- derived ------------------------------------------------------------------------------

    def robot_id(self, index: int) -> int:
        r = self.robots[index]
        return index if r.id is None else r.id

    def identity_index(self, index: int) -> int:
        r = self.robots[index]
        return self.robot_id(index) if r.identity is None else r.identity

    @property
    def identity_indices(self) -> list[int]:
        """Each robot's pattern index in the palette, in the file's order (how vision knows it)."""
        return [self.identity_index(i) for i in range(len(self.robots))]

    def identity(self, index: int) -> IdentityPattern:
        return identity_pattern(self.identity_index(index), self.palette.config)

    def host(self, name: str) -> HostSpec:
        for h in self.hosts:
            if h.name == name:
                return h
        raise ConfigError(f"host {name!r}: not in fleet {self.name!r} (hosts: {', '.join(h.name for h in self.hosts)})")

    def by_id(self, robot_id: int) -> tuple[int, RobotSpec]:
        for i, r in enumerate(self.robots):
            if self.robot_id(i) == robot_id:
                return i, r
        raise ConfigError(f"robot {robot_id}: not in fleet {self.name!r}")

    @property
    def robot_ids(self) -> list[int]:
        return [self.robot_id(i) for i in range(len(self.robots))]

    @property
    def keys_dir(self) -> Path:
        p = Path(self.security.keys)
        return p if p.is_absolute() else Path(self.base) / p

    @property
    def on_world(self) -> bool:
        """Whether the robots are the emulated world's (an adapter's ``relay`` is ``"world"``):
        the fleet is the emulated rig's (:func:`deploy.run.config.resolve_emulated`)."""
        return any(a.relay == WORLD_RELAY for h in self.hosts for a in h.adapters)

    @property
    def curve(self) -> bool:
        return self.security.mode == "curve"

    def link_config(self, index: int, adapter: str, relay: str, host: str = ""):
        """The robot link of robot ``index`` on ``adapter`` (relayed when ``relay``)."""
        data: dict[str, Any] = dict(self.link)
        if self.robots:
            r = self.robots[index]
            data.update(name=r.name, address=r.address, identity=to_mapping(self.identity(index)))
        if relay:
            h, p = AdapterSpec(name="x", relay=relay).relay_host_port()
            data.update(transport="tcp", tcp_host=h, tcp_port=p, bt_adapter=f"{host}-{adapter}" if host else adapter)
        else:
            data.update(transport="bleak", bt_adapter=adapter)
        return from_mapping(LinkConfig, data, prefix="link.")


def load_fleet(path: str | Path) -> Fleet:
    """Read a fleet file; relative paths in it are relative to its directory."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such fleet file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: unreadable ({exc})") from None
    return parse_fleet(text, base=str(path.resolve().parent))


def parse_fleet(text: str, base: str = ".") -> Fleet:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"fleet file: not valid TOML ({exc})") from None
    return fleet_from_mapping(data, base)


def fleet_from_mapping(data: Mapping[str, Any], base: str = ".") -> Fleet:
    if not isinstance(data, Mapping):
        raise ConfigError(f"fleet: expected a table, got {data!r:.60}")
    if "base" in data:
        raise ConfigError("unknown key base (the fleet's directory is where its file is)")
    link = data.get("link", {})
    if not isinstance(link, Mapping):
        raise ConfigError(f"link: expected a table, got {link!r:.60}")
    palette = data.get("palette")
    if isinstance(palette, Mapping):
        data = {**data, "palette": with_palette_file(dict(palette), base, "palette")}
    return from_mapping(Fleet, {**data, "link": dict(link), "base": base})


def fleet_to_mapping(fleet: Fleet) -> dict[str, Any]:
    """The fleet as TOML-writable data (what :func:`fleet_from_mapping` reads back)."""
    out = to_mapping(fleet)
    out.pop("base", None)
    out["link"] = dict(fleet.link)
    return out


def dump_fleet(fleet: Fleet) -> str:
    return dump_toml(fleet_to_mapping(fleet))


# ---------------------------------------------------------------------------------------------
# Planning


@dataclass(frozen=True)
class Placement:
    robot: int  # robot id
    index: int  # position in the fleet file
    name: str
    host: str
    adapter: str
    relay: str


@dataclass(frozen=True)
class Plan:
    placements: tuple[Placement, ...]
    limits: dict[str, dict[str, int]]  # host -> adapter -> planning limit
    host_limits: dict[str, int | None]

    def on_host(self, host: str) -> list[Placement]:
        return [p for p in self.placements if p.host == host]

    def on_adapter(self, host: str, adapter: str) -> list[Placement]:
        return [p for p in self.placements if p.host == host and p.adapter == adapter]

    def to_json(self) -> dict:
        hosts = {}
        for h, adapters in self.limits.items():
            hosts[h] = {
                "limit": self.host_limits[h],
                "robots": len(self.on_host(h)),
                "adapters": {
                    a: {"limit": lim, "robots": [p.name for p in self.on_adapter(h, a)]} for a, lim in adapters.items()
                },
            }
        return {"robots": [dataclasses.asdict(p) for p in self.placements], "hosts": hosts}


def plan(fleet: Fleet, per_adapter: int | None = None, camera_host: int | None = None) -> Plan:
    """Place every robot on a host and adapter (see the module docstring); ``per_adapter`` and
    ``camera_host`` override the fleet's limits. Raises PlanError naming what overflows."""
    per = fleet.limits.per_adapter if per_adapter is None else per_adapter
    cam = fleet.limits.camera_host if camera_host is None else camera_host
    if not 1 <= per <= MAX_LINKS:
        raise PlanError(f"per_adapter = {per!r}: must be 1..{MAX_LINKS}")
    if cam < 0:
        raise PlanError(f"camera_host = {cam!r}: must be >= 0")
    limits: dict[str, dict[str, int]] = {}
    host_limits: dict[str, int | None] = {}
    for h in fleet.hosts:
        limits[h.name] = {a.name: min(a.capacity, per if a.max_robots is None else a.max_robots) for a in h.adapters}
        host_limit = h.max_robots
        if h.name == fleet.administrator.host:
            host_limit = cam if host_limit is None else min(host_limit, cam)
        host_limits[h.name] = host_limit
    load = {h: {a: 0 for a in ad} for h, ad in limits.items()}
    chosen: dict[int, tuple[str, str]] = {}

    def host_room(h: str) -> int:
        lim = host_limits[h]
        used = sum(load[h].values())
        return 10**9 if lim is None else lim - used

    def describe(h: str) -> str:
        parts = [f"{a} {load[h][a]}/{lim}" for a, lim in limits[h].items()]
        lim = host_limits[h]
        tail = (
            f", host limit {lim}" + (" (camera host)" if h == fleet.administrator.host else "")
            if lim is not None
            else ""
        )
        return f"{h} [{', '.join(parts)}{tail}]"

    # Pinned robots first (adapter pins, then host pins), so free robots never take their place.
    order = sorted(
        range(len(fleet.robots)), key=lambda i: (0 if fleet.robots[i].adapter else 1 if fleet.robots[i].host else 2, i)
    )
    for i in order:
        r = fleet.robots[i]
        if r.adapter:
            h, a = r.host, r.adapter
            if load[h][a] >= limits[h][a]:
                raise PlanError(
                    f"robot {r.name!r} is pinned to {h}/{a}, which is full: adapter {a} on host {h} "
                    f"takes at most {limits[h][a]} robots"
                )
            if host_room(h) <= 0:
                raise PlanError(
                    f"robot {r.name!r} is pinned to host {h}, which is full: host {h} takes at most "
                    f"{host_limits[h]} robots"
                )
        else:
            candidates = [r.host] if r.host else [h.name for h in fleet.hosts]
            best = None
            for h in candidates:
                if host_room(h) <= 0:
                    continue
                for a, lim in limits[h].items():
                    # Room on the adapter, capped by the host's own limit: the camera host
                    # (five in all) fills last, adapters on other hosts evenly.
                    room = min(lim - load[h][a], host_room(h))
                    if room > 0 and (best is None or room > best[0]):
                        best = (room, h, a)
            if best is None:
                where = (
                    f"host {r.host}: " + describe(r.host)
                    if r.host
                    else "every adapter is full: " + "; ".join(describe(h.name) for h in fleet.hosts)
                )
                total = sum(
                    min(sum(ad.values()), host_limits[h] if host_limits[h] is not None else 10**9)
                    for h, ad in limits.items()
                )
                raise PlanError(
                    f"robot {r.name!r} does not fit ({len(fleet.robots)} robots, room for {total}); {where}"
                )
            _, h, a = best
        load[h][a] += 1
        chosen[i] = (h, a)
    placements = []
    for i in range(len(fleet.robots)):
        h, a = chosen[i]
        adapter = fleet.host(h).adapter(a)
        placements.append(Placement(fleet.robot_id(i), i, fleet.robots[i].name, h, a, adapter.relay if adapter else ""))
    return Plan(tuple(placements), limits, host_limits)


def format_plan(fleet: Fleet, p: Plan) -> str:
    lines = [
        f"fleet {fleet.name}: {len(p.placements)} robots on {len(fleet.hosts)} hosts "
        f"(administrator on {fleet.administrator.host})"
    ]
    for h in fleet.hosts:
        on = p.on_host(h.name)
        lim = p.host_limits[h.name]
        lines.append(f"{h.name} ({h.address}): {len(on)} robots" + (f", limit {lim}" if lim is not None else ""))
        for a in h.adapters:
            names = [f"{x.name} (#{x.robot})" for x in p.on_adapter(h.name, a.name)]
            lim_a = p.limits[h.name][a.name]
            via = f" via {a.relay}" if a.relay else ""
            lines.append(f"  {a.name}{via}: {len(names)}/{lim_a}  " + ", ".join(names))
    return "\n".join(lines)
