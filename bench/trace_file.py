"""``DIR/trace.parquet``: a run's one full-rate copy of every signal, columnar and compressed, lossless.

One mechanism for every rig: each rig declares its signals (:class:`Signal`: name, unit, meaning, encoding,
by the field of its trace they hold) and builds its columns with :func:`signal_columns`; :func:`make_table`
and :func:`write_table` write them (zstd, the encodings below), :func:`read_table` checks the format and the
rig, :func:`field_values` reads a field back (a ``same_as`` column's nulls filled in). The names say the
signal and its unit (as ``maglev-bench export`` names them); each field's metadata holds ``unit``,
``meaning`` and the trace field it belongs to, the schema's metadata the format, the rig, the level and
the rate. Floats are float64, written bit for bit (NaN included). The tray's layout is below; the EMS
rig's (its cases, its sessions' journals) is :mod:`bench.ems_records`.

The tray: one row per control period, one column per signal (per magnet for the 20-magnet signals:
``gap_L1_m`` .. ``gap_R10_m``, magnets 1-10 of the left side then of the right side, as ``bench/trace.py``
indexes them 0-19; :data:`COLUMNS`).

At the CAN levels the file also holds what the processes' per-period rows (``plant.bin``,
``controller.bin``, :data:`bench.records.PLANT_ROW` / :data:`~bench.records.CONTROLLER_ROW`) have beyond
the trace (:data:`PLANT_EXTRAS`, :data:`CONTROLLER_EXTRAS`: the period index, the setpoints the coil
drivers applied, the sensor frames, the controller's own clock, latency, period and CPU per stage), so
:func:`rows_from_table` rebuilds both journals byte for byte; the runner removes them once that is checked
(:func:`finalize_records`). Two columns are mostly equal to another one (the plant's sensor samples are
what the controller measured; the setpoints applied are the previous period's commands): they are stored
as null where they are bit-equal to it (field metadata ``same_as``, ``lag_rows``) and hold the value where
they differ (a lost or late frame), which costs nothing when they agree.

Encoding (measured on the 45 s eccentric-load run, ``python -m bench.space_bench``): zstd level 3,
dictionary off, BYTE_STREAM_SPLIT on the continuous float signals (true states, estimates, forces,
timings: 10-20 % smaller), plain for the quantised ones (sensor readings, CAN commands: BYTE_STREAM_SPLIT
triples them), DELTA_BINARY_PACKED for the period index.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from bench.records import CONTROLLER_ROW, PLANT_ROW, atomic_write, read_rows
from bench.trace import N_MAGNETS, Trace

TRACE_FILE = "trace.parquet"
LEGACY_TRACE_FILE = "trace.npz"          # runs recorded before trace.parquet (still read)
FORMAT = "maglev-bench trace 1"
JOURNALS = ("plant.bin", "controller.bin")
MAGNETS = [f"{'L' if k < 10 else 'R'}{k % 10 + 1}" for k in range(N_MAGNETS)]
ZSTD_LEVEL = 3


class TraceFileError(ValueError):
    """A run directory without a readable trace (the message names the file and what was expected)."""


@dataclass(frozen=True)
class Signal:
    """One signal of the file: its name before the unit, the unit suffix, its meaning, its width (1 or the
    magnet count; or the sub-names of a small vector), whether BYTE_STREAM_SPLIT suits it (continuous
    floats), and the signal it mostly equals (``same_as`` with ``lag_rows``)."""

    name: str
    unit: str
    meaning: str
    split: bool = True
    same_as: str | None = None
    lag_rows: int = 0
    parts: tuple[str, ...] = ()


# Trace field -> its columns (the export's names; bench/export.py writes the same)
COLUMNS: dict[str, Signal] = {
    "t": Signal("t", "s", "bench time"),
    "x_cg": Signal("x_cg", "m", "true tray-centre travel position"),
    "z": Signal("heave", "m", "true heave (0 = nominal gap)"),
    "roll": Signal("roll", "rad", "true roll p"),
    "pitch": Signal("pitch", "rad", "true pitch q"),
    "z_hat": Signal("heave_estimate", "m", "Kalman-filter heave estimate"),
    "roll_hat": Signal("roll_estimate", "rad", "Kalman-filter roll estimate"),
    "pitch_hat": Signal("pitch_estimate", "rad", "Kalman-filter pitch estimate"),
    "z_ref": Signal("heave_reference", "m", "heave reference", split=False),
    "gap": Signal("gap", "m", "true gap under the magnet (NaN where uncovered)"),
    "gap_meas": Signal("gap_sensor", "m", "gap-sensor reading (NaN where invalid)", split=False),
    "current": Signal("current", "a", "actual coil current"),
    "current_cmd": Signal("current_setpoint", "a", "commanded coil current", split=False),
    "force": Signal("force", "n", "magnet force on the tray"),
    "active": Signal("active", "1", "magnet in the controller's active set (0/1)"),
    "virt_f": Signal("virtual_force", "n", "virtual input F (total lift)"),
    "virt_fq": Signal("virtual_pitch_force", "n", "virtual input F_q (pitch pair)"),
    "virt_alpha": Signal("virtual_roll_split", "1", "virtual input alpha (roll split)"),
    "state": Signal("state", "code", "controller state (0 IDLE, 1 LIFTING, 2 LEVITATING, 3 TRAVELLING, 4 LANDING, "
                                     "5 FAULT)"),
}
#: The period index of both journals (plant's when it has rows) and whether the controller wrote that row
#: (False: the plant's periods after the controller died, see bench.records.merge_trace).
PERIOD = Signal("period", "n", "control period index n (SYNC counter, unwrapped)")
CONTROLLER_ROW_FLAG = Signal("controller_row", "1", "the controller recorded this period (0: the plant's periods "
                                                     "after it stopped)")
#: PLANT_ROW fields the trace lacks (the others are trace columns: n, t, x_cg, pose, gap, current, force)
PLANT_EXTRAS: dict[str, Signal] = {
    "setpoint": Signal("applied_setpoint", "a", "coil-current setpoint the coil drivers applied in the period",
                       split=False, same_as="current_cmd", lag_rows=1),
    "gap_sample": Signal("gap_sample", "m", "gap the sensor nodes sent at this SYNC (NaN: none)", split=False,
                         same_as="gap_meas"),
    "x_sample": Signal("x_sample", "m", "position the position node sent at this SYNC (NaN: none)", split=False),
}
#: CONTROLLER_ROW fields the trace lacks (the others: state, estimate, z_ref, active, current_cmd, gap_meas,
#: virtual; its t is its own clock, stored as t_controller)
CONTROLLER_EXTRAS: dict[str, Signal] = {
    "t": Signal("t_controller", "s", "bench time by the controller's clock", same_as="t"),
    "missing": Signal("missing_frames", "count", "sensor frames missing at the period's deadline"),
    "latency_s": Signal("latency", "s", "SYNC to command sent"),
    "period_s": Signal("period", "s", "time since the previous period began"),
    "cpu_s": Signal("cpu", "s", "time in each stage of the period (perf_counter)",
                    parts=("decode", "control", "send")),
}


def _column_names(sig: Signal, width: int) -> list[str]:
    if sig.parts:
        return [f"{sig.name}_{p}_{sig.unit}" for p in sig.parts]
    if width == N_MAGNETS:
        return [f"{sig.name}_{m}_{sig.unit}" for m in MAGNETS]
    return [f"{sig.name}_{sig.unit}"]


def column_name(sig: Signal) -> str:
    """The column of a one-column signal (``t_s``, ``period_n``)."""
    return _column_names(sig, 1)[0]


def trace_columns(trace: Mapping[str, npt.NDArray[Any]]) -> Iterator[tuple[str, Signal, str, npt.NDArray[Any]]]:
    """(column name, signal, field, values) of every Trace signal, magnets expanded."""
    for key, sig in COLUMNS.items():
        values = trace[key]
        names = _column_names(sig, values.shape[1] if values.ndim == 2 else 1)
        if values.ndim == 2:
            for k, name in enumerate(names):
                yield name, sig, key, values[:, k]
        else:
            yield names[0], sig, key, values


@dataclass(frozen=True)
class Column:
    """One column of a trace file: its name, its values (an array, or a pyarrow Array with nulls for a
    ``same_as`` signal), its field metadata, whether BYTE_STREAM_SPLIT is used for it."""

    name: str
    values: Any
    meta: dict[str, str]
    split: bool


def signal_columns(arrays: Any, signals: Mapping[str, Signal], *, prefix: str = "",
                   refs: Mapping[str, list[Column]] | None = None) -> list[Column]:
    """The columns of ``signals`` (field -> :class:`Signal`) from ``arrays`` (field -> values: a mapping or a
    structured array of rows; 1-D, or 2-D with one column per magnet or part). Each field's metadata: unit,
    meaning, ``field`` (``prefix.key``, or the key without a prefix), ``index`` for a column of a 2-D
    signal; a signal with ``same_as`` names its reference among ``refs`` (field -> its columns, built
    before) and is stored as null where it is bit-equal to it (shifted by ``lag_rows``)."""
    out: list[Column] = []
    for key, sig in signals.items():
        values = arrays[key]
        names = _column_names(sig, values.shape[1] if values.ndim == 2 else 1)
        ref_cols = (refs or {}).get(sig.same_as, []) if sig.same_as else []
        if sig.same_as and not ref_cols:
            raise ValueError(f"signal {key!r}: its reference {sig.same_as!r} has no columns (expected it first)")
        for k, name in enumerate(names):
            v = values[:, k] if values.ndim == 2 else values
            index = k if values.ndim == 2 else None
            meta = {"unit": sig.unit, "meaning": sig.meaning + (f", magnet {MAGNETS[k]}" if index is not None
                                                                 and not sig.parts else ""),
                    "field": f"{prefix}.{key}" if prefix else key}
            if index is not None:
                meta["index"] = str(index)
            arr: Any = np.ascontiguousarray(v)
            if sig.same_as:
                ref = ref_cols[k] if len(ref_cols) == len(names) else ref_cols[0]
                meta |= {"same_as": ref.name, "lag_rows": str(sig.lag_rows)}
                arr = _same_as(v, ref.values, sig.lag_rows)
            out.append(Column(name, arr, meta, sig.split and v.dtype == np.float64))
    return out


def make_table(columns: Sequence[Column], meta: Mapping[str, str]) -> tuple[Any, set[str]]:
    """(the pyarrow Table of ``columns`` with ``meta`` as the schema's metadata, the names of the columns
    written with BYTE_STREAM_SPLIT)."""
    import pyarrow as pa

    arrays = [c.values if isinstance(c.values, pa.Array) else pa.array(c.values) for c in columns]
    schema = pa.schema([pa.field(c.name, a.type, metadata=c.meta) for c, a in zip(columns, arrays, strict=True)],
                       metadata=dict(meta))
    return pa.Table.from_arrays(arrays, schema=schema), {c.name for c in columns if c.split}


def trace_meta(cfg: Any) -> dict[str, str]:
    """The schema metadata a run's configuration gives the file: level, control rate, rig."""
    return {"level": cfg.level, "rate_hz": repr(cfg.control.rate_hz), "rig": cfg.rig}


