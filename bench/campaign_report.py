"""``DIR/report.html`` of a campaign: one self-contained page (figures as base64 PNG, no script, no network).

Sections: the counts (outcome by agreement with ``[expect]``); verdict maps over the varied keys coloured
by outcome (a strip for one key, a scatter for two, a pairs matrix for more; a run that disagrees with
``[expect]`` is ringed in black); histograms of the key measurements (those ``[expect]`` names, then those
with limits) stacked by outcome, with the procedure's limits drawn and ``[expect]``'s bounds dashed (a
measurement whose limit depends on the configuration: each run's value against its own limits, which are then
at 0 and 1); the runs that disagree, with their reasons, links
to their run directories and their re-run commands; and every run in a table.
"""

from __future__ import annotations

import base64
import io
import math
import os
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.campaign_spec import CampaignSpec
from bench.html import Raw, badge, esc, link, outcome_class, page, section, table

# PASS and FAIL as bench/html.py's badges; ERROR and ABORTED apart from FAIL in the figures
OUTCOME_COLOURS = {"PASS": "#1a7f37", "FAIL": "#cf222e", "ERROR": "#8250df", "ABORTED": "#bc4c00"}
OTHER_COLOUR = "#9a6700"
MAX_HISTOGRAMS = 12
MAX_PAIR_KEYS = 6


def _colour(outcome: str) -> str:
    return OUTCOME_COLOURS.get(outcome, OTHER_COLOUR)


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _is_num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _axis_values(rows: Sequence[Mapping[str, Any]], key: str) -> tuple[np.ndarray, list[str] | None]:
    """Positions of every row on a key's axis: the number, or the category's index (with its labels)."""
    vals = [r.get("values", {}).get(key) for r in rows]
    if all(_is_num(v) for v in vals):
        return np.array(vals, dtype=float), None
    cats = sorted({str(v) for v in vals})
    return np.array([cats.index(str(v)) for v in vals], dtype=float), cats


