"""The model as the worker and the reference loop call it: panoramas in, heading rate out.

Pure functions of what one robot sees (this panorama, the previous one, its own heading
change and the time between them) and the parameters: no clock, socket or global state.
The delay is the caller's business: :class:`DelayLine` keeps the history it needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.errors import InputError
from shared.model import kernels
from shared.model.kernels import AVERAGE_CODES, KernelParams
from shared.model.params import ModelParams
from shared.panorama import Panorama, kernel_backend


def kernel_params(params: ModelParams) -> KernelParams:
    """The flat float tuple the kernels take (derived once per parameter set: a worker asks
    twice a frame, and hashing the parameters for a cache lookup cost more than the lookup
    saved)."""
    return _derived(params, "_kernel_params", _kernel_params)


def _kernel_params_array(params: ModelParams) -> np.ndarray:
    """:func:`kernel_params` as a read-only float64 array, as ``perceive_edges`` takes it."""
    return _derived(params, "_kernel_params_array", _params_array)


def _derived(params: ModelParams, key: str, make):
    # kept beside the instance's fields, outside them: equality, hashing and to_mapping see
    # only the fields, as for functools.cached_property on a frozen dataclass
    value = params.__dict__.get(key)
    if value is None:
        value = params.__dict__[key] = make(params)
    return value


def _params_array(params: ModelParams) -> np.ndarray:
    a = np.array(kernel_params(params), dtype=np.float64)
    a.flags.writeable = False
    return a


def _kernel_params(params: ModelParams) -> KernelParams:
    f = float
    return KernelParams(
        k_att=f(params.k_att),
        k_par=f(params.k_par),
        k_anc=f(params.k_anc),
        eps=f(params.blind_spot_eps),
        avoid=f(params.avoidance),
        avoid_distance=f(params.avoid_distance_a),
        avoid_strength=f(params.avoid_strength),
        anchor=f(params.anchor),
        average=AVERAGE_CODES[params.average],
        p_att=f(params.att_distance_power),
        p_par=f(params.par_distance_power),
        p_anc=f(params.anc_distance_power),
        align_edges=f(params.alignment_at == "edges"),
        compensated=f(params.flow_frame == "compensated"),
        gated=f(params.matching == "gated"),
        gate_rate=f(params.match_gate_rad_per_tu),
        wide_formula=f(params.wide_objects == "formula"),
        c_att=f(params.c_att),
        c_par=f(params.c_par),
        c_anc=f(params.c_anc),
        k_div=f(params.k_div),
        blind_half=f(0.5 * params.blind_sector_rad),
        delay_now=f(params.delay_frame == "current"),
        inverse_width=f(params.neighbour_distance == "inverse_width"),
        exact=f(params.matching == "exact"),
        sim_arith=0.0,  # libm's log, rates divided by dt: the worker's, the reference loop's (sim.batch: 1)
    )


@dataclass(frozen=True)
class Terms:
    """The model's terms for one observer at one instant (rad per time unit, ungained).

    ``looming`` is the divergence-avoidance extension (weighted by ``k_div``, 0 by default).
    """

    attraction: float
    alignment: float
    anchor: float
    n_objects: int
    n_matched: int
    looming: float = 0.0

    def heading_rate(self, params: ModelParams) -> float:
        """``k_att w_att + k_par w_par + k_anc w_anc + k_div w_div`` (rad per time unit), no noise."""
        return kernels.heading_rate(self.attraction, self.alignment, self.anchor, self.looming, kernel_params(params))


ZERO_TERMS = Terms(0.0, 0.0, 0.0, 0, 0, 0.0)
_NO_EDGES = np.zeros((0, 2))  # read only by the kernels
_NO_ANCHOR = np.zeros(2)


def perceive(
    now: Panorama,
    previous: Panorama | None,
    params: ModelParams,
    dt_tu: float,
    heading_change_rad: float = 0.0,
    compiled: bool = False,
    edge_rates: np.ndarray | None = None,
) -> Terms:
    """The model terms from two consecutive panoramas of one robot.

    ``dt_tu``: time between ``previous`` and ``now`` (time units, > 0 when ``previous`` is
    given); ``heading_change_rad``: the robot's own heading change over that time (used when
    ``params.flow_frame == "compensated"``). Without ``previous`` there is no optic flow and
    the alignment term is 0.

    ``edge_rates``: ``(K, 2)``, the angular rates of each object's rising and falling edge in
    the robot's body frame (rad per time unit, its own turning included), required with a
    ``previous`` panorama under ``params.matching == "exact"`` and read only then: the flow from the true kinematics, which only a
    simulator knows (``sim.exactflow``); matching then plays no part.
    """
    if previous is not None and not (math.isfinite(dt_tu) and dt_tu > 0):
        raise InputError(f"dt_tu: must be a finite number > 0, got {dt_tu!r}")
    if not math.isfinite(heading_change_rad):
        raise InputError(f"heading_change_rad: must be finite, got {heading_change_rad!r}")
    if params.anchor and now.anchor is None:
        raise InputError("now: the parameters use the anchor but the panorama has no anchor channel")
    edges = np.ascontiguousarray(now.edges)
    if params.matching == "exact" and previous is not None:
        if edge_rates is None:
            raise InputError(
                "matching = 'exact': the exact optic flow needs the simulated kinematics (edge_rates); "
                "a robot sees only panoramas: use matching = 'paper' or 'gated'"
            )
        rates = np.ascontiguousarray(edge_rates, dtype=np.float64)
        if rates.shape != (edges.shape[0], 2) or not np.all(np.isfinite(rates)):
            raise InputError(f"edge_rates: expected finite ({edges.shape[0]}, 2), got shape {rates.shape}")
    else:
        rates = _NO_EDGES
    k = kernel_backend(compiled)
    prev = np.ascontiguousarray(previous.edges) if previous is not None else _NO_EDGES
    anchor = now.anchor if now.anchor is not None else _NO_ANCHOR
    size = max(edges.shape[0], prev.shape[0]) + 1
    w_att, w_par, w_anc, w_div, n_matched = k.perceive_edges(
        edges,
        edges.shape[0],
        prev,
        prev.shape[0],
        previous is not None,
        float(anchor[0]),
        float(anchor[1]),
        float(heading_change_rad),
        float(dt_tu) if previous is not None else 0.0,
        _kernel_params_array(params),
        np.zeros(size, dtype=np.int64),
        np.zeros((size, 5)),
        np.zeros((10, size)),
        rates,
    )
    return Terms(float(w_att), float(w_par), float(w_anc), int(edges.shape[0]), int(n_matched), float(w_div))


class DelayLine:
    """A fixed delay of ``steps`` pushes: ``push(x)`` returns what was pushed ``steps`` ago.

    Until ``steps`` values have gone in, it returns ``initial`` (the agent has perceived
    nothing yet). ``steps == 0`` passes values straight through. It holds terms by default;
    the worker's ``delay_frame = "current"`` holds ``(panorama, heading)`` pairs, ``initial=None``.
    """

    def __init__(self, steps: int, initial: object = ZERO_TERMS) -> None:
        if steps < 0:
            raise InputError(f"steps: must be >= 0, got {steps}")
        self._buffer: list = [initial] * steps
        self._index = 0

    def push(self, value):
        if not self._buffer:
            return value
        out = self._buffer[self._index]
        self._buffer[self._index] = value
        self._index = (self._index + 1) % len(self._buffer)
        return out
