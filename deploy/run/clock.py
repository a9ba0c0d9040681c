"""The run's one clock: seconds since the run started, where the run starts at the scene time
of its first frame (frame 0, the first one the administrator processed and logged).

Every time a person reads about a run uses it: the live page, the video's overlay,
``timeseries.csv``, ``trajectories.parquet``. The world's own scene time does not start at 0
(the world may run while vision compiles), so it is never shown as such.
"""

from __future__ import annotations

import numpy as np

NS = 1_000_000_000


def run_seconds(scene_ns: np.ndarray) -> np.ndarray:
    """``(F,)`` scene times (ns) of a run's logged frames, in order -> ``(F,)`` seconds since
    the first."""
    scene_ns = np.asarray(scene_ns, dtype=np.int64)
    if scene_ns.size == 0:
        return np.zeros(0)
    return (scene_ns - scene_ns[0]) / NS


class RunClock:
    """The same clock while the run goes on: the first scene time it is given is the run's
    start (callers give it frame 0 first)."""

    def __init__(self) -> None:
        self.origin_ns: int | None = None

    def seconds(self, scene_ns: int) -> float:
        """Seconds since the run's start of the frame at ``scene_ns`` (ns, the world's clock)."""
        if self.origin_ns is None:
            self.origin_ns = int(scene_ns)
        return (int(scene_ns) - self.origin_ns) / NS
