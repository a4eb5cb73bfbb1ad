"""Layout checks of a matplotlib figure, read from matplotlib itself (window extents with the renderer).

:func:`layout_problems` draws the figure once (without writing any file) and returns what a reader would
call broken, as sentences naming the artists; an empty list means the layout is sound:

* an axes that keeps less than a sane share of the figure (an event label or a legend that squashes it:
  its height below ``min_height_frac`` of the figure's, or its width below ``min_width_frac``), an axes
  that sits (partly) off the canvas, two axes that overlap;
* a text that falls (partly) outside the canvas (a cut-off y-label, an event label past the edge);
* two texts that overlap: titles, axis labels, tick labels, legend entries, event labels, notes
  (overlapping tick labels of one axis are the same fault as a label over a title).

Axes whose gid is in ``decoration_gids`` (e.g. an event strip: a row of the layout that holds only labels)
are exempt from the share rule; their texts are checked like any other. Text extents are shrunk by
``tolerance_px`` on every side before the overlap test, so texts that merely touch pass.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.axis import Axis
from matplotlib.figure import Figure
from matplotlib.text import Text
from matplotlib.transforms import Bbox

__all__ = ["EVENT_STRIP_GID", "LayoutError", "assert_layout", "layout_problems"]

EVENT_STRIP_GID = "event-strip"
"""The gid of an axes that holds only event labels (exempt from the share rule)."""


class LayoutError(AssertionError):
    """A figure's layout is broken (the message lists every problem)."""


@dataclass(frozen=True)
class _Item:
    what: str
    bbox: Bbox


def assert_layout(fig: Figure, name: str = "figure", *, min_height_frac: float | None = None,
                  min_width_frac: float = 0.3) -> None:
    """Raise :class:`LayoutError` listing every problem :func:`layout_problems` finds."""
    problems = layout_problems(fig, min_height_frac=min_height_frac, min_width_frac=min_width_frac)
    if problems:
        raise LayoutError(f"{name}: " + "; ".join(problems))


def layout_problems(fig: Figure, *, min_height_frac: float | None = None, min_width_frac: float = 0.3,
                    tolerance_px: float = 1.0, decoration_gids: Iterable[str] = (EVENT_STRIP_GID,)) -> list[str]:
    """Problems of ``fig``'s layout (see the module docstring); ``min_height_frac`` defaults to 0.3 / n
    for n data axes stacked in a column (0.3 for a single row)."""
    fig.draw_without_rendering()
    renderer = fig.canvas.get_renderer()      # type: ignore[attr-defined]
    canvas = Bbox.from_bounds(0, 0, fig.bbox.width, fig.bbox.height)
    problems: list[str] = []
    skip = set(decoration_gids)
    data_axes = [ax for ax in fig.axes if ax.get_visible() and ax.get_gid() not in skip]
    problems += _axes_problems(data_axes, fig, canvas, min_height_frac, min_width_frac, tolerance_px)
    items = _texts(fig, renderer)
    for it in items:
        if not _inside(it.bbox, canvas, tolerance_px):
            problems.append(f"{it.what} falls outside the canvas ({_fmt(it.bbox)} in {_fmt(canvas)})")
    shrunk = [(it, _shrink(it.bbox, tolerance_px)) for it in items]
    for i, (a, ba) in enumerate(shrunk):
        for b, bb in shrunk[i + 1:]:
            if ba.overlaps(bb) and _area(_intersection(ba, bb)) > 0:
                problems.append(f"{a.what} overlaps {b.what}")
    return problems


# --------------------------------------------------------------------------------------------- helpers


