"""``maglev-bench export DIR --format csv|parquet|rrd``: a run's trace (``DIR/trace.parquet``) as a table,
or as a full-rate Rerun recording.

The columns are the rig's (its ``trace_columns`` hook, bench.rigs; the rig is the one trace.parquet names,
or an older run's record's): the tray's below; the EMS rig's are ``case_code`` and its signals, the cases'
rows one after the other (:func:`bench.ems_records.export_columns`; the code's meaning lists the cases).

The tray: one row per control period; one column per signal, per magnet for the 20-magnet signals. Column names say
the signal and its unit (SI; the project's suffixes: ``_s``, ``_m``, ``_rad``, ``_a``, ``_n``; ``_1`` for a
dimensionless value; flags 0/1, the state as its code): ``t_s``, ``heave_m``, ``gap_L1_m`` .. ``gap_R10_m``
(magnets 1-10 of the left side, then of the right side, as ``bench/trace.py`` indexes them 0-19), the names
trace.parquet uses (:mod:`bench.trace_file`). Parquet keeps each column's unit and meaning in its field
metadata (``unit``, ``meaning``); CSV has one header row, floats written with 17 significant digits (they
read back bit for bit), NaN as ``nan``. The export holds the trace's signals only, as plain columns (the
run's own trace.parquet also holds the processes' rows, some stored as differences): ``DIR/trace.csv``,
``DIR/trace-export.parquet``. ``rrd`` (the tray's): every period of every signal as ``DIR/telemetry-full.rrd``
(the run's telemetry.rrd keeps the scalars at ``telemetry.record_rate_hz``), with the run's events.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from bench.trace_file import COLUMNS as SIGNALS
from bench.trace_file import MAGNETS, TraceFileError, load_trace, trace_rig

FORMATS = ("csv", "parquet", "rrd")
DEFAULT_NAMES = {"csv": "trace.csv", "parquet": "trace-export.parquet", "rrd": "telemetry-full.rrd"}
__all__ = ["COLUMNS", "FORMATS", "MAGNETS", "ExportError", "columns", "export", "read_back", "run_columns",
           "tray_columns"]
ExportColumn = tuple[str, str, str, npt.NDArray[Any]]
"""(column name with its unit, unit, meaning, values)."""

# Trace field -> (column name before the unit, unit suffix, meaning)
COLUMNS: dict[str, tuple[str, str, str]] = {k: (s.name, s.unit, s.meaning) for k, s in SIGNALS.items()}


class ExportError(ValueError):
    """A bad export request (the message names the bad value and what was expected)."""


def columns(trace: dict[str, npt.NDArray[Any]]) -> Iterator[tuple[str, str, str, npt.NDArray[Any]]]:
    """(column name, unit, meaning, values) for every signal of a trace, magnets expanded."""
    missing = sorted(set(COLUMNS) - set(trace))
    if missing:
        raise ExportError(f"the trace lacks {', '.join(missing)}: expected every signal of bench/trace.py")
    for key, (name, unit, meaning) in COLUMNS.items():
        values = trace[key]
        if values.ndim == 2:
            for k in range(values.shape[1]):
                yield f"{name}_{MAGNETS[k]}_{unit}", unit, f"{meaning}, magnet {MAGNETS[k]}", values[:, k]
        else:
            yield f"{name}_{unit}", unit, meaning, values


def _trace_arrays(run_dir: Path) -> dict[str, npt.NDArray[Any]]:
    try:
        tr = load_trace(run_dir)
    except TraceFileError as exc:
        raise ExportError(str(exc)) from None
    return {k: v for k, v in vars(tr).items() if isinstance(v, np.ndarray)}


def tray_columns(run_dir: Path) -> list[ExportColumn]:
    """The tray's trace as the export's columns (its ``trace_columns`` hook, bench.rigs)."""
    return list(columns(_trace_arrays(run_dir)))


def run_columns(run_dir: Path) -> list[ExportColumn]:
    """The run's trace as its rig exports it (ExportError: no trace, an unreadable one, a rig that has no
    export or that this bench does not know)."""
    from bench.rigs import RigError, get_rig, hook

    try:
        rig = get_rig(trace_rig(run_dir))
        if rig.trace_columns is None:
            raise ExportError(f"{run_dir}: the {rig.label} rig declares no export of its trace (Rig.trace_columns)")
        cols: list[ExportColumn] = hook(rig.trace_columns)(run_dir)
    except (TraceFileError, RigError) as exc:
        raise ExportError(str(exc)) from None
    return cols


def _cell(v: Any) -> str:
    if isinstance(v, np.bool_ | bool):
        return "1" if v else "0"
    if isinstance(v, np.integer | int):
        return str(int(v))
    f = float(v)
    return "nan" if math.isnan(f) else repr(f)


def export(run_dir: Path, fmt: str, output: Path | None = None) -> Path:
    """Write the trace of ``run_dir`` as ``fmt``; the file written (ExportError on bad input, nothing
    written then: the table goes to a temporary name first and is renamed when complete)."""
    if fmt not in FORMATS:
        raise ExportError(f"format {fmt!r}: expected one of {', '.join(FORMATS)}")
    if fmt == "rrd":
        try:
            rig = trace_rig(run_dir)
        except TraceFileError as exc:
            raise ExportError(str(exc)) from None
        if rig != "tray":
            raise ExportError(f"{run_dir}: --format rrd writes the tray rig's recording, this is a run of the {rig} "
                              f"rig (csv or parquet export its trace)")
    arrays = _trace_arrays(run_dir) if fmt == "rrd" else {}
    cols = list(columns(arrays)) if fmt == "rrd" else run_columns(run_dir)
    out = output if output is not None else run_dir / DEFAULT_NAMES[fmt]
    if out.exists():
        raise ExportError(f"{out} exists: expected a new file (nothing written; -o names another)")
    if not out.parent.is_dir():
        raise ExportError(f"{out.parent}: no such directory")
    tmp = out.with_name(f".{out.name}.partial")
    try:
        if fmt == "rrd":
            _write_rrd(run_dir, tmp, arrays)
        elif fmt == "csv":
            with tmp.open("w", newline="") as f:
                w = csv.writer(f)
                w.writerow([c[0] for c in cols])
                for row in zip(*(c[3] for c in cols), strict=True):
                    w.writerow([_cell(v) for v in row])
        else:
            import pyarrow as pa
            import pyarrow.parquet as pq

            fields = [pa.field(name, pa.from_numpy_dtype(values.dtype),
                               metadata={"unit": unit, "meaning": meaning}) for name, unit, meaning, values in cols]
            table = pa.Table.from_arrays([pa.array(c[3]) for c in cols], schema=pa.schema(fields))
            pq.write_table(table, tmp)
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return out


def _write_rrd(run_dir: Path, path: Path, arrays: dict[str, npt.NDArray[Any]]) -> None:
    """Every period of the trace as the run's recording layout (bench.recorder.write_trace_recording), with
    the run's configuration (record.json's bench_config) and events (events.json)."""
    from bench.config import ConfigError, load_config
    from bench.recorder import write_trace_recording
    from bench.telemetry_schema import trace_batches
    from bench.trace import Trace

    raw: dict[str, Any] = {}
    with contextlib.suppress(OSError, ValueError, AttributeError):
        raw = json.loads((run_dir / "record.json").read_text()).get("metadata", {}).get("bench_config") or {}
    try:
        cfg = load_config(base=raw if isinstance(raw, dict) else None, check_environment=False)
    except ConfigError:          # (a record of another version of the bench: the recording's defaults)
        cfg = load_config(check_environment=False)
    events: list[tuple[float, str]] = []
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        events = [(float(e["t_s"]), str(e["event"])) for e in json.loads((run_dir / "events.json").read_text())]
    n = int(arrays["t"].shape[0])
    trace = Trace(**arrays, length=n)
    if n < 2:
        raise ExportError(f"{run_dir}: the trace holds {n} period(s); expected at least 2 for a recording")
    write_trace_recording(path, cfg, trace_batches(trace), events, recording_id=run_dir.name, full_rate=True)


def read_back(path: Path) -> dict[str, npt.NDArray[Any]]:
    """An exported table as column name -> array (float64, or the column's own type in Parquet)."""
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        table = pq.read_table(path)
        return {name: table.column(name).to_numpy() for name in table.column_names}
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    names, body = rows[0], rows[1:]
    return {name: np.array([float(r[i]) for r in body]) for i, name in enumerate(names)}
