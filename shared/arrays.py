"""Checks for array arguments at public boundaries: shapes, dtypes and finiteness, named."""

from __future__ import annotations

import math

import numpy as np

from shared.errors import InputError


def as_points(name: str, value: object, n: int | None = None) -> np.ndarray:
    """``value`` as a finite float64 ``(N, 2)`` array (``N == n`` when given)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected an (N, 2) array of numbers, got {value!r:.80}") from None
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise InputError(f"{name}: expected shape (N, 2), got {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise InputError(f"{name}: expected {n} points, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.argwhere(~np.isfinite(arr))[0][0])
        raise InputError(f"{name}: point {bad} is not finite ({arr[bad].tolist()})")
    return np.ascontiguousarray(arr)


def as_vector(name: str, value: object, n: int | None = None) -> np.ndarray:
    """``value`` as a finite float64 ``(N,)`` array (``N == n`` when given)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a list of numbers, got {value!r:.80}") from None
    if arr.ndim != 1:
        raise InputError(f"{name}: expected shape (N,), got {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise InputError(f"{name}: expected {n} values, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.argwhere(~np.isfinite(arr))[0][0])
        raise InputError(f"{name}: value {bad} is not finite ({arr[bad]!r})")
    return np.ascontiguousarray(arr)


def as_positive(name: str, value: object) -> float:
    """``value`` as a finite float > 0."""
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(x) or x <= 0:
        raise InputError(f"{name}: must be a finite number > 0, got {value!r}")
    return x


def as_point(name: str, value: object) -> tuple[float, float]:
    """``value`` as a finite ``(x, y)``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a point (x, y), got {value!r}") from None
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: expected a finite point (x, y), got {value!r}")
    return float(arr[0]), float(arr[1])
