"""The run directory's records: how they are written so that nothing is lost, and read back.

- **Rows**: each process appends fixed-size binary rows (numpy structured dtype) to its own file in the run
  directory and flushes them in small batches, so a reader (the procedure's plug, or a post-mortem after a
  crash) sees every complete row written so far; a torn last row is ignored. A failed write (a full disk)
  never stops the writer's loop: the file is cut back to its last whole row, the rows are counted as lost
  (:class:`Appender`), and later rows are written once there is room again. These journals are the record
  while the run goes; at its end they are written into ``DIR/trace.parquet`` with every field
  (:mod:`bench.trace_file`) and removed once it reproduces them byte for byte (a run that died keeps them
  for ``maglev-bench recover``).
- **Whole files** (record.json, junit.xml, events.json, trace.parquet, recording.json, ...) are written by
  :func:`atomic_write` only: a temporary file beside the target, fsync, rename, fsync of the directory, so
  a reader sees the old file or the new one, never a torn one, whatever kills the writer.
- **The run directory** is claimed atomically (:func:`claim_run_dir`: ``mkdir``, then an ``O_EXCL``
  ``DIR/orchestrator.json`` that names the orchestrator and, as they start, every process of the run).
- **Room**: :func:`estimate_run_bytes` is what a run will write (per artefact, from its duration, rate and
  bytes per period); the runner refuses a run that does not fit, and keeps ``DIR/.space-reserve``
  (:data:`RESERVE_BYTES`) for the final records, released by the first of them that meets a full disk.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import shutil
import socket
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, BinaryIO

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


class Appender:
    """Appends whole records of ``record_size`` bytes to a file, never raising on a failed write.

    A write that fails (ENOSPC, EIO, ...) or is short cuts the file back to its last whole record (so the
    rows after it stay aligned and a reader never meets a torn record in the middle), counts the records
    as lost, keeps the first error, and returns; the next block is tried again (a disk that has room again
    takes it). A control loop that writes through this never blocks longer than the write itself and never
    dies of its record."""

    def __init__(self, path: Path, record_size: int) -> None:
        self.path = path
        self.record_size = record_size
        self._file: BinaryIO = path.open("ab", buffering=0)
        self._good = self._file.seek(0, os.SEEK_END) // record_size * record_size
        self.lost_records = 0
        self.error: str | None = None

    def append(self, block: bytes | memoryview) -> bool:
        """Write ``block`` (whole records); False if it was not written (counted in lost_records)."""
        view = memoryview(block).cast("B")
        done = 0
        try:
            while done < len(view):
                n = self._file.write(view[done:])
                if not n:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                done += n
        except OSError as exc:
            self.lost_records += len(view) // self.record_size
            if self.error is None:
                self.error = f"{self.path.name}: {exc.strerror or exc} (errno {exc.errno})"
            with contextlib.suppress(OSError):
                os.ftruncate(self._file.fileno(), self._good)
                self._file.seek(self._good)
            return False
        self._good += len(view)
        return True

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._file.close()

    @property
    def closed(self) -> bool:
        return self._file.closed

    def report(self) -> dict[str, Any]:
        """What a process adds to its ``DIR/<name>_frames.json``: records lost and why (none: empty)."""
        return {} if self.error is None else {f"{self.path.stem}_lost": self.lost_records,
                                              f"{self.path.stem}_error": self.error}


class RowWriter:
    """Appends rows of one dtype to a file, flushing every ``batch`` rows (and on close). ``tap`` gets a
    copy of every flushed block (the process's telemetry publisher: it only enqueues it). A failed write
    loses that block only (see :class:`Appender`); the tap gets it anyway."""

    def __init__(self, path: Path, dtype: np.dtype, batch: int = 50,
                 tap: Callable[[npt.NDArray[np.void]], None] | None = None) -> None:
        self.path = path
        self.dtype = dtype
        self.tap = tap
        self._out = Appender(path, dtype.itemsize)
        self._buf = np.zeros(batch, dtype=dtype)
        self._fill = 0

    def row(self) -> np.void:
        """The next row to fill in place (written on the next flush)."""
        if self._fill == self._buf.shape[0]:
            self.flush()
        r = self._buf[self._fill]
        self._fill += 1
        return r

    def put(self, values: tuple[Any, ...]) -> None:
        """The next row, every field in the dtype's order (one assignment: about 3x quicker than filling
        :meth:`row` field by field, which matters once per control period)."""
        if self._fill == self._buf.shape[0]:
            self.flush()
        self._buf[self._fill] = values
        self._fill += 1

    def flush(self) -> None:
        if self._fill:
            block = self._buf[: self._fill]
            self._out.append(block.tobytes())
            if self.tap is not None:
                self.tap(block.copy())
            self._fill = 0

    def close(self) -> None:
        self.flush()
        self._out.close()

    @property
    def lost_rows(self) -> int:
        return self._out.lost_records

    def report(self) -> dict[str, Any]:
        return self._out.report()


def write_cpu_report(out_dir: Path | None, name: str, periods: int, cpu_at_first_period_s: float | None) -> None:
    """``DIR/<name>_cpu.json``: the CPU time this process (all its threads) used in all and from its first
    control period on, and its periods, written when it stops (what the telemetry-overhead benchmark
    compares; the difference is start-up: imports, the numba cache, connecting). In-process (virtual) runs
    share one process, so there the figure is the whole bench's."""
    if out_dir is None:
        return
    total = time.process_time()
    running = total - cpu_at_first_period_s if cpu_at_first_period_s is not None else None
    with contextlib.suppress(OSError):
        atomic_write_json(out_dir / f"{name}_cpu.json", {"cpu_s": total, "cpu_running_s": running,
                                                         "periods": periods}, indent=None)


