"""The controller's log of the per-period frames, merged with the supervisor's into the run's CAN log at the end.

The supervisor does not receive the per-period frames (SYNC, samples, command: the hub would copy each to
it and its Python would log each); the controller, which sends or receives every one of them anyway,
appends each to ``DIR/frames.bin`` as a fixed 80-byte record (``FRAME_RECORD``: timestamp, identifier,
length, flags, 64 data bytes) in a preallocated buffer written out with its rows. When the bench stops,
:func:`merge_into_candump` turns the records into candump lines and merges them by timestamp with the
supervisor's own log (heartbeats, status, requests), so ``DIR/can.log`` holds every frame of the bus as
before (``cantools decode`` and ``maglev-bench replay`` read it).

:func:`finish_bus_log` does that as ``bus.log`` says: ``blf`` (the default) writes ``DIR/can.blf``, Vector's
binary logging format through python-can's BLFWriter (zlib-compressed, timestamps in ns: 3.5 MB for the
226 000 frames of the 45 s eccentric-load run against 19 MB of candump text, read back by python-can's
LogReader with every id, data byte, FD/BRS and direction flag identical and the timestamps as float64 Unix
time holds them) and removes the supervisor's text and frames.bin; ``candump`` keeps ``DIR/can.log`` (text,
timestamps in us); ``none`` removes both (no CAN log).
"""

from __future__ import annotations

import contextlib
import io
import os
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can

from bench.records import Appender, _fsync_dir, atomic_write

FRAME_RECORD = struct.Struct("<dIBB64s2x")   # timestamp [s, time.time()], id, length, flags, data
FLAG_FD, FLAG_BRS, FLAG_RX = 0x1, 0x2, 0x4
CANDUMP_CHANNEL = "vcan0"                     # what can.Logger writes for a bus without a channel name


class FrameLog:
    """Appends frames to ``path`` (``buffered`` records per write; ``flush``/``close`` write the rest). A
    failed write loses that block only, counted (:class:`bench.records.Appender`)."""

    def __init__(self, path: Path, buffered: int = 512) -> None:
        self._out = Appender(path, FRAME_RECORD.size)
        self._buf = bytearray(buffered * FRAME_RECORD.size)
        self._capacity = buffered
        self._n = 0

    def add(self, msg: can.Message, rx: bool) -> None:
        flags = (FLAG_FD if msg.is_fd else 0) | (FLAG_BRS if msg.bitrate_switch else 0) | (FLAG_RX if rx else 0)
        FRAME_RECORD.pack_into(self._buf, self._n * FRAME_RECORD.size, msg.timestamp, msg.arbitration_id,
                               len(msg.data), flags, bytes(msg.data))
        self._n += 1
        if self._n == self._capacity:
            self.flush()

    def flush(self) -> None:
        if self._n:
            self._out.append(memoryview(self._buf)[: self._n * FRAME_RECORD.size])
            self._n = 0

    def close(self) -> None:
        if not self._out.closed:
            self.flush()
            self._out.close()

    def report(self) -> dict[str, Any]:
        return self._out.report()


def _frame_records(path: Path) -> Iterator[tuple[float, int, int, int, bytes]]:
    """The whole records of a frame log: (timestamp [s], id, length, flags, data); a torn last one ignored."""
    raw = path.read_bytes()
    size = FRAME_RECORD.size
    return FRAME_RECORD.iter_unpack(raw[: len(raw) // size * size])


def _candump_lines(path: Path) -> list[tuple[float, str]]:
    out = []
    for ts, arb_id, length, flags, data in _frame_records(path):
        ident = f"{arb_id:08X}" if arb_id > 0x7FF else f"{arb_id:03X}"
        body = ("#1" if flags & FLAG_BRS else "#0") if flags & FLAG_FD else ""   # candump's FD flags: BRS = 1
        out.append((ts, f"({ts:f}) {CANDUMP_CHANNEL} {ident}#{body}{data[:length].hex().upper()} "
                        f"{'R' if flags & FLAG_RX else 'T'}\n"))
    return out


def merge_into_candump(log_path: Path, frames_path: Path) -> int:
    """Merge the records of ``frames_path`` into the candump file ``log_path`` by timestamp (stable: equal
    times keep the supervisor's line first), then remove ``frames_path``. Returns the records merged."""
    if not frames_path.exists():
        return 0
    frames = _candump_lines(frames_path)
    lines: list[tuple[float, str]] = []
    if log_path.exists():
        for line in log_path.read_text().splitlines(keepends=True):
            with contextlib.suppress(ValueError):
                lines.append((float(line[1:line.index(")")]), line))
    merged = sorted(lines + frames, key=lambda item: item[0])
    # (atomic: a full disk leaves can.log and frames.bin as they were, nothing lost; OSError to the caller)
    atomic_write(log_path, "".join(text for _, text in merged), reserve=False)
    frames_path.unlink()
    return len(frames)


BUS_LOG_FORMATS = ("blf", "candump", "none")
BLF_NAME, CANDUMP_NAME, FRAMES_NAME = "can.blf", "can.log", "frames.bin"


def frame_messages(frames_path: Path) -> list[can.Message]:
    """The records of ``frames_path`` as python-can messages (a torn last record ignored)."""
    if not frames_path.exists():
        return []
    return [can.Message(timestamp=ts, arbitration_id=arb_id, is_extended_id=arb_id > 0x7FF, data=data[:length],
                        is_fd=bool(flags & FLAG_FD), bitrate_switch=bool(flags & FLAG_BRS), is_rx=bool(flags & FLAG_RX),
                        channel=CANDUMP_CHANNEL)
            for ts, arb_id, length, flags, data in _frame_records(frames_path)]


def _candump_messages(log_path: Path) -> list[can.Message]:
    if not log_path.exists():
        return []
    from can.io import CanutilsLogReader

    out: list[can.Message] = []
    with log_path.open() as f:
        lines = [line for line in f if line.endswith("\n")]      # (a torn last line: not a frame)
    with contextlib.suppress(ValueError, IndexError):
        out.extend(CanutilsLogReader(io.StringIO("".join(lines))))
    return out


def write_blf(path: Path, messages: list[can.Message]) -> None:
    """``messages`` as a BLF file, atomically (a temporary file beside it, fsync, rename)."""
    tmp = path.with_name(f".{path.name}.partial")
    try:
        with can.BLFWriter(str(tmp)) as w:
            for m in messages:
                w.on_message_received(m)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def finish_bus_log(out_dir: Path, fmt: str) -> Path | None:
    """The run's CAN log as ``fmt`` (``bus.log``, see the module docstring): the supervisor's candump text
    (``DIR/can.log``) and the controller's ``DIR/frames.bin`` merged by timestamp (stable: equal times keep
    the supervisor's frame first). Returns the log written (None for ``none``). A failed write (OSError to
    the caller) leaves both inputs as they were: nothing lost."""
    log, frames = out_dir / CANDUMP_NAME, out_dir / FRAMES_NAME
    if fmt == "candump":
        merge_into_candump(log, frames)
        return log
    if fmt == "none":
        frames.unlink(missing_ok=True)
        log.unlink(missing_ok=True)
        return None
    if fmt != "blf":
        raise ValueError(f"bus.log {fmt!r}: expected one of {', '.join(BUS_LOG_FORMATS)}")
    merged = sorted(_candump_messages(log) + frame_messages(frames), key=lambda m: m.timestamp)
    write_blf(out_dir / BLF_NAME, merged)
    frames.unlink(missing_ok=True)
    log.unlink(missing_ok=True)
    return out_dir / BLF_NAME