# --- writing ---------------------------------------------------------------------------------------------

@dataclass
class Records:
    """What goes to the file: the trace, and at the CAN levels the journals' rows aligned with it
    (``plant`` and ``ctrl`` one row per trace row, ``ctrl_present`` False where the controller wrote none)."""

    trace: Trace
    plant: npt.NDArray[np.void] | None = None
    ctrl: npt.NDArray[np.void] | None = None
    ctrl_present: npt.NDArray[np.bool_] | None = None
    meta: dict[str, str] = field(default_factory=dict)


def records_from_rows(plant: npt.NDArray[np.void], ctrl: npt.NDArray[np.void]) -> Records:
    """The journals merged as :func:`bench.records.merge_trace` merges them (the plant's tail after a dead
    controller kept: nothing of the rows is dropped that the two share), with their rows aligned."""
    from bench.records import merge_trace

    trace = merge_trace(plant, ctrl, keep_plant_tail=True).view()
    if plant.shape[0] == 0:
        return Records(trace, None, ctrl, np.ones(ctrl.shape[0], dtype=bool))
    n = plant["n"]
    if ctrl.shape[0] and n[-1] > ctrl["n"][-1]:
        keep = n <= ctrl["n"][-1]
        n = np.concatenate([np.intersect1d(n[keep], ctrl["n"]), n[~keep]])
    else:
        n = np.intersect1d(n, ctrl["n"])
    ip = np.searchsorted(plant["n"], n)
    present = np.isin(n, ctrl["n"])
    aligned = np.zeros(n.shape[0], dtype=CONTROLLER_ROW)
    aligned[present] = ctrl[np.searchsorted(ctrl["n"], n[present])]
    assert trace.length == n.shape[0], (trace.length, n.shape[0])
    return Records(trace, plant[ip], aligned, present)


