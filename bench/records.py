"""Per-period rows written incrementally by the bench's processes, and read back into a :class:`Trace`.

Each process appends fixed-size binary rows (numpy structured dtype) to its own file in the run
directory and flushes them in small batches, so a reader (the procedure's plug, or a post-mortem after a
crash) sees every complete row written so far; a torn last row is ignored.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import numpy as np
import numpy.typing as npt

from bench.trace import N_MAGNETS, Trace

PLANT_ROW = np.dtype([
    ("n", "<i8"), ("t", "<f8"), ("x_cg", "<f8"), ("pose", "<f8", 3), ("gap", "<f8", N_MAGNETS),
    ("current", "<f8", N_MAGNETS), ("setpoint", "<f8", N_MAGNETS), ("force", "<f8", N_MAGNETS),
    ("gap_sample", "<f8", N_MAGNETS), ("x_sample", "<f8"),   # what the sensor nodes sent at this SYNC (NaN: none)
])
CONTROLLER_ROW = np.dtype([
    ("n", "<i8"), ("t", "<f8"), ("state", "<i1"), ("estimate", "<f8", 3), ("z_ref", "<f8"),
    ("active", "?", N_MAGNETS), ("current_cmd", "<f8", N_MAGNETS), ("gap_meas", "<f8", N_MAGNETS),
    ("virtual", "<f8", 3), ("missing", "<i1"), ("latency_s", "<f8"), ("period_s", "<f8"),
    # time in each stage of the period [s], by perf_counter (its CPU unless the process was preempted):
    # decode, control (estimator + law), encode + send
    ("cpu_s", "<f8", 3),
])


class RowWriter:
    """Appends rows of one dtype to a file, flushing every ``batch`` rows (and on close). ``tap`` gets a
    copy of every flushed block (the process's telemetry publisher: it only enqueues it)."""

    def __init__(self, path: Path, dtype: np.dtype, batch: int = 50,
                 tap: Callable[[npt.NDArray[np.void]], None] | None = None) -> None:
        self.path = path
        self.dtype = dtype
        self.tap = tap
        self._file: BinaryIO = path.open("ab", buffering=0)
        self._buf = np.zeros(batch, dtype=dtype)
        self._fill = 0

    def row(self) -> np.void:
        """The next row to fill in place (written on the next flush)."""
        if self._fill == self._buf.shape[0]:
            self.flush()
        r = self._buf[self._fill]
        self._fill += 1
        return r

    def flush(self) -> None:
        if self._fill:
            block = self._buf[: self._fill]
            self._file.write(block.tobytes())
            if self.tap is not None:
                self.tap(block.copy())
            self._fill = 0

    def close(self) -> None:
        self.flush()
        self._file.close()


def fresh_run_dir(requested: Path) -> Path:
    """requested if it does not exist or is empty, else the first free requested-2, -3, ... (never overwrite)."""
    if not requested.exists() or (requested.is_dir() and not any(requested.iterdir())):
        return requested
    for n in range(2, 10000):
        candidate = requested.with_name(f"{requested.name}-{n}")
        if not candidate.exists():
            return candidate
    raise FileExistsError(f"no free run directory next to {requested}")


def write_cpu_report(out_dir: Path | None, name: str, periods: int, cpu_at_first_period_s: float | None) -> None:
    """``DIR/<name>_cpu.json``: the CPU time this process (all its threads) used in all and from its first
    control period on, and its periods, written when it stops (what the telemetry-overhead benchmark
    compares; the difference is start-up: imports, the numba cache, connecting). In-process (virtual) runs
    share one process, so there the figure is the whole bench's."""
    if out_dir is None:
        return
    import json
    import time

    total = time.process_time()
    running = total - cpu_at_first_period_s if cpu_at_first_period_s is not None else None
    with contextlib.suppress(OSError):
        (out_dir / f"{name}_cpu.json").write_text(json.dumps({"cpu_s": total, "cpu_running_s": running,
                                                              "periods": periods}))


def write_counts(out_dir: Path | None, name: str, counts: dict[str, int]) -> None:
    """``DIR/<name>_frames.json``: what a process counted and ignored (undecodable, stale, held frames,
    injected frame faults), written when it stops."""
    if out_dir is None:
        return
    import json

    with contextlib.suppress(OSError):
        (out_dir / f"{name}_frames.json").write_text(json.dumps(counts))


def read_rows(path: Path, dtype: np.dtype) -> npt.NDArray[np.void]:
    """Every complete row in the file (an empty array if it does not exist yet)."""
    if not path.exists():
        return np.zeros(0, dtype=dtype)
    raw = path.read_bytes()
    n = len(raw) // dtype.itemsize
    return np.frombuffer(raw[: n * dtype.itemsize], dtype=dtype)


def read_last_row(path: Path, dtype: np.dtype) -> np.void | None:
    """The last complete row of the file, read without loading the rest (None if there is none)."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        return None
    n = size // dtype.itemsize
    if n == 0:
        return None
    with path.open("rb") as f:
        f.seek((n - 1) * dtype.itemsize)
        row: np.void = np.frombuffer(f.read(dtype.itemsize), dtype=dtype)[0]
    return row


def merge_trace(plant: npt.NDArray[np.void], ctrl: npt.NDArray[np.void], *, keep_plant_tail: bool = False) -> Trace:
    """A Trace of the periods both processes recorded, matched on the period index n.

    Without plant rows (``hil``: real hardware has no emulator to ask) the controller's view stands in:
    pose from the estimator, gaps as measured, currents as commanded, forces unknown (NaN).
    ``keep_plant_tail``: the plant's periods after the controller's last row follow (the controller died;
    its columns there are NaN, no command, state IDLE).
    """
    if plant.shape[0] == 0:
        return _from_controller(ctrl)
    if keep_plant_tail and ctrl.shape[0] and plant["n"][-1] > ctrl["n"][-1]:
        tail = plant[plant["n"] > ctrl["n"][-1]]
        filler = np.zeros(tail.shape[0], dtype=ctrl.dtype)
        filler["n"] = tail["n"]
        filler["t"] = tail["t"]
        for name in ("estimate", "z_ref", "gap_meas", "virtual", "latency_s", "period_s", "cpu_s"):
            filler[name] = np.nan
        ctrl = np.concatenate([ctrl, filler])
    _, ip, ic = np.intersect1d(plant["n"], ctrl["n"], return_indices=True)
    tr = _from_controller(ctrl[ic])
    p = plant[ip]
    tr.t[: tr.length] = p["t"]
    tr.x_cg[: tr.length] = p["x_cg"]
    tr.z[: tr.length], tr.roll[: tr.length], tr.pitch[: tr.length] = p["pose"].T
    tr.gap[: tr.length] = p["gap"]
    tr.current[: tr.length] = p["current"]
    tr.force[: tr.length] = p["force"]
    return tr


def _from_controller(ctrl: npt.NDArray[np.void]) -> Trace:
    """The controller's rows as a Trace (truth fields filled from its own view; see merge_trace)."""
    n = ctrl.shape[0]
    tr = Trace.allocate(max(2, n))
    tr.t[:n] = ctrl["t"]
    tr.z_hat[:n], tr.roll_hat[:n], tr.pitch_hat[:n] = ctrl["estimate"].T
    tr.z[:n], tr.roll[:n], tr.pitch[:n] = ctrl["estimate"].T
    tr.z_ref[:n] = ctrl["z_ref"]
    tr.gap[:n] = ctrl["gap_meas"]
    tr.gap_meas[:n] = ctrl["gap_meas"]
    tr.current[:n] = ctrl["current_cmd"]
    tr.current_cmd[:n] = ctrl["current_cmd"]
    tr.active[:n] = ctrl["active"]
    tr.virt_f[:n], tr.virt_fq[:n], tr.virt_alpha[:n] = ctrl["virtual"].T
    tr.state[:n] = ctrl["state"]
    tr.length = n
    return tr