def write_counts(out_dir: Path | None, name: str, counts: Mapping[str, Any]) -> None:
    """``DIR/<name>_frames.json``: what a process counted and ignored (undecodable, stale, held frames,
    injected frame faults) and, if the disk refused some, the records it lost; written when it stops."""
    if out_dir is None:
        return
    with contextlib.suppress(OSError):
        atomic_write_json(out_dir / f"{name}_frames.json", dict(counts), indent=None)


def read_events(path: Path) -> list[tuple[float, str]]:
    """(t_s, event) of every whole line of a ``*_events.jsonl`` file (none if it is missing; a torn or
    malformed line, as a killed writer leaves, is skipped)."""
    try:
        text = path.read_text(errors="replace")
    except FileNotFoundError:
        return []
    out: list[tuple[float, str]] = []
    for line in text.splitlines():
        try:
            e = json.loads(line)
            out.append((float(e["t_s"]), str(e["event"])))
        except (ValueError, KeyError, TypeError):
            continue
    return out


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


# --- whole files: written atomically ---------------------------------------------------------------------

RESERVE_NAME = ".space-reserve"
#: Room kept in the run directory for the final records (record.json, junit.xml, events.json,
#: recording.json: tens of kB for the procedures here, see ``python -m bench.space_bench``) so that a disk
#: that fills mid-run still gets a record that says so.
RESERVE_BYTES = 2 * 1024 * 1024