def verdict_map(rows: Sequence[Mapping[str, Any]], keys: Sequence[str]) -> str | None:
    """Base64 PNG of the verdict map over ``keys`` (None without varied keys or rows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    if not keys or not rows:
        return None
    keys = list(keys)[:MAX_PAIR_KEYS]
    outcomes = [str(r.get("outcome")) for r in rows]
    colours = [_colour(o) for o in outcomes]
    disagree = np.array([not r.get("agrees") for r in rows])
    jitter_rng = np.random.default_rng(0)
    axes_vals = {k: _axis_values(rows, k) for k in keys}

    def jittered(k: str) -> np.ndarray:
        v, cats = axes_vals[k]
        return v + (jitter_rng.uniform(-0.25, 0.25, v.size) if cats is not None else 0.0)

    def label_axis(ax: Any, k: str, which: str) -> None:
        _, cats = axes_vals[k]
        if cats is not None:
            getattr(ax, f"set_{which}ticks")(range(len(cats)))
            if which == "x" and len(cats) > 2:
                ax.set_xticklabels(cats, fontsize=7, rotation=35, ha="right")
            else:
                getattr(ax, f"set_{which}ticklabels")(cats, fontsize=8)
        getattr(ax, f"set_{which}label")(k)

    def dots(ax: Any, x: np.ndarray, y: np.ndarray) -> None:
        ax.scatter(x, y, c=colours, s=28, alpha=0.85, edgecolors="none")
        if disagree.any():
            ax.scatter(x[disagree], y[disagree], s=90, facecolors="none", edgecolors="black", linewidths=1.3)

    if len(keys) == 1:
        fig, ax = plt.subplots(figsize=(9, 3.2), constrained_layout=True)
        order = [o for o in OUTCOME_COLOURS if o in outcomes] + sorted(set(outcomes) - set(OUTCOME_COLOURS))
        y = np.array([order.index(o) for o in outcomes], dtype=float) + jitter_rng.uniform(-0.2, 0.2, len(rows))
        dots(ax, jittered(keys[0]), y)
        ax.set_yticks(range(len(order)))
        ax.set_yticklabels(order)
        ax.set_ylim(-0.6, len(order) - 0.4)
        label_axis(ax, keys[0], "x")
        ax.set_title(f"verdict by {keys[0]} ({len(rows)} runs)")
    elif len(keys) == 2:
        fig, ax = plt.subplots(figsize=(7.5, 6), constrained_layout=True)
        dots(ax, jittered(keys[0]), jittered(keys[1]))
        label_axis(ax, keys[0], "x")
        label_axis(ax, keys[1], "y")
        ax.set_title(f"verdict over {keys[0]} x {keys[1]} ({len(rows)} runs)")
    else:
        n = len(keys)
        fig, grid = plt.subplots(n, n, figsize=(2.4 * n, 2.4 * n), constrained_layout=True, squeeze=False)
        for i, ki in enumerate(keys):
            for j, kj in enumerate(keys):
                ax = grid[i][j]
                if j > i:
                    ax.axis("off")
                    continue
                if i == j:
                    v, _ = axes_vals[ki]
                    groups = [v[np.array(outcomes) == o] for o in OUTCOME_COLOURS]
                    ax.hist(groups, bins=12, stacked=True, color=list(OUTCOME_COLOURS.values()))
                else:
                    dots(ax, jittered(kj), jittered(ki))
                    # a categorical key's ticks at its categories in every panel (labels on the edges only)
                    y_cats = axes_vals[ki][1]
                    if y_cats is not None:
                        ax.set_yticks(range(len(y_cats)))
                    if j != 0:
                        ax.set_yticklabels([])
                x_cats = axes_vals[kj][1]
                if x_cats is not None:
                    ax.set_xticks(range(len(x_cats)))
                if i == n - 1:
                    label_axis(ax, kj, "x")
                else:
                    ax.set_xticklabels([])
                if j == 0 and i != 0:
                    label_axis(ax, ki, "y")
                ax.tick_params(labelsize=7)
        fig.suptitle(f"verdict over {n} varied keys ({len(rows)} runs)")
        ax = grid[0][n - 1]
    handles = [Line2D([], [], marker="o", ls="", color=c, label=o) for o, c in OUTCOME_COLOURS.items()
               if o in outcomes]
    if disagree.any():
        handles.append(Line2D([], [], marker="o", ls="", markerfacecolor="none", markeredgecolor="black",
                              markersize=9, label="disagrees with [expect]"))
    if len(keys) <= 2:
        ax.legend(handles=handles, loc="best", fontsize=8, framealpha=0.9)
    else:
        fig.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.9)
    return _png(fig)


def _expect_bounds(spec: CampaignSpec) -> dict[str, list[float]]:
    """Numeric bounds [expect] puts on measurements (to draw them)."""
    out: dict[str, list[float]] = {}
    for case in spec.expect.cases:
        for check in case.checks:
            for b in (check.lo, check.hi):
                if _is_num(b):
                    out.setdefault(check.name, []).append(float(b))  # type: ignore[arg-type]
    return out


def key_measurements(spec: CampaignSpec, rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """Numeric measurements worth a histogram: those [expect] names, then those with limits, then others."""
    numeric: dict[str, None] = {}
    for r in rows:
        for k, v in r.get("measurements", {}).items():
            if _is_num(v):
                numeric[k] = None
    named = {c.name for case in spec.expect.cases for c in case.checks} | {
        n for e in spec.expect.exprs() for n in e.names}
    limited = {k for r in rows for k in r.get("limits", {})}
    ranked = sorted(numeric, key=lambda k: (k not in named, k not in limited))
    return ranked[:MAX_HISTOGRAMS]


def histograms(spec: CampaignSpec, rows: Sequence[Mapping[str, Any]]) -> str | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = key_measurements(spec, rows)
    if not names:
        return None
    cols = min(3, len(names))
    nrows = math.ceil(len(names) / cols)
    fig, grid = plt.subplots(nrows, cols, figsize=(4.3 * cols, 3.0 * nrows), constrained_layout=True,
                             squeeze=False)
    bounds = _expect_bounds(spec)
    for ax in grid.flat[len(names):]:
        ax.axis("off")
    for ax, name in zip(grid.flat, names, strict=False):
        # (with [expect] bounds of its own the raw values are what the reader compares: no relative axis)
        relative = None if bounds.get(name) else _relative_to_limits(rows, name)
        if relative is not None:
            _relative_histogram(ax, name, *relative)
        else:
            _histogram(ax, name, rows, bounds.get(name, []))
        ax.tick_params(labelsize=7)
    return _png(fig)


MANY_LIMITS = 4
"""A measurement whose runs have more distinct limits than this is drawn against each run's own limits."""


