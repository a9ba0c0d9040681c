"""What every benchmark reports alongside its figures: latency percentiles and the machine."""

from __future__ import annotations

import platform
from pathlib import Path

import numpy as np


def percentiles(values) -> dict[str, float]:
    """``p50``, ``p99`` and ``max`` of ``values`` (any unit; NaN when empty) and their count ``n``."""
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan"), "n": 0}
    return {
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "n": int(a.size),
    }


def cpu_model() -> str:
    """The CPU's model name (Linux ``/proc/cpuinfo``; elsewhere what :mod:`platform` knows):
    figures from different machines differ by up to 2x, so every benchmark names it."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"