def atomic_write(path: Path, data: bytes | str | Callable[[IO[bytes]], None], *, reserve: bool = False,
                 mode: int = 0o644) -> int:
    """Write ``path`` whole or not at all: a temporary file beside it (same directory, so the rename is
    atomic), flushed and fsynced, renamed over ``path``, the directory fsynced. ``data`` is the content or
    a function that writes it to the open binary file (``np.savez``, an XML tree). On any OSError the
    temporary file is removed (the old ``path``, if any, is untouched) and the error raised; on ENOSPC
    with ``reserve`` (the orchestrator's final records only: record.json, junit.xml, events.json,
    recording.json) the run directory's space reserve is released first and the write tried once more.
    The reserve is then taken again from what is left (so the big files written after this one, which
    do not use it, cannot eat the room of the next final record). Returns the bytes written."""
    payload = data.encode() if isinstance(data, str) else data
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")
    released = False
    for attempt in (0, 1):
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, mode)
            with os.fdopen(fd, "wb") as f:
                if callable(payload):
                    payload(f)
                else:
                    f.write(payload)
                f.flush()
                os.fsync(f.fileno())
                size = f.tell()
            os.replace(tmp, path)
            _fsync_dir(path.parent)
            if released:
                free = free_bytes(path.parent) or 0
                make_reserve(path.parent, min(RESERVE_BYTES, free))
            return size
        except OSError as exc:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            if exc.errno == errno.ENOSPC and reserve and attempt == 0 and release_reserve(path.parent):
                released = True
                continue
            raise
    raise AssertionError("unreachable")  # pragma: no cover


def atomic_write_json(path: Path, value: Any, *, indent: int | None = 1, reserve: bool = False) -> int:
    return atomic_write(path, json.dumps(value, indent=indent), reserve=reserve)


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def describe_write_error(path: Path, exc: OSError) -> str:
    """One line for a record that could not be written: which, why, and the room left."""
    free = free_bytes(path.parent)
    room = f", {free / 1e6:.1f} MB free" if free is not None else ""
    return f"{path.name} not written: {exc.strerror or exc} (errno {exc.errno}{room} on {path.parent})"


# --- room on the disk ------------------------------------------------------------------------------------

def free_bytes(path: Path) -> int | None:
    """Bytes an unprivileged writer may still use on the filesystem of ``path`` (or of its nearest existing
    ancestor); None if that cannot be told."""
    p = Path(os.path.abspath(path))
    while True:
        try:
            st = os.statvfs(p)
            return st.f_bavail * st.f_frsize
        except FileNotFoundError:
            if p.parent == p:
                return None
            p = p.parent
        except OSError:
            return None


def make_reserve(run_dir: Path, nbytes: int = RESERVE_BYTES) -> bool:
    """Allocate ``DIR/.space-reserve`` of ``nbytes`` (False if the disk has no room for it)."""
    if nbytes <= 0:
        return False
    try:
        fd = os.open(run_dir / RESERVE_NAME, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o600)
    except OSError:
        return False
    try:
        try:
            os.posix_fallocate(fd, 0, nbytes)
        except OSError as exc:
            if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL):
                raise
            block = b"\0" * 65536          # a filesystem without fallocate: real blocks, written
            for start in range(0, nbytes, len(block)):
                os.write(fd, block[: min(len(block), nbytes - start)])
            os.fsync(fd)
        return True
    except OSError:
        with contextlib.suppress(OSError):
            os.unlink(run_dir / RESERVE_NAME)
        return False
    finally:
        os.close(fd)


def release_reserve(run_dir: Path) -> bool:
    """Free the run directory's space reserve; True if there was one."""
    try:
        os.unlink(run_dir / RESERVE_NAME)
        return True
    except OSError:
        return False


@dataclass(frozen=True)
class SpaceEstimate:
    """What a run is expected to write, per artefact [bytes], and when it peaks."""

    artefacts: Mapping[str, int]
    periods: int

    @property
    def total(self) -> int:
        return sum(self.artefacts.values())

    def describe(self) -> str:
        parts = sorted(self.artefacts.items(), key=lambda kv: -kv[1])
        return ", ".join(f"{name} {size / 1e6:.1f} MB" for name, size in parts if size >= 50_000)


