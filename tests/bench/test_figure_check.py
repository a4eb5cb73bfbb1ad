"""The layout checker finds what a reader calls broken, from matplotlib's own extents: the faults the old
figures had (an axes squashed by a long rotated event label, overlapping tick labels, a cut-off y-label,
labels over a title), and it passes a sound figure."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.transforms import blended_transform_factory

from bench.figure_check import LayoutError, assert_layout, layout_problems


def _stack(n: int = 3, layout: str | None = "constrained") -> tuple[Figure, list]:
    fig = Figure(figsize=(8, 6), dpi=100, layout=layout)
    FigureCanvasAgg(fig)
    axes = list(fig.subplots(n, 1, sharex=True))
    for i, ax in enumerate(axes):
        ax.plot(np.arange(10), np.arange(10) * (i + 1))
        ax.set_ylabel(f"signal {i} [unit]")
    axes[-1].set_xlabel("time [s]")
    fig.suptitle("a sound figure")
    return fig, axes


def test_a_sound_figure_passes() -> None:
    fig, _ = _stack()
    assert layout_problems(fig) == []
    assert_layout(fig)


def test_a_long_rotated_event_label_in_the_layout_squashes_the_axes() -> None:
    """The old figures: "bench up: CONTROLLER, ..." drawn rotated at the top of the first axes, in the layout."""
    fig, axes = _stack()
    top = axes[0]
    top.text(0.5, 0.98, " bench up: CONTROLLER, GAP_LEFT, GAP_RIGHT, COIL_LEFT, COIL_RIGHT, TRAVEL_DRIVE",
             transform=blended_transform_factory(top.transData, top.transAxes), rotation=90, va="top", fontsize=7)
    problems = layout_problems(fig)
    assert any("keeps" in p and "height" in p for p in problems), problems
    with pytest.raises(LayoutError, match="height"):
        assert_layout(fig, "pose")


def test_overlapping_tick_labels_are_found() -> None:
    fig = Figure(figsize=(8, 1.6), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.set_yticks(range(20), [f"L#{k}" for k in range(20)], fontsize=9)    # 20 labels on a short axes
    problems = layout_problems(fig, min_height_frac=0.0)
    assert any("tick label" in p and "overlaps tick label" in p for p in problems), problems


def test_a_cut_off_label_and_a_text_off_the_canvas_are_found() -> None:
    fig, axes = _stack(2, layout=None)
    axes[0].set_position((0.0, 0.55, 0.9, 0.4))           # no room left of the axes for its y-label
    fig.text(0.95, 0.5, "a note that runs past the right edge of the canvas")
    problems = layout_problems(fig)
    assert any("signal 0" in p and "outside the canvas" in p for p in problems), problems
    assert any("a note that runs" in p and "outside the canvas" in p for p in problems), problems


def test_text_over_a_title_is_found_and_invisible_text_is_not() -> None:
    fig, axes = _stack(2)
    axes[0].set_title("left side", loc="left")
    fig.draw_without_rendering()
    fig.set_layout_engine("none")
    title = axes[0].title if axes[0].get_title() else axes[0]._left_title
    x, y = title.get_position()
    hidden = axes[0].text(x, y, "hidden", transform=title.get_transform(), visible=False)
    assert layout_problems(fig) == []
    axes[0].text(x, y, "an event label", transform=title.get_transform(), va="baseline")
    problems = layout_problems(fig)
    assert any("'left side'" in p and "event label" in p for p in problems), problems
    assert not any("hidden" in p for p in problems)
    assert hidden.get_visible() is False
