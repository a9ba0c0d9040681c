"""Waits on a ``flock run``'s scene clock, read from its progress lines (``frame N  t S/D s``),
for tests whose timeline is in seconds: on a loaded machine the administrator skips frames,
so a frame count reached late would shift the rest of the test toward the run's end."""

from __future__ import annotations

import re

from runhelp import FlockRun

SCENE = re.compile(r"^frame\s+\d+\s+t\s+([\d.]+)/")


def scene_s(line: str) -> float | None:
    """The scene time (s) of a progress line, ``None`` for any other line."""
    m = SCENE.match(line)
    return float(m.group(1)) if m else None


def wait_scene(run: FlockRun, t_s: float, timeout_s: float) -> float:
    """Wait until a progress line of ``run`` says scene time ``t_s`` or later; returns that
    line's scene time (s)."""
    line = run.wait_line(lambda x: (scene_s(x) or 0.0) >= t_s, timeout_s, f"scene time {t_s:g} s")
    return scene_s(line)