#: Measured bytes per control period of the Rerun recording (``python -m bench.space_bench``) when it keeps
#: every period (telemetry.record_rate_hz at or above the control rate): the live plane at the CAN levels, the
#: trace's batches at mil; and what it holds whatever the rate (the scene at scene_rate_hz, the events, the
#: nodes' status). At a record rate r below the control rate f the scalars take r/f of the difference. And
#: the bytes a recording has whatever its length (blueprint, static entities, the last chunks).
RRD_BYTES_PER_PERIOD = {"mil": 470, "sil": 780, "hil": 780}
RRD_FIXED_BYTES_PER_PERIOD = 25
RRD_STATIC_BYTES = 300_000
#: Measured bytes per control period of trace.parquet (bench.trace_file: zstd, lossless; at the CAN levels
#: with every field of the journals), the 45 s eccentric-load run: 216 at mil, 237 at sil (hil, not measured
#: here: as sil).
PARQUET_BYTES_PER_PERIOD = {"mil": 230, "sil": 250, "hil": 250}
#: The figures (PNG) and the small files (logs, JSON, the final records beside the reserve), measured.
FIGURES_BYTES = 1_200_000
SMALL_FILES_BYTES = 300_000
#: The supervisor's own frames (heartbeats, status at 10 Hz) in can.log, per second of bench time.
SUPERVISED_CANLOG_BYTES_PER_S = 8_000
#: Frames of one control period (SYNC, GAP_LEFT, GAP_RIGHT, POSITION, COIL_CMD) and their candump text:
#: "(1797486811.285117) vcan0 320##1<2 hex digits per data byte> T\n" is 35 characters + 2 per byte.
PERIODIC_FRAME_BYTES = (4, 32, 32, 8, 48)      # data lengths, see drivers/tray.dbc (tested)
CANDUMP_LINE_OVERHEAD = 35
FRAME_RECORD_BYTES = 80                         # bench.framelog.FRAME_RECORD.size
#: Measured bytes per control period of can.blf (python-can's BLFWriter, zlib): the five frames of a period,
#: 79 for the 45 s eccentric-load run (the supervisor's frames included).
BLF_BYTES_PER_PERIOD = 85
SPACE_MARGIN = 1.1


def estimate_run_bytes(*, level: str, rig: str, rate_hz: float, duration_s: float, figures: bool,
                       telemetry_record: bool, record_rate_hz: float | None = None,
                       can_log: str = "blf") -> SpaceEstimate:
    """The run's expected size per artefact, as its rig estimates it (``bench.rigs.Rig.run_bytes``; by
    default :func:`plain_run_bytes` with the rig's trace bytes per period). ``record_rate_hz``
    (telemetry.record_rate_hz; None: every period) and ``can_log`` (bus.log) go to a hook that takes them."""
    import inspect

    from bench.rigs import get_rig, hook

    r = get_rig(rig)
    if r.run_bytes is not None:
        fn = hook(r.run_bytes)
        extra: dict[str, Any] = {}
        params = inspect.signature(fn).parameters
        if "record_rate_hz" in params:
            extra["record_rate_hz"] = record_rate_hz
        if "can_log" in params:
            extra["can_log"] = can_log
        est: SpaceEstimate = fn(level=level, rate_hz=rate_hz, duration_s=duration_s, figures=figures,
                                telemetry_record=telemetry_record, **extra)
        return est
    return plain_run_bytes(rate_hz=rate_hz, duration_s=duration_s, figures=figures,
                           bytes_per_period=r.trace_bytes_per_period)


def plain_run_bytes(*, rate_hz: float, duration_s: float, figures: bool, bytes_per_period: int) -> SpaceEstimate:
    """A rig that writes only its trace, events and figures: periods = duration x rate [Hz] + 1, times
    ``bytes_per_period`` for trace.npz, plus the figures, the small files and the reserve."""
    periods = math.ceil(duration_s * rate_hz) + 1
    a: dict[str, int] = {"small files + reserve": SMALL_FILES_BYTES + RESERVE_BYTES}
    if figures:
        a["figures"] = FIGURES_BYTES
    a["trace.npz"] = periods * bytes_per_period
    return SpaceEstimate(a, periods)


