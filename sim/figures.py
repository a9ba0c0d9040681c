"""Figures of simulated runs (matplotlib, headless)."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np


def pyplot():
    """matplotlib's pyplot on the headless Agg backend (imported on first use: matplotlib is
    heavy, and most commands draw nothing)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def trajectory_figure(
    path: Path,
    t: np.ndarray,
    positions: np.ndarray,
    headings: np.ndarray,
    P: np.ndarray,
    M: np.ndarray,
    O: np.ndarray,
    window_start_tu: float,
    anchor_xy: tuple[float, float] | None,
    title: str,
    tail_tu: float = 100.0,
) -> None:
    """Paths over the last ``tail_tu`` with final headings, and P, M, O against time.

    ``positions``: ``(T, N, 2)``; ``headings``: ``(T, N)``; ``P, M, O``: ``(T,)``.
    """
    plt = pyplot()
    fig, (ax, axs) = plt.subplots(1, 2, figsize=(12, 5.2), gridspec_kw={"width_ratios": [1, 1.4]})
    tail = t >= t[-1] - tail_tu
    n = positions.shape[1]
    colours = plt.cm.tab10(np.arange(n) % 10)
    for i in range(n):
        ax.plot(positions[tail, i, 0], positions[tail, i, 1], lw=0.8, color=colours[i], alpha=0.8)
        x, y = positions[-1, i]
        ax.add_patch(plt.Circle((x, y), 1.0, color=colours[i], alpha=0.6))
        ax.arrow(
            x,
            y,
            1.6 * np.cos(headings[-1, i]),
            1.6 * np.sin(headings[-1, i]),
            head_width=0.5,
            color="k",
            length_includes_head=True,
        )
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


def phase_colours(P: np.ndarray, M: np.ndarray, O: np.ndarray, o_scale: float = 0.5) -> np.ndarray:
    """RGB image from the order metrics: red = P (schooling), blue = M (milling), green = O / o_scale."""
    return np.clip(np.stack([P, np.clip(O / o_scale, 0, 1), M], axis=-1), 0, 1)


def draw_phase_diagram(
    ax,
    k_att: np.ndarray,
    k_par: np.ndarray,
    P: np.ndarray,
    M: np.ndarray,
    O: np.ndarray,
    title: str,
    o_level: float = 0.3,
) -> None:
    """One panel in the paper's style: colour from (P, M, O); P = 0.5 dotted, M = 0.5 dashed,
    O = ``o_level`` solid. Grids are ``(n_att, n_par)``; k_att on x, k_par on y."""
    img = phase_colours(P, M, O).transpose(1, 0, 2)
    dx = (k_att[1] - k_att[0]) / 2 if len(k_att) > 1 else 0.005
    dy = (k_par[1] - k_par[0]) / 2 if len(k_par) > 1 else 0.005
    ax.imshow(
        img,
        origin="lower",
        extent=(k_att[0] - dx, k_att[-1] + dx, k_par[0] - dy, k_par[-1] + dy),
        aspect="auto",
        interpolation="nearest",
    )
    if len(k_att) > 1 and len(k_par) > 1:
        X, Y = np.meshgrid(k_att, k_par, indexing="ij")
        for field, level, style in ((P, 0.5, ":"), (M, 0.5, "--"), (O, o_level, "-")):
            if field.min() < level < field.max():
                ax.contour(X, Y, field, levels=[level], colors="white", linestyles=style, linewidths=1.2)
    ax.set_xlabel("k_att")
    ax.set_ylabel("k_par")
    ax.set_title(title, fontsize=10)


# what each pure colour of phase_colours means: (label, P, M, O)
COLOUR_KEY = (
    ("schooling: P = 1", 1.0, 0.0, 0.0),
    ("milling: M = 1", 0.0, 1.0, 0.0),
    ("opaque: O >= 0.5", 0.0, 0.0, 0.5),
    ("swarming: all 0", 0.0, 0.0, 0.0),
)
CAPTION_CHARS_PER_INCH = 15  # 8-point text: about 15 characters an inch, so a wrapped line fits the figure


def draw_colour_key(ax, o_scale: float = 0.5) -> None:
    """The key to :func:`phase_colours` in ``ax``: the (P, M) square at O = 0 and at
    O = ``o_scale``, with the pure colours named (the axes is labelled ``colour key``)."""
    from matplotlib.patches import Patch

    n = 11
    P, M = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="xy")
    left = phase_colours(P, M, np.zeros_like(P), o_scale)
    right = phase_colours(P, M, np.full_like(P, o_scale), o_scale)
    ax.imshow(left, origin="lower", extent=(0, 1, 0, 1), interpolation="nearest")
    ax.imshow(right, origin="lower", extent=(1.15, 2.15, 0, 1), interpolation="nearest")
    ax.set_xlim(0, 2.15)
    ax.set_ylim(0, 1)
    ax.set_xticks([0, 1, 1.15, 2.15], ["0", "1", "0", "1"], fontsize=7)
    ax.set_yticks([0, 1], ["0", "1"], fontsize=7)
    ax.set_xlabel("P (schooling)", fontsize=8)
    ax.set_ylabel("M (milling)", fontsize=8)
    ax.set_title(f"colour key\nleft O = 0, right O >= {o_scale:g}", fontsize=8)
    ax.set_label("colour key")
    for spine in ax.spines.values():
        spine.set_visible(False)
    handles = [
        Patch(color=phase_colours(np.array(p), np.array(m), np.array(o), o_scale), label=label)
        for label, p, m, o in COLOUR_KEY
    ]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.6), fontsize=7, frameon=False)


