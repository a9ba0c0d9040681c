"""Figures of simulated runs (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def trajectory_figure(path: Path, t: np.ndarray, positions: np.ndarray, headings: np.ndarray,
                      P: np.ndarray, M: np.ndarray, O: np.ndarray, window_start_tu: float,
                      anchor_xy: tuple[float, float] | None, title: str, tail_tu: float = 100.0) -> None:
    """Paths over the last ``tail_tu`` with final headings, and P, M, O against time.

    ``positions``: ``(T, N, 2)``; ``headings``: ``(T, N)``; ``P, M, O``: ``(T,)``.
    """
    plt = _pyplot()
    fig, (ax, axs) = plt.subplots(1, 2, figsize=(12, 5.2), gridspec_kw={"width_ratios": [1, 1.4]})
    tail = t >= t[-1] - tail_tu
    n = positions.shape[1]
    colours = plt.cm.tab10(np.arange(n) % 10)
    for i in range(n):
        ax.plot(positions[tail, i, 0], positions[tail, i, 1], lw=0.8, color=colours[i], alpha=0.8)
        x, y = positions[-1, i]
        ax.add_patch(plt.Circle((x, y), 1.0, color=colours[i], alpha=0.6))
        ax.arrow(x, y, 1.6 * np.cos(headings[-1, i]), 1.6 * np.sin(headings[-1, i]), head_width=0.5,
                 color="k", length_includes_head=True)
    if anchor_xy is not None:
        ax.plot(*anchor_xy, marker="x", color="red", ms=10, mew=2, label="anchor")
        ax.legend(loc="upper right")
    ax.set_aspect("equal")
    ax.set_xlabel("x (a)")
    ax.set_ylabel("y (a)")
    ax.set_title(f"last {tail_tu:g} time units")
    axs.plot(t, P, label="P (polarization)", lw=0.8)
    axs.plot(t, M, label="M (milling)", lw=0.8)
    axs.plot(t, O, label="O (opacity)", lw=0.8)
    axs.axvspan(window_start_tu, t[-1], color="grey", alpha=0.15, label="averaging window")
    axs.axhline(0.5, color="k", lw=0.5, ls=":")
    axs.set_ylim(0, 1)
    axs.set_xlabel("time (a/U)")
    axs.legend(loc="upper left", fontsize=8, ncol=2)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
