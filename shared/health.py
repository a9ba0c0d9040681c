"""A run's health judged against its thresholds (``[health]``): one sentence per threshold
crossed, the same words in ``summary.json``, on the terminal and on the live page."""

from __future__ import annotations


def rate_reason(achieved_fps: float, per: str, designed_fps: float, min_fraction: float, key: str) -> str | None:
    """The achieved rate (frames per ``per``: "scene second", "wall second") below
    ``min_fraction`` of ``designed_fps`` (a NaN rate counts as below); ``key`` names the
    threshold."""
    if achieved_fps >= min_fraction * designed_fps:
        return None
    return (
        f"{'lockstep ran at' if key.endswith('lockstep_wall_fraction') else 'achieved'} {achieved_fps:.1f} "
        f"frames per {per}, {100 * achieved_fps / designed_fps:.0f} % of the designed {designed_fps:g} "
        f"({key} {min_fraction:g})"
    )


def skipped_reason(skipped: int, fraction: float, of: str, max_fraction: float) -> str | None:
    """More than ``max_fraction`` of the frames skipped (``of``: whose frames, "the world's")."""
    if fraction <= max_fraction:
        return None
    return f"{skipped} frames skipped, {100 * fraction:.1f} % of {of} (health.max_skipped_fraction {max_fraction:g})"


def tracked_reason(tracked_fraction: float | None, min_fraction: float) -> str | None:
    """Vision saw fewer than ``min_fraction`` of the robot-frames (a NaN fraction counts as
    below; ``None``: nothing to judge yet)."""
    if tracked_fraction is None or tracked_fraction >= min_fraction:
        return None
    return f"vision tracked {100 * tracked_fraction:.1f} % of the robot-frames (health.min_tracked_fraction {min_fraction:g})"


def lost_reason(robots: list[int], how: str, max_lost: int) -> str | None:
    """More than ``max_lost`` robots lost (``how``: "lost", "lost for good")."""
    if len(robots) <= max_lost:
        return None
    return (
        f"robot{'s' if len(robots) > 1 else ''} {', '.join(map(str, sorted(robots)))} {how} "
        f"(health.max_robots_lost {max_lost})"
    )