def phase_figure(
    panels: list[tuple[str, dict]],
    o_level: float = 0.3,
    markers: list[tuple[str, tuple[float, float]]] | None = None,
):
    """Phase diagrams side by side, a colour key at the right and a caption under them that
    wraps to the figure's width; each panel is ``(title, results arrays)`` of a sweep. Returns
    the matplotlib figure (the caller saves and closes it)."""
    plt = pyplot()
    width_in = 4.2 * len(panels) + 2.2
    fig = plt.figure(figsize=(width_in, 5.0), layout="constrained")
    grid = fig.add_gridspec(1, len(panels) + 1, width_ratios=[*([1.0] * len(panels)), 0.45])
    for k, (title, arrays) in enumerate(panels):
        ax = fig.add_subplot(grid[0, k])
        P, M, O = (arrays[name].mean(axis=-1) for name in ("P", "M", "O"))
        draw_phase_diagram(ax, arrays["k_att"], arrays["k_par"], P, M, O, title, o_level)
        for label, (x, y) in markers or []:
            ax.plot(x, y, marker="o", mfc="none", mec="yellow", ms=8)
            ax.annotate(label, (x, y), color="yellow", fontsize=7, xytext=(4, 4), textcoords="offset points")
    key = fig.add_subplot(grid[0, -1])
    draw_colour_key(key)
    caption = (
        "Colour: red = P (polarisation, schooling), blue = M (milling), green = O / 0.5 (opacity); "
        "mean over each point's runs. White lines: P = 0.5 dotted, M = 0.5 dashed, "
        f"O = {o_level:g} solid. Circles: the paper's reference points."
    )
    fig.supxlabel(textwrap.fill(caption, int(width_in * CAPTION_CHARS_PER_INCH)), fontsize=8)
    return fig


def sweep_figure(
    path: Path,
    panels: list[tuple[str, dict]],
    o_level: float = 0.3,
    markers: list[tuple[str, tuple[float, float]]] | None = None,
) -> None:
    """:func:`phase_figure` written to ``path`` (PNG, 110 dpi)."""
    plt = pyplot()
    fig = phase_figure(panels, o_level, markers)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def collision_figure(path: Path, arrays: dict, title: str) -> None:
    """Per point: mean share of time with a collision, and agents involved when colliding."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    k_att, k_par = arrays["k_att"], arrays["k_par"]
    dx = (k_att[1] - k_att[0]) / 2 if len(k_att) > 1 else 0.005
    dy = (k_par[1] - k_par[0]) / 2 if len(k_par) > 1 else 0.005
    extent = (k_att[0] - dx, k_att[-1] + dx, k_par[0] - dy, k_par[-1] + dy)
    for ax, name, label in (
        (axes[0], "collision_fraction", "share of time with a collision"),
        (axes[1], "collision_agents", "agents involved (when colliding)"),
    ):
        im = ax.imshow(
            arrays[name].mean(axis=-1).T,
            origin="lower",
            extent=extent,
            aspect="auto",
            interpolation="nearest",
            cmap="magma",
        )
        fig.colorbar(im, ax=ax, label=label)
        ax.set_xlabel("k_att")
        ax.set_ylabel("k_par")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def reference_series_figure(
    path: Path,
    series: list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    title: str,
) -> None:
    """Rows of (trajectory tail, P/M/O series) for named runs.

    Each item: ``(label, t (T,), positions (T, N, 2), headings (T, N), P, M, O (T,))``.
    """
    plt = pyplot()
    fig, axes = plt.subplots(
        len(series), 2, figsize=(12, 3.6 * len(series)), squeeze=False, gridspec_kw={"width_ratios": [1, 2.6]}
    )
    for row, (label, t, pos, _heads, P, M, O) in zip(axes, series):
        ax, axs = row
        tail = t >= t[-1] - 100
        for i in range(pos.shape[1]):
            ax.plot(pos[tail, i, 0], pos[tail, i, 1], lw=0.7)
            ax.plot(pos[-1, i, 0], pos[-1, i, 1], "o", ms=4, color="k")
        ax.plot(0, 0, "rx")
        ax.set_aspect("equal")
        ax.set_title(label, fontsize=9)
        axs.plot(t, P, lw=0.7, label="P")
        axs.plot(t, M, lw=0.7, label="M")
        axs.plot(t, O, lw=0.7, label="O")
        axs.axhline(0.5, color="k", lw=0.5, ls=":")
        axs.set_ylim(0, 1)
        axs.legend(loc="upper right", fontsize=8)
    axes[-1][1].set_xlabel("time (a/U)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
