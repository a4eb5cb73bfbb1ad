"""Replay a recorded run's sensor frames into a fresh controller and compare its commands with the record.

A regression check for controller changes: ``maglev-bench replay DIR/can.blf`` reads the run's
configuration (``DIR/config.json``), walks the log in order, hands the controller the bench requests and
moves exactly where they arrived between periods, and the samples of every SYNC period; each command it
computes is compared with the COIL_CMD the recorded controller sent for that period.

A log that holds fewer periods than the run recorded (``DIR/controller.bin`` beside it, or the rows
``DIR/trace.parquet`` holds once the journal went, has one row per period the controller ran; without
them, a log that does not end with the bench's STOP) is **partial**: its comparison says nothing about
the periods it lacks, so it is reported as such, never as identical.
The log is BLF (``DIR/can.blf``, ``bus.log = "blf"``, the default) or candump text (``DIR/can.log``). A log
that is neither, or a configuration that is not the run's JSON, is refused naming the line
or the position and what was expected.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np
from can.io import CanutilsLogReader

from bench.config import BenchConfig, ConfigError, load_config
from bench.params import controller_params, plant_params
from bench.records import CONTROLLER_ROW, read_rows
from bench.trace_file import TRACE_FILE, TraceFileError, run_rows
from controller.node import ControllerNode
from controller.statemachine import TransitionError
from controller.tray_controller import ControllerError, TrayController
from drivers.codec import FrameError, TrayCodec
from drivers.frames import (
    SYNC_MODULO,
    BenchCommand,
    BenchRequest,
    CoilCommand,
    DriveCommand,
    GapSample,
    PositionSample,
    Side,
    Sync,
)
from drivers.nodes import counter_age


class ReplayError(ValueError):
    """The log or the run directory cannot be replayed (the message says why)."""


@dataclass
class ReplayResult:
    periods: int = 0
    compared: int = 0
    mismatches: int = 0
    max_abs_diff_a: float = 0.0
    first_mismatch: int | None = None
    undecodable: int = 0
    notes: list[str] = field(default_factory=list)
    expected_periods: int | None = None     # the periods the run recorded (controller.bin), if known
    stopped: bool = False                   # the log holds the bench's STOP (the end of a run)
    torn: bool = False                      # its last line has no end of line: the log was cut there
    blf: bool = False                       # the log is BLF (torn: shorter than its header says)

    @property
    def partial(self) -> bool:
        """The log lacks periods the run had (see the module docstring)."""
        if self.torn:
            return True
        if self.expected_periods is not None:
            return self.periods < self.expected_periods
        return not self.stopped

    @property
    def identical(self) -> bool:
        return self.compared > 0 and self.mismatches == 0 and not self.partial

    def describe_partial(self) -> str:
        torn = ("" if not self.torn else "it is shorter than its BLF header says: it was cut there; " if self.blf
                else "its last line is torn (no end of line): it was cut there; ")
        return torn + self._describe_periods()

    def _describe_periods(self) -> str:
        if self.expected_periods is not None:
            return (f"the log holds {self.periods} of the {self.expected_periods} periods the run recorded "
                    f"(its controller rows): truncated or cut short")
        return "the log does not end with the bench's STOP (and there are no controller rows beside it to count " \
               "the run's periods): it may be cut short"


class _Lines:
    """The log's lines as text, counted (for the message about a line that is not candump)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.lineno = 0
        self.line = ""
        self.torn = False           # a last line without its end of line (not handed on: it is incomplete)
        self._file = path.open("rb")

    def __iter__(self) -> Iterator[str]:
        for raw in self._file:
            self.lineno += 1
            if not raw.endswith(b"\n"):
                self.torn = True
                return
            try:
                self.line = raw.decode("ascii")
            except UnicodeDecodeError as exc:
                raise ReplayError(f"{self.path} line {self.lineno}: not text (byte 0x{raw[exc.start]:02x} at column "
                                  f"{exc.start + 1}); expected a candump log, lines like '(1712.000123) vcan0 "
                                  f"320##1AABB...'") from None
            yield self.line

    def close(self) -> None:
        self._file.close()


def _blf_frames(path: Path, codec: TrayCodec, result: ReplayResult) -> Iterator[object]:
    """The frames of a BLF log (bus.log = "blf"); one cut short (a container torn) counts as torn."""
    import struct
    import zlib

    try:
        reader = can.BLFReader(str(path))
    except can.io.blf.BLFParseError as exc:
        raise ReplayError(f"{path}: not a BLF log ({exc}); expected DIR/can.blf as the bench writes it") from None
    except OSError as exc:
        raise ReplayError(f"cannot read {path}: {exc.strerror or exc}") from None
    result.blf = True
    with contextlib.suppress(OSError):
        # (python-can's reader stops quietly at a cut container: the header's size says the file is short)
        result.torn = path.stat().st_size < int(getattr(reader, "file_size", 0))
    def messages() -> Iterator[can.Message]:
        try:
            yield from reader
        except (struct.error, zlib.error, can.io.blf.BLFParseError, EOFError):
            result.torn = True

    try:
        yield from _decoded(messages(), codec, result)
    finally:
        reader.stop()


def _decoded(messages: Iterator[can.Message], codec: TrayCodec, result: ReplayResult) -> Iterator[object]:
    """Each log message decoded (those the codec refuses are counted in ``result.undecodable``)."""
    for msg in messages:
        try:
            yield codec.decode(msg)
        except FrameError:
            result.undecodable += 1