def rrd_bytes_per_period(level: str, rate_hz: float, record_rate_hz: float | None) -> float:
    """The Rerun recording's bytes per control period at ``record_rate_hz`` (None: every period)."""
    full = RRD_BYTES_PER_PERIOD[level]
    share = 1.0 if record_rate_hz is None else min(1.0, record_rate_hz / rate_hz)
    return RRD_FIXED_BYTES_PER_PERIOD + (full - RRD_FIXED_BYTES_PER_PERIOD) * share


def tray_run_bytes(*, level: str, rate_hz: float, duration_s: float, figures: bool,
                   telemetry_record: bool, record_rate_hz: float | None = None,
                   can_log: str = "blf") -> SpaceEstimate:
    """The tray's run's expected size per artefact at its peak: periods = duration x rate, times the bytes
    each artefact writes per period. At the CAN levels that peak is the end of the run, when everything
    exists at once: the journals (plant.bin, controller.bin: their dtype) and frames.bin (its records)
    while trace.parquet (measured bytes per period) and the CAN log (can.blf: measured; can.log: the
    candump text of the per-period frames) are written from them, before they are removed; the Rerun
    recording at its rate and the figures as measured, plus the small files and the reserve. (``record_rate_hz``
    None: the configuration's default, 100 Hz.)"""
    periods = math.ceil(duration_s * rate_hz) + 1
    a: dict[str, int] = {"small files + reserve": SMALL_FILES_BYTES + RESERVE_BYTES}
    if figures:
        a["figures"] = FIGURES_BYTES
    a["trace.parquet"] = periods * PARQUET_BYTES_PER_PERIOD.get(level, PARQUET_BYTES_PER_PERIOD["mil"]) + 10_000
    if telemetry_record and level in ("mil", "sil", "hil"):
        a["telemetry.rrd"] = int(periods * rrd_bytes_per_period(
            level, rate_hz, _default_record_rate_hz() if record_rate_hz is None else record_rate_hz)) + RRD_STATIC_BYTES
    if level in ("sil", "hil"):
        if level == "sil":
            a["plant.bin"] = periods * PLANT_ROW.itemsize
        a["controller.bin"] = periods * CONTROLLER_ROW.itemsize
        a["frames.bin"] = periods * FRAME_RECORD_BYTES * len(PERIODIC_FRAME_BYTES)
        supervisor = int(duration_s * SUPERVISED_CANLOG_BYTES_PER_S)     # its candump text, merged at the end
        if can_log == "candump":
            a["can.log"] = periods * sum(CANDUMP_LINE_OVERHEAD + 2 * n for n in PERIODIC_FRAME_BYTES) + supervisor
        elif can_log == "blf":
            a["can.blf"] = periods * BLF_BYTES_PER_PERIOD
            a["can.log (the supervisor's, until merged)"] = supervisor
        else:
            a["can.log (the supervisor's, until removed)"] = supervisor
    return SpaceEstimate(a, periods)


def _default_record_rate_hz() -> float:
    """telemetry.record_rate_hz's default (for an estimate asked without a configuration)."""
    from bench.config import TelemetryConfig

    return TelemetryConfig().record_rate_hz


def trace_row_bytes() -> int:
    """Bytes of one row of every array of a Trace (what trace.npz stores per period)."""
    tr = Trace.allocate(1)
    return sum(v.nbytes for v in vars(tr).values() if isinstance(v, np.ndarray))


def landing_room_bytes(*, rate_hz: float, landing_s: float, plant_rows: bool, telemetry_record: bool,
                       record_rate_hz: float | None = None) -> int:
    """What the processes of a CAN level write during a landing of ``landing_s`` (rows, frames, the
    recording) plus the small final files: the room the supervisor keeps (below it, it aborts)."""
    per_period = (CONTROLLER_ROW.itemsize + (PLANT_ROW.itemsize if plant_rows else 0)
                  + FRAME_RECORD_BYTES * len(PERIODIC_FRAME_BYTES)
                  + (rrd_bytes_per_period("sil", rate_hz, record_rate_hz) if telemetry_record else 0))
    return int(landing_s * rate_hz * per_period) + SMALL_FILES_BYTES


