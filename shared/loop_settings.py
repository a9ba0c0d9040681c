"""Settings of the closed loop that the administrator sends every worker in its CONFIG message.

One place decides the timing rules both sides must agree on (frame period, staleness budget,
heartbeats, the enable lease) and the model every worker runs, so workers need only their own
robot's settings locally. Times in seconds (``_s``), counts as plain integers.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from shared.bolt import SPEED_M_S, TIME_UNIT_S
from shared.config import setting, validate
from shared.errors import ConfigError
from shared.model.params import ModelParams, interpretation, with_variant

CLOCKS = ("realtime", "lockstep")


def robot_model() -> ModelParams:
    """The model as the paper ran it on robots: avoidance and anchor on, and no simulated
    delay or noise (``tau = k_eta = 0``: the robots bring their own), on the project's default
    reading of the equations."""
    return with_variant(interpretation(), "anchor").replace(k_noise=0.0)


@dataclass(frozen=True)
class LoopSettings:
    """Timing and model of one closed-loop run.

    - ``frame_period_s``: nominal time between panoramas (scene time). Sets the delay line
      when ``model.delay_tu > 0`` and the default staleness budget.
    - ``stale_budget_frames``: a worker stops its robot when its newest panorama is older
      than this many frame periods (wall clock). In ``lockstep`` the world waits for the
      loop, so the budget is ``max(stale_budget_frames * frame_period_s, lockstep_budget_s)``.
    - ``heartbeat_ivl_s`` x ``liveness``: how long either side tolerates silence from the
      other (a peer is lost after ``liveness`` missed heartbeats).
    - ``enable_ivl_s``, ``enable_lease_s``: the administrator renews every worker's permission
      to drive every ``enable_ivl_s``; a permission lapses ``enable_lease_s`` after it was sent.
    - ``speed_m_s``: the cruise speed U every robot is driven at.
    - ``seed``: seeds each worker's heading-noise generator (with its robot id), used only when
      ``model.k_noise > 0`` (the paper sets it to 0 on robots).
    - ``calibration_min_s``: a worker measuring its robot's yaw offset holds it at BOLT
      heading 0 at least this long (scene time) before it trusts the heading it sees; it must
      exceed the rig's dead time from command to motion, or the robot is measured before it
      has started to turn (``flock run`` sets it from the emulated delay).
    - ``max_clock_skew_s``: a worker refuses a panorama whose capture stamp (on its own
      clock, through its offset estimate) is later than the panorama's arrival by more than
      this: the residue of the offset estimate is microseconds on one host and the transit
      jitter of the control plane across hosts, far below it; a stamp beyond it is a broken
      clock or a forged frame, and acting on it would defeat the stale rule.
    - ``model``: default :func:`robot_model`.
    """

    clock: str = setting("realtime", choices=CLOCKS)
    frame_period_s: float = setting(0.025, lo=1e-4, hi=10.0)
    stale_budget_frames: float = setting(4.0, lo=1.0, hi=1e4)
    lockstep_budget_s: float = setting(2.0, lo=0.01, hi=600.0)
    heartbeat_ivl_s: float = setting(0.05, lo=0.005, hi=10.0)
    liveness: int = setting(4, lo=2, hi=100)
    enable_ivl_s: float = setting(0.1, lo=0.005, hi=10.0)
    enable_lease_s: float = setting(0.4, lo=0.01, hi=60.0)
    telemetry_ivl_s: float = setting(1.0, lo=0.05, hi=600.0)
    speed_m_s: float = setting(SPEED_M_S, lo=0.0, hi=2.0)
    seed: int = setting(0, lo=0, hi=2**63 - 1)
    calibration_min_s: float = setting(0.25, lo=0.0, hi=60.0)
    max_clock_skew_s: float = setting(0.01, lo=0.0, hi=10.0)
    model: ModelParams = field(default_factory=robot_model)

    def __post_init__(self) -> None:
        validate(self)
        if self.enable_lease_s <= self.enable_ivl_s:
            raise ConfigError(
                f"enable_lease_s = {self.enable_lease_s!r}: must exceed enable_ivl_s = "
                f"{self.enable_ivl_s!r} or every lease lapses before it is renewed"
            )
        if self.model.matching == "exact":
            raise ConfigError(
                "model.matching = 'exact': the exact optic flow needs the simulated kinematics, which a "
                "robot does not have (a simulator option): use 'paper' or 'gated'"
            )
        if self.model.delay_tu > 0:
            self.model.delay_steps(self.frame_period_s / TIME_UNIT_S)

    @property
    def stale_budget_s(self) -> float:
        budget = self.stale_budget_frames * self.frame_period_s
        return max(budget, self.lockstep_budget_s) if self.clock == "lockstep" else budget

    @property
    def silence_s(self) -> float:
        """How long a peer may stay silent before it is treated as lost."""
        return self.heartbeat_ivl_s * self.liveness