def _frames(path: Path, codec: TrayCodec, result: ReplayResult) -> Iterator[object]:
    if path.suffix.lower() == ".blf":
        yield from _blf_frames(path, codec, result)
        return
    try:
        lines = _Lines(path)
    except OSError as exc:
        raise ReplayError(f"cannot read {path}: {exc.strerror or exc}") from None
    reader = CanutilsLogReader(lines)  # type: ignore[arg-type]

    def messages() -> Iterator[can.Message]:
        try:
            yield from reader
        except ReplayError:
            raise
        except (ValueError, IndexError, OverflowError) as exc:
            raise ReplayError(f"{path} line {lines.lineno}: {lines.line.strip()[:60]!r} is not a candump line "
                              f"({exc}); expected '(timestamp) channel ID#DATA [R|T]'") from None
        except OSError as exc:
            raise ReplayError(f"cannot read {path}: {exc.strerror or exc}") from None
        result.torn = lines.torn

    try:
        yield from _decoded(messages(), codec, result)
    finally:
        lines.close()


def _load_run_config(config_path: Path) -> BenchConfig:
    try:
        raw = json.loads(config_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise ReplayError(f"cannot read {config_path}: {exc}; expected the run's configuration (JSON)") from None
    except json.JSONDecodeError as exc:
        raise ReplayError(f"{config_path}: not valid JSON at line {exc.lineno}, column {exc.colno} ({exc.msg}); "
                          f"expected the run's configuration as the bench wrote it") from None
    if not isinstance(raw, dict):
        raise ReplayError(f"{config_path}: expected a JSON object (the run's configuration), got "
                          f"{type(raw).__name__}")
    try:
        # (no environment checks: the files and addresses of the run's day need not exist for a replay)
        return load_config(base=raw, check_environment=False)
    except ConfigError as exc:
        raise ReplayError(f"{config_path}: not a valid run configuration:\n" + str(exc)) from None


def replay(log_path: Path, config_path: Path | None = None) -> ReplayResult:
    """Replay ``log_path`` (BLF or candump, by its suffix) against a fresh controller built from the run's config."""
    if not log_path.is_file():
        raise ReplayError(f"{log_path} is not a file (expected DIR/can.log or DIR/can.blf of a sil run)")
    config_path = config_path or log_path.with_name("config.json")
    if not config_path.is_file():
        raise ReplayError(f"{config_path} not found: the replay needs the run's configuration beside its log")
    cfg = _load_run_config(config_path)
    period_s = 1.0 / cfg.control.rate_hz
    node = ControllerNode(TrayController(controller_params(cfg, plant_params(cfg))))
    codec = TrayCodec()
    result = ReplayResult()
    n = 0                                     # absolute index of the next period
    current: int | None = None                # counter of the period being collected
    samples: dict[str, object] = {}
    pending_cmd: tuple[float, ...] | None = None

    def finish_period() -> None:
        nonlocal n, current, samples, pending_cmd
        if current is None:
            return
        cmd = node.step(current, n * period_s, samples.get("left"), samples.get("right"),  # type: ignore[arg-type]
                        samples.get("pos"))  # type: ignore[arg-type]
        result.periods += 1
        if pending_cmd is not None:
            diff = float(np.max(np.abs(np.asarray(cmd.currents_a) - np.asarray(pending_cmd))))
            result.compared += 1
            result.max_abs_diff_a = max(result.max_abs_diff_a, diff)
            if diff > 0:
                result.mismatches += 1
                if result.first_mismatch is None:
                    result.first_mismatch = n
        n += 1
        current, samples, pending_cmd = None, {}, None

    ctrl = node.controller
    for value in _frames(log_path, codec, result):
        if isinstance(value, Sync):
            finish_period()
            current = value.counter
        elif isinstance(value, GapSample | PositionSample) and value.counter == current:
            key = "pos" if isinstance(value, PositionSample) else ("left" if value.side is Side.LEFT else "right")
            samples[key] = value
        elif isinstance(value, CoilCommand) and value.counter == current:
            pending_cmd = value.currents_a
            finish_period()
        elif isinstance(value, DriveCommand):
            finish_period()
            start_n = n + counter_age(value.start_counter, n % SYNC_MODULO)
            _safely(result, lambda v=value, s=start_n: ctrl.travel(n * period_s, until_s=s * period_s + v.duration_s))
        elif isinstance(value, BenchRequest):
            finish_period()
            if value.command is BenchCommand.STOP:
                result.stopped = True
            _safely(result, lambda v=value, t=n * period_s: node.apply(v.command, t))
    finish_period()
    if result.periods == 0:
        raise ReplayError(f"{log_path} holds no SYNC period of the tray protocol")
    rows = log_path.with_name("controller.bin")
    if rows.is_file():
        result.expected_periods = int(read_rows(rows, CONTROLLER_ROW).shape[0])
    elif log_path.with_name(TRACE_FILE).is_file():      # (the journal went once trace.parquet held its rows)
        with contextlib.suppress(TraceFileError):
            result.expected_periods = int(run_rows(log_path.parent, "controller").shape[0])
    return result


def _safely(result: ReplayResult, action: object) -> None:
    try:
        action()  # type: ignore[operator]
    except (TransitionError, ControllerError) as exc:
        result.notes.append(str(exc))
