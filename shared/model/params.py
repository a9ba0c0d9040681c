"""Model parameters: one frozen dataclass, every ambiguity of the paper a named option.

Units are the model's own: lengths in agent radii ``a`` (suffix ``_a``), times in ``a/U``
(suffix ``_tu``, "time units"), angles in radians. The paper's robots have ``a = 3.5 cm`` and
``U = 0.14 m/s``, so one time unit is 0.25 s.

See ``docs/explanations/model.md`` for what each option means and why its default was chosen.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

from shared.config import setting, validate
from shared.errors import ConfigError

Average = Literal["mean", "sum", "field"]
AlignmentAt = Literal["integral", "edges"]
FlowFrame = Literal["self", "compensated"]
Matching = Literal["paper", "gated", "exact"]
WideObjects = Literal["contact", "formula"]
Variant = Literal["original", "avoidance", "anchor", "supplemented"]

VARIANTS: tuple[str, ...] = ("original", "avoidance", "anchor", "supplemented")
PAPER_DELAY_TU = 2.4  # median robot-in-the-loop delay, 600 ms at 4 a/s
NOISE_STEPS = ("sqrt_dt", "per_step", "dt")  # readings of how k_eta enters a step (ModelParams.noise_step)


@dataclass(frozen=True)
class ModelParams:
    """Gains, switches and interpretation options of the visual model (dimensionless)."""

    k_att: float = setting(0.07, lo=-10.0, hi=10.0, doc="attraction gain k_odot")
    k_par: float = setting(0.16, lo=-10.0, hi=10.0, doc="alignment gain k_parallel")
    k_anc: float = setting(0.005, lo=-10.0, hi=10.0, doc="anchor gain k_c")
    k_noise: float = setting(0.01, lo=0.0, hi=10.0, doc="heading noise k_eta (Wiener increment)")
    noise_step: str = setting(
        "sqrt_dt",
        choices=NOISE_STEPS,
        doc="how k_eta enters one step of dt: k_eta sqrt(dt) xi (a Wiener increment), k_eta xi per step, "
        "or dt k_eta xi",
    )
    blind_spot_eps: float = setting(1.0, lo=0.0, hi=1.0, doc="b(phi) = 1 + eps cos(phi)")

    avoidance: bool = setting(True, doc="invert attraction for near objects (A = avoid_strength)")
    avoid_distance_a: float = setting(3.0, lo=0.0, lo_open=True, hi=1e3, doc="avoid when R < this")
    avoid_strength: float = setting(-5.0, lo=-1e3, hi=1e3, doc="A(R) for near objects")

    anchor: bool = setting(True, doc="the virtual anchor channel is seen and obeyed")
    anchor_radius_a: float = setting(1.0, lo=0.0, lo_open=True, hi=1e4, doc="radius of the anchor disc")

    delay_tu: float = setting(PAPER_DELAY_TU, lo=0.0, hi=1e3, doc="perception-to-action delay tau")
    delay_frame: str = setting(
        "current",
        choices=("past", "current"),
        doc="the delayed panorama in the body frame the agent had then (past) or has "
        "now (current: the scene of t - tau turned by the agent's own turn since)",
    )

    average: str = setting(
        "mean",
        choices=("mean", "sum", "field"),
        doc="<...>: mean over objects, plain sum, or field average (sum / 2 pi)",
    )
    att_distance_power: float = setting(0.0, lo=-4.0, hi=4.0, doc="attraction weight R^p")
    par_distance_power: float = setting(1.0, lo=-4.0, hi=4.0, doc="alignment weight R^p")
    anc_distance_power: float = setting(2.0, lo=-4.0, hi=4.0, doc="anchor weight R^p")
    alignment_at: str = setting(
        "integral",
        choices=("integral", "edges"),
        doc="alignment integrated over each object or summed at its two edges",
    )
    flow_frame: str = setting(
        "self", choices=("self", "compensated"), doc="optic flow in the turning body frame or corrected by own turning"
    )
    matching: str = setting(
        "paper",
        choices=("paper", "gated", "exact"),
        doc="feature-matching rule; exact: no matching, every edge's angular rate from the simulated "
        "kinematics (simulator only: a robot has no exact flow)",
    )
    match_gate_rad_per_tu: float = setting(
        3.0, lo=0.0, lo_open=True, hi=1e3, doc="gated rule: largest edge displacement rate matched"
    )
    wide_objects: str = setting(
        "contact", choices=("contact", "formula"), doc="objects wider than pi: R = a (contact) or a / sin(dphi / 2)"
    )
    neighbour_distance: str = setting(
        "half_sine",
        choices=("half_sine", "inverse_width"),
        doc="a neighbour's apparent distance R from its angular width w: a / sin(w / 2) (exact for a disc), "
        "or a / w (R 'inversely depends on this optical size'); the anchor's is a / sin(w / 2) in both",
    )
    c_att: float = setting(0.8, lo=0.0, hi=1e3, doc="scale constant of the attraction term")
    c_par: float = setting(0.8, lo=0.0, hi=1e3, doc="scale constant of the alignment term")
    c_anc: float = setting(1.0, lo=0.0, hi=1e3, doc="scale constant of the anchor term")

    # Extensions from the paper's future work (off by default: not part of the paper's model).
    k_div: float = setting(
        0.0, lo=-10.0, hi=10.0, doc="looming avoidance gain: turn away from objects whose divergence D > 0"
    )
    blind_sector_rad: float = setting(
        0.0, lo=0.0, hi=2.0 * math.pi - 1e-6, doc="width of a true blind sector behind the agent (nothing seen there)"
    )

    def __post_init__(self) -> None:
        validate(self)
        if self.matching == "exact" and self.blind_sector_rad > 0.0:
            # a clipped edge's rate is the sector border's, which the simulator does not track
            raise ConfigError("matching = 'exact' does not combine with blind_sector_rad > 0")

    def replace(self, **changes: object) -> ModelParams:
        """A copy with some fields changed (validated)."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ConfigError(f"unknown model parameter {sorted(unknown)[0]}")
        return dataclasses.replace(self, **changes)

    def noise_per_step(self, dt_tu: float) -> float:
        """The standard deviation of one step's heading noise (rad) at a step of ``dt_tu``
        (a/U): ``k_noise`` times ``sqrt(dt)``, ``1`` or ``dt`` (``noise_step``). The paper gives
        ``k_eta`` but not how it enters a step; at ``dt = 0.1`` the three differ tenfold each."""
        if dt_tu <= 0:
            raise ConfigError(f"dt = {dt_tu!r}: must be > 0")
        scale = {"sqrt_dt": math.sqrt(dt_tu), "per_step": 1.0, "dt": dt_tu}[self.noise_step]
        return self.k_noise * scale

    def delay_steps(self, dt_tu: float) -> int:
        """The delay as a whole number of steps of ``dt_tu``; raises if it is not one."""
        if dt_tu <= 0:
            raise ConfigError(f"dt = {dt_tu!r}: must be > 0")
        steps = round(self.delay_tu / dt_tu)
        if abs(steps * dt_tu - self.delay_tu) > 1e-9 * max(1.0, self.delay_tu):
            raise ConfigError(f"delay_tu = {self.delay_tu!r} is not a whole number of steps of dt = {dt_tu!r}")
        return int(steps)