def _encodings(names: list[str], split: set[str]) -> dict[str, Any]:
    return {"compression": "zstd", "compression_level": ZSTD_LEVEL, "use_dictionary": False,
            "use_byte_stream_split": sorted(split) or False, "write_statistics": False}


def _same_as(values: npt.NDArray[Any], ref: npt.NDArray[Any], lag: int) -> Any:
    """``values`` as an Arrow array with null where it is bit-equal to ``ref`` shifted by ``lag`` rows."""
    import pyarrow as pa

    v = np.ascontiguousarray(values, dtype=np.float64)
    shifted = np.full(v.shape[0], np.nan)
    if lag < v.shape[0]:
        shifted[lag:] = ref[: v.shape[0] - lag]
    same = v.view(np.uint64) == shifted.view(np.uint64)
    same[:lag] = False
    return pa.array(v, mask=same)


def build_table(rec: Records) -> Any:
    """The pyarrow Table of :class:`Records` (see the module docstring) and its BYTE_STREAM_SPLIT columns."""
    tr = rec.trace.view()
    arrays = {f.name: getattr(tr, f.name) for f in fields(tr) if f.name != "length"}
    cols = signal_columns(arrays, COLUMNS)
    by_field: dict[str, list[Column]] = {}
    for c in cols:
        by_field.setdefault(c.meta["field"], []).append(c)
    if rec.ctrl is not None:
        assert rec.ctrl_present is not None
        src = rec.plant if rec.plant is not None else rec.ctrl
        cols.append(Column(column_name(PERIOD), np.ascontiguousarray(src["n"]),
                           {"unit": PERIOD.unit, "meaning": PERIOD.meaning, "field": "rows.n"}, False))
        cols.append(Column(column_name(CONTROLLER_ROW_FLAG), rec.ctrl_present,
                           {"unit": "1", "meaning": CONTROLLER_ROW_FLAG.meaning, "field": "controller.present"},
                           False))
        if rec.plant is not None:
            cols += signal_columns(rec.plant, PLANT_EXTRAS, prefix="plant", refs=by_field)
        cols += signal_columns(rec.ctrl, CONTROLLER_EXTRAS, prefix="controller", refs=by_field)
    schema_meta = {"format": FORMAT, "rows": str(tr.length),
                   "journals": ",".join(JOURNALS[int(rec.plant is None):]) if rec.ctrl is not None else "",
                   **rec.meta}
    return make_table(cols, schema_meta)