class NoRoomError(OSError):
    """The run does not fit on the disk of its run directory (the message says how much is needed)."""


def check_room(out: Path, estimate: SpaceEstimate, keep_bytes: int = 0) -> None:
    """NoRoomError unless the filesystem of ``out`` has room for the estimate (with SPACE_MARGIN) and
    still ``keep_bytes`` after it (what the supervisor keeps for a landing: the run's own writes must
    never trip its watch)."""
    free = free_bytes(out)
    need = int(estimate.total * SPACE_MARGIN) + keep_bytes
    if free is not None and free < need:
        keep = f", with {keep_bytes / 1e6:.1f} MB kept for a landing" if keep_bytes else ""
        raise NoRoomError(errno.ENOSPC, f"--out {str(out)!r}: {free / 1e6:.1f} MB free on its filesystem, the "
                                        f"run needs about {need / 1e6:.1f} MB ({estimate.describe()}{keep}; "
                                        f"{estimate.periods} periods); free some space or choose another --out")


# --- the run directory: claimed atomically, with who owns it ---------------------------------------------

OWNER_NAME = "orchestrator.json"


class RunDirError(ValueError):
    """The run directory cannot be used (the message names the path, what is wrong and what was expected)."""


def check_out_path(requested: Path | str) -> Path:
    """``--out`` as given, refused with RunDirError when it cannot be a run directory: empty, the root,
    under a file, on a pseudo-filesystem (/proc, /sys, /dev), or unwritable."""
    text = str(requested)
    if text.strip() == "":
        raise RunDirError("--out '': expected a directory path for the run (e.g. --out runs/x)")
    path = Path(os.path.abspath(os.path.expanduser(text)))
    if path.parent == path:
        raise RunDirError(f"--out {text!r}: the root directory; expected a directory for the run below it "
                          f"(e.g. --out /tmp/runs/x)")
    for pseudo in ("/proc", "/sys", "/dev"):
        if path == Path(pseudo) or Path(pseudo) in path.parents:
            raise RunDirError(f"--out {text!r}: {pseudo} is a kernel pseudo-filesystem; expected a directory on "
                              f"a disk")
    p = path
    while not p.exists():
        p = p.parent
    if not p.is_dir():
        raise RunDirError(f"--out {text!r}: {str(p)!r} is a file, not a directory; expected a directory path")
    if not os.access(p, os.W_OK | os.X_OK):
        raise RunDirError(f"--out {text!r}: {str(p)!r} is not writable (permission denied or a read-only "
                          f"filesystem); expected a directory the bench may write")
    return path


