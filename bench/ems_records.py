"""The EMS rig's records: its trace (:class:`EmsTrace`), its sessions' journals (:data:`EMS_PLANT_ROW`,
:data:`EMS_CONTROLLER_ROW`) and its run's ``DIR/trace.parquet``, on the tray's mechanism
(:mod:`bench.trace_file`) with the EMS rig's signals (:data:`SIGNALS`).

An EMS run runs several *cases*, one (design, scenario) each, kept by the plug under ``design/tag``
(ems-initial-gap five, ems-compare forty); at ``sil`` each is a lockstep CAN session in
``DIR/sessions/NN-design-tag/``. The file is:

* one table: the cases' rows one after the other, in the order they ran, one row per control period of
  the case, one column per signal with its unit in its name (``t_s``, ``gap_m``, ``voltage_command_v``,
  ...), and ``case_code`` saying whose row it is (dictionary-encoded: a few bytes in all). Why one table
  with a case column, not a file, a table or a row group per case: the cases share every column; the
  readers want all of a run's cases at once (the figures and ``maglev-bench compare`` group them by
  scenario and design, the export gives one table that a spreadsheet or pandas groups by ``case_code``);
  one file is one copy to write, read back, check against the journals and prune; and zstd does better
  on whole columns (a row group per case: 13 % more for ems-initial-gap). Each case's ``t_s`` starts at 0,
  as the figures draw it;
* the schema's metadata: the format (``maglev-bench trace 1``), the rig (``ems``), the level, the rate and
  ``cases``: a JSON list indexed by the case code, each ``{"label", "design", "tag", "rows", "complete"}``
  (``complete`` false: a session that did not finish, kept as far as it got) and at sil ``"session"``
  (its directory, relative to the run's); ``case_code``'s meaning lists the labels too;
* at ``sil`` also what the sessions' journals have beyond the trace: the period index ``period_n``, the
  controller's clock ``t_controller_s`` (null where bit-equal to the plant's ``t_s``), its latency and
  loop period (wall clock). :func:`finalize_ems_records` writes the file, reads it back, and removes each
  session's journal whose bytes it reproduces (one it does not, as a killed session's torn last row or
  rows one side has and the other lacks, stays in its session directory); :func:`session_rows` gives a
  journal's rows either way, and :func:`recover_ems_records` folds a killed run's sessions the same way.

Floats are float64, written bit for bit (NaN included). Encodings as the tray's (zstd 3, dictionary off),
BYTE_STREAM_SPLIT per signal as measured on ems-initial-gap at sil (five cases, 5000 rows): on the
continuous signals, not on the quantised ones (the sensor samples and the commands: the wire's 0.1 um,
1 mA and 1 mV steps; the applied voltage, the previous command), nor on the time, the mass, the model
acceleration and the flags (each smaller plain): 263 kB, against 304 kB with it on every float column.
An older run's ``trace.npz`` (one array per ``design__tag__signal``) is still read (:func:`load_ems_cases`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from bench.records import FIGURES_BYTES, RESERVE_BYTES, SMALL_FILES_BYTES, SpaceEstimate, read_rows
from bench.trace_file import (
    FORMAT,
    LEGACY_TRACE_FILE,
    PERIOD,
    TRACE_FILE,
    Column,
    Finalized,
    Signal,
    TraceFileError,
    column_name,
    field_values,
    make_table,
    read_table,
    schema_meta,
    signal_columns,
    trace_path,
    write_table,
)

if TYPE_CHECKING:
    from plantsim.ems_emulator import EmsTruth

FloatArray = npt.NDArray[np.float64]
RIG = "ems"
SESSIONS = "sessions"
JOURNALS = ("ems_plant.bin", "ems_controller.bin")

EMS_PLANT_ROW = np.dtype([("n", "<i8"), ("t", "<f8"), ("gap", "<f8"), ("vel", "<f8"), ("flux", "<f8"),
                          ("current", "<f8"), ("force", "<f8"), ("voltage", "<f8"), ("mass", "<f8"),
                          ("rail", "<f8")])
EMS_CONTROLLER_ROW = np.dtype([("n", "<i8"), ("t", "<f8"), ("gap_meas", "<f8"), ("current_meas", "<f8"),
                               ("voltage_cmd", "<f8"), ("u", "<f8"), ("y3", "<f8"), ("vel_hat", "<f8"),
                               ("integral", "<f8"), ("missing", "<f8"), ("latency_s", "<f8"), ("period_s", "<f8")])
"""``latency_s``: wall time from the period's SYNC to its command [s]; ``period_s``: wall time from the previous
period's SYNC to this one's [s] (NaN for the first period)."""
PLANT_FIELDS = ("t", "gap", "vel", "flux", "current", "force", "voltage", "mass", "rail")
CONTROLLER_FIELDS = ("gap_meas", "current_meas", "voltage_cmd", "u", "y3", "vel_hat", "integral", "missing")


@dataclass
class EmsTrace:
    """Per-period signals of one EMS run (SI). Truth at t_n: gap, vel, flux, current, force, mass, rail,
    and the voltage the driver applied over [t_n, t_n+1]; the controller's view of sample n: gap_meas,
    current_meas, voltage_cmd, u (chain input), y3, vel_hat, integral; missing = sample frame missing."""

    t: FloatArray
    gap: FloatArray
    vel: FloatArray
    flux: FloatArray
    current: FloatArray
    force: FloatArray
    voltage: FloatArray
    mass: FloatArray
    rail: FloatArray
    gap_meas: FloatArray
    current_meas: FloatArray
    voltage_cmd: FloatArray
    u: FloatArray
    y3: FloatArray
    vel_hat: FloatArray
    integral: FloatArray
    missing: FloatArray
    length: int = 0

    @classmethod
    def allocate(cls, n: int) -> EmsTrace:
        return cls(**{f.name: np.full(n, np.nan) for f in fields(cls) if f.name != "length"}, length=0)

    def view(self) -> EmsTrace:
        n = self.length
        return EmsTrace(**{f.name: getattr(self, f.name)[:n] for f in fields(self) if f.name != "length"},
                        length=n)

    def arrays(self) -> dict[str, FloatArray]:
        return {f.name: getattr(self, f.name)[: self.length] for f in fields(self) if f.name != "length"}

    def record_truth(self, n: int, truth: EmsTruth) -> None:
        self.t[n], self.gap[n], self.vel[n], self.flux[n] = truth.t, truth.gap_m, truth.vel_m_s, truth.flux_wb
        self.current[n], self.force[n], self.voltage[n] = truth.current_a, truth.force_n, truth.voltage_v
        self.mass[n], self.rail[n] = truth.mass_kg, truth.rail_m


TRACE_FIELDS = tuple(f.name for f in fields(EmsTrace) if f.name != "length")

# EmsTrace field -> its column (the export's names)
SIGNALS: dict[str, Signal] = {
    "t": Signal("t", "s", "bench time of the case (0 at its start)", split=False),
    "gap": Signal("gap", "m", "true air gap z under the magnet"),
    "vel": Signal("velocity", "m_s", "true gap rate z' [m/s]"),
    "flux": Signal("flux", "wb", "true magnet flux"),
    "current": Signal("current", "a", "true coil current"),
    "force": Signal("force", "n", "magnet force"),
    "voltage": Signal("voltage", "v", "voltage the driver applied over [t_n, t_n+1]", split=False),
    "mass": Signal("mass", "kg", "levitated mass", split=False),
    "rail": Signal("rail", "m", "rail profile offset (the bump)"),
    "gap_meas": Signal("gap_sensor", "m", "gap the sensor node sent for sample n (NaN: none)", split=False),
    "current_meas": Signal("current_sensor", "a", "current the sensor node sent for sample n (NaN: none)",
                           split=False),
    "voltage_cmd": Signal("voltage_command", "v", "voltage the controller commanded from sample n", split=False),
    "u": Signal("chain_input", "m_s3", "input u of the integrator chain [m/s^3] (NaN for the PID)"),
    "y3": Signal("acceleration_model", "m_s2", "the design's model acceleration y3 [m/s^2]", split=False),
    "vel_hat": Signal("velocity_estimate", "m_s", "observer's gap-rate estimate y2 [m/s]"),
    "integral": Signal("gap_error_integral", "m_s", "integral y0 of the gap error z - z0 over time "
                                                         "[m s, not m/s]"),
    "missing": Signal("sample_missing", "1", "the sample frame missed the period's deadline (0/1)", split=False),
}
CASE = Signal("case", "code", "the case (design/scenario) the row belongs to: the schema metadata's cases",
              split=False)
#: EMS_CONTROLLER_ROW fields the trace lacks (its n is the period index, as the plant's)
CONTROLLER_EXTRAS: dict[str, Signal] = {
    "t": Signal("t_controller", "s", "bench time by the controller's clock", same_as="t"),
    "latency_s": Signal("latency", "s", "wall time from the period's SYNC to its command"),
    "period_s": Signal("period", "s", "wall time since the previous period's SYNC (NaN for the first)"),
}


@dataclass
class EmsCase:
    """One case of a run: its label ``design/tag``, its trace, at sil its session's journals aligned with
    the trace's rows (``plant``, ``ctrl``) and its session directory (relative to the run's), and whether
    it finished."""

    label: str
    design: str
    tag: str
    trace: EmsTrace
    plant: npt.NDArray[np.void] | None = None
    ctrl: npt.NDArray[np.void] | None = None
    session: str = ""
    complete: bool = True

    def describe(self) -> dict[str, Any]:
        d: dict[str, Any] = {"label": self.label, "design": self.design, "tag": self.tag,
                             "rows": self.trace.length, "complete": self.complete}
        if self.session:
            d["session"] = self.session
        return d


# --- the journals ----------------------------------------------------------------------------------------

def merge_ems_rows(plant: npt.NDArray[np.void], ctrl: npt.NDArray[np.void]
                   ) -> tuple[EmsTrace, npt.NDArray[np.void], npt.NDArray[np.void]]:
    """The periods both sides recorded, matched on the period index n: (the trace, the plant's and the
    controller's rows of each of its rows)."""
    _, ip, ic = np.intersect1d(plant["n"], ctrl["n"], return_indices=True)
    p, c = plant[ip], ctrl[ic]
    n = p.shape[0]
    tr = EmsTrace.allocate(max(2, n))
    for name in PLANT_FIELDS:
        getattr(tr, name)[:n] = p[name]
    for name in CONTROLLER_FIELDS:
        getattr(tr, name)[:n] = c[name]
    tr.length = n
    return tr, p, c


def session_journals(session_dir: Path) -> tuple[npt.NDArray[np.void], npt.NDArray[np.void]]:
    """A session's journals as they are on the disk (plant rows, controller rows; empty when missing)."""
    return (read_rows(session_dir / JOURNALS[0], EMS_PLANT_ROW),
            read_rows(session_dir / JOURNALS[1], EMS_CONTROLLER_ROW))


def session_case(run_dir: Path, session_dir: Path, *, label: str = "", design: str = "", tag: str = "",
                 complete: bool = True) -> EmsCase:
    """The case a session's journals hold (label, design and tag default to its ``session.json``'s)."""
    if not (label and design and tag):
        label, design, tag = _session_label(session_dir)
    tr, p, c = merge_ems_rows(*session_journals(session_dir))
    return EmsCase(label, design, tag, tr.view(), p, c, session_dir.relative_to(run_dir).as_posix(), complete)


def _session_label(session_dir: Path) -> tuple[str, str, str]:
    """(label, design, tag) from ``session.json`` (its ``label``; an older one's design, the tag from the
    directory name ``NN-design-tag``)."""
    try:
        spec = json.loads((session_dir / "session.json").read_text())
    except (OSError, ValueError):
        spec = {}
    design = str(spec.get("design", ""))
    label = str(spec.get("label", ""))
    if label:
        d, _, tag = label.partition("/")
        return label, design or d, tag
    prefix = session_dir.name.partition("-")[2]
    tag = prefix[len(design) + 1:] if design and prefix.startswith(design + "-") else prefix
    return f"{design}/{tag}", design, tag


def session_dirs(run_dir: Path) -> list[Path]:
    """The run's session directories in the order they ran (``DIR/sessions/NN-...``)."""
    root = run_dir / SESSIONS
    if not root.is_dir():
        return []
    return sorted((p for p in root.iterdir() if p.is_dir() and (p / "session.json").is_file()), key=lambda p: p.name)


# --- writing ---------------------------------------------------------------------------------------------

def build_ems_table(cases: Sequence[EmsCase], meta: Mapping[str, str]) -> tuple[Any, set[str]]:
    """The table of ``cases`` (see the module docstring) and its BYTE_STREAM_SPLIT columns. The journals'
    columns are there when every case has its journals (sil), else in none (mil)."""
    journals = bool(cases) and all(c.plant is not None and c.ctrl is not None for c in cases)
    if not journals and any(c.plant is not None or c.ctrl is not None for c in cases):
        raise ValueError("some cases have their journals and some do not: expected all (sil) or none (mil)")
    lengths = [c.trace.length for c in cases]
    codes = np.repeat(np.arange(len(cases), dtype=np.int16), lengths)
    arrays = {k: np.concatenate([getattr(c.trace, k)[: c.trace.length] for c in cases]) if cases else np.zeros(0)
              for k in TRACE_FIELDS}
    listing = ", ".join(f"{k} {c.label}" for k, c in enumerate(cases))
    cols = [Column(column_name(CASE), codes, {"unit": CASE.unit, "meaning": f"{CASE.meaning} ({listing})",
                                              "field": "case"}, False)]
    trace_cols = signal_columns(arrays, SIGNALS)
    cols += trace_cols
    if journals:
        plant = np.concatenate([c.plant for c in cases if c.plant is not None])
        ctrl = np.concatenate([c.ctrl for c in cases if c.ctrl is not None])
        if not np.array_equal(plant["n"], ctrl["n"]):
            raise ValueError("the cases' plant and controller rows are not aligned on the period index")
        cols.append(Column(column_name(PERIOD), np.ascontiguousarray(plant["n"]),
                           {"unit": PERIOD.unit, "meaning": PERIOD.meaning, "field": "rows.n"}, False))
        by_field = {c.meta["field"]: [c] for c in trace_cols}
        cols += signal_columns(ctrl, CONTROLLER_EXTRAS, prefix="controller", refs=by_field)
    schema = {"format": FORMAT, "rig": RIG, "rows": str(sum(lengths)),
              "journals": ",".join(JOURNALS) if journals else "", "cases": json.dumps([c.describe() for c in cases]),
              **{k: v for k, v in meta.items() if k not in ("format", "rig", "rows", "journals", "cases")}}
    return make_table(cols, schema)


def write_ems_trace(path: Path, cases: Sequence[EmsCase], meta: Mapping[str, str]) -> int:
    """``cases`` as ``path`` (trace.parquet); the bytes written."""
    table, split = build_ems_table(cases, meta)
    return write_table(path, table, split, dictionary=[column_name(CASE)])


# --- reading ---------------------------------------------------------------------------------------------

def read_ems_table(path: Path) -> Any:
    return read_table(path, rig=RIG)


def cases_from_table(table: Any) -> list[EmsCase]:
    """The cases the table holds, each with its trace and (sil) its journals' rows."""
    try:
        listed = json.loads(schema_meta(table).get("cases", ""))
    except ValueError:
        listed = None
    if not isinstance(listed, list) or not all(isinstance(c, dict) and {"label", "design", "tag", "rows"} <= set(c)
                                               for c in listed):
        raise TraceFileError("the EMS trace lists no cases (schema metadata 'cases': expected a JSON list of "
                             "{label, design, tag, rows})")
    codes = field_values(table, "case")
    if codes is None:
        raise TraceFileError("the EMS trace has no case column (field 'case')")
    arrays = {}
    for k in TRACE_FIELDS:
        v = field_values(table, k)
        if v is None:
            raise TraceFileError(f"the EMS trace lacks {k}: expected every signal of bench.ems_records.EmsTrace")
        arrays[k] = v
    n = field_values(table, "rows.n")
    extras = {k: field_values(table, f"controller.{k}") for k in CONTROLLER_EXTRAS}
    counts = np.bincount(codes.astype(np.int64), minlength=len(listed)) if codes.size else np.zeros(len(listed), int)
    if counts.shape[0] != len(listed) or [int(x) for x in counts] != [int(c["rows"]) for c in listed]:
        raise TraceFileError(f"the EMS trace's case column ({counts.tolist()} rows per case) disagrees with its "
                             f"cases ({[c['rows'] for c in listed]})")
    out = []
    for code, c in enumerate(listed):
        rows = np.flatnonzero(codes == code)
        tr = EmsTrace(**{name: np.ascontiguousarray(a[rows]) for name, a in arrays.items()}, length=rows.shape[0])
        case = EmsCase(str(c["label"]), str(c["design"]), str(c["tag"]), tr, session=str(c.get("session", "")),
                       complete=bool(c.get("complete", True)))
        if n is not None:
            case.plant = np.zeros(rows.shape[0], dtype=EMS_PLANT_ROW)
            case.ctrl = np.zeros(rows.shape[0], dtype=EMS_CONTROLLER_ROW)
            case.plant["n"] = case.ctrl["n"] = n[rows]
            for name in PLANT_FIELDS:
                case.plant[name] = arrays[name][rows]
            for name in CONTROLLER_FIELDS:
                case.ctrl[name] = arrays[name][rows]
            for name, values in extras.items():
                assert values is not None
                case.ctrl[name] = values[rows]
        out.append(case)
    return out


def load_ems_cases(run_dir: Path) -> list[EmsCase]:
    """Every case of an EMS run from ``DIR/trace.parquet`` (or an older run's ``trace.npz``, whose cases
    have no journals and count as complete); TraceFileError when there is none, it is unreadable or another
    rig's."""
    path = trace_path(run_dir)
    if path.name == TRACE_FILE:
        return cases_from_table(read_ems_table(path))
    return _legacy_cases(path)


def _legacy_cases(path: Path) -> list[EmsCase]:
    try:
        with np.load(path) as z:
            keys = [tuple(k.split("__")) for k in z.files]
            labels = list(dict.fromkeys((k[0], k[1]) for k in keys if len(k) == 3))
            out = []
            for design_key, tag in labels:
                missing = [n for n in TRACE_FIELDS if f"{design_key}__{tag}__{n}" not in z.files]
                if missing:
                    raise TraceFileError(f"{path}: case {design_key}/{tag} lacks {', '.join(missing)}: expected "
                                         f"every signal of bench.ems_records.EmsTrace")
                arrays = {n: z[f"{design_key}__{tag}__{n}"] for n in TRACE_FIELDS}
                design = design_key.replace("_", "-")
                out.append(EmsCase(f"{design}/{tag}", design, tag, EmsTrace(**arrays, length=len(arrays["t"]))))
    except (OSError, ValueError) as exc:
        if isinstance(exc, TraceFileError):
            raise
        raise TraceFileError(f"{path}: not a readable trace ({exc})") from None
    if not out:
        raise TraceFileError(f"{path}: no EMS case in it (expected arrays named design__tag__signal)")
    return out


def session_rows(session_dir: Path, which: str) -> npt.NDArray[np.void]:
    """A session's journal (``which``: "plant" or "controller"): its ``ems_<which>.bin`` while it exists (a
    run going on, one that died, a journal the file did not reproduce), else the rows the run's
    trace.parquet holds for that session (the journal was removed once they were there)."""
    dtype = EMS_PLANT_ROW if which == "plant" else EMS_CONTROLLER_ROW
    path = session_dir / f"ems_{which}.bin"
    run_dir = session_dir.parent.parent
    if path.exists() or not (run_dir / TRACE_FILE).is_file():
        return read_rows(path, dtype)
    rel = session_dir.relative_to(run_dir).as_posix()
    for case in cases_from_table(read_ems_table(run_dir / TRACE_FILE)):
        if case.session == rel:
            rows = case.plant if which == "plant" else case.ctrl
            return rows if rows is not None else np.zeros(0, dtype=dtype)
    return np.zeros(0, dtype=dtype)


# --- the end of a run: the file written, the sessions' journals checked against it and removed -----------

def finalize_ems_records(run_dir: Path, cases: Sequence[EmsCase], *, meta: Mapping[str, str],
                         remove: bool = True) -> Finalized:
    """Write ``DIR/trace.parquet`` of ``cases``, read it back, and (``remove``) remove each session journal
    whose bytes it reproduces (the cases at sil come from :func:`session_case`; one whose rows it does not
    reproduce stays). OSError when the file cannot be written (the journals stay); TraceFileError, an
    OSError too, when it does not read back."""
    size = write_ems_trace(run_dir / TRACE_FILE, cases, meta)
    back = {c.session: c for c in cases_from_table(read_ems_table(run_dir / TRACE_FILE)) if c.session}
    removed, kept = [], []
    for case in cases:
        if not case.session:
            continue
        got = back.get(case.session)
        for name, rows in zip(JOURNALS, (got.plant, got.ctrl) if got else (None, None), strict=True):
            path = run_dir / case.session / name
            if not path.exists():
                continue
            raw = path.read_bytes()
            if rows is not None and raw == rows.tobytes():
                if remove:
                    path.unlink()
                    removed.append(f"{case.session}/{name}")
            else:
                n_back = rows.shape[0] if rows is not None else 0
                kept.append(f"{case.session}/{name}: {len(raw)} bytes, {TRACE_FILE} reproduces {n_back} rows of it")
    return Finalized(size, sum(c.trace.length for c in cases), removed, kept)


def recover_ems_records(run_dir: Path, *, meta: Mapping[str, str]) -> Finalized | None:
    """A killed run's sessions (every one with journals; the last as far as it got, not complete) as
    ``DIR/trace.parquet``, the journals it reproduces removed (None: no session wrote any row)."""
    dirs = [d for d in session_dirs(run_dir) if any((d / j).exists() for j in JOURNALS)]
    if not dirs:
        return None
    cases = [session_case(run_dir, d) for d in dirs]
    for d, case in zip(dirs, cases, strict=True):
        case.complete = case.trace.length == _session_periods(d)
    return finalize_ems_records(run_dir, cases, meta=meta)


def _session_periods(session_dir: Path) -> int | None:
    """The periods a session runs when it finishes (its ``session.json``: scenario duration x rate)."""
    try:
        spec = json.loads((session_dir / "session.json").read_text())
        return round(float(spec["scenario"]["duration_s"]) / (1.0 / float(spec["config"]["control"]["rate_hz"])))
    except (OSError, ValueError, KeyError, TypeError):
        return None


# --- the export --------------------------------------------------------------------------------------------

def export_columns(run_dir: Path) -> list[tuple[str, str, str, npt.NDArray[Any]]]:
    """The run's trace as the export's columns (the EMS rig's ``trace_columns`` hook, bench.rigs): (name,
    unit, meaning, values) of ``case_code`` (its meaning lists the cases) and every signal, the cases one
    after the other."""
    cases = load_ems_cases(run_dir)
    lengths = [c.trace.length for c in cases]
    listing = ", ".join(f"{k} {c.label}" for k, c in enumerate(cases))
    out: list[tuple[str, str, str, npt.NDArray[Any]]] = [
        (column_name(CASE), CASE.unit, f"{CASE.meaning} ({listing})",
         np.repeat(np.arange(len(cases), dtype=np.int16), lengths))]
    for key, sig in SIGNALS.items():
        out.append((column_name(sig), sig.unit, sig.meaning,
                    np.concatenate([getattr(c.trace, key)[: c.trace.length] for c in cases])))
    return out


__all__ = ["CASE", "CONTROLLER_EXTRAS", "EMS_CONTROLLER_ROW", "EMS_PLANT_ROW", "JOURNALS", "LEGACY_TRACE_FILE",
           "SIGNALS", "EmsCase", "EmsTrace", "build_ems_table", "cases_from_table", "export_columns",
           "finalize_ems_records", "load_ems_cases", "merge_ems_rows", "recover_ems_records", "session_case",
           "session_dirs", "session_rows", "write_ems_trace"]


# --- what an EMS run writes (bench.rigs.Rig.run_bytes) -----------------------------------------------------
#: Measured bytes per control period (ems-initial-gap, 5 cases of 1 s at 1 kHz, 2026-12-25): trace.parquet 44
#: at mil and 53 at sil (with the journals' fields), telemetry.rrd about 200 per session period, can.blf 25;
#: each taken about 15 % up (the rates, noise and designs move them).
EMS_PARQUET_BYTES_PER_PERIOD = {"mil": 50, "sil": 60}
EMS_RRD_BYTES_PER_PERIOD = 230
EMS_RRD_STATIC_BYTES = 300_000
EMS_BLF_BYTES_PER_PERIOD = 30


def ems_run_bytes(*, level: str, rate_hz: float, duration_s: float, figures: bool, telemetry_record: bool,
                  can_log: str = "blf") -> SpaceEstimate:
    """An EMS run's expected size per artefact at its peak [bytes]: periods = duration x rate + 1; at sil the
    end of the run, when the sessions' journals (their dtypes) still exist beside trace.parquet, the
    sessions' recordings and CAN logs; the figures and the small files as the plain estimate counts them."""
    import math

    periods = math.ceil(duration_s * rate_hz) + 1
    a: dict[str, int] = {"small files + reserve": SMALL_FILES_BYTES + RESERVE_BYTES}
    if figures:
        a["figures"] = FIGURES_BYTES
    a["trace.parquet"] = periods * EMS_PARQUET_BYTES_PER_PERIOD.get(level, EMS_PARQUET_BYTES_PER_PERIOD["sil"]) \
        + 10_000
    if level != "mil":
        a["sessions' journals"] = periods * (EMS_PLANT_ROW.itemsize + EMS_CONTROLLER_ROW.itemsize)
        if telemetry_record:
            a["sessions' telemetry.rrd"] = periods * EMS_RRD_BYTES_PER_PERIOD + EMS_RRD_STATIC_BYTES
        if can_log == "blf":
            a["sessions' can.blf"] = periods * EMS_BLF_BYTES_PER_PERIOD
        elif can_log == "candump":
            a["sessions' can.log"] = periods * 3 * 60        # (SYNC, sample, command: a candump line each)
    return SpaceEstimate(a, periods)