def _relative_to_limits(rows: Sequence[Mapping[str, Any]], name: str
                        ) -> tuple[str, list[tuple[float, str]], int] | None:
    """Where the runs' limits of ``name`` depend on the configuration (more than :data:`MANY_LIMITS`
    distinct ones): (mode, (value relative to its run's limits, outcome) per run, runs left out), or None.
    Mode ``"band"`` (limits on both sides): (v - low) / (high - low), 0 and 1 at the limits; ``"above"``
    (an upper limit only): v - high, the limit at 0; ``"below"`` (a lower limit only): v - low."""
    pairs = []
    for r in rows:
        lim, v = r.get("limits", {}).get(name), r.get("measurements", {}).get(name)
        if lim and _is_num(v) and math.isfinite(v):
            lo, hi = (x if x is not None and math.isfinite(x) else None for x in lim[:2])
            pairs.append((float(v), lo, hi, str(r.get("outcome"))))
    distinct = {(lo, hi) for _, lo, hi, _ in pairs}
    if len(distinct) <= MANY_LIMITS:
        return None
    kinds = Counter("band" if lo is not None and hi is not None and hi > lo else
                    "above" if hi is not None else "below" if lo is not None else "" for _, lo, hi, _ in pairs)
    mode = kinds.most_common(1)[0][0]
    out: list[tuple[float, str]] = []
    for v, lo, hi, outcome in pairs:
        if mode == "band" and lo is not None and hi is not None and hi > lo:
            out.append(((v - lo) / (hi - lo), outcome))
        elif mode == "above" and hi is not None and lo is None:
            out.append((v - hi, outcome))
        elif mode == "below" and lo is not None and hi is None:
            out.append((v - lo, outcome))
    return (mode, out, len(rows) - len(out)) if mode and out else None


def _stacked(ax: Any, finite: Sequence[tuple[float, str]], lo: float, hi: float, span: float) -> None:
    """The values stacked by outcome in 20 bins over lo..hi, or (lo..hi narrower than ``span``) in bins
    centred on them ``span`` wide in all."""
    if hi - lo >= span:
        edges = np.linspace(lo, hi, 21)
    else:
        mid = 0.5 * (lo + hi)
        edges = np.linspace(mid - 0.5 * span, mid + 0.5 * span, 21 if hi > lo else 3)
    groups = [[v for v, o in finite if o == out] for out in OUTCOME_COLOURS]
    ax.hist(groups, bins=edges, stacked=True, color=list(OUTCOME_COLOURS.values()))


def _relative_histogram(ax: Any, name: str, mode: str, values: Sequence[tuple[float, str]], left_out: int) -> None:
    """A measurement judged against limits that differ from run to run: each run's value against its own
    limits (:func:`_relative_to_limits`), the limits as black lines at 0 (and 1)."""
    data = np.array([v for v, _ in values])
    marks = [0.0, 1.0] if mode == "band" else [0.0]
    lo, hi = min(float(data.min()), *marks), max(float(data.max()), *marks)
    span = max(hi - lo, 1e-9)
    # the bins over the values only (the view includes the limits): a narrow spread keeps its shape
    # (at least 2 % of the view wide: values all alike would draw a bar too thin to see)
    _stacked(ax, values, float(data.min()), float(data.max()), max(float(np.ptp(data)), 0.02 * span))
    ax.set_xlim(lo - 0.08 * span, hi + 0.08 * span)
    for x in marks:
        ax.axvline(x, color="black", lw=1.5)
    label = {"band": "(v - low) / (high - low) of its run's limits",
             "above": "v - its run's upper limit", "below": "v - its run's lower limit"}[mode]
    title = f"{name}\n{label}" + (f" ({left_out} runs without a value)" if left_out else "")
    ax.set_title(title, fontsize=9)


