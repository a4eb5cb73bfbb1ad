"""``maglev-bench compare RUN_DIR RUN_DIR [...]``: runs of one procedure overlaid, and their differences.

Each run is labelled by what sets it apart: the configuration keys whose values differ between the runs
(``controller.kind=pd`` against ``controller.kind=proposed``; the run directory's name when nothing
differs). The comparison writes, into a fresh directory:

* ``pose.png`` (tray): heave deviation from the reference [um], roll and pitch [mrad] while levitating,
  every run's truth overlaid (the paper's Fig. 2 for ``travel`` with ``pd`` against ``proposed``);
* ``<scenario>.png`` (EMS): the gap of every run and design of each scenario the runs share;
* ``compare.html``: the runs, the differences table and the figures (offline, :mod:`bench.html`);
* the differences table on the console: every measurement, its value in each run and the difference to
  the first run (the reference), with each run's outcome.

Bad input (fewer than two runs, a directory that is not a run, runs of different procedures) raises
:class:`CompareError` before anything is written.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from bench.html import Raw, badge, esc, figure, link, outcome_class, page, section, table
from bench.report import Measurement, measurements

__all__ = ["CompareError", "Comparison", "RunInfo", "compare", "difference_rows", "load_run", "pose_overlay"]


class CompareError(ValueError):
    """The runs cannot be compared (the message names the directory and what was expected)."""


@dataclass
class RunInfo:
    """What a comparison needs of one run directory."""

    path: Path
    procedure: str
    rig: str
    outcome: str
    config: dict[str, Any]
    measurements: list[Measurement]
    label: str = ""

    @property
    def values(self) -> dict[str, Measurement]:
        return {m.name: m for m in self.measurements}


@dataclass
class Comparison:
    """The result: the runs (labelled), the differences table, and what was written."""

    runs: list[RunInfo]
    header: tuple[str, ...]
    rows: list[tuple[str, ...]]
    out_dir: Path
    files: list[Path] = field(default_factory=list)


def load_run(path: Path) -> RunInfo:
    """A run directory's record (CompareError if ``path`` is not a run directory of this bench)."""
    path = Path(path)
    rec_path = path / "record.json"
    if not path.is_dir():
        raise CompareError(f"{path}: not a directory; expected a run directory (the --out of `maglev-bench run`)")
    if not rec_path.is_file():
        raise CompareError(f"{path}: no record.json; expected a run directory (the --out of `maglev-bench run`)")
    try:
        record = json.loads(rec_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise CompareError(f"{rec_path}: not a readable OpenHTF JSON record ({exc})") from None
    meta = record.get("metadata") if isinstance(record, dict) else None
    if not isinstance(meta, dict) or not meta.get("procedure"):
        raise CompareError(f"{rec_path}: the record names no procedure (metadata.procedure); expected a record "
                           f"written by `maglev-bench run`")
    raw_cfg = meta.get("bench_config")
    cfg: dict[str, Any] = raw_cfg if isinstance(raw_cfg, dict) else {}
    return RunInfo(path=path, procedure=str(meta["procedure"]), rig=str(cfg.get("rig", "tray")),
                   outcome=str(record.get("outcome", "?")), config=cfg, measurements=measurements(record))


def compare(dirs: Sequence[Path], out_dir: Path | str, *, figures: bool = True) -> Comparison:
    """Compare the runs in ``dirs`` (the first is the reference); write into a fresh ``out_dir``."""
    from bench.records import RunDirError, claim_run_dir

    if len(dirs) < 2:
        raise CompareError(f"compare needs at least two run directories, got {len(dirs)}")
    runs = [load_run(Path(d)) for d in dirs]
    names = {r.procedure for r in runs}
    if len(names) > 1:
        listing = ", ".join(f"{r.path} ({r.procedure})" for r in runs)
        raise CompareError(f"the runs are of different procedures: {listing}; compare runs of one procedure")
    _label(runs)
    header, rows = difference_rows(runs)
    try:
        out = claim_run_dir(out_dir, {"command": "compare"})     # (atomic, never an existing one)
    except RunDirError as exc:
        raise CompareError(str(exc)) from None
    result = Comparison(runs=runs, header=header, rows=rows, out_dir=out)
    if figures:
        result.files += _rig_figures(runs, out)
    result.files.append(_write_html(result))
    return result


# ------------------------------------------------------------------------------------------ the table


def difference_rows(runs: Sequence[RunInfo]) -> tuple[tuple[str, ...], list[tuple[str, ...]]]:
    """(header, rows): per measurement (in the first run's order, then any the others add) its value in each
    run, and for each further run its difference to the first (numbers: b - a and the relative change;
    other values: "same" or "differs")."""
    names: list[str] = []
    for r in runs:
        names += [m.name for m in r.measurements if m.name not in names]
    ref = runs[0]
    header = ("measurement", *(f"[{i + 1}] {r.label}" for i, r in enumerate(runs)),
              *(f"[{i + 1}] − [1]" for i in range(1, len(runs))))
    rows = []
    for name in names:
        cells = [_cell(r.values.get(name)) for r in runs]
        a = ref.values.get(name)
        diffs = [_diff(a, r.values.get(name)) for r in runs[1:]]
        rows.append((name, *cells, *diffs))
    return header, rows


def _cell(m: Measurement | None) -> str:
    if m is None:
        return "—"
    v = m.value
    text = f"{v:.4g}" if isinstance(v, float) else "—" if v is None else str(v)
    unit = f" {m.unit}" if m.unit and v is not None else ""
    flag = "" if m.outcome == "PASS" else f" ({m.outcome})"
    return f"{text}{unit}{flag}"


def _diff(a: Measurement | None, b: Measurement | None) -> str:
    if a is None or b is None:
        return "—"
    x, y = a.value, b.value
    if _number(x) and _number(y):
        d = float(y) - float(x)
        rel = f" ({d / abs(float(x)):+.0%})" if float(x) != 0 and math.isfinite(d / abs(float(x))) else ""
        unit = f" {a.unit}" if a.unit else ""
        return f"{d:+.4g}{unit}{rel}"
    return "same" if x == y else "differs"


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(float(v))


_NOT_A_DIFFERENCE = ("telemetry.", "bus.hub_", "realtime.")


def _label(runs: Sequence[RunInfo]) -> None:
    """Label each run by the configuration keys whose values differ between the runs."""
    from bench.config import flatten

    flat = [flatten(r.config) for r in runs]
    keys = sorted({k for f in flat for k in f})
    differing = [k for k in keys if len({json.dumps(f.get(k), sort_keys=True) for f in flat}) > 1
                 and not k.startswith(_NOT_A_DIFFERENCE)]
    for r, f in zip(runs, flat, strict=True):
        bits = [f"{k}={f.get(k)}" for k in differing[:3]]
        r.label = ", ".join(bits) if bits else r.path.name
    if len({r.label for r in runs}) < len(runs):             # not telling them apart: the directory names
        for r in runs:
            r.label = f"{r.path.name}" + (f" ({r.label})" if r.label != r.path.name else "")


# ------------------------------------------------------------------------------------------ figures


def _load_tray(run: RunInfo) -> Any:
    from bench.trace import Trace
    from bench.trace_file import TraceFileError, has_trace, load_trace

    if not has_trace(run.path):
        return None
    try:
        trace: Trace = load_trace(run.path)
    except TraceFileError:      # another rig's trace (the EMS rig's): no overlay for it
        return None
    return trace


def _rig_figures(runs: Sequence[RunInfo], out: Path) -> list[Path]:
    """The overlays of the first run's rig (its ``compare_figures`` hook, bench.rigs): none for a rig without
    one, or one this bench does not know."""
    from bench.rigs import RigError, get_rig, hook

    try:
        rig = get_rig(runs[0].rig)
    except RigError:
        return []
    if rig.compare_figures is None:
        return []
    files: list[Path] = hook(rig.compare_figures)(runs, out)
    return files


def tray_figures(runs: Sequence[RunInfo], out: Path) -> list[Path]:
    """The tray's overlay (:func:`pose_overlay`) as ``out/pose.png`` (none without traces)."""
    from bench.figures import DPI

    fig = pose_overlay(runs)
    if fig is None:
        return []
    path = out / "pose.png"
    fig.savefig(path, dpi=DPI)
    return [path]


def pose_overlay(runs: Sequence[RunInfo]) -> Figure | None:
    """Heave deviation [um], roll and pitch [mrad] while levitating, every run's truth overlaid (None when
    no run has a trace)."""
    from bench.figures import ENVELOPE, _envelope, decimate, freeze_layout, new_time_figure, robust_limits
    from bench.figures import _Run as FigRun

    traces = [(r, _load_tray(r)) for r in runs]
    traces = [(r, t) for r, t in traces if t is not None and t.length >= 2]
    if not traces:
        return None
    fig, _, axes = new_time_figure(3, title=f"{runs[0].procedure}: pose while levitating, runs overlaid",
                                   strip=False)
    windows = []
    series: list[list[np.ndarray]] = [[], [], []]
    for i, (r, tr) in enumerate(traces):
        fr = FigRun.of(tr.view())
        w = fr.window(fr.holding) or fr.span
        windows.append(w)
        z_ref = np.where(np.isfinite(tr.z_ref), tr.z_ref, 0.0)
        rows = [((tr.z - z_ref), ENVELOPE["heave_m"], 1e6), (tr.roll, ENVELOPE["angle_rad"], 1e3),
                (tr.pitch, ENVELOPE["angle_rad"], 1e3)]
        for k, (ax, (values, bound, scale)) in enumerate(zip(axes, rows, strict=True)):
            y = np.where(fr.holding, _envelope(values[: tr.length], bound), np.nan) * scale
            xs, ys = decimate(tr.t[: tr.length], y, span=w)
            ax.plot(xs, ys, color=f"C{i}", linewidth=1.2, label=f"[{i + 1}] {r.label}" if k == 0 else None)
            series[k].append(y)
    window = (min(w[0] for w in windows), max(w[1] for w in windows))
    for ax, drawn, label, floor in zip(axes, series, ("heave z − z$_{ref}$ [µm]", "roll [mrad]", "pitch [mrad]"),
                                       (2.0, 0.005, 0.005), strict=True):
        lim = robust_limits(drawn, floor=floor)
        if lim is not None:
            ax.set_ylim(*lim)
        ax.set_ylabel(label)
        ax.grid(True, linewidth=0.4, alpha=0.6)
    axes[0].set_xlim(*window)
    axes[-1].set_xlabel("time [s]")
    fig.legend(loc="outside lower center", ncol=min(3, len(traces)), fontsize=8, frameon=False)
    freeze_layout(fig)
    return fig


def _load_ems(path: Path) -> dict[str, dict[str, Any]]:
    """An EMS run's traces by scenario and design (none when it has no EMS trace: another rig's, or none)."""
    from bench.ems_figures import load_ems_run
    from bench.trace_file import TraceFileError, has_trace

    if not has_trace(path):
        return {}
    try:
        return dict(load_ems_run(path)[0])
    except TraceFileError:
        return {}


def ems_figures(runs: Sequence[RunInfo], out: Path) -> list[Path]:
    """The EMS runs' gaps overlaid, one ``out/<scenario>.png`` per scenario any run has."""
    from bench.ems_figures import DESIGN_STYLES
    from bench.figures import DPI, decimate, freeze_layout, new_time_figure, robust_limits

    loaded = [_load_ems(r.path) for r in runs]
    tags = list(dict.fromkeys(tag for by_tag in loaded for tag in by_tag))
    paths = []
    for tag in tags:
        fig, _, (ax,) = new_time_figure(1, title=f"{runs[0].procedure}: {tag}, runs overlaid", strip=False)
        gaps: list[np.ndarray] = []
        spans: list[tuple[float, float]] = []
        for i, (r, by_tag) in enumerate(zip(runs, loaded, strict=True)):
            for design, tr in by_tag.get(tag, {}).items():
                style = {k: v for k, v in DESIGN_STYLES.get(design, {}).items() if k in ("linestyle", "linewidth")}
                ax.plot(*decimate(tr.t, tr.gap * 1e3), color=f"C{i}", **style, label=f"[{i + 1}] {r.label}: {design}")
                gaps.append(tr.gap * 1e3)
                spans.append((float(tr.t[0]), float(tr.t[-1])))
        if not gaps:
            continue
        window = (min(s[0] for s in spans), max(s[1] for s in spans))
        lim = robust_limits(gaps, floor=0.2)
        if lim is not None:
            ax.set_ylim(*lim)
        ax.set_xlim(*window)
        ax.set_ylabel("gap z [mm]")
        ax.set_xlabel("time [s]")
        ax.grid(True, linewidth=0.4, alpha=0.6)
        fig.legend(loc="outside right center", fontsize=7, frameon=False, handlelength=3.0)
        freeze_layout(fig)
        path = out / f"{tag}.png"
        fig.savefig(path, dpi=DPI)
        paths.append(path)
    return paths


# ------------------------------------------------------------------------------------------ the page


def _write_html(c: Comparison) -> Path:
    runs_rows, classes = [], []
    for i, r in enumerate(c.runs):
        report = r.path / "report.html"
        where = link(_relative(report, c.out_dir), str(r.path)) if report.is_file() else Raw(esc(r.path))
        runs_rows.append((f"[{i + 1}]", r.label, where, badge(r.outcome)))
        classes.append("" if r.outcome == "PASS" else outcome_class(r.outcome))
    figs = "".join(figure(p.name, p.stem).html for p in c.files if p.suffix == ".png")
    parts: list[object] = [
        Raw(f"<h1>compare: {esc(c.runs[0].procedure)}</h1>"),
        Raw(f'<p class="meta">{len(c.runs)} runs; differences against [1] {esc(c.runs[0].label)}</p>'),
        section("runs", "Runs", table(("", "label", "run directory", "outcome"), runs_rows, row_classes=classes)),
        section("figures", "Figures", Raw(f'<div class="figures">{figs}</div>' if figs else
                                          '<p class="muted">no traces to overlay.</p>')),
        section("differences", "Measurements", table(c.header, c.rows, numeric=range(1, len(c.header)),
                                                     table_id="differences-table")),
    ]
    path = c.out_dir / "compare.html"
    from bench.records import atomic_write

    atomic_write(path, page(f"compare: {c.runs[0].procedure}", *parts))
    return path


def _relative(target: Path, start: Path) -> str:
    """``target`` as a link from a page in ``start``."""
    import os

    return Path(os.path.relpath(target.resolve(), start.resolve())).as_posix()


def format_runs(runs: Sequence[RunInfo]) -> str:
    return "\n".join(f"[{i + 1}] {r.label}: {r.path} ({r.outcome})" for i, r in enumerate(runs))