# Named readings of the paper's equations. "literal" is the equations as printed, read
# plainly (see docs/explanations/model.md). "self-referred" is the reading of the terms the reproduction
# study (docs/explanations/reproduction.md) found closest to the paper's diagrams without the delay, with an
# anchor of 8 a and the delayed panorama in the body frame of its time. "efference" is the
# project default (the field defaults above are that reading, so a configuration that names
# only gains gets it): the same terms with the paper's own anchor size (a disc of radius a,
# the size its k_c criterion points to) and the delayed scene seen in the current body frame
# (an efference copy of the agent's own turning) -- the reading measured to reproduce the most
# of the paper with its delay: milling at (0.07, 0.16) and swarming at (0.25, 0.04), each in
# 10 of 10 seeds, and the milling/swarming split of the supplemented panel.
INTERPRETATIONS: dict[str, dict[str, object]] = {
    "literal": dict(
        average="mean",
        att_distance_power=2.0,
        par_distance_power=0.0,
        anc_distance_power=2.0,
        alignment_at="integral",
        flow_frame="compensated",
        matching="paper",
        wide_objects="formula",
        anchor_radius_a=1.0,
        c_att=1.0,
        c_par=1.0,
        c_anc=1.0,
        delay_frame="past",
    ),
    "self-referred": dict(
        average="mean",
        att_distance_power=0.0,
        par_distance_power=1.0,
        anc_distance_power=2.0,
        alignment_at="integral",
        flow_frame="self",
        matching="paper",
        wide_objects="contact",
        anchor_radius_a=8.0,
        c_att=0.8,
        c_par=0.8,
        c_anc=1.0,
        delay_frame="past",
    ),
    "efference": dict(
        average="mean",
        att_distance_power=0.0,
        par_distance_power=1.0,
        anc_distance_power=2.0,
        alignment_at="integral",
        flow_frame="self",
        matching="paper",
        wide_objects="contact",
        anchor_radius_a=1.0,
        c_att=0.8,
        c_par=0.8,
        c_anc=1.0,
        delay_frame="current",
    ),
}
DEFAULT_INTERPRETATION = "efference"


def interpretation(name: str = DEFAULT_INTERPRETATION, **overrides: object) -> ModelParams:
    """Parameters of a named reading of the paper, with optional overrides."""
    try:
        base = INTERPRETATIONS[name]
    except KeyError:
        raise ConfigError(f"interpretation = {name!r}: must be one of {', '.join(INTERPRETATIONS)}") from None
    return ModelParams().replace(**{**base, **overrides})


def with_variant(params: ModelParams, variant: str, delay_tu: float | None = None) -> ModelParams:
    """Switch the terms of one of the paper's panels on or off.

    ``original``: attraction and alignment only; ``avoidance``: + avoidance; ``anchor``:
    + avoidance + anchor; ``supplemented``: + avoidance + anchor + delay (tau = 2.4 unless
    ``delay_tu`` is given).
    """
    if variant not in VARIANTS:
        raise ConfigError(f"variant = {variant!r}: must be one of {', '.join(VARIANTS)}")
    switches = {
        "original": dict(avoidance=False, anchor=False, delay_tu=0.0),
        "avoidance": dict(avoidance=True, anchor=False, delay_tu=0.0),
        "anchor": dict(avoidance=True, anchor=True, delay_tu=0.0),
        "supplemented": dict(avoidance=True, anchor=True, delay_tu=PAPER_DELAY_TU),
    }[variant]
    if delay_tu is not None:
        switches["delay_tu"] = delay_tu
    return params.replace(**switches)