def _axes_problems(axes: list[Axes], fig: Figure, canvas: Bbox, min_height_frac: float | None,
                   min_width_frac: float, tol: float) -> list[str]:
    out: list[str] = []
    if not axes:
        return out
    columns: dict[int, int] = {}
    for ax in axes:                              # axes stacked in one column share its left edge
        key = round(ax.get_position().x0 * 100)
        columns[key] = columns.get(key, 0) + 1
    for ax in axes:
        bb = ax.get_window_extent()
        name = _axes_name(ax)
        n_stacked = columns[round(ax.get_position().x0 * 100)]
        h_min = min_height_frac if min_height_frac is not None else 0.3 / n_stacked
        h_frac, w_frac = bb.height / fig.bbox.height, bb.width / fig.bbox.width
        if h_frac < h_min:
            out.append(f"{name} keeps {h_frac:.1%} of the figure's height (< {h_min:.1%})")
        if w_frac < min_width_frac / max(1, len(columns)):
            out.append(f"{name} keeps {w_frac:.1%} of the figure's width (< {min_width_frac / len(columns):.1%})")
        if not _inside(bb, canvas, tol):
            out.append(f"{name} sits off the canvas ({_fmt(bb)})")
    for i, a in enumerate(axes):
        for b in axes[i + 1:]:
            ia = _shrink(a.get_window_extent(), tol)
            ib = _shrink(b.get_window_extent(), tol)
            if ia.overlaps(ib) and _area(_intersection(ia, ib)) > 0:
                out.append(f"{_axes_name(a)} overlaps {_axes_name(b)}")
    return out


def _axes_name(ax: Axes) -> str:
    label = ax.get_ylabel() or ax.get_title(loc="left") or ax.get_title() or ax.get_gid() or "?"
    return f"axes {label!r}"


def _texts(fig: Figure, renderer: object) -> list[_Item]:
    """Every visible, non-empty text that is drawn, with what it is (invisible subtrees are skipped)."""
    items: list[_Item] = []
    for artist in _walk(fig):
        if isinstance(artist, Axis):
            ax = artist.axes
            for tick_label in _drawn_tick_labels(artist):
                items.append(_Item(f"tick label {tick_label.get_text()!r} of {_axes_name(ax)}",
                                   tick_label.get_window_extent(renderer)))     # type: ignore[arg-type]
            for text in (artist.label, artist.offsetText):
                if text.get_visible() and text.get_text().strip():
                    items.append(_Item(f"text {_short(text.get_text())!r}",
                                       text.get_window_extent(renderer)))       # type: ignore[arg-type]
        elif isinstance(artist, Text) and artist.get_text().strip():
            items.append(_Item(f"text {_short(artist.get_text())!r}",
                               artist.get_window_extent(renderer)))             # type: ignore[arg-type]
    return items


def _walk(artist: Artist) -> Iterator[Artist]:
    """``artist`` and its visible descendants; an Axis is yielded whole (its ticks are read apart)."""
    if not artist.get_visible():
        return
    yield artist
    if isinstance(artist, Axis):
        return
    for child in artist.get_children():
        yield from _walk(child)


def _drawn_tick_labels(axis: Axis) -> list[Text]:
    lo, hi = sorted(axis.get_view_interval())
    span = hi - lo
    out: list[Text] = []
    for tick in (*axis.get_major_ticks(), *axis.get_minor_ticks()):
        loc = tick.get_loc()
        if loc is None or not lo - 1e-9 * span <= loc <= hi + 1e-9 * span:
            continue
        for lab in (tick.label1, tick.label2):
            if lab.get_visible() and lab.get_text().strip():
                out.append(lab)
    return out


def _inside(bb: Bbox, canvas: Bbox, tol: float) -> bool:
    return (bb.x0 >= canvas.x0 - tol and bb.y0 >= canvas.y0 - tol and bb.x1 <= canvas.x1 + tol
            and bb.y1 <= canvas.y1 + tol)


def _shrink(bb: Bbox, px: float) -> Bbox:
    return Bbox.from_extents(bb.x0 + px, bb.y0 + px, bb.x1 - px, bb.y1 - px)


def _intersection(a: Bbox, b: Bbox) -> Bbox:
    return Bbox.from_extents(max(a.x0, b.x0), max(a.y0, b.y0), min(a.x1, b.x1), min(a.y1, b.y1))


def _area(bb: Bbox) -> float:
    return max(0.0, bb.width) * max(0.0, bb.height)


def _short(text: str, n: int = 40) -> str:
    return text if len(text) <= n else text[: n - 1] + "…"


def _fmt(bb: Bbox) -> str:
    return f"[{bb.x0:.0f}, {bb.y0:.0f}, {bb.x1:.0f}, {bb.y1:.0f}] px"
