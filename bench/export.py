"""``maglev-bench export DIR --format csv|parquet``: a run's trace (``DIR/trace.npz``) as a table.

One row per control period; one column per signal, per magnet for the 20-magnet signals. Column names say
the signal and its unit (SI; the project's suffixes: ``_s``, ``_m``, ``_rad``, ``_a``, ``_n``; ``_1`` for a
dimensionless value; flags 0/1, the state as its code): ``t_s``, ``heave_m``, ``gap_L1_m`` .. ``gap_R10_m``
(magnets 1-10 of the left side, then of the right side, as ``bench/trace.py`` indexes them 0-19).
Parquet keeps each column's unit and meaning in its field metadata (``unit``, ``meaning``); CSV has one
header row, floats written with 17 significant digits (they read back bit for bit), NaN as ``nan``.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from bench.trace import N_MAGNETS

FORMATS = ("csv", "parquet")
MAGNETS = [f"{'L' if k < 10 else 'R'}{k % 10 + 1}" for k in range(N_MAGNETS)]

# trace.npz key -> (column name before the unit, unit suffix, meaning)
COLUMNS: dict[str, tuple[str, str, str]] = {
    "t": ("t", "s", "bench time"),
    "x_cg": ("x_cg", "m", "true tray-centre travel position"),
    "z": ("heave", "m", "true heave (0 = nominal gap)"),
    "roll": ("roll", "rad", "true roll p"),
    "pitch": ("pitch", "rad", "true pitch q"),
    "z_hat": ("heave_estimate", "m", "Kalman-filter heave estimate"),
    "roll_hat": ("roll_estimate", "rad", "Kalman-filter roll estimate"),
    "pitch_hat": ("pitch_estimate", "rad", "Kalman-filter pitch estimate"),
    "z_ref": ("heave_reference", "m", "heave reference"),
    "gap": ("gap", "m", "true gap under the magnet (NaN where uncovered)"),
    "gap_meas": ("gap_sensor", "m", "gap-sensor reading (NaN where invalid)"),
    "current": ("current", "a", "actual coil current"),
    "current_cmd": ("current_setpoint", "a", "commanded coil current"),
    "force": ("force", "n", "magnet force on the tray"),
    "active": ("active", "1", "magnet in the controller's active set (0/1)"),
    "virt_f": ("virtual_force", "n", "virtual input F (total lift)"),
    "virt_fq": ("virtual_pitch_force", "n", "virtual input F_q (pitch pair)"),
    "virt_alpha": ("virtual_roll_split", "1", "virtual input alpha (roll split)"),
    "state": ("state", "code", "controller state (0 IDLE, 1 LIFTING, 2 LEVITATING, 3 TRAVELLING, 4 LANDING, "
                              "5 FAULT)"),
}


class ExportError(ValueError):
    """A bad export request (the message names the bad value and what was expected)."""


def columns(trace: dict[str, npt.NDArray[Any]]) -> Iterator[tuple[str, str, str, npt.NDArray[Any]]]:
    """(column name, unit, meaning, values) for every signal of a trace, magnets expanded."""
    missing = sorted(set(COLUMNS) - set(trace))
    if missing:
        raise ExportError(f"trace.npz lacks {', '.join(missing)}: expected every signal of bench/trace.py")
    for key, (name, unit, meaning) in COLUMNS.items():
        values = trace[key]
        if values.ndim == 2:
            for k in range(values.shape[1]):
                yield f"{name}_{MAGNETS[k]}_{unit}", unit, f"{meaning}, magnet {MAGNETS[k]}", values[:, k]
        else:
            yield f"{name}_{unit}", unit, meaning, values


def load_trace(run_dir: Path) -> dict[str, npt.NDArray[Any]]:
    path = run_dir / "trace.npz"
    if not run_dir.is_dir():
        raise ExportError(f"{run_dir}: not a directory (expected a run directory holding trace.npz)")
    if not path.is_file():
        raise ExportError(f"{run_dir}: no trace.npz in it (expected the directory of a finished run)")
    try:
        with np.load(path) as npz:
            return {k: npz[k] for k in npz.files}
    except (OSError, ValueError) as exc:
        raise ExportError(f"{path}: not a readable trace ({exc})") from None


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
    cols = list(columns(load_trace(run_dir)))
    out = output if output is not None else run_dir / f"trace.{fmt}"
    if out.exists():
        raise ExportError(f"{out} exists: expected a new file (nothing written; -o names another)")
    if not out.parent.is_dir():
        raise ExportError(f"{out.parent}: no such directory")
    tmp = out.with_name(f".{out.name}.partial")
    try:
        if fmt == "csv":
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