def _histogram(ax: Any, name: str, rows: Sequence[Mapping[str, Any]], expect_bounds: Sequence[float]) -> None:
    """A measurement's values stacked by outcome, its few limits (black) and [expect]'s bounds (dashed)."""
    vals = [(r.get("measurements", {}).get(name), str(r.get("outcome"))) for r in rows]
    finite = [(float(v), o) for v, o in vals if _is_num(v) and math.isfinite(v)]
    dropped = sum(1 for v, _ in vals if _is_num(v) and not math.isfinite(v))
    limits = [r.get("limits", {}).get(name) for r in rows if r.get("limits", {}).get(name)]
    lines = [(lim[side], "limit") for lim in limits for side in (0, 1)
             if lim[side] is not None and math.isfinite(lim[side])]
    lines += [(b, "expect") for b in expect_bounds]
    if finite:
        data = np.array([v for v, _ in finite])
        lo, hi = float(data.min()), float(data.max())
    else:
        xs = [x for x, _ in lines] or [0.0]
        lo, hi = min(xs), max(xs)
    span = max(hi - lo, 1e-3 * max(abs(lo), abs(hi)), 1e-9)
    view = [lo - 0.1 * span, hi + 0.1 * span]
    near = [x for x, _ in lines if lo - 3 * span <= x <= hi + 3 * span]
    view = [min([view[0], *(x - 0.05 * span for x in near)]), max([view[1], *(x + 0.05 * span for x in near)])]
    if finite:
        _stacked(ax, finite, lo, lo + span if hi == lo else hi, span)
    ax.set_xlim(*view)
    off_scale: list[str] = []
    varying = len({tuple(lim[:2]) for lim in limits}) > MANY_LIMITS
    varying_notes: list[str] = []
    for kind in ("limit", "expect"):
        xs = sorted({x for x, k in lines if k == kind})
        if not xs:
            continue
        colour, style = ("black", "-") if kind == "limit" else ("#1f77b4", "--")
        inside = [x for x in xs if view[0] <= x <= view[1]]
        if kind == "limit" and varying:   # one limit per run: the range each side's limits cover, shaded
            for side in (0, 1):
                sx = [lim[side] for lim in limits if lim[side] is not None and math.isfinite(lim[side])]
                if sx and max(sx) >= view[0] and min(sx) <= view[1]:
                    ax.axvspan(max(min(sx), view[0]), min(max(sx), view[1]), color="black", alpha=0.15, lw=0)
                elif sx:
                    varying_notes.append(f"{'<-' if max(sx) < view[0] else '->'} limits {min(sx):.4g} .. "
                                         f"{max(sx):.4g}")
        else:
            for x in inside:
                ax.axvline(x, color=colour, lw=1.5, ls=style)
        off_scale += [f"{'<-' if x < view[0] else '->'} {kind} {x:.4g}" for x in xs if x not in inside]
    if varying:
        off_scale = [o for o in off_scale if " limit " not in o] + varying_notes
        name += "\n(one limit per run, from its configuration: their range shaded)"
    title = name + (f" ({dropped} infinite not shown)" if dropped else "")
    if off_scale:      # (in the title, outside the data: a note inside the axes would hide bars)
        title += "\noff scale: " + ", ".join(dict.fromkeys(off_scale[:4]))
    ax.set_title(title, fontsize=9)


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.5g}"
    if isinstance(v, list):
        return "[" + ", ".join(f"{x:.4g}" if isinstance(x, float) else str(x) for x in v) + "]"
    return "" if v is None else str(v)