def write_table(path: Path, table: Any, split: set[str], *, dictionary: Sequence[str] = ()) -> int:
    """Write the table atomically (bench.records.atomic_write; no space reserve: it is kept for the small
    final records): zstd, BYTE_STREAM_SPLIT on ``split``, dictionary encoding on ``dictionary`` only (a
    column of few values, as the EMS rig's case), DELTA_BINARY_PACKED on the period index. Returns the
    bytes written."""
    import pyarrow.parquet as pq

    period = column_name(PERIOD)
    kw = _encodings(table.column_names, split)
    if dictionary:
        kw["use_dictionary"] = list(dictionary)
    if period in table.column_names:
        kw["column_encoding"] = {period: "DELTA_BINARY_PACKED"}
    return atomic_write(path, lambda f: pq.write_table(table, f, **kw), reserve=False)


def write_trace_file(path: Path, rec: Records) -> int:
    """``rec`` as ``path`` (trace.parquet); the bytes written."""
    table, split = build_table(rec)
    return write_table(path, table, split)


# --- reading ---------------------------------------------------------------------------------------------

def read_table(path: Path, *, rig: str | None = None) -> Any:
    """The file's table (TraceFileError when it is unreadable, not a maglev-bench trace, or, with ``rig``,
    another rig's; a file without a rig in its metadata is the tray's, as recovered runs wrote it)."""
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except (OSError, ValueError) as exc:
        raise TraceFileError(f"{path}: not a readable trace ({exc})") from None
    meta = table.schema.metadata or {}
    if meta.get(b"format", b"").decode() != FORMAT:
        raise TraceFileError(f"{path}: not a maglev-bench trace (format {meta.get(b'format')!r}; expected "
                             f"{FORMAT!r})")
    got = meta.get(b"rig", b"tray").decode()
    if rig is not None and got != rig:
        raise TraceFileError(f"{path}: the {got} rig's trace (expected the {rig} rig's)")
    return table


