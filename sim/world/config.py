"""Settings of the simulated world: arena, emulated BOLTs, their dynamics, clock and endpoints.

World units are SI (metres, seconds); the model's units (``a``, ``a/U``) appear only where
the administrator turns poses into panoramas.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from shared.bolt import COMMAND_INTERVAL_S, RADIUS_M
from shared.config import setting, validate
from shared.errors import ConfigError

CLOCKS = ("realtime", "lockstep")


@dataclass(frozen=True)
class BoltPower:
    """Sleep and battery of an emulated BOLT (estimates, not measurements; world time).

    A BOLT that received no command for ``sleep_after_idle_s`` sleeps (0: never): it sends
    will-sleep (19/25) ``will_sleep_notice_s`` before, did-sleep (19/26) when it sleeps, stops,
    darkens its LEDs and matrix and answers every command but power and ping with ``target
    unavailable`` until woken (19/13); for ``wake_ready_s`` after a wake its secondary processor
    (drive, matrix) still answers ``target unavailable``. Its battery starts at
    ``battery_start_v`` and drains ``battery_drain_v_h`` volts per hour; voltage state (19/23) is
    low below ``battery_low_v`` and critical below ``battery_critical_v``.
    """

    sleep_after_idle_s: float = setting(300.0, lo=0.0, hi=86400.0, doc="idle time before sleeping; 0 = never")
    will_sleep_notice_s: float = setting(10.0, lo=0.0, hi=3600.0)
    wake_ready_s: float = setting(0.2, lo=0.0, hi=10.0, doc="secondary processor not ready after a wake")
    battery_start_v: float = setting(4.1, lo=2.5, hi=5.0)
    battery_drain_v_h: float = setting(0.2, lo=0.0, hi=100000.0)
    battery_low_v: float = setting(3.6, lo=2.5, hi=5.0)
    battery_critical_v: float = setting(3.4, lo=2.5, hi=5.0)

    def __post_init__(self) -> None:
        validate(self, "world.dynamics.power.")
        if not self.battery_critical_v < self.battery_low_v:
            raise ConfigError(
                f"world.dynamics.power.battery_critical_v = {self.battery_critical_v!r}: must be "
                f"below battery_low_v = {self.battery_low_v!r}"
            )
        if self.sleep_after_idle_s and self.will_sleep_notice_s >= self.sleep_after_idle_s:
            raise ConfigError(
                f"world.dynamics.power.will_sleep_notice_s = {self.will_sleep_notice_s!r}: must be "
                f"shorter than sleep_after_idle_s = {self.sleep_after_idle_s!r}"
            )


@dataclass(frozen=True)
class BoltDynamics:
    """How an emulated BOLT moves and answers (figures are estimates, not measurements: see
    docs/explanations/closed-loop.md). ``max_speed_m_s`` must match the workers' ``link.max_speed_m_s``."""

    slew_rate_deg_s: float = setting(360.0, lo=1.0, hi=10000.0, doc="fastest turn toward the commanded heading")
    speed_tau_s: float = setting(0.25, lo=0.0, hi=10.0, doc="time constant of the speed controller")
    max_speed_m_s: float = setting(2.0, lo=0.01, hi=10.0, doc="ground speed at speed byte 255")
    actuation_latency_s: float = setting(0.03, lo=0.0, hi=2.0, doc="command arrival to effect (world time)")
    ack_latency_s: float = setting(0.01, lo=0.0, hi=2.0, doc="delay of each answer (realtime clock only)")
    min_command_interval_s: float = setting(COMMAND_INTERVAL_S, lo=0.0, hi=1.0)
    stop_on_disconnect: bool = setting(True, doc="a BOLT whose link drops stops at once")
    require_unlock: bool = setting(True, doc="ignore commands until the unlock handshake")
    power: BoltPower = field(default_factory=BoltPower)

    def __post_init__(self) -> None:
        validate(self, "world.dynamics.")


@dataclass(frozen=True)
class WorldConfig:
    """The world: ``robots`` BOLTs named ``<name_prefix><index:03d>`` (addresses
    ``EM:00:00:00:<hi>:<lo>``) in a square arena of half-width ``arena_half_m`` centred on the
    origin (the anchor's default place), started in a disc of ``init_disc_radius_m`` with at
    least ``init_min_separation_m`` between centres, headings uniform, yaw offsets uniform
    (``yaw_offsets = "random"``) or zero, all from ``seed``.

    ``clock``: ``realtime`` free-runs; ``lockstep`` advances ``frame_period_s`` per ``step``
    request only. Physics runs at ``physics_dt_s``, which must divide the frame period.
    Port/endpoint 0/``*`` means "pick a free one" (the world reports what it bound).
    """

    robots: int = setting(10, lo=1, hi=1000)
    clock: str = setting("realtime", choices=CLOCKS)
    frame_period_s: float = setting(0.025, lo=1e-3, hi=10.0)
    physics_dt_s: float = setting(0.005, lo=1e-4, hi=0.1)
    arena_half_m: float = setting(1.35, lo=0.1, hi=100.0)
    radius_m: float = setting(RADIUS_M, lo=0.001, hi=1.0)
    init_disc_radius_m: float = setting(6 * RADIUS_M, lo=0.0, hi=100.0)
    init_min_separation_m: float = setting(2.5 * RADIUS_M, lo=0.0, hi=10.0)
    yaw_offsets: str = setting("random", choices=("random", "zero"))
    seed: int = setting(0, lo=0, hi=2**63 - 1)
    name_prefix: str = "SB-E"
    tcp_host: str = "127.0.0.1"
    tcp_port: int = setting(0, lo=0, hi=65535)
    control: str = "tcp://127.0.0.1:*"
    poses: str = "tcp://127.0.0.1:*"
    dynamics: BoltDynamics = field(default_factory=BoltDynamics)

    def __post_init__(self) -> None:
        validate(self, "world.")
        substeps = self.frame_period_s / self.physics_dt_s
        if abs(substeps - round(substeps)) > 1e-6:
            raise ConfigError(
                f"world.physics_dt_s = {self.physics_dt_s!r}: must divide frame_period_s = {self.frame_period_s!r}"
            )
        if self.init_disc_radius_m + self.radius_m > self.arena_half_m:
            raise ConfigError(
                f"world.init_disc_radius_m = {self.init_disc_radius_m!r}: the start disc "
                f"leaves the arena (half-width {self.arena_half_m!r})"
            )

    @property
    def substeps(self) -> int:
        return int(round(self.frame_period_s / self.physics_dt_s))

    def name(self, i: int) -> str:
        return f"{self.name_prefix}{i:03d}"

    def address(self, i: int) -> str:
        return f"EM:00:00:00:{(i >> 8) & 0xFF:02X}:{i & 0xFF:02X}"
