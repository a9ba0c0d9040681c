"""Order metrics (polarization, milling, opacity), collisions, and phase classification.

Every function is vectorised over leading axes: positions ``(..., N, 2)``, headings
``(..., N)``, so a whole time series (or a batch of runs) goes in one call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.config import setting, validate
from shared.errors import InputError

PHASES = ("schooling", "milling", "swarming", "bistable")


def polarization(headings: np.ndarray) -> np.ndarray:
    """``P = |mean_i e_i|`` over the last axis; ``headings``: ``(..., N)`` rad."""
    h = np.asarray(headings, dtype=np.float64)
    return np.hypot(np.cos(h).mean(axis=-1), np.sin(h).mean(axis=-1))


def milling(positions: np.ndarray, headings: np.ndarray) -> np.ndarray:
    """``M = |mean_i (y_i x e_i)|``, ``y_i`` the unit vector from the centre of mass to ``i``.

    An agent exactly at the centre of mass has no ``y_i`` and contributes 0 (it still counts
    in the mean). ``positions``: ``(..., N, 2)``; ``headings``: ``(..., N)``.
    """
    pos = np.asarray(positions, dtype=np.float64)
    h = np.asarray(headings, dtype=np.float64)
    rel = pos - pos.mean(axis=-2, keepdims=True)
    norm = np.hypot(rel[..., 0], rel[..., 1])
    safe = np.where(norm > 0, norm, 1.0)
    cross = (rel[..., 0] * np.sin(h) - rel[..., 1] * np.cos(h)) / safe
    cross = np.where(norm > 0, cross, 0.0)
    return np.abs(cross.mean(axis=-1))


def opacity(coverages: np.ndarray) -> np.ndarray:
    """``O = mean_i`` (fraction of ``i``'s panorama covered); ``coverages``: ``(..., N)``."""
    return np.asarray(coverages, dtype=np.float64).mean(axis=-1)


def collision_agents(positions: np.ndarray, radius: float = 1.0) -> np.ndarray:
    """Number of agents in at least one pair closer than ``2 radius``; ``(..., N, 2) -> (...)``."""
    pos = np.asarray(positions, dtype=np.float64)
    diff = pos[..., :, None, :] - pos[..., None, :, :]
    d2 = (diff**2).sum(axis=-1)
    n = pos.shape[-2]
    close = d2 < (2.0 * radius) ** 2
    close &= ~np.eye(n, dtype=bool)
    return close.any(axis=-1).sum(axis=-1)


def collision_pairs(positions: np.ndarray, radius: float = 1.0) -> np.ndarray:
    """Number of pairs closer than ``2 radius``; ``(..., N, 2) -> (...)``."""
    pos = np.asarray(positions, dtype=np.float64)
    diff = pos[..., :, None, :] - pos[..., None, :, :]
    d2 = (diff**2).sum(axis=-1)
    n = pos.shape[-2]
    iu = np.triu_indices(n, k=1)
    return (d2[..., iu[0], iu[1]] < (2.0 * radius) ** 2).sum(axis=-1)


@dataclass(frozen=True)
class CollisionStats:
    """Collisions over a time series: share of samples with any collision, agents involved."""

    time_fraction: float
    mean_agents_when_colliding: float
    max_agents: int
    agents_histogram: tuple[int, ...]  # samples with exactly 0, 1, 2, ... agents colliding

    def to_json(self) -> dict:
        return {
            "time_fraction": self.time_fraction,
            "mean_agents_when_colliding": self.mean_agents_when_colliding,
            "max_agents": self.max_agents,
            "agents_histogram": list(self.agents_histogram),
        }


def collision_stats(agents_involved: np.ndarray) -> CollisionStats:
    """Summary of a ``(T,)`` series of agents-in-collision counts."""
    a = np.asarray(agents_involved).astype(np.int64).ravel()
    if a.size == 0:
        raise InputError("agents_involved: empty series")
    colliding = a > 0
    frac = float(colliding.mean())
    mean_agents = float(a[colliding].mean()) if colliding.any() else 0.0
    return CollisionStats(frac, mean_agents, int(a.max()), tuple(int(c) for c in np.bincount(a)))


@dataclass(frozen=True)
class PhaseRule:
    """How a run's phase is named from its P(t), M(t) over the averaging window.

    1. The series are smoothed by a moving average over ``smooth_tu`` time units; each sample
       is then schooling (P > t, M < t), milling (M > t, P < t) or neither.
    2. **bistable** if at least ``bistable_min_fraction`` of the window is schooling *and* at
       least that much is milling (the flock alternates between the two).
    3. Otherwise by the time-averaged values: schooling (P > t, M < t), milling (P < t,
       M > t), swarming (both < t). When both exceed ``t`` (rare) the larger one names it.
    """

    threshold: float = setting(0.5, lo=0.0, hi=1.0)
    smooth_tu: float = setting(10.0, lo=0.0, hi=1e6)
    bistable_min_fraction: float = setting(0.2, lo=0.0, lo_open=True, hi=0.5)

    def __post_init__(self) -> None:
        validate(self)


@dataclass(frozen=True)
class PhaseResult:
    phase: str
    P: float
    M: float
    schooling_fraction: float
    milling_fraction: float


def moving_average(x: np.ndarray, width: int) -> np.ndarray:
    """Centred moving average over the last axis with a window of ``width`` samples (edges shrink)."""
    x = np.asarray(x, dtype=np.float64)
    if width <= 1:
        return x
    kernel = np.ones(width)
    csum = np.apply_along_axis(lambda v: np.convolve(v, kernel, mode="same"), -1, x)
    counts = np.convolve(np.ones(x.shape[-1]), kernel, mode="same")
    return csum / counts


def classify(P: np.ndarray, M: np.ndarray, sample_dt_tu: float, rule: PhaseRule = PhaseRule()) -> PhaseResult:
    """Phase of one run from its ``(T,)`` P and M series sampled every ``sample_dt_tu``."""
    P = np.asarray(P, dtype=np.float64)
    M = np.asarray(M, dtype=np.float64)
    if P.ndim != 1 or P.shape != M.shape or P.size == 0:
        raise InputError(f"P, M: expected two equal non-empty (T,) series, got {P.shape} and {M.shape}")
    if not (math.isfinite(sample_dt_tu) and sample_dt_tu > 0):
        raise InputError(f"sample_dt_tu: must be > 0, got {sample_dt_tu!r}")
    width = max(1, int(round(rule.smooth_tu / sample_dt_tu)))
    ps, ms = moving_average(P, width), moving_average(M, width)
    t = rule.threshold
    school = float(np.mean((ps > t) & (ms < t)))
    mill = float(np.mean((ms > t) & (ps < t)))
    p_mean, m_mean = float(P.mean()), float(M.mean())
    if school >= rule.bistable_min_fraction and mill >= rule.bistable_min_fraction:
        phase = "bistable"
    elif p_mean > t and m_mean > t:
        phase = "schooling" if p_mean >= m_mean else "milling"
    elif p_mean > t:
        phase = "schooling"
    elif m_mean > t:
        phase = "milling"
    else:
        phase = "swarming"
    return PhaseResult(phase, p_mean, m_mean, school, mill)


def majority_phase(phases: list[str]) -> str:
    """The most common phase among runs of one point (ties: the first in ``PHASES`` order)."""
    if not phases:
        raise InputError("phases: empty")
    counts = {p: phases.count(p) for p in PHASES}
    return max(PHASES, key=lambda p: (counts[p], -PHASES.index(p)))