def schema_meta(table: Any) -> dict[str, str]:
    """The schema's metadata, decoded."""
    return {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}


def _resolved(table: Any, name: str) -> npt.NDArray[Any]:
    """A column's values, a ``same_as`` column's nulls filled from its reference (shifted by lag_rows)."""
    col = table.column(name)
    meta = table.schema.field(name).metadata or {}
    if b"same_as" not in meta:
        return np.asarray(col.to_numpy(zero_copy_only=False))
    ref = np.asarray(table.column(meta[b"same_as"].decode()).to_numpy(zero_copy_only=False), dtype=np.float64)
    lag = int(meta.get(b"lag_rows", b"0"))
    out = np.asarray(col.fill_null(np.nan).to_numpy(zero_copy_only=False), dtype=np.float64).copy()
    null = np.asarray(col.is_null().to_numpy(zero_copy_only=False), dtype=bool)
    shifted = np.full(out.shape[0], np.nan)
    if lag < out.shape[0]:
        shifted[lag:] = ref[: out.shape[0] - lag]
    out[null] = shifted[null]
    return out


def field_values(table: Any, field_name: str) -> npt.NDArray[Any] | None:
    names = [f.name for f in table.schema if (f.metadata or {}).get(b"field", b"").decode() == field_name]
    if not names:
        return None
    vals = [_resolved(table, n) for n in names]
    idx = [(table.schema.field(n).metadata or {}).get(b"index") for n in names]
    if idx[0] is None:
        return vals[0]
    return np.column_stack(vals)


def trace_from_table(table: Any) -> Trace:
    arrays: dict[str, npt.NDArray[Any]] = {}
    for f in fields(Trace):
        if f.name == "length":
            continue
        v = field_values(table, f.name)
        if v is None:
            raise TraceFileError(f"the trace lacks {f.name}: expected every signal of bench/trace.py")
        arrays[f.name] = v
    arrays["active"] = arrays["active"].astype(bool)
    arrays["state"] = arrays["state"].astype(np.int8)
    return Trace(**arrays, length=int(table.num_rows))


def rows_from_table(table: Any) -> tuple[npt.NDArray[np.void], npt.NDArray[np.void]]:
    """The journals (plant rows, controller rows) the file holds, as bench.records wrote them (empty arrays
    when it holds none: a mil run, or the plant's at hil)."""
    n = field_values(table, "rows.n")
    if n is None:
        return np.zeros(0, dtype=PLANT_ROW), np.zeros(0, dtype=CONTROLLER_ROW)
    tr = trace_from_table(table)
    present = field_values(table, "controller.present")
    assert present is not None
    present = present.astype(bool)
    plant = np.zeros(0, dtype=PLANT_ROW)
    if field_values(table, "plant.x_sample") is not None:
        plant = np.zeros(tr.length, dtype=PLANT_ROW)
        plant["n"], plant["t"], plant["x_cg"] = n, tr.t, tr.x_cg
        plant["pose"] = np.column_stack([tr.z, tr.roll, tr.pitch])
        plant["gap"], plant["current"], plant["force"] = tr.gap, tr.current, tr.force
        for key in PLANT_EXTRAS:
            plant[key] = field_values(table, f"plant.{key}")
    ctrl = np.zeros(tr.length, dtype=CONTROLLER_ROW)
    ctrl["n"], ctrl["state"] = n, tr.state
    ctrl["estimate"] = np.column_stack([tr.z_hat, tr.roll_hat, tr.pitch_hat])
    ctrl["z_ref"], ctrl["active"], ctrl["current_cmd"], ctrl["gap_meas"] = tr.z_ref, tr.active, tr.current_cmd, \
        tr.gap_meas
    ctrl["virtual"] = np.column_stack([tr.virt_f, tr.virt_fq, tr.virt_alpha])
    for key in CONTROLLER_EXTRAS:
        ctrl[key] = field_values(table, f"controller.{key}")
    return plant, ctrl[present]


def trace_path(run_dir: Path) -> Path:
    """The run's trace file: trace.parquet, or an older run's trace.npz (TraceFileError if neither)."""
    if not run_dir.is_dir():
        raise TraceFileError(f"{run_dir}: not a directory (expected a run directory holding {TRACE_FILE})")
    for name in (TRACE_FILE, LEGACY_TRACE_FILE):
        if (run_dir / name).is_file():
            return run_dir / name
    raise TraceFileError(f"{run_dir}: no {TRACE_FILE} in it (expected the directory of a finished run)")


