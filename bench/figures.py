"""Paper-style PNG figures of one run (:class:`bench.trace.Trace`).

:func:`build_figures` lays out the run's figures (bare :class:`matplotlib.figure.Figure` objects on their
own Agg canvas: no pyplot global state) and :func:`write_figures` saves them:

===================  ==========================================================================================
file                 content
===================  ==========================================================================================
pose.png             while levitating (and travelling): heave deviation from the reference z - z_ref [um],
                     roll [mrad], pitch [mrad]; truth solid, Kalman estimate dashed (the papers' Fig. 2 and 11)
lift_landing.png     the whole run: heave z [mm] with z_ref (lift, hover, landing, a drop), and the tracking
                     error z - z_ref [um] while the loop is on
gaps.png             gap of the active magnets [mm] (true solid, measured lighter), left/right side
currents.png         coil currents [A] (actual solid, commanded dashed) of the magnets that carried any
forces.png           magnet forces [N], the same magnets
virtual_inputs.png   F [N], F_q [N], alpha [-] while levitated; only for controllers that have virtual inputs
travel.png           only when the tray travels: x_cg [m] and the active set (magnet vs time)
===================  ==========================================================================================

Magnets k = 0..9 are the left side and 10..19 the right side; both are labelled #1..#10 as in the paper
(``#{k % 10 + 1}``) and share the colour of their position on the side.

**Layout.** Every time figure has the same rows whatever its events: an event strip on top (an axes with
no decorations, gid :data:`bench.figure_check.EVENT_STRIP_GID`), then the data axes; the layout is computed
once (constrained layout) and frozen before the event labels go in, which are left out of the layout
(``in_layout=False``) and placed in the strip in up to three rows so that no two labels overlap and no
event line runs through a label (a label that fits nowhere is shortened, and as a last resort left out:
its line stays, the run report's timeline has every event). Events at the same time share one label.

**Valid data only.** Estimates are drawn only while the loop is on (a levitated state); every sample
outside the physical envelope (:data:`ENVELOPE`) is masked; the y-limits are set from the drawn data
(never autoscaled to a non-finite value), and an estimate that leaves the truth by more than three times
the truth's own range (a diverged filter) is masked too, with a note naming when.

**Decimation.** Lines are decimated to the figure's pixel width: per pixel column the minimum and the
maximum sample (in time order, at their own times), so spikes survive and at most
``2 x`` :data:`COLUMNS` points are drawn per line.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, overload

import numpy as np
import numpy.typing as npt
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.font_manager import FontProperties
from matplotlib.layout_engine import ConstrainedLayoutEngine
from matplotlib.lines import Line2D
from matplotlib.transforms import blended_transform_factory, offset_copy

from bench.figure_check import EVENT_STRIP_GID
from bench.trace import N_MAGNETS, FloatArray, Trace
from controller.statemachine import LEVITATED, State

__all__ = ["COLUMNS", "ENVELOPE", "FIGURE_NAMES", "SAVE_OPTIONS", "VIRTUAL_INPUT_CONTROLLERS", "EventStrip",
           "build_figures", "decimate", "freeze_layout", "new_figure", "new_time_figure", "robust_limits",
           "write_figures"]

FIGSIZE = (8.0, 6.0)
DPI = 150
COLUMNS = int(FIGSIZE[0] * DPI)
"""Pixel columns of a figure: lines are decimated to a min/max pair per column."""
SAVE_OPTIONS: dict[str, Any] = {"dpi": DPI, "pil_kwargs": {"compress_level": 1}}
"""How a figure is saved: zlib level 1 encodes a figure's PNG in about 0.6 times the time of the default
level 6 for 1.15 times the bytes (the same pixels)."""

FIGURE_NAMES = ("pose", "lift_landing", "gaps", "currents", "forces", "virtual_inputs", "travel")

VIRTUAL_INPUT_CONTROLLERS = frozenset({"pose"})
"""Controller kinds whose allocation runs on the virtual inputs F, F_q, alpha (controller (c))."""

ENVELOPE = {"heave_m": 20e-3, "angle_rad": 50e-3}
"""Physical bounds of the pose [m], [rad]: the tray moves between its pads (gap 10.3 mm) and the magnets
(gap 0): |z| <= 5.3 mm, |roll|, |pitch| <= 10.3 mm / 0.5 m = 21 mrad; anything beyond these generous
bounds is a diverged estimate, not a pose."""

_N_SIDE = N_MAGNETS // 2
_SIDES = (("left side", range(0, _N_SIDE)), ("right side", range(_N_SIDE, N_MAGNETS)))
_COLOURS = [colormaps["tab10"](i) for i in range(10)]  # one colour per position on a side, #1..#10
_HOLDING = (int(State.LEVITATING), int(State.TRAVELLING))
_LOOP_ON = tuple(int(s) for s in LEVITATED)
_TRUTH: dict[str, Any] = {"color": "C0", "linewidth": 1.1}
_ESTIMATE: dict[str, Any] = {"color": "C1", "linewidth": 1.0, "linestyle": (0, (4, 2))}
_REF: dict[str, Any] = {"color": "k", "linewidth": 0.9, "linestyle": ":"}
_LEGEND: dict[str, Any] = {"fontsize": 7.5, "frameon": False, "handlelength": 2.2, "labelspacing": 0.3}

STRIP_ROWS = 3
_STRIP_HEIGHT_IN = 0.42
_EVENT_FONT = 7.0
_EVENT_LINE: dict[str, Any] = {"color": "0.45", "linewidth": 0.7, "linestyle": (0, (5, 3)), "zorder": 0.8}
_MAX_LABEL = 46


def write_figures(trace: Trace, out_dir: Path, *, title: str, events: Sequence[tuple[float, str]] = (),
                  controller_kind: str | None = None, only: Collection[str] | None = None) -> list[Path]:
    """Write the run's figures as PNGs into ``out_dir`` (created if needed) and return their paths
    (``only``: just those of these names the run has, see :func:`build_figures`).

    ``events`` are ``(time [s], label)`` pairs drawn as labelled vertical lines on every time figure;
    events outside a figure's time window are not drawn. Each figure's title is ``f"{title}: {what}"``.
    ``controller_kind`` decides whether the virtual inputs are drawn (None: when they vary while levitated).
    Raises ``ValueError`` if the trace has fewer than two filled rows (nothing is written).
    """
    out_dir = Path(out_dir)
    paths: list[Path] = []
    for name, fig in build_figures(trace, title=title, events=events, controller_kind=controller_kind,
                                   only=only):
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / f"{name}.png"
        fig.savefig(path, **SAVE_OPTIONS)
        paths.append(path)
        fig.clear()
    return paths


def build_figures(trace: Trace, *, title: str, events: Sequence[tuple[float, str]] = (),
                  controller_kind: str | None = None, only: Collection[str] | None = None
                  ) -> Iterator[tuple[str, Figure]]:
    """The run's figures, laid out and frozen, one at a time as ``(name, figure)`` (see the module doc);
    ``only``: just these of them."""
    tr = trace.view()
    if tr.length < 2:
        raise ValueError(f"trace has {tr.length} rows; need at least 2 to plot")
    run = _Run.of(tr)
    builders = [("pose", _pose), ("lift_landing", _lift_landing), ("gaps", _gaps), ("currents", _currents),
                ("forces", _forces)]
    if _has_virtual_inputs(run, controller_kind):
        builders.append(("virtual_inputs", _virtual_inputs))
    if _travels(run):
        builders.append(("travel", _travel))
    for name, build in builders:
        if only is None or name in only:
            yield name, build(run, title, events)


# ------------------------------------------------------------------------------------ shared machinery


def decimate(t: FloatArray, y: npt.NDArray[Any], columns: int = COLUMNS,
             span: tuple[float, float] | None = None) -> tuple[FloatArray, FloatArray]:
    """Min/max per pixel column of ``y`` ((n,) or (n, m)) against ``t`` ((n,), increasing).

    The span (default: t's finite range) is cut into ``columns`` equal time columns; each column that holds
    samples contributes its minimum and its maximum sample in time order, at their own times (so the
    returned x has the shape of the returned y). NaNs are ignored within a column; a column whose samples
    are all NaN gives NaN (a break in the line). Traces with at most ``2 columns`` rows are returned whole.
    """
    y = np.asarray(y, dtype=float)
    y2 = y.reshape(y.shape[0], -1)
    n, m = y2.shape
    if n <= 2 * columns:
        return np.broadcast_to(t[:, None], (n, m)).reshape(y.shape).copy(), y
    lo, hi = span if span is not None else (float(np.nanmin(t)), float(np.nanmax(t)))
    width = (hi - lo) / columns if hi > lo else 1.0
    col = np.clip(((t - lo) / width).astype(np.int64, copy=False), 0, columns - 1)
    starts = np.flatnonzero(np.r_[True, col[1:] != col[:-1]])       # t increasing: columns are runs
    nan = np.isnan(y2)
    imin = np.minimum.reduceat(np.where(nan, np.inf, y2), starts, axis=0)
    imax = np.maximum.reduceat(np.where(nan, -np.inf, y2), starts, axis=0)
    # positions of the minimum and maximum inside each run (first occurrence)
    run_id = np.repeat(np.arange(starts.size), np.diff(np.r_[starts, n]))
    rows = np.arange(n)[:, None]
    big = np.int64(n)
    at_min = np.where(y2 == imin[run_id], rows, big)
    at_max = np.where(y2 == imax[run_id], rows, big)
    pmin = np.minimum.reduceat(at_min, starts, axis=0)
    pmax = np.minimum.reduceat(at_max, starts, axis=0)
    empty = ~np.isfinite(imin)
    first = np.broadcast_to(starts[:, None], pmin.shape)
    pmin = np.where(empty, first, pmin)
    pmax = np.where(empty, first, pmax)
    idx = np.stack([np.minimum(pmin, pmax), np.maximum(pmin, pmax)], axis=1).reshape(2 * starts.size, m)
    ys = np.take_along_axis(y2, idx, axis=0)
    ys = np.where(np.repeat(empty, 2, axis=0), np.nan, ys)
    xs = t[idx]
    if y.ndim == 1:
        return xs[:, 0], ys[:, 0]
    return xs, ys


def robust_limits(primary: Sequence[npt.NDArray[Any]], secondary: Sequence[npt.NDArray[Any]] = (),
                  *, floor: float) -> tuple[float, float] | None:
    """y-limits from the finite samples of ``primary`` (else of ``secondary``), padded by 6 % and to at
    least ``floor`` in height; None when nothing is finite. Secondary samples widen the limits only where
    they are finite (callers mask diverged ones first, :func:`mask_diverged`)."""
    def finite(arrays: Sequence[npt.NDArray[Any]]) -> FloatArray:
        vals = [np.asarray(a, dtype=float).ravel() for a in arrays]
        allv = np.concatenate(vals) if vals else np.empty(0)
        return allv[np.isfinite(allv)]

    p, s = finite(primary), finite(secondary)
    vals = np.concatenate([p, s])
    if vals.size == 0:
        return None
    lo, hi = float(vals.min()), float(vals.max())
    pad = max(0.06 * (hi - lo), 0.0)
    lo, hi = lo - pad, hi + pad
    if hi - lo < floor:
        mid = 0.5 * (lo + hi)
        lo, hi = mid - floor / 2, mid + floor / 2
    return lo, hi


def mask_diverged(estimate: FloatArray, truth: FloatArray, *, floor: float) -> tuple[FloatArray, float | None]:
    """``estimate`` with the samples that leave ``truth`` by more than max(3 x truth's range, floor) masked
    (where the truth is known), and the time index of the first masked sample (None if none)."""
    p = truth[np.isfinite(truth)]
    if p.size == 0:
        return estimate, None
    tol = max(3.0 * float(np.ptp(p)), floor)
    bad = np.isfinite(estimate) & np.isfinite(truth) & (np.abs(estimate - truth) > tol)
    if not bad.any():
        return estimate, None
    return np.where(bad, np.nan, estimate), float(np.flatnonzero(bad)[0])


def _apply_limits(ax: Axes, limits: tuple[float, float] | None) -> None:
    if limits is not None:
        ax.set_ylim(*limits)
    else:
        ax.set_ylim(-1.0, 1.0)
        ax.text(0.5, 0.5, "no valid samples", transform=ax.transAxes, ha="center", va="center",
                fontsize=9, color="0.4")


@dataclass(frozen=True)
class EventStrip:
    """Places event labels in the strip axes above the data axes: see the module docstring."""

    fig: Figure
    strip: Axes
    axes: Sequence[Axes]

    def draw(self, events: Sequence[tuple[float, str]], window: tuple[float, float]) -> None:
        marks = merge_events(events, window, self._tolerance(window))
        for t_ev, _ in marks:
            for ax in self.axes:
                ax.axvline(t_ev, **_EVENT_LINE)
        freeze_layout(self.fig)
        renderer = self.fig.canvas.get_renderer()         # type: ignore[attr-defined]
        font = FontProperties(size=_EVENT_FONT)
        x0, x1 = self.strip.bbox.x0, self.strip.bbox.x1
        pad = 3.0 * self.fig.dpi / 72.0                    # 3 pt between a line and its label, in px
        gap = 3.0 * self.fig.dpi / 72.0
        trans = blended_transform_factory(self.strip.transData, self.strip.transAxes)
        pxs = [float(self.strip.transData.transform((t_ev, 0.0))[0]) for t_ev, _ in marks]
        variants = [[(text, float(renderer.get_text_width_height_descent(text, font, ismath=False)[0]))
                     for text in _shortened(label)] for _, label in marks]
        placements = place_labels(pxs, variants, (x0, x1), pad=pad, gap=gap, rows=STRIP_ROWS)
        for (t_ev, _), placed in zip(marks, placements, strict=True):
            if placed is None:
                continue                         # its line stays in the data axes; the report lists it
            y = (placed.row + 0.5) / STRIP_ROWS
            self.strip.plot([t_ev, t_ev], [0.0, y + 0.5 / STRIP_ROWS], transform=trans, clip_on=False,
                            **{**_EVENT_LINE, "linestyle": "-"})
            self.strip.text(t_ev, y, placed.text,
                            transform=offset_copy(trans, fig=self.fig, x=placed.side * 3.0, units="points"),
                            ha="left" if placed.side > 0 else "right", va="center", fontsize=_EVENT_FONT,
                            color="0.15", in_layout=False, clip_on=False, parse_math=False)

    def _tolerance(self, window: tuple[float, float]) -> float:
        """Events closer than 3 px share a label."""
        return 3.0 * (window[1] - window[0]) / COLUMNS


@dataclass(frozen=True)
class Placement:
    """Where one event label goes: its text, its row in the strip (0 = nearest the axes), its side of the
    event line (+1 right, -1 left) and its extent [a, b] in pixels."""

    text: str
    row: int
    side: int
    a: float
    b: float


def place_labels(pxs: Sequence[float], variants: Sequence[Sequence[tuple[str, float]]],
                 bounds: tuple[float, float], *, pad: float, gap: float, rows: int,
                 budget: int = 4000) -> list[Placement | None]:
    """Place one label per event line (at ``pxs`` [px], in time order) in ``rows`` rows within ``bounds``.

    Each event has text variants (full first, then shorter) with their widths [px]. A label sits beside
    its line (``pad`` px away), and its line runs up from the axes through every lower row: a placement is
    valid when no two labels in a row come closer than ``gap`` px, no line runs through a label, and no
    label leaves the bounds. Depth-first search over (variant, row, side), best first, scoring the full
    text 3, a shortened one 2 and 1, none 0; it returns the best assignment found within ``budget`` nodes.
    """
    n = len(pxs)
    options: list[list[tuple[int, Placement]]] = []
    for px, texts in zip(pxs, variants, strict=True):
        opts: list[tuple[int, Placement]] = []
        for i, (text, width) in enumerate(texts):
            score = max(1, 3 - i - texts[0][0].endswith("…"))
            for row in range(rows):
                for side in (1, -1):
                    a, b = (px + pad, px + pad + width) if side > 0 else (px - pad - width, px - pad)
                    if a >= bounds[0] and b <= bounds[1]:
                        opts.append((score, Placement(text, row, side, a, b)))
        options.append(opts)
    best: list[Placement | None] = [None] * n
    best_score = -1
    chosen: list[Placement | None] = []
    nodes = 0

    def fits(k: int, p: Placement) -> bool:
        px = pxs[k]
        for j, q in enumerate(chosen):
            if q is None:
                continue
            if q.row == p.row and p.a - gap < q.b and q.a < p.b + gap:
                return False
            qx = pxs[j]
            if q.row >= p.row and p.a - gap <= qx <= p.b + gap:      # its line runs through this label
                return False
            if p.row >= q.row and q.a - gap <= px <= q.b + gap:      # this line runs through its label
                return False
        return True

    def search(k: int, score: int) -> None:
        nonlocal best, best_score, nodes
        nodes += 1
        if score + 3 * (n - k) <= best_score or nodes > budget:
            return
        if k == n:
            best, best_score = list(chosen), score
            return
        for value, p in options[k]:
            if fits(k, p):
                chosen.append(p)
                search(k + 1, score + value)
                chosen.pop()
                if nodes > budget:
                    return
        chosen.append(None)
        search(k + 1, score)
        chosen.pop()

    search(0, 0)
    return best


def merge_events(events: Sequence[tuple[float, str]], window: tuple[float, float], tolerance: float
                 ) -> list[tuple[float, str]]:
    """Events inside ``window``, tidied (``state X`` -> ``X``, ``bench up: ...`` -> ``bench up``), those
    within ``tolerance`` [s] of the previous one merged into one label (``a · b``), in time order."""
    out: list[tuple[float, list[str]]] = []
    for t_ev, raw in sorted(events, key=lambda e: e[0]):
        if not (math.isfinite(t_ev) and window[0] <= t_ev <= window[1]):
            continue
        label = _tidy(raw)
        if out and t_ev - out[-1][0] <= tolerance:
            if label not in out[-1][1]:
                out[-1][1].append(label)
        else:
            out.append((t_ev, [label]))
    return [(t, " · ".join(labels)) for t, labels in out]


def _tidy(label: str) -> str:
    label = " ".join(label.split())
    if label.startswith("state "):
        label = label[len("state "):]
    if label.startswith("bench up:"):
        label = "bench up"
    return label


def _shortened(label: str) -> Iterator[str]:
    """The label, then shorter versions of it (at a word boundary where possible, with an ellipsis)."""
    if len(label) <= _MAX_LABEL:
        yield label
    for n in (_MAX_LABEL, 30, 20, 12):
        if len(label) > n:
            cut = label[: n - 1]
            space = cut.rfind(" ")
            if space > n // 2:
                cut = cut[:space]
            yield cut.rstrip(" ·,:") + "…"


def freeze_layout(fig: Figure) -> None:
    """Lay ``fig`` out once with matplotlib's constrained layout and keep it: the figure has no layout
    engine, so what is added afterwards (event labels) cannot move anything, and saving does not lay it
    out (or draw it) again."""
    ConstrainedLayoutEngine(h_pad=0.04, w_pad=0.04).execute(fig)


def new_figure(figsize: tuple[float, float] = FIGSIZE) -> Figure:
    """A bare figure on its own Agg canvas (no pyplot state), to be laid out by :func:`freeze_layout`."""
    fig = Figure(figsize=figsize, dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


@overload
def new_time_figure(n_rows: int, *, height_ratios: Sequence[float] | None = ..., title: str = ...,
                    strip: Literal[True] = ...) -> tuple[Figure, Axes, list[Axes]]: ...
@overload
def new_time_figure(n_rows: int, *, height_ratios: Sequence[float] | None = ..., title: str = ...,
                    strip: bool) -> tuple[Figure, Axes | None, list[Axes]]: ...
def new_time_figure(n_rows: int, *, height_ratios: Sequence[float] | None = None, title: str = "",
                    strip: bool = True) -> tuple[Figure, Axes | None, list[Axes]]:
    """A figure with an event strip on top (unless ``strip`` is False: a kind of figure that never has
    events) and ``n_rows`` data axes sharing the time axis."""
    fig = new_figure()
    ratios = list(height_ratios) if height_ratios is not None else [1.0] * n_rows
    data_in = FIGSIZE[1] * 0.72                          # about the height the data rows get
    strip_ratio = sum(ratios) * _STRIP_HEIGHT_IN / data_in
    rows = [strip_ratio, *ratios] if strip else ratios
    all_axes = list(np.atleast_1d(fig.subplots(len(rows), 1, sharex=True, height_ratios=rows,
                                               gridspec_kw={"hspace": 0.02})))
    strip_ax: Axes | None = None
    if strip:
        strip_ax, all_axes = all_axes[0], all_axes[1:]
        strip_ax.set_gid(EVENT_STRIP_GID)
        strip_ax.set_axis_off()
    if title:
        fig.suptitle(title, fontsize=11)
    return fig, strip_ax, all_axes


def _finish(fig: Figure, strip: Axes, axes: list[Axes], window: tuple[float, float],
            events: Sequence[tuple[float, str]]) -> Figure:
    axes[0].set_xlim(*window)
    strip.set_xlim(*window)
    for ax in axes:
        ax.grid(True, linewidth=0.4, alpha=0.6)
    axes[-1].set_xlabel("time [s]")
    EventStrip(fig, strip, axes).draw(events, window)
    return fig


# ------------------------------------------------------------------------------------------- the run


@dataclass(frozen=True)
class _Run:
    """The trace with the masks every figure needs."""

    tr: Trace
    loop_on: npt.NDArray[np.bool_]
    holding: npt.NDArray[np.bool_]
    span: tuple[float, float]

    @classmethod
    def of(cls, tr: Trace) -> _Run:
        t = tr.t
        finite = t[np.isfinite(t)]
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        if hi <= lo:
            hi = lo + 1e-3
        state = tr.state.astype(np.int64)
        return cls(tr=tr, loop_on=np.isin(state, _LOOP_ON), holding=np.isin(state, _HOLDING), span=(lo, hi))

    def window(self, mask: npt.NDArray[np.bool_]) -> tuple[float, float] | None:
        """From the first to the last sample of ``mask``, and the period after it (where the state
        change that ends it is stamped)."""
        t = self.tr.t[mask & np.isfinite(self.tr.t)]
        if t.size < 2 or t[-1] <= t[0]:
            return None
        dt = float(np.median(np.diff(t[: min(t.size, 100)])))
        return float(t[0]), min(float(t[-1]) + 1.5 * dt, self.span[1])

    def line(self, ax: Axes, y: npt.NDArray[Any], window: tuple[float, float] | None = None,
             **kw: Any) -> None:
        """Plot ``y`` against time, only the rows inside ``window``, decimated to the pixel columns."""
        t = self.tr.t
        if window is not None:
            sel = (t >= window[0]) & (t <= window[1])
            t, y = t[sel], y[sel]
        xs, ys = decimate(t, y, span=window)
        ax.plot(xs, ys, **kw)


def _envelope(values: FloatArray, bound: float) -> FloatArray:
    return np.where(np.isfinite(values) & (np.abs(values) <= bound), values, np.nan)


def _legend(fig: Figure, handles: list[Line2D]) -> None:
    fig.legend(handles=handles, loc="outside right center", **_LEGEND)


def _style_handles() -> list[Line2D]:
    return [Line2D([], [], label="truth", **_TRUTH), Line2D([], [], label="estimate", **_ESTIMATE)]


# ------------------------------------------------------------------------------------------- figures


def _pose(run: _Run, title: str, events: Sequence[tuple[float, str]]) -> Figure:
    tr = run.tr
    window = run.window(run.holding) or run.window(run.loop_on) or run.span
    shown = run.holding if run.holding.any() else (run.loop_on if run.loop_on.any() else np.ones_like(run.loop_on))
    what = "pose while levitating" if run.holding.any() else "pose (never levitated)"
    fig, strip, axes = new_time_figure(3, title=f"{title}: {what}")
    z_ref = np.where(np.isfinite(tr.z_ref), tr.z_ref, 0.0)
    rows = [
        ("heave z − z$_{ref}$ [µm]", 1e6, tr.z - z_ref, tr.z_hat - z_ref, ENVELOPE["heave_m"], 2.0),
        ("roll [mrad]", 1e3, tr.roll, tr.roll_hat, ENVELOPE["angle_rad"], 0.005),
        ("pitch [mrad]", 1e3, tr.pitch, tr.pitch_hat, ENVELOPE["angle_rad"], 0.005),
    ]
    for ax, (ylabel, scale, truth, est, bound, floor) in zip(axes, rows, strict=True):
        truth = np.where(shown, _envelope(truth, bound), np.nan) * scale
        est = np.where(shown & run.loop_on, _envelope(est, bound), np.nan) * scale
        est, first_bad = mask_diverged(est, truth, floor=10 * floor)
        run.line(ax, truth, window, **_TRUTH)
        run.line(ax, est, window, **_ESTIMATE)
        ax.set_ylabel(ylabel)
        _apply_limits(ax, robust_limits([truth], [est], floor=floor))
        if first_bad is not None:
            ax.set_title(f"estimate diverged: masked from {tr.t[int(first_bad)]:.3f} s", loc="right",
                         fontsize=7.5, color="0.3")
    _legend(fig, _style_handles())
    return _finish(fig, strip, axes, window, events)


def _lift_landing(run: _Run, title: str, events: Sequence[tuple[float, str]]) -> Figure:
    tr = run.tr
    fig, strip, axes = new_time_figure(2, height_ratios=[1.6, 1.0], title=f"{title}: lift and landing")
    ax_z, ax_e = axes
    truth = _envelope(tr.z, ENVELOPE["heave_m"])
    est = np.where(run.loop_on, _envelope(tr.z_hat, ENVELOPE["heave_m"]), np.nan)
    est, _ = mask_diverged(est, truth, floor=1e-3)
    run.line(ax_z, truth * 1e3, **_TRUTH)
    run.line(ax_z, est * 1e3, **_ESTIMATE)
    run.line(ax_z, np.where(run.loop_on, tr.z_ref, np.nan) * 1e3, **_REF)
    ax_z.set_ylabel("heave z [mm]")
    _apply_limits(ax_z, robust_limits([truth * 1e3], [est * 1e3], floor=0.5))
    err = np.where(run.loop_on, truth - tr.z_ref, np.nan) * 1e6
    err_est = np.where(run.loop_on, est - tr.z_ref, np.nan) * 1e6
    err_est, _ = mask_diverged(err_est, err, floor=20.0)
    run.line(ax_e, err, **_TRUTH)
    run.line(ax_e, err_est, **_ESTIMATE)
    ax_e.set_ylabel("z − z$_{ref}$ [µm]\n(loop on)")
    _apply_limits(ax_e, robust_limits([err], [err_est], floor=2.0))
    _legend(fig, [*_style_handles(), Line2D([], [], label="$z_{ref}$", **_REF)])
    return _finish(fig, strip, axes, run.span, events)


def _magnets_with_data(*matrices: FloatArray) -> list[int]:
    """Magnets (0..19) with any finite, non-zero sample in any of the matrices."""
    used = np.zeros(N_MAGNETS, dtype=bool)
    for m in matrices:
        used |= np.any(np.isfinite(m) & (np.abs(m) > 1e-9), axis=0)
    return [int(k) for k in np.flatnonzero(used)]


def _side_figure(run: _Run, title: str, events: Sequence[tuple[float, str]],
                 series: Sequence[tuple[FloatArray, dict[str, Any]]], ylabel: str,
                 styles: Sequence[tuple[str, dict[str, Any]]], floor: float) -> Figure:
    """Two stacked axes (left, right side); each series is an (N, 20) matrix drawn per magnet."""
    fig, strip, axes = new_time_figure(2, title=title)
    used = _magnets_with_data(*(values for values, _ in series))
    t = run.tr.t
    decimated = [(decimate(t, values), kw) for values, kw in series]
    for ax, (side, ks) in zip(axes, _SIDES, strict=True):
        mine = [k for k in ks if k in used]
        for (xs, ys), kw in decimated:
            for k in mine:
                ax.plot(xs[:, k], ys[:, k], color=_COLOURS[k % _N_SIDE], **kw)
        ax.set_ylabel(f"{side}\n{ylabel}")
        _apply_limits(ax, robust_limits([values[:, mine] for values, _ in series], floor=floor) if mine else None)
    positions = sorted({k % _N_SIDE for k in used})
    handles = [Line2D([], [], color=_COLOURS[i], linewidth=1.4, label=f"#{i + 1}") for i in positions]
    handles += [Line2D([], [], color="0.3", label=label, **kw) for label, kw in styles]
    _legend(fig, handles)
    return _finish(fig, strip, axes, run.span, events)


def _gaps(run: _Run, title: str, events: Sequence[tuple[float, str]]) -> Figure:
    tr = run.tr
    meas_kw: dict[str, Any] = {"linewidth": 0.7, "alpha": 0.4}
    true_kw: dict[str, Any] = {"linewidth": 1.1}
    gap = np.where(tr.active, tr.gap, np.nan)
    meas = np.where(tr.active, tr.gap_meas, np.nan)
    bound = 0.05                                           # 50 mm: nothing under a magnet is farther
    return _side_figure(run, f"{title}: gaps of the active magnets", events,
                        [(_envelope(meas, bound) * 1e3, meas_kw), (_envelope(gap, bound) * 1e3, true_kw)],
                        "gap [mm]", [("true", true_kw), ("measured", meas_kw)], floor=0.05)


def _currents(run: _Run, title: str, events: Sequence[tuple[float, str]]) -> Figure:
    tr = run.tr
    act_kw: dict[str, Any] = {"linewidth": 1.1}
    cmd_kw: dict[str, Any] = {"linewidth": 0.7, "linestyle": (0, (4, 2))}
    return _side_figure(run, f"{title}: coil currents", events, [(tr.current, act_kw), (tr.current_cmd, cmd_kw)],
                        "current [A]", [("actual", act_kw), ("commanded", cmd_kw)], floor=0.1)


def _forces(run: _Run, title: str, events: Sequence[tuple[float, str]]) -> Figure:
    return _side_figure(run, f"{title}: magnet forces", events, [(run.tr.force, {"linewidth": 1.1})],
                        "force [N]", [], floor=1.0)


def _has_virtual_inputs(run: _Run, controller_kind: str | None) -> bool:
    if controller_kind is not None:
        return controller_kind in VIRTUAL_INPUT_CONTROLLERS
    tr = run.tr
    return any(np.nanmax(v[run.loop_on], initial=-np.inf) > np.nanmin(v[run.loop_on], initial=np.inf)
               for v in (tr.virt_f, tr.virt_fq, tr.virt_alpha))


def _virtual_inputs(run: _Run, title: str, events: Sequence[tuple[float, str]]) -> Figure:
    tr = run.tr
    fig, strip, axes = new_time_figure(3, title=f"{title}: virtual inputs (while levitated)")
    rows = [(tr.virt_f, "F [N]", 1.0), (tr.virt_fq, "$F_q$ [N]", 1.0), (tr.virt_alpha, r"$\alpha$ [-]", 0.01)]
    for ax, (values, label, floor) in zip(axes, rows, strict=True):
        v = np.where(run.loop_on & np.isfinite(values), values, np.nan)
        run.line(ax, v, color="C0", linewidth=1.1)
        ax.set_ylabel(label)
        _apply_limits(ax, robust_limits([v], floor=floor))
    return _finish(fig, strip, axes, run.span, events)


def _travels(run: _Run) -> bool:
    x = run.tr.x_cg[np.isfinite(run.tr.x_cg)]
    return bool(x.size) and float(np.ptp(x)) > 1e-3


def _travel(run: _Run, title: str, events: Sequence[tuple[float, str]]) -> Figure:
    tr = run.tr
    ever = [int(k) for k in np.flatnonzero(tr.active.any(axis=0))]
    fig, strip, (ax_x, ax_a) = new_time_figure(2, height_ratios=[1.0, 1.6], title=f"{title}: travel")
    run.line(ax_x, tr.x_cg, color="C0", linewidth=1.1)
    ax_x.set_ylabel("$x_{cg}$ [m]")
    _apply_limits(ax_x, robust_limits([tr.x_cg], floor=0.01))
    # the active set: one row per magnet that was ever active, bars where it is (in pixel columns)
    t = tr.t
    lo, hi = run.span
    width = (hi - lo) / COLUMNS
    col = np.clip(((t - lo) / width).astype(np.int64), 0, COLUMNS - 1)
    starts = np.flatnonzero(np.r_[True, col[1:] != col[:-1]])
    edges = np.append(t[starts], hi + float(np.median(np.diff(t))) if t.size > 1 else hi)
    for row, k in enumerate(ever):
        on = np.logical_or.reduceat(tr.active[:, k], starts)
        change = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
        s, e = np.flatnonzero(change == 1), np.flatnonzero(change == -1)
        ranges = [(float(edges[a]), float(edges[b] - edges[a])) for a, b in zip(s, e, strict=True)]
        ax_a.broken_barh(ranges, (row - 0.38, 0.76), facecolors=_COLOURS[k % _N_SIDE], edgecolor="none")
    n_left = sum(1 for k in ever if k < _N_SIDE)
    if 0 < n_left < len(ever):
        ax_a.axhline(n_left - 0.5, color="0.4", linewidth=0.6)
    ax_a.set_ylim(len(ever) - 0.5, -0.5)
    ax_a.set_yticks(range(len(ever)), [f"{'L' if k < _N_SIDE else 'R'}#{k % _N_SIDE + 1}" for k in ever],
                    fontsize=7 if len(ever) <= 14 else 6)
    ax_a.set_ylabel("active magnet")
    _finish(fig, strip, [ax_x, ax_a], run.span, events)
    ax_a.yaxis.grid(False)
    return fig
