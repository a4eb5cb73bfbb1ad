"""Typed frames of the EMS rig and their codec, driven by ``ems.dbc`` through cantools (no I/O).

The DBC next to this file is the single source of truth for the EMS wire format. Every sample and command
carries the SYNC counter. Quantisation as in :mod:`drivers.codec`: encode rounds to the nearest LSB,
decode returns ``raw * scale``; :func:`drivers.codec.quantize` with the LSBs below computes the same float,
so values already on the grid survive a round trip bit for bit (the model-in-the-loop bench quantises with
it and stays identical to the CAN bench).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import Any

import can
import cantools
from cantools.database.can import Database
from cantools.database.errors import DecodeError, EncodeError

from drivers.codec import FrameError, FrameLengthError, FrameValueError, UnknownFrameError
from drivers.frames import SYNC_MODULO, NodeState, Sync

DBC_PATH = Path(__file__).with_name("ems.dbc")

GAP_LSB_M = 1e-7
CURRENT_LSB_A = 0.001
VOLTAGE_LSB_V = 0.001
SEQUENCE_MODULO = 1 << 8
PERIODS_MODULO = 1 << 32


class EmsNode(IntEnum):
    CONTROLLER = 1
    SENSOR = 2
    DRIVER = 3


class DriverFault(IntEnum):
    WATCHDOG = 1
    SATURATED = 2
    REVERSE_BLOCKED = 4


class EmsBenchCommand(IntEnum):
    RUN_UNTIL = 1
    STOP = 2


@dataclass(frozen=True)
class EmsSample:
    """Sensor node -> controller: gap [m] and coil current [A] sampled at SYNC ``counter``."""

    counter: int
    gap_m: float
    current_a: float
    gap_valid: bool = True
    current_valid: bool = True


@dataclass(frozen=True)
class VoltageCommand:
    """Controller -> driver: coil voltage [V] for the samples of SYNC ``counter``."""

    counter: int
    voltage_v: float
    enable: bool = True


@dataclass(frozen=True)
class EmsBenchRequest:
    command: EmsBenchCommand
    argument: int = 0


@dataclass(frozen=True)
class EmsStatus:
    """Heartbeat/status of a node: lifecycle state, fault bits, wrapping sequence, periods done."""

    node: EmsNode
    state: NodeState
    fault_bits: int = 0
    sequence: int = 0
    periods: int = 0


EmsFrame = Sync | EmsSample | VoltageCommand | EmsBenchRequest | EmsStatus

_STATUS_NAMES = {EmsNode.CONTROLLER: "EMS_STATUS_CONTROLLER", EmsNode.SENSOR: "EMS_STATUS_SENSOR",
                 EmsNode.DRIVER: "EMS_STATUS_DRIVER"}


@functools.cache
def _database() -> Database:
    db = cantools.database.load_file(str(DBC_PATH))
    assert isinstance(db, Database)
    return db


class EmsCodec:
    """Typed EMS frames <-> :class:`can.Message` through cantools (strict range checks on encode)."""

    def __init__(self) -> None:
        self.db = _database()
        self._by_id = {m.frame_id: m for m in self.db.messages}

    def _message(self, name: str, signals: dict[str, Any]) -> can.Message:
        msg = self.db.get_message_by_name(name)
        for key, value in signals.items():
            if isinstance(value, float) and not math.isfinite(value):
                raise FrameValueError(f"{name}.{key} = {value!r}: expected a finite value")
        try:
            data = msg.encode(signals, strict=True)
        except (EncodeError, ValueError, KeyError) as exc:
            raise FrameValueError(f"{name}: cannot encode {signals}: {exc}") from exc
        return can.Message(arbitration_id=msg.frame_id, data=data, is_extended_id=False, is_fd=msg.is_fd)

    def encode(self, frame: EmsFrame) -> can.Message:
        if isinstance(frame, Sync):
            return self._message("SYNC", {"counter": frame.counter % SYNC_MODULO, "period_us": frame.period_us})
        if isinstance(frame, EmsSample):
            return self._message("EMS_SAMPLE", {
                "counter": frame.counter % SYNC_MODULO,
                "gap": frame.gap_m if frame.gap_valid else 0.0,
                "current": frame.current_a if frame.current_valid else 0.0,
                "gap_valid": int(frame.gap_valid), "current_valid": int(frame.current_valid)})
        if isinstance(frame, VoltageCommand):
            return self._message("EMS_VOLTAGE_CMD", {"counter": frame.counter % SYNC_MODULO,
                                                     "voltage": frame.voltage_v, "enable": int(frame.enable)})
        if isinstance(frame, EmsBenchRequest):
            return self._message("EMS_BENCH_CMD", {"command": int(frame.command), "argument": frame.argument})
        if isinstance(frame, EmsStatus):
            return self._message(_STATUS_NAMES[frame.node], {
                "state": int(frame.state), "fault_bits": frame.fault_bits,
                "sequence": frame.sequence % SEQUENCE_MODULO, "periods": frame.periods % PERIODS_MODULO})
        raise TypeError(f"not an EMS frame: {frame!r}")

    def decode(self, msg: can.Message) -> EmsFrame:
        """The typed value of ``msg``. Raises only :class:`FrameError` subclasses for any content of ``msg``
        (an error or remote frame carries no signal, whatever its id: a bus error frame has id 0, SYNC's)."""
        if msg.is_error_frame or msg.is_remote_frame:
            raise FrameError(f"0x{msg.arbitration_id:03X}: {'error' if msg.is_error_frame else 'remote'} frame, "
                             f"expected a data frame of {DBC_PATH.name}")
        m = self._by_id.get(msg.arbitration_id)
        if m is None or msg.is_extended_id:
            raise UnknownFrameError(f"frame id 0x{msg.arbitration_id:x} is not in {DBC_PATH.name}")
        if len(msg.data) != m.length:
            raise FrameLengthError(f"{m.name}: expected {m.length} data bytes, got {len(msg.data)}")
        try:
            decoded = m.decode(bytes(msg.data), decode_choices=False, scaling=True)
        except DecodeError as exc:  # pragma: no cover - length is checked above
            raise FrameError(f"{m.name}: {exc}") from exc
        s: dict[str, Any] = dict(decoded)  # type: ignore[arg-type]
        name = m.name
        if name == "SYNC":
            return Sync(counter=int(s["counter"]), period_us=int(s["period_us"]))
        if name == "EMS_SAMPLE":
            gv, cv = bool(s["gap_valid"]), bool(s["current_valid"])
            return EmsSample(int(s["counter"]), float(s["gap"]) if gv else math.nan,
                             float(s["current"]) if cv else math.nan, gv, cv)
        if name == "EMS_VOLTAGE_CMD":
            return VoltageCommand(int(s["counter"]), float(s["voltage"]), bool(s["enable"]))
        if name == "EMS_BENCH_CMD":
            try:
                return EmsBenchRequest(EmsBenchCommand(int(s["command"])), int(s["argument"]))
            except ValueError as exc:
                raise FrameValueError(f"EMS_BENCH_CMD: unknown command {s['command']}") from exc
        node = {v: k for k, v in _STATUS_NAMES.items()}[name]
        try:
            state = NodeState(int(s["state"]))
        except ValueError as exc:
            raise FrameValueError(f"{name}: unknown node state {s['state']}") from exc
        return EmsStatus(node, state, int(s["fault_bits"]), int(s["sequence"]), int(s["periods"]))