def has_trace(run_dir: Path) -> bool:
    return any((run_dir / n).is_file() for n in (TRACE_FILE, LEGACY_TRACE_FILE))


def trace_rig(run_dir: Path) -> str:
    """The rig whose trace the run directory holds: trace.parquet's own (its schema's ``rig``; the tray's
    when it names none), or for an older run's trace.npz the rig of its record (record.json's
    configuration; the tray's when there is none). TraceFileError when there is no trace."""
    import json

    import pyarrow.parquet as pq

    path = trace_path(run_dir)
    if path.name == TRACE_FILE:
        try:
            meta = pq.read_schema(path).metadata or {}
        except (OSError, ValueError) as exc:
            raise TraceFileError(f"{path}: not a readable trace ({exc})") from None
        return meta.get(b"rig", b"tray").decode()
    try:
        record = json.loads((run_dir / "record.json").read_text())
        rig = record["metadata"]["bench_config"]["rig"]
    except (OSError, ValueError, KeyError, TypeError):
        return "tray"
    return rig if isinstance(rig, str) else "tray"


def load_trace(run_dir: Path) -> Trace:
    """The run's trace (:class:`bench.trace.Trace`, filled rows only) from ``DIR/trace.parquet`` (or an
    older run's ``trace.npz``); TraceFileError when there is none, it is unreadable or another rig's."""
    path = trace_path(run_dir)
    if path.name == TRACE_FILE:
        return trace_from_table(read_table(path, rig="tray"))
    if (rig := trace_rig(run_dir)) != "tray":
        raise TraceFileError(f"{path}: the {rig} rig's trace (expected the tray rig's)")
    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files if k != "length"}
    except (OSError, ValueError) as exc:
        raise TraceFileError(f"{path}: not a readable trace ({exc})") from None
    wanted = [f.name for f in fields(Trace) if f.name != "length"]
    missing = [k for k in wanted if k not in arrays]
    if missing:
        raise TraceFileError(f"{path}: the trace lacks {', '.join(missing)}: expected every signal of bench/trace.py")
    n = int(np.isfinite(arrays["t"]).sum())
    return Trace(**{k: arrays[k][:n] for k in wanted}, length=n)


def run_rows(run_dir: Path, which: str) -> npt.NDArray[np.void]:
    """A run's journal (``which``: "plant" or "controller"): ``DIR/<which>.bin`` while it exists (a run
    going on, or one that died), else the rows trace.parquet holds (the runner removed the journal once
    they were there)."""
    dtype = PLANT_ROW if which == "plant" else CONTROLLER_ROW
    path = run_dir / f"{which}.bin"
    if path.exists() or not (run_dir / TRACE_FILE).is_file():
        return read_rows(path, dtype)
    plant, ctrl = rows_from_table(read_table(run_dir / TRACE_FILE, rig="tray"))
    return plant if which == "plant" else ctrl


# --- the end of a run: the file written, the journals checked against it and removed ---------------------

@dataclass
class Finalized:
    bytes_written: int
    rows: int
    removed: list[str]
    kept: list[str]          # journals kept, each with why


def finalize_records(run_dir: Path, *, meta: Mapping[str, str], remove: bool = True) -> Finalized:
    """At the end of a CAN-level run (its processes stopped): write ``DIR/trace.parquet`` from the journals,
    read it back, and remove each journal whose rows it reproduces byte for byte (``remove``; a journal that
    differs, as after a process died, stays, and ``recover`` reads it). OSError when the file cannot be
    written (the journals stay)."""
    plant, ctrl = run_rows(run_dir, "plant"), run_rows(run_dir, "controller")
    rec = records_from_rows(plant, ctrl)
    rec.meta.update(meta)
    size = write_trace_file(run_dir / TRACE_FILE, rec)
    back_plant, back_ctrl = rows_from_table(read_table(run_dir / TRACE_FILE))
    removed, kept = [], []
    for name, rows, back in (("plant.bin", plant, back_plant), ("controller.bin", ctrl, back_ctrl)):
        if not (run_dir / name).exists():
            continue
        if rows.tobytes() == back.tobytes():
            if remove:
                (run_dir / name).unlink()
                removed.append(name)
        else:
            kept.append(f"{name}: {rows.shape[0]} rows, {TRACE_FILE} reproduces {back.shape[0]} of them")
    return Finalized(size, rec.trace.length, removed, kept)
