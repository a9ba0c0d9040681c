"""Figures a person reads without the source: the phase diagram's caption fits and its colours
have a key, metrics.png has y labels and vision's lines over the true ones, and the sweep's
final lines say in words what they mean."""

from __future__ import annotations

import re

import numpy as np
import pytest
from PIL import Image

matplotlib = pytest.importorskip("matplotlib")
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from deploy.run.report import metrics_figure, plot_metrics  # noqa: E402
from sim.commands import sweep_result_lines  # noqa: E402
from sim.figures import phase_colours, phase_figure, sweep_figure  # noqa: E402
from sim.sweep import REFERENCE_POINTS  # noqa: E402


def _grid(n: int = 5, repeats: int = 2) -> dict[str, np.ndarray]:
    k = np.linspace(0, 0.3, n)
    A, B = np.meshgrid(k, k, indexing="ij")
    ones = np.ones((1, 1, repeats))
    return {
        "k_att": k,
        "k_par": k,
        "P": np.clip(3 * A - B, 0, 1)[..., None] * ones,
        "M": np.clip(3 * B - A, 0, 1)[..., None] * ones,
        "O": np.clip(0.6 - A - B, 0, 1)[..., None] * ones,
    }


def _inside(fig, artist) -> bool:
    box = artist.get_window_extent(fig.canvas.get_renderer())
    return box.x0 >= 0 and box.y0 >= 0 and box.x1 <= fig.bbox.width and box.y1 <= fig.bbox.height


@pytest.mark.parametrize("panels", [1, 4])
def test_phase_diagram_caption_fits_and_has_a_colour_key(tmp_path, panels: int) -> None:
    items = [(f"panel {k}: a long title of a sweep, N=10, 3 runs/point", _grid()) for k in range(panels)]
    fig = phase_figure(items, markers=list(REFERENCE_POINTS.items()))
    fig.canvas.draw()
    caption = fig._supxlabel
    assert caption is not None and "red = P" in caption.get_text() and _inside(fig, caption)
    keys = [ax for ax in fig.axes if ax.get_label() == "colour key"]
    assert len(keys) == 1
    key = keys[0]
    assert key.get_xlabel().startswith("P") and key.get_ylabel().startswith("M") and _inside(fig, key)
    legend = key.get_legend()
    names = [t.get_text() for t in legend.get_texts()]
    assert any("schooling" in n for n in names) and any("milling" in n for n in names)
    assert _inside(fig, legend)
    # the key's pure colours are the ones phase_colours gives the named states
    red = phase_colours(np.array(1.0), np.array(0.0), np.array(0.0))
    assert np.allclose(legend.legend_handles[0].get_facecolor()[:3], red)
    plt.close(fig)
    path = tmp_path / "phase_diagram.png"
    sweep_figure(path, items)
    # 4.2 in per panel and 2.2 in for the key, 5 in high, at 110 dpi: not cropped to fit
    assert Image.open(path).size == (round((4.2 * panels + 2.2) * 110), 550)


def _series(n: int = 200) -> dict[str, np.ndarray]:
    t = np.arange(n) * 0.05
    P, M = 0.5 + 0.4 * np.sin(t), 0.3 + 0.2 * np.cos(t)
    return {
        "t_s": t,
        "t_tu": t / 0.25,
        "P": P,
        "M": M,
        "O": 0.2 + 0 * t,
        "P_seen": P + 0.01,
        "M_seen": M - 0.01,
        "collision_agents": np.zeros(n),
    }


def test_metrics_axes_are_labelled_and_vision_is_drawn_over_the_truth(tmp_path) -> None:
    fig = metrics_figure(_series(), {"window_frames": 50}, "a run")
    top, bottom = fig.axes[:2]
    assert top.get_ylabel() and bottom.get_ylabel()
    assert "s" in bottom.get_xlabel() and "start" in bottom.get_xlabel()
    lines = {line.get_label(): line for line in top.get_lines()}
    for m in ("P", "M"):
        true, seen = lines[f"{m} (true poses)"], lines[f"{m} (vision's poses)"]
        assert seen.get_zorder() > true.get_zorder() and seen.get_linestyle() != true.get_linestyle()
    # the x data are the run's seconds, a/U only on the labelled second axis
    assert np.allclose(lines["P (true poses)"].get_xdata(), _series()["t_s"])
    assert any("a/U" in ax.get_xlabel() for ax in top.child_axes)
    plt.close(fig)
    path = tmp_path / "metrics.png"
    plot_metrics(path, _series(), {}, "a run")
    w, h = Image.open(path).size
    assert (w, h) == (990, 660)


def test_sweep_final_lines_read_alone() -> None:
    refs = {
        name: {
            "k_att": xy[0],
            "k_par": xy[1],
            "phase": "swarming",
            "counts": {"schooling": 0, "milling": 1 if name == "milling" else 0, "swarming": 3, "bistable": 0},
            "agreement": {"swarming": 3, "milling": 1}.get(name, 0),
            "runs": 4 if name == "milling" else 3,
        }
        for name, xy in REFERENCE_POINTS.items()
    }
    summary = {"folder": "runs/quick", "grid": {"k_att": [0, 0.1], "k_par": [0, 0.1, 0.2], "repeats": 3}}
    lines = sweep_result_lines("supplemented", {**summary, "reference_points": refs})
    text = "\n".join(lines)
    assert not re.search(r"\(\d+/\d+\)", text)
    assert "runs/quick" in lines[0] and "2 x 3 points" in lines[0]
    bistable = next(line for line in lines if "reference point bistable" in line)
    assert "(k_att 0.2, k_par 0.25)" in bistable and "swarming in 3 of 3 runs" in bistable
    assert "paper reports bistable" in bistable and "0 of 3 agree" in bistable
    assert "as the paper reports" in next(line for line in lines if "point swarming" in line)
    assert "milling in 1, swarming in 3 of 4 runs" in text