def claim_run_dir(requested: Path | str, owner: Mapping[str, Any] | None = None) -> Path:
    """Claim a fresh run directory and return it: ``requested`` if it does not exist or is empty, else the
    first free ``requested-2``, ``-3``, ... (runs are never overwritten). The claim is atomic across
    processes: ``mkdir`` of the directory, then ``O_EXCL`` creation of ``DIR/orchestrator.json`` (who
    owns the run: this process's PID and start time, host, the ``owner`` fields); of two runs started
    together with the same ``--out`` each gets its own directory. RunDirError when none can be made."""
    requested = check_out_path(requested)      # (absolute from here)
    for n in range(1, 10000):
        candidate = requested if n == 1 else requested.with_name(f"{requested.name}-{n}")
        try:
            candidate.mkdir(parents=True)
        except FileExistsError:
            if not candidate.is_dir() or any(p.name != OWNER_NAME for p in candidate.iterdir()):
                continue      # a file, or someone's run (an empty directory is taken, as before)
        except OSError as exc:
            raise RunDirError(f"--out {str(requested)!r}: cannot create {str(candidate)!r}: "
                              f"{exc.strerror or exc}") from None
        try:
            fd = os.open(candidate / OWNER_NAME, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
        except FileExistsError:
            continue          # another run claimed it between our mkdir/listing and now
        except OSError as exc:
            raise RunDirError(f"--out {str(requested)!r}: cannot write in {str(candidate)!r}: "
                              f"{exc.strerror or exc}") from None
        with os.fdopen(fd, "w") as f:
            json.dump(owner_record(owner), f, indent=1)
        return candidate
    raise RunDirError(f"--out {str(requested)!r}: no free run directory next to it (tried -2 .. -9999)")


def process_start_ticks(pid: int) -> int | None:
    """The process's start time in clock ticks since boot (/proc/PID/stat field 22): with the PID it names
    one process for good (PIDs are reused, start times are not). None if it is gone."""
    try:
        raw = Path(f"/proc/{pid}/stat").read_bytes()
    except OSError:
        return None
    fields_ = raw[raw.rfind(b")") + 2:].split()
    return int(fields_[19])


def process_alive(pid: int, start_ticks: int | None) -> bool:
    """The process that was ``pid`` (started at ``start_ticks``) still runs (a zombie does not)."""
    try:
        raw = Path(f"/proc/{pid}/stat").read_bytes()
    except OSError:
        return False
    rest = raw[raw.rfind(b")") + 2:].split()
    if rest[0] in (b"Z", b"X"):
        return False
    return start_ticks is None or int(rest[19]) == start_ticks


def owner_record(extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    pid = os.getpid()
    return {"pid": pid, "start_ticks": process_start_ticks(pid), "host": socket.gethostname(),
            "started_unix_s": round(time.time(), 3), **(extra or {}), "processes": {}}


def read_owner(run_dir: Path) -> dict[str, Any]:
    """``DIR/orchestrator.json`` (an empty dict if it is missing or unreadable)."""
    try:
        value = json.loads((run_dir / OWNER_NAME).read_text())
    except (OSError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}


def register_process(run_dir: Path, name: str, pid: int) -> None:
    """Add a process of the run (name -> PID and start time) to ``DIR/orchestrator.json`` (atomically):
    what ``recover`` and the tests check for survivors."""
    owner = read_owner(run_dir) or owner_record()
    owner.setdefault("processes", {})[name] = {"pid": pid, "start_ticks": process_start_ticks(pid)}
    with contextlib.suppress(OSError):
        atomic_write_json(run_dir / OWNER_NAME, owner)


def whole_or_nothing(target: Path, write: Callable[[Path], object]) -> None:
    """A file or directory a library writes itself (Rerun's file sink, matplotlib): written under a
    temporary name and renamed, or removed with an OSError when it failed or filled the disk (Rerun's
    sink does not raise when the disk refuses its writes: a disk left with no room counts as that)."""
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
    try:
        try:
            write(tmp)
        except OSError:
            raise
        except Exception as exc:    # (Rerun raises RuntimeError for a refused write)
            free = free_bytes(target.parent)
            if free is not None and free < 4096:
                raise OSError(errno.ENOSPC, f"{os.strerror(errno.ENOSPC)} ({type(exc).__name__}: {exc})") from None
            raise
        free = free_bytes(target.parent)
        if free is not None and free < 4096:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        os.replace(tmp, target)
    except BaseException:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            with contextlib.suppress(OSError):
                tmp.unlink()
        raise


def save_events(path: Path, events: Sequence[tuple[float, str]]) -> None:
    """``events.json``: the run's timeline, ``[{"t_s", "event"}]`` (bench time [s] to the microsecond)."""
    atomic_write_json(path, [{"t_s": round(t, 6), "event": e} for t, e in events], reserve=True)
