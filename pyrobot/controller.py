"""One robot's controller: panoramas in, a BOLT drive command out. Pure (no I/O, no clock).

Per accepted panorama (the same sequence as :mod:`sim.reference` runs for one agent):

1. terms from this panorama and the previous one (no optic flow on the first, or after a gap
   longer than the staleness budget), with the robot's own heading change for the flow
   compensation, through :func:`shared.model.core.perceive`;
2. the delay line (``model.delay_tu``, whole frames; the paper uses 0 on robots because the
   robots bring their own delay);
3. ``desired += dt * rate + noise_per_step(dt) * xi`` (``k_noise sqrt(dt)`` by default) with ``dt`` from the scene clock;
4. the desired world heading becomes a BOLT heading through the robot's yaw offset, and the
   speed ``U`` a speed byte: ONE ``drive_with_heading`` command.

The desired heading is integrated, not re-read from the camera each frame: the BOLT's own
heading controller follows it, as in the paper's PyRobot, which sends a desired heading.
Before the yaw offset is known (:class:`YawCalibrator`) the robot is held still at BOLT
heading 0, which shows the camera where that heading points.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from shared.bolt import TIME_UNIT_S, speed_to_byte, world_to_bolt_deg, wrap_rad
from shared.loop_settings import LoopSettings, robot_model
from shared.model.core import DelayLine, perceive
from shared.panorama import Panorama, compute_panoramas
from shared.wire import STATE_CALIBRATING, STATE_DRIVING, PanoramaMsg


@dataclass(frozen=True)
class Command:
    """A BOLT drive command: ``heading_deg`` 0..359 (BOLT frame, clockwise), ``speed`` 0..255;
    ``state`` the worker state code it was decided in; ``rate`` the model's heading rate
    (rad per time unit) and ``desired_rad`` the desired world heading, for telemetry."""

    heading_deg: int
    speed: int
    state: int
    rate: float = 0.0
    desired_rad: float = 0.0


class YawCalibrator:
    """Finds the yaw offset of a robot held at BOLT heading 0 from the headings the camera sees.

    Settled when the last ``window`` headings, all at least ``min_s`` of scene time after the
    hold began, lie within ``tolerance_rad`` of their circular mean; the offset is that mean
    (the world heading of BOLT heading 0).
    """

    def __init__(self, window: int = 6, tolerance_rad: float = math.radians(1.5), min_s: float = 0.25) -> None:
        self.window, self.tolerance, self.min_ns = window, tolerance_rad, int(min_s * 1e9)
        self._start_ns: int | None = None
        self._recent: deque[float] = deque(maxlen=window)

    def restart(self) -> None:
        self._start_ns = None
        self._recent.clear()

    def feed(self, scene_ns: int, heading_rad: float) -> float | None:
        if self._start_ns is None:
            self._start_ns = scene_ns
        if scene_ns - self._start_ns < self.min_ns:
            return None
        self._recent.append(heading_rad)
        if len(self._recent) < self.window:
            return None
        h = np.array(self._recent)
        mean = math.atan2(np.sin(h).mean(), np.cos(h).mean())
        spread = np.abs(np.angle(np.exp(1j * (h - mean))))
        return float(mean) if float(spread.max()) <= self.tolerance else None


def warm_up_kernels() -> None:
    """Run the compiled model once on made-up panoramas, so numba compiles (or loads from its
    disk cache) every kernel a compiled :class:`Controller` calls. Numba compiles on the first
    call, which takes seconds: a worker doing that on its first panorama answers nobody
    meanwhile, and its administrator rightly takes it for hung. The kernels depend on the
    argument types only, so any parameters do."""
    params = robot_model()
    now, prev = compute_panoramas(
        [[0.0, 0.0], [3.0, 0.5], [-2.0, 2.5]], [0.0, 0.5, 1.0], anchor=(4.0, -3.0), compiled=True
    )[:2]
    perceive(now, None, params, 1.0, compiled=True)
    perceive(now, prev, params, 0.1, heading_change_rad=0.01, compiled=True).heading_rate(params)


class Controller:
    """The model loop of one robot (see the module docstring).

    ``settings``: the run's loop settings (model, frame period, speed); ``robot``: its id
    (seeds the noise generator with ``settings.seed``); ``max_speed_m_s``: the speed byte 255
    of this robot; ``yaw_offset_rad``: known offset, or ``None`` to calibrate;
    ``compiled``: run the numba-compiled kernels (same code, about 10x faster per step).
    """

    def __init__(
        self,
        settings: LoopSettings,
        robot: int,
        max_speed_m_s: float,
        yaw_offset_rad: float | None = None,
        compiled: bool = False,
        calibrator: YawCalibrator | None = None,
    ) -> None:
        self.settings = settings
        self.params = settings.model
        self.compiled = compiled
        self.speed_byte = speed_to_byte(settings.speed_m_s, max_speed_m_s)
        self.yaw_offset = yaw_offset_rad
        self.calibrator = calibrator or YawCalibrator(min_s=settings.calibration_min_s)
        self.rng = np.random.default_rng([settings.seed, robot])
        frame_tu = settings.frame_period_s / TIME_UNIT_S
        self._delay_steps = self.params.delay_steps(frame_tu) if self.params.delay_tu > 0 else 0
        self._max_gap_ns = settings.stale_budget_frames * settings.frame_period_s * 1e9
        self.last_bolt_deg: int | None = None
        self.seen_rad: float | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the flow history and the desired heading (after a stop or a gap): the next
        panorama starts afresh from the heading the camera sees."""
        self._previous: Panorama | None = None
        self._previous_view: Panorama | None = None
        self._previous_scene_ns = 0
        self._previous_heading = 0.0
        self.desired: float | None = None
        self._delay = DelayLine(self._delay_steps)
        # delay_frame = "current": the delay holds what was seen (and the heading it was seen
        # from), and every percept is turned into the frame of the heading last commanded.
        self._scene_delay = DelayLine(self._delay_steps, initial=None)
        self._previous_frame = 0.0

    def unsent(self, last_sent_deg: int | None) -> None:
        """The last step's command never reached the link (its frame went stale while it was
        computed): forget the step, as after a stop, and hold where the robot was last told
        to point (``last_sent_deg``, :attr:`last_bolt_deg` before that step)."""
        self.reset()
        self.last_bolt_deg = last_sent_deg

    def hold(self) -> Command:
        """The command that holds the robot still: speed 0, pointing where it was last sent
        (or where the camera last saw it), so stopping never turns the robot."""
        if self.last_bolt_deg is not None:
            heading = self.last_bolt_deg
        elif self.yaw_offset is not None and self.seen_rad is not None:
            heading = world_to_bolt_deg(self.seen_rad, self.yaw_offset)
        else:
            heading = 0
        return Command(heading, 0, STATE_DRIVING)

    def step(self, msg: PanoramaMsg) -> Command:
        self.seen_rad = msg.heading_rad
        if self.yaw_offset is None:
            offset = self.calibrator.feed(msg.scene_ns, msg.heading_rad)
            if offset is None:
                self.last_bolt_deg = 0
                return Command(0, 0, STATE_CALIBRATING)
            self.yaw_offset = offset
            self.reset()
        now = msg.panorama
        prev = self._previous
        dt_ns = msg.scene_ns - self._previous_scene_ns
        if prev is not None and not (0 < dt_ns <= self._max_gap_ns):
            prev = None  # no optic flow across a gap (or a scene clock that went backwards)
        if self.desired is None:
            self.desired = msg.heading_rad
        if self.params.delay_frame == "current":
            return self._step_in_current_frame(msg, prev is not None, dt_ns)
        if prev is None:
            terms = perceive(now, None, self.params, 1.0, compiled=self.compiled)
            dt_tu = self.settings.frame_period_s / TIME_UNIT_S
        else:
            dt_tu = dt_ns / 1e9 / TIME_UNIT_S
            turn = wrap_rad(msg.heading_rad - self._previous_heading)
            terms = perceive(now, prev, self.params, dt_tu, heading_change_rad=turn, compiled=self.compiled)
        rate = self._delay.push(terms).heading_rate(self.params)
        return self._turn(msg, rate, dt_tu)

    def _step_in_current_frame(self, msg: PanoramaMsg, has_prev: bool, dt_ns: int) -> Command:
        """``delay_frame = "current"``: act on the (model-)delayed panorama turned from the
        heading it was seen from into the heading last commanded, the one the robot is turning
        to while this command travels (an efference copy of its own turning)."""
        dt_tu = dt_ns / 1e9 / TIME_UNIT_S if has_prev else self.settings.frame_period_s / TIME_UNIT_S
        seen = self._scene_delay.push((msg.panorama, msg.heading_rad))
        rate = 0.0
        if seen is not None:
            frame = self.desired
            view = seen[0].rotated(wrap_rad(frame - seen[1]))
            if self._previous_view is None or not has_prev:
                terms = perceive(view, None, self.params, 1.0, compiled=self.compiled)
            else:
                terms = perceive(
                    view,
                    self._previous_view,
                    self.params,
                    dt_tu,
                    heading_change_rad=wrap_rad(frame - self._previous_frame),
                    compiled=self.compiled,
                )
            rate = terms.heading_rate(self.params)
            self._previous_view, self._previous_frame = view, frame
        return self._turn(msg, rate, dt_tu)

    def _turn(self, msg: PanoramaMsg, rate: float, dt_tu: float) -> Command:
        step = dt_tu * rate
        if self.params.k_noise > 0 and dt_tu > 0:
            step += self.params.noise_per_step(dt_tu) * float(self.rng.standard_normal())
        self.desired = wrap_rad(self.desired + step)
        self._previous, self._previous_scene_ns, self._previous_heading = msg.panorama, msg.scene_ns, msg.heading_rad
        bolt = world_to_bolt_deg(self.desired, self.yaw_offset)
        self.last_bolt_deg = bolt
        return Command(bolt, self.speed_byte, STATE_DRIVING, rate, self.desired)
