"""``DIR/report.html``: one self-contained page per run, written from what the run directory holds.

Sections: the verdict (every measurement with its value, limits and margin, failures first in colour),
the procedure's summary table where it has one (the EMS design table), the figures, the event timeline,
loop timing (the CAN levels' ``loop_timing`` phase and the processes' CPU), the configuration, the
procedure's warnings, and a link to every file of the run. It needs no network (no script, no CDN: the
stylesheet is inline, :mod:`bench.html`) and links the figures relatively, so it works opened from disk
for as long as it sits in its run directory.

**Margin** (:func:`margin`): how far the value is inside its limit, in the measurement's unit, and as a
share of the limit: one-sided ``x <= b``: b - x and (b - x) / |b|; ``a <= x``: x - a and (x - a) / |a|;
two-sided ``a <= x <= b``: the distance to the nearer bound and that over (b - a) / 2. Negative: outside.
Validators that are not numeric bounds (``x == True``, text checks) have no margin.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from bench.html import Raw, badge, esc, figure, link, outcome_class, page, section, table

__all__ = ["REPORT_NAME", "Measurement", "margin", "measurements", "write_report"]

REPORT_NAME = "report.html"

TRAY_CAPTIONS: Mapping[str, str] = {
    "pose": "Pose while levitating: heave deviation from the reference [µm], roll and pitch [mrad]; solid "
            "truth, dashed the Kalman filter's estimate",
    "lift_landing": "Lift and landing: heave over the whole run [mm] with the reference, and the tracking "
                    "error while the loop is on [µm]",
    "gaps": "Gaps of the active magnets [mm], true and measured, per side",
    "currents": "Coil currents [A], actual and commanded, of the magnets that carried any",
    "forces": "Magnet forces [N]",
    "virtual_inputs": "Virtual inputs of the pose controller while levitated: F [N], F_q [N], alpha",
    "travel": "Travel: the tray's centre x_cg [m] and the active set (magnet against time)",
}
_ORDER = ("pose", "lift_landing", "travel", "gaps", "currents", "forces", "virtual_inputs")


@dataclass(frozen=True)
class Measurement:
    """One measurement of the record, as the report shows it."""

    phase: str
    name: str
    value: Any
    unit: str
    limits: str
    outcome: str
    doc: str


def measurements(record: Mapping[str, Any]) -> list[Measurement]:
    """Every measurement of an OpenHTF JSON record (``record.json``), in phase order."""
    out = []
    for ph in record.get("phases", []):
        for m in ph.get("measurements", {}).values():
            units = m.get("units") or {}
            out.append(Measurement(phase=ph.get("name", "?"), name=m.get("name", "?"), value=m.get("measured_value"),
                                   unit=units.get("suffix") or "", limits="; ".join(map(str, m.get("validators", []))),
                                   outcome=str(m.get("outcome", "?")), doc=m.get("docstring") or ""))
    return out


_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_TWO = re.compile(rf"^\s*({_NUM})\s*<=\s*x\s*<=\s*({_NUM})\s*$")
_LE = re.compile(rf"^\s*x\s*<=\s*({_NUM})\s*$")
_GE = re.compile(rf"^\s*(?:({_NUM})\s*<=\s*x|x\s*>=\s*({_NUM}))\s*$")


def margin(value: Any, limits: str) -> tuple[float, float] | None:
    """(margin in the value's unit, margin as a share of the limit) for a numeric bound; see the module
    docstring. None when the value is not a number or the limits are not numeric bounds."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return None
    x = float(value)
    if m := _TWO.match(limits):
        a, b = float(m.group(1)), float(m.group(2))
        d = min(x - a, b - x)
        half = (b - a) / 2
        return d, d / half if half > 0 else math.nan
    if m := _LE.match(limits):
        b = float(m.group(1))
        return b - x, (b - x) / abs(b) if b else math.nan
    if m := _GE.match(limits):
        a = float(m.group(1) or m.group(2))
        return x - a, (x - a) / abs(a) if a else math.nan
    return None


def write_report(run_dir: Path) -> Path:
    """Write ``run_dir/report.html`` from the run directory's files and return its path."""
    run_dir = Path(run_dir)
    record = _json(run_dir / "record.json") or {}
    meta = record.get("metadata", {})
    cfg = meta.get("bench_config", {}) or {}
    name = meta.get("procedure") or meta.get("test_name") or run_dir.name
    outcome = str(record.get("outcome") or "NO RECORD")
    level = meta.get("level") or cfg.get("level", "?")
    rig = cfg.get("rig", "tray")
    ms = measurements(record)
    events = [(float(e.get("t_s", math.nan)), str(e.get("event", ""))) for e in _json(run_dir / "events.json") or []]
    parts: list[object] = [
        Raw(f"<h1>{esc(name)} {badge(outcome).html}</h1>"),
        Raw(f'<p class="meta">{esc(_subtitle(record, rig, level, cfg, run_dir))}</p>'),
        Raw('<nav><a href="#verdict">verdict</a><a href="#figures">figures</a><a href="#timeline">timeline</a>'
            '<a href="#timing">loop timing</a><a href="#configuration">configuration</a>'
            '<a href="#files">files</a></nav>'),
    ]
    details = record.get("outcome_details") or []
    if details:
        parts.append(Raw("<p><b>" + "<br>".join(esc(f"{d.get('code')}: {d.get('description')}") for d in details)
                         + "</b></p>"))
    summary = _summary_table(name, ms)
    if summary is not None:
        parts.append(section("summary", "Summary", summary))
    parts.append(section("verdict", "Verdict", _verdict(ms)))
    parts.append(section("figures", "Figures", _figures(run_dir, rig, cfg)))
    parts.append(section("timeline", "Event timeline", _timeline(events)))
    parts.append(section("timing", "Loop timing", _timing(run_dir, ms, level)))
    parts.append(section("configuration", "Configuration", _configuration(cfg)))
    warnings = [r for r in record.get("log_records", []) if int(r.get("level", 0)) >= 30]
    if warnings:
        parts.append(section("warnings", "Warnings", table(
            ("level", "message"), [(_level(r.get("level", 0)), r.get("message", "")) for r in warnings])))
    parts.append(section("files", "Files", _files(run_dir)))
    path = run_dir / REPORT_NAME
    from bench.records import atomic_write

    atomic_write(path, page(f"{name}: {outcome}", *parts))   # (whole or not at all; OSError on a full disk)
    return path


# --------------------------------------------------------------------------------------------- sections


def _subtitle(record: Mapping[str, Any], rig: str, level: str, cfg: Mapping[str, Any], run_dir: Path) -> str:
    bits = [f"rig {rig}", f"level {level}"]
    r = _rig(rig)
    kind: Any = cfg
    for part in (r.controller_key.split(".") if r is not None and r.controller_key else ["?"]):
        kind = kind.get(part, "") if isinstance(kind, Mapping) else ""
    if kind:                        # (the rig's controller_key: the tray's controller.kind)
        bits.append(f"controller {kind}")
    start, end = record.get("start_time_millis"), record.get("end_time_millis")
    if isinstance(start, int | float):
        bits.append("started " + datetime.fromtimestamp(start / 1000, tz=UTC).strftime("%Y-%m-%d %H:%M:%S UTC"))
        if isinstance(end, int | float) and end >= start:
            bits.append(f"{(end - start) / 1000:.1f} s")
    bits.append(f"record {run_dir.name}/record.json")
    return " · ".join(bits)


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    return "—" if value is None else str(value)


def _verdict(ms: Sequence[Measurement]) -> Raw:
    if not ms:
        return Raw('<p class="muted">no measurements (no record).</p>')
    order = sorted(range(len(ms)), key=lambda i: (ms[i].outcome == "PASS", i))   # failures first
    rows, classes = [], []
    for i in order:
        m = ms[i]
        mg = margin(m.value, m.limits)
        unit = f" {m.unit}" if m.unit else ""
        mg_text = "" if mg is None else f"{mg[0]:+.4g}{unit}" + ("" if not math.isfinite(mg[1]) else f" ({mg[1]:+.0%})")
        value = _fmt(m.value) + (unit if m.value is not None else "")
        name = Raw(f'<span title="{esc(m.doc)}">{esc(m.name)}</span>') if m.doc else m.name
        rows.append((m.phase, name, value, m.limits or "—", mg_text, badge(m.outcome)))
        classes.append("" if m.outcome == "PASS" else outcome_class(m.outcome))
    n_bad = sum(1 for m in ms if m.outcome != "PASS")
    head = Raw(f'<p>{len(ms)} measurements, {n_bad} not passing (listed first). Hover a name for what it '
               f'measures. Margin: how far inside its limit the value is (negative: outside), in its unit and as '
               f'a share of the limit (two-sided limits: of the half-width, +100 % = in the middle).</p>')
    return Raw(head.html + table(("phase", "measurement", "value", "limits", "margin", "outcome"), rows,
                                 row_classes=classes, numeric=(2, 4), table_id="verdict-table").html)


def _summary_table(name: str, ms: Sequence[Measurement]) -> Raw | None:
    try:
        from procedures import get_procedure

        proc = get_procedure(name)
    except Exception:           # a record of a procedure this bench no longer has: no summary
        return None
    if proc.summary_table is None:
        return None
    result = proc.summary_table({m.name: m.value for m in ms})
    if result is None:
        return None
    header, rows = result
    return table(header, rows, numeric=range(1, len(header)), table_id="summary-table")


def _rig(name: str) -> Any:
    """The rig of a record (bench.rigs), or None for one this bench does not know (a plugin gone)."""
    from bench.rigs import RigError, get_rig

    try:
        return get_rig(name)
    except RigError:
        return None


def _rig_captions(rig: str, cfg: Mapping[str, Any]) -> dict[str, str]:
    """The rig's figure captions by PNG stem (its ``captions`` hook), or none."""
    r = _rig(rig)
    if r is None or r.captions is None:
        return {}
    from bench.rigs import hook

    return dict(hook(r.captions)(cfg))


def _figures(run_dir: Path, rig: str, cfg: Mapping[str, Any]) -> Raw:
    fig_dir = run_dir / "figures"
    pngs = sorted(fig_dir.glob("*.png")) if fig_dir.is_dir() else []
    if not pngs:
        return Raw('<p class="muted">no figures (run with figures on, i.e. without --no-figures).</p>')
    rank = {n: i for i, n in enumerate(_ORDER)}
    pngs.sort(key=lambda p: (p.stem == "region_of_attraction", rank.get(p.stem, len(rank)), p.stem))
    captions = _rig_captions(rig, cfg)
    items = [figure(f"figures/{p.name}", captions.get(p.stem) or TRAY_CAPTIONS.get(p.stem) or p.stem) for p in pngs]
    return Raw('<div class="figures">' + "".join(i.html for i in items) + "</div>")


def _timeline(events: Sequence[tuple[float, str]]) -> Raw:
    if not events:
        return Raw('<p class="muted">no events recorded.</p>')
    rows = [(f"{t:.3f}", e) for t, e in sorted(events, key=lambda e: e[0])]
    return table(("t [s]", "event"), rows, numeric=(0,), table_id="timeline-table", compact=True)


def _timing(run_dir: Path, ms: Sequence[Measurement], level: str) -> Raw:
    timing = [m for m in ms if m.phase == "loop_timing"]
    parts = []
    if timing:
        parts.append(table(("measurement", "value", "outcome"),
                           [(m.name, _fmt(m.value) + (f" {m.unit}" if m.unit else ""), badge(m.outcome))
                            for m in timing], numeric=(1,), table_id="timing-table", compact=True).html)
    else:
        parts.append(f'<p class="muted">no loop timing at level {esc(level)} (one process, synthetic time: '
                     f"the loop's timing is measured at the CAN levels).</p>")
    cpu_rows = []
    for f in sorted(run_dir.glob("*_cpu.json")):
        d = _json(f) or {}
        cpu_rows.append((f.stem.removesuffix("_cpu"), _fmt(d.get("cpu_s")), _fmt(d.get("cpu_running_s")),
                         _fmt(d.get("periods"))))
    if cpu_rows:
        parts.append(table(("process", "CPU [s]", "CPU while running [s]", "periods"), cpu_rows,
                           numeric=(1, 2, 3), compact=True).html)
    return Raw("".join(parts))


def _configuration(cfg: Mapping[str, Any]) -> Raw:
    """The keys that differ from the bench's defaults (set by the procedure or the operator), then every key."""
    if not cfg:
        return Raw('<p class="muted">no configuration in the record.</p>')
    from bench.config import config_to_dict, flatten, load_config

    flat = flatten(cfg)
    try:
        defaults = flatten(config_to_dict(load_config()))
    except Exception:                  # (a bench whose defaults cannot be built still shows every key)
        defaults = {}

    def show(v: Any) -> str:
        return v if isinstance(v, str) else json.dumps(v)

    changed = [(k, show(v), show(defaults[k]) if k in defaults else "—") for k, v in sorted(flat.items())
               if k not in defaults or defaults[k] != v]
    every = [(k, show(v)) for k, v in sorted(flat.items())]
    head = (table(("key", "value", "default"), changed, table_id="config-changed-table", compact=True).html
            if changed else '<p class="muted">every key at its default.</p>')
    return Raw(f"<p>Set by the procedure or on the command line:</p>{head}"
               f"<details><summary>every key ({len(every)}), as the run used it</summary>"
               + table(("key", "value"), every, table_id="config-table", compact=True).html + "</details>")


def _files(run_dir: Path) -> Raw:
    rows = []
    for p in sorted(run_dir.rglob("*")):
        if p.is_file() and p.name != REPORT_NAME and not p.name.startswith("."):   # (temporary files, the reserve)
            rel = p.relative_to(run_dir).as_posix()
            rows.append((link(rel), _size(p.stat().st_size)))
    return table(("file", "size"), rows, numeric=(1,), table_id="files-table", compact=True)


def _size(n: int) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000  # type: ignore[assignment]
    return f"{n} B"


def _level(level: Any) -> str:
    return {30: "WARNING", 40: "ERROR", 50: "CRITICAL"}.get(int(level), str(level))


def _json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