def _link(out_dir: Path, run_dir: str) -> Raw:
    rel = os.path.relpath(run_dir, out_dir)
    return Raw(f"{link(rel + '/', rel)} ({link(rel + '/record.json', 'record')})")


def _image(ident: str, alt: str, png: str, caption: str) -> Raw:
    """An inline (base64) figure: the campaign's page is one self-contained file."""
    return Raw(f'<figure><img id="{esc(ident)}" alt="{esc(alt)}" src="data:image/png;base64,{png}">'
               f"<figcaption>{esc(caption)}</figcaption></figure>")


def _nowrap(text: str) -> Raw:
    """A value kept on one line (``frame-drop``, not ``frame-`` / ``drop``)."""
    return Raw(f'<span style="white-space:nowrap">{esc(text)}</span>')


def _scroll(inner: Raw) -> Raw:
    """A wide table scrolls sideways in its own box instead of squashing its columns."""
    return Raw(f'<div style="overflow-x:auto">{inner}</div>')


def render(spec: CampaignSpec, rows: Sequence[Mapping[str, Any]], *, total: int, interrupted: bool,
           value_keys: Sequence[str], out_dir: Path) -> str:

    rows = sorted(rows, key=lambda r: r["run"])
    counts = Counter((str(r.get("outcome")), bool(r.get("agrees"))) for r in rows)
    outcomes = sorted({o for o, _ in counts}, key=lambda o: (o not in OUTCOME_COLOURS, o))
    bad = [r for r in rows if not r.get("agrees")]
    parts: list[object] = []
    verdict, cls = ((f"{len(bad)} disagree", "fail") if bad else ("all agree", "pass") if len(rows) == total
                    else ("incomplete", "other"))
    parts.append(Raw(f'<h1>Campaign: {esc(spec.procedure)} <span class="badge {cls}">{esc(verdict)}</span></h1>'))
    if spec.description:
        parts.append(Raw(f"<p>{esc(spec.description)}</p>"))
    parts.append(Raw(f'<p class="meta">spec <code>{esc(spec.path)}</code>, hash <code>{esc(spec.spec_hash[:12])}'
                     f"</code>, seed {spec.seed}, {spec.grid_size} grid point(s) x {spec.runs} run(s) = {total} runs; "
                     f"{len(bad)} disagree with [expect].</p>"))
    parts.append(Raw('<nav><a href="#counts-section">counts</a><a href="#expect">expectation</a>'
                     '<a href="#verdict">verdict map</a><a href="#measurements">key measurements</a>'
                     '<a href="#disagreeing">runs that disagree</a><a href="#all-runs">all runs</a></nav>'))
    if len(rows) < total:
        note = " (interrupted; re-run with the same --out to resume)" if interrupted else ""
        parts.append(Raw(f'<table class="compact"><tbody><tr class="other"><td>{len(rows)} of {total} runs '
                         f"recorded{esc(note)}.</td></tr></tbody></table>"))
    count_rows: list[list[object]] = []
    for o in outcomes:
        a, d = counts.get((o, True), 0), counts.get((o, False), 0)
        count_rows.append([badge(o), a, d, a + d])
    n_agree = sum(v for (_, a), v in counts.items() if a)
    count_rows.append([Raw("<strong>all</strong>"), n_agree, len(rows) - n_agree, len(rows)])
    parts.append(section("counts-section", "Counts",
                         table(["outcome", "agrees with [expect]", "disagrees", "total"], count_rows,
                               numeric=(1, 2, 3), table_id="counts", compact=True)))
    parts.append(section("expect", "Expectation",
                         Raw("<ul>" + "".join(f"<li><code>{esc(c.describe())}</code></li>" for c in spec.expect.cases)
                             + "</ul>")))
    varied = [a.key for a in spec.axes]
    fig = verdict_map(rows, varied)
    parts.append(section("verdict", "Verdict map",
                         _image("verdict-map", "verdict map", fig, "each run at its varied values, coloured by "
                                "outcome; a run that disagrees with [expect] is ringed in black") if fig
                         else Raw("<p>No varied keys.</p>")))
    hist = histograms(spec, rows)
    parts.append(section("measurements", "Key measurements",
                         _image("histograms", "histograms", hist, "stacked by outcome; the procedure's limits in "
                                "black, [expect] bounds dashed blue; where a limit depends on the configuration, "
                                "each run against its own limits (at 0 and 1), or the range of the runs' limits "
                                "shaded where [expect] bounds the same measurement") if hist
                         else Raw("<p>No numeric measurements.</p>")))
    def values(r: Mapping[str, Any]) -> list[object]:
        return [_nowrap(_cell(r.get("values", {}).get(k))) for k in value_keys]

    if bad:
        head = ["run", *value_keys, "outcome", "expected", "what differs", "reason", "run directory"]
        body = [[r["run"], *values(r), badge(str(r.get("outcome"))), _cell(r.get("expected")), _cell(r.get("why")),
                 _cell(r.get("reason")), _link(out_dir, str(r.get("run_dir")))] for r in bad]
        reruns = "".join(f"<p>run {esc(r['run'])} alone:</p><pre>{esc(_cell(r.get('rerun')))}</pre>" for r in bad)
        listed = _scroll(table(head, body, numeric=(0,), table_id="disagree",
                               row_classes=[outcome_class(str(r.get("outcome"))) for r in bad]))
        disagree: object = Raw(f'{listed}<details id="reruns" open><summary>re-run commands</summary>{reruns}'
                               "</details>")
    else:
        disagree = Raw("<p>None: every recorded run met its expectation.</p>")
    parts.append(section("disagreeing", f"Runs that disagree with [expect] ({len(bad)})", disagree))
    names = key_measurements(spec, rows)
    expected = list(dict.fromkeys(_cell(r.get("expected")) for r in rows))
    one_expected = len(expected) == 1          # (then said once above the table, not on every row)
    # A few expectations (the cases of a spec): each named once above the table, the rows carry its label,
    # so a long text does not wrap every row of a narrow column.
    labels = {e: f"E{i + 1}" for i, e in enumerate(expected)} if 1 < len(expected) <= 9 else {}
    head = ["run", *value_keys, "outcome", *([] if one_expected else ["expected"]), "agrees", *names, "wall s",
            "run directory"]
    body = [[r["run"], *values(r), badge(str(r.get("outcome"))),
             *([] if one_expected else [labels.get(_cell(r.get("expected")), _cell(r.get("expected")))]),
             "yes" if r.get("agrees") else "NO",
             *(_cell(r.get("measurements", {}).get(n)) for n in names), _cell(r.get("wall_s")),
             _link(out_dir, str(r.get("run_dir")))] for r in rows]
    first_num = 1 + len(value_keys) + (2 if one_expected else 3)
    if one_expected and rows:
        said_once = Raw(f'<p class="meta">every run expected: <code>{esc(expected[0])}</code></p>')
    elif labels:
        said_once = Raw('<p class="meta">expected:</p><ul class="meta">'
                        + "".join(f"<li>{esc(label)}: <code>{esc(e)}</code></li>" for e, label in labels.items())
                        + "</ul>")
    else:
        said_once = Raw("")
    parts.append(section("all-runs", f"All runs ({len(rows)})", said_once,
                         Raw("<details open><summary>table</summary>"),
                         _scroll(table(head, body, row_classes=["" if r.get("agrees") else "fail" for r in rows],
                                       numeric=(0, *range(first_num, first_num + len(names) + 1)),
                                       table_id="runs")),
                         Raw("</details>")))
    return page(f"campaign {spec.procedure}", *parts)


def write_report(path: Path, *, spec: CampaignSpec, rows: Sequence[Mapping[str, Any]], total: int,
                 interrupted: bool, value_keys: Sequence[str]) -> None:
    from bench.records import atomic_write

    text = render(spec, rows, total=total, interrupted=interrupted, value_keys=value_keys, out_dir=path.parent)
    atomic_write(path, text.encode())

