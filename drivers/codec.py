"""Pure codec between the typed frames of :mod:`drivers.frames` and CAN messages, driven by ``tray.dbc``.

The DBC next to this file is the single source of truth for the wire format: ids, lengths, FD flags, signal
positions, scales and ranges all come from it (loaded once with cantools). Nothing here touches a bus;
:class:`can.Message` is only the frame container.

Two encode/decode paths, both built from the same cantools database:

- **cantools** (``TrayCodec(fast=False)``, and always for the low-rate frames): ``Message.encode`` /
  ``Message.decode`` of cantools.
- **fast path** (default, for the per-period frames SYNC, COIL_CMD, GAP_LEFT, GAP_RIGHT and POSITION that run
  about five times per control period): each message's signals (start bit, length, signedness, scale,
  offset, limits, read from cantools' ``Message`` objects) are compiled into one little-endian integer
  pack/unpack. ``tests/drivers/test_codec.py`` proves it byte-identical to cantools for random values.

Quantisation: encode rounds to the nearest LSB exactly as cantools does (``round((value - offset) / scale)``),
decode returns ``raw * scale + offset`` as cantools does; :func:`quantize` computes the same float, so
``decode(encode(x)) == x`` bit for bit for every ``x`` already on the grid.

Range checks (both paths, before encoding): a value is accepted if it is finite and within the signal's DBC
``[minimum, maximum]`` widened by 1e-6 LSB (cantools' own strict-encode tolerance); otherwise
:class:`FrameValueError` names the message, the signal, the value and the allowed range. SYNC counters are
taken modulo 2**16 and the heartbeat sequence modulo 2**8 before that check (both are wrapping by design).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import Any, TypeVar

import can
import cantools
from cantools.database.can import Database
from cantools.database.can import Message as DbcMessage
from cantools.database.errors import DecodeError, EncodeError

from drivers.frames import (
    N_PER_SIDE,
    SYNC_MODULO,
    BenchCommand,
    BenchRequest,
    CoilCommand,
    CoilFault,
    CoilStatus,
    ControllerStatus,
    DriveCommand,
    FaultInjection,
    FaultKind,
    GapSample,
    Heartbeat,
    LoadCommand,
    NodeId,
    NodeState,
    PositionSample,
    SensorFault,
    Side,
    Sync,
)

__all__ = [
    "CURRENT_LSB_A",
    "DBC_PATH",
    "FAST_PATH_FRAMES",
    "GAP_LSB_M",
    "X_LSB_M",
    "Frame",
    "FrameError",
    "FrameLengthError",
    "FrameValueError",
    "TrayCodec",
    "UnknownFrameError",
    "default_codec",
    "quantize",
]

DBC_PATH = Path(__file__).with_name("tray.dbc")

GAP_LSB_M = 1e-7          # GAP_LEFT/GAP_RIGHT gap_k
CURRENT_LSB_A = 0.00025   # COIL_CMD current_NN, COIL_STATUS_* current_k
X_LSB_M = 1e-6            # POSITION x, DRIVE_CMD distance

N_COILS = 2 * N_PER_SIDE
SEQUENCE_MODULO = 1 << 8

#: frames encoded and decoded by the compiled fast path when ``fast=True`` (the rest always by cantools)
FAST_PATH_FRAMES = frozenset({"SYNC", "COIL_CMD", "GAP_LEFT", "GAP_RIGHT", "POSITION"})

Frame = (
    Sync | GapSample | PositionSample | CoilCommand | CoilStatus | Heartbeat | BenchRequest | ControllerStatus
    | DriveCommand | LoadCommand | FaultInjection
)


class FrameError(ValueError):
    """Root of every error the codec raises for a frame's content (never for a programming error)."""


class UnknownFrameError(FrameError):
    """The frame's id (or id format) is not in the DBC."""


class FrameLengthError(FrameError):
    """The frame's data length is not the DBC length of its message."""


class FrameValueError(FrameError):
    """A value that cannot be represented (out of range, NaN/inf, wrong channel count, unknown enum value)."""


def quantize(value_si: float, lsb: float) -> float:
    """``value_si`` rounded to the nearest multiple of ``lsb``, as the float the decoder returns.

    Computed as cantools computes it: encode ``raw = round(value / scale)`` (the DBC offsets are 0), decode
    ``raw * scale + offset``; adding the integer offset 0 does not change the float, so this equals
    ``TrayCodec.decode(TrayCodec.encode(...))`` of the same value bit for bit.
    """
    return round(value_si / lsb) * lsb


# ------------------------------------------------------------------------------------------------------------
# compiled layout of one DBC message


@dataclass(frozen=True, slots=True)
class _Field:
    name: str
    start: int
    length: int
    signed: bool
    scale: Any          # int or float, exactly as cantools holds it
    offset: Any
    mask: int
    integer: bool       # identity conversion (scale 1, offset 0): raw = round(value), decode returns the int
    lo: float           # accepted physical range, cantools' strict tolerance included
    hi: float
    minimum: float
    maximum: float
    unit: str


def _fmt(x: float) -> str:
    return f"{x:.12g}"


def _compile_pack(layout: _Layout) -> Callable[[Sequence[Any]], bytes]:
    """``pack(values)`` for one message as one generated function: per signal the range check and
    ``raw = round((value - offset) / scale)`` (``round(value)`` for an identity signal) exactly as cantools
    computes them, the raw values masked, shifted to their start bits and or-ed into one little-endian
    integer. The constants are the fields' own objects (bound by name, never printed), so each step is the
    same float operation the per-field loop did; tests/drivers/test_codec.py holds it byte-identical to
    cantools for random values."""
    ns: dict[str, Any] = {"_raise": layout._raise_range, "_fields": layout.fields, "_round": round}
    names, checks, terms = [], [], []
    for k, f in enumerate(layout.fields):
        ns[f"lo{k}"], ns[f"hi{k}"], ns[f"s{k}"], ns[f"o{k}"] = f.lo, f.hi, f.scale, f.offset
        names.append(f"v{k}")
        checks.append(f"    if not lo{k} <= v{k} <= hi{k}:\n        _raise(_fields[{k}], v{k})\n")
        raw = f"_round(v{k})" if f.integer else f"_round((v{k} - o{k}) / s{k})"
        terms.append(f"(({raw} & {f.mask}) << {f.start})")
    src = (f"def pack(values):\n    ({', '.join(names)},) = values\n{''.join(checks)}"
           f"    return ({' | '.join(terms)}).to_bytes({layout.length}, 'little')\n")
    exec(compile(src, f"<codec pack {layout.name}>", "exec"), ns)
    fn: Callable[[Sequence[Any]], bytes] = ns["pack"]
    return fn


def _compile_unpack(layout: _Layout) -> Callable[[bytes | bytearray], list[Any]]:
    """``unpack(data)`` for one message as one generated function: each signal's raw value shifted and
    masked out of the frame's little-endian integer, sign-extended if signed, then ``raw * scale + offset``
    as cantools decodes it (the raw int for an identity signal)."""
    ns: dict[str, Any] = {}
    signs, items = [], []
    for k, f in enumerate(layout.fields):
        ns[f"s{k}"], ns[f"o{k}"] = f.scale, f.offset
        raw = f"((n >> {f.start}) & {f.mask})"
        if f.signed:
            signs.append(f"    r{k} = {raw}\n    if r{k} >> {f.length - 1}:\n        r{k} -= {1 << f.length}\n")
            raw = f"r{k}"
        items.append(raw if f.integer else f"{raw} * s{k} + o{k}")
    src = (f"def unpack(data):\n    n = int.from_bytes(data, 'little')\n{''.join(signs)}"
           f"    return [{', '.join(items)}]\n")
    exec(compile(src, f"<codec unpack {layout.name}>", "exec"), ns)
    fn: Callable[[bytes | bytearray], list[Any]] = ns["unpack"]
    return fn


class _Layout:
    """One DBC message, its signals in the order the codec's frame mapping uses."""

    __slots__ = ("fields", "frame_id", "is_fd", "label", "length", "message", "name", "names", "pack", "unpack")

    def __init__(self, message: DbcMessage, names: Sequence[str]) -> None:
        if message.is_extended_frame:
            raise RuntimeError(f"{message.name}: the codec expects standard 11-bit ids")
        have = {s.name for s in message.signals}
        if have != set(names):
            raise RuntimeError(
                f"{message.name}: DBC signals {sorted(have)} do not match the codec's {sorted(names)}"
            )
        self.message = message
        self.name: str = message.name
        self.frame_id: int = message.frame_id
        self.length: int = message.length
        self.is_fd: bool = bool(message.is_fd)
        self.label = f"{self.name} (0x{self.frame_id:03X})"
        self.names = tuple(names)
        fields = []
        for name in names:
            s = message.get_signal_by_name(name)
            if s.byte_order != "little_endian" or s.conversion.is_float or s.multiplexer_ids:
                raise RuntimeError(f"{self.label}: signal {name} must be a plain little-endian integer signal")
            scale, offset = s.conversion.scale, s.conversion.offset
            raw_min = -(1 << (s.length - 1)) if s.is_signed else 0
            raw_max = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
            minimum = s.minimum if s.minimum is not None else raw_min * scale + offset
            maximum = s.maximum if s.maximum is not None else raw_max * scale + offset
            if not raw_min <= round((minimum - offset) / scale) <= round((maximum - offset) / scale) <= raw_max:
                raise RuntimeError(f"{self.label}: range of signal {name} does not fit its {s.length} bits")
            tol = abs(scale) * 1e-6
            fields.append(_Field(
                name=name, start=s.start, length=s.length, signed=s.is_signed, mask=(1 << s.length) - 1,
                scale=scale, offset=offset, integer=scale == 1 and offset == 0, lo=minimum - tol, hi=maximum + tol,
                minimum=minimum, maximum=maximum, unit=s.unit or "",
            ))
        self.fields: tuple[_Field, ...] = tuple(fields)
        self.pack: Callable[[Sequence[Any]], bytes] = _compile_pack(self)
        """The frame's bytes for its signals' physical values (FrameValueError for one out of range)."""
        self.unpack: Callable[[bytes | bytearray], list[Any]] = _compile_unpack(self)
        """The signals' physical values of the frame's bytes (ints for the identity signals)."""

    # -- checks shared by both paths

    def check(self, values: Sequence[Any]) -> None:
        for f, v in zip(self.fields, values, strict=True):
            if not f.lo <= v <= f.hi:
                self._raise_range(f, v)

    def _raise_range(self, f: _Field, v: Any) -> None:
        unit = f" {f.unit}" if f.unit else ""
        allowed = f"allowed range [{_fmt(f.minimum)}, {_fmt(f.maximum)}]{unit}"
        if isinstance(v, float | int) and not math.isfinite(v):
            raise FrameValueError(f"{self.label}: signal {f.name} = {v!r} is not a finite number; {allowed}")
        raise FrameValueError(f"{self.label}: signal {f.name} = {v!r}{unit} is outside its {allowed}")

    # -- fast path: ``pack``/``unpack``, compiled per message in __init__ (_compile_pack, _compile_unpack)

    # -- cantools path

    def cantools_pack(self, values: Sequence[Any]) -> bytes:
        self.check(values)
        try:
            return bytes(self.message.encode(dict(zip(self.names, values, strict=True)), scaling=True, strict=True))
        except EncodeError as e:  # pragma: no cover - the range check above comes first
            raise FrameValueError(f"{self.label}: {e}") from e

    def cantools_unpack(self, data: bytes | bytearray) -> list[Any]:
        try:
            decoded = self.message.decode(bytes(data), decode_choices=False, scaling=True)
        except DecodeError as e:  # pragma: no cover - the length is checked before
            raise FrameError(f"{self.label}: {e}") from e
        assert isinstance(decoded, dict)
        return [decoded[name] for name in self.names]


# ------------------------------------------------------------------------------------------------------------
# frame mappings: typed value <-> signal values in layout order

_SYNC_NAMES = ("counter", "period_us")
_COIL_CMD_NAMES = ("counter", "enable", *(f"current_{k:02d}" for k in range(N_COILS)))
_GAP_NAMES = ("counter", "valid_mask", "fault", *(f"gap_{k}" for k in range(N_PER_SIDE)))
_POSITION_NAMES = ("counter", "x", "moving", "valid")
_COIL_STATUS_NAMES = ("last_counter", "fault", *(f"current_{k}" for k in range(N_PER_SIDE)))
_BENCH_NAMES = ("command", "request_id", "argument")
_CONTROLLER_STATUS_NAMES = ("state", "fault_code", "counter", "request_id", "deadline_misses")
_DRIVE_NAMES = ("distance", "duration", "start_counter")
_LOAD_NAMES = ("mass", "x", "y")
_FAULT_NAMES = ("kind", "channel", "value")
_HEARTBEAT_NAMES = ("state", "fault_bits", "sequence")

_GAP_FRAME = {Side.LEFT: "GAP_LEFT", Side.RIGHT: "GAP_RIGHT"}
_COIL_STATUS_FRAME = {Side.LEFT: "COIL_STATUS_LEFT", Side.RIGHT: "COIL_STATUS_RIGHT"}

_E = TypeVar("_E", bound=IntEnum)


def _enum(kind: type[_E], raw: int, label: str, signal: str) -> _E:
    try:
        return kind(raw)
    except ValueError:
        choices = ", ".join(f"{m.value} {m.name}" for m in kind)
        raise FrameValueError(f"{label}: signal {signal} = {raw} is not a {kind.__name__} ({choices})") from None


def _channels(label: str, what: str, values: Sequence[Any], n: int) -> None:
    if len(values) != n:
        raise FrameValueError(f"{label}: expected {n} {what}, got {len(values)}")


_Encoder = Callable[[Any], tuple[_Layout, list[Any]]]
_Decoder = Callable[[_Layout, list[Any]], Frame]


class TrayCodec:
    """Encodes every dataclass of :mod:`drivers.frames` to a :class:`can.Message` and decodes it back.

    ``fast=True`` (default) uses the compiled fast path for :data:`FAST_PATH_FRAMES`; ``fast=False`` runs
    every frame through cantools (reference mode, and what the tests compare against).
    """

    def __init__(self, dbc_path: str | Path | None = None, *, fast: bool = True) -> None:
        self.dbc_path = Path(dbc_path) if dbc_path is not None else DBC_PATH
        self.db: Database = _load(self.dbc_path)
        self.fast = fast
        self._layouts: dict[str, _Layout] = {}
        self._by_id: dict[int, tuple[_Layout, _Decoder]] = {}
        self._pack: dict[str, Callable[[Sequence[Any]], bytes]] = {}
        self._unpack: dict[str, Callable[[bytes | bytearray], list[Any]]] = {}
        m = self._register
        m("SYNC", _SYNC_NAMES, self._dec_sync)
        m("COIL_CMD", _COIL_CMD_NAMES, self._dec_coil_cmd)
        m("GAP_LEFT", _GAP_NAMES, self._dec_gap)
        m("GAP_RIGHT", _GAP_NAMES, self._dec_gap)
        m("POSITION", _POSITION_NAMES, self._dec_position)
        m("COIL_STATUS_LEFT", _COIL_STATUS_NAMES, self._dec_coil_status)
        m("COIL_STATUS_RIGHT", _COIL_STATUS_NAMES, self._dec_coil_status)
        m("BENCH_CMD", _BENCH_NAMES, self._dec_bench)
        m("CONTROLLER_STATUS", _CONTROLLER_STATUS_NAMES, self._dec_controller_status)
        m("DRIVE_CMD", _DRIVE_NAMES, self._dec_drive)
        m("LOAD_CMD", _LOAD_NAMES, self._dec_load)
        m("FAULT_CMD", _FAULT_NAMES, self._dec_fault)
        for node in NodeId:
            m(f"HEARTBEAT_{node.name}", _HEARTBEAT_NAMES, self._dec_heartbeat)
            if self._layouts[f"HEARTBEAT_{node.name}"].frame_id != 0x700 + node.value:
                raise RuntimeError(f"HEARTBEAT_{node.name} must have id 0x{0x700 + node.value:03X}")
        extra = {msg.name for msg in self.db.messages} - set(self._layouts)
        if extra:
            raise RuntimeError(f"{self.dbc_path}: messages without a frame type: {sorted(extra)}")
        for name, lsb in (("GAP_LEFT", GAP_LSB_M), ("COIL_CMD", CURRENT_LSB_A), ("POSITION", X_LSB_M)):
            scales = {f.scale for f in self._layouts[name].fields if not f.integer}
            if scales != {lsb}:
                raise RuntimeError(f"{name}: DBC scale {scales} differs from the codec's LSB constant {lsb}")
        self._encoders: dict[type, _Encoder] = {
            Sync: self._enc_sync,
            CoilCommand: self._enc_coil_cmd,
            GapSample: self._enc_gap,
            PositionSample: self._enc_position,
            CoilStatus: self._enc_coil_status,
            BenchRequest: self._enc_bench,
            ControllerStatus: self._enc_controller_status,
            DriveCommand: self._enc_drive,
            LoadCommand: self._enc_load,
            FaultInjection: self._enc_fault,
            Heartbeat: self._enc_heartbeat,
        }
        known = ", ".join(f"0x{fid:03X} {lay.name}" for fid, (lay, _) in sorted(self._by_id.items()))
        self._known = known

    def _register(self, name: str, names: Sequence[str], decoder: _Decoder) -> None:
        try:
            message = self.db.get_message_by_name(name)
        except KeyError:
            raise RuntimeError(f"{self.dbc_path}: message {name} missing") from None
        layout = _Layout(message, names)
        self._layouts[name] = layout
        self._by_id[layout.frame_id] = (layout, decoder)
        if self.fast and name in FAST_PATH_FRAMES:
            self._pack[name], self._unpack[name] = layout.pack, layout.unpack
        else:
            self._pack[name], self._unpack[name] = layout.cantools_pack, layout.cantools_unpack

    # -- public API

    @property
    def frame_ids(self) -> dict[str, int]:
        """DBC message name -> frame id."""
        return {name: lay.frame_id for name, lay in self._layouts.items()}

    def message_name(self, frame_id: int) -> str:
        """The DBC name of ``frame_id`` (raises :class:`UnknownFrameError`)."""
        return self._lookup(frame_id, False)[0].name

    def encode(self, value: Frame) -> can.Message:
        """The CAN message for ``value`` (FD frames with ``is_fd`` and ``bitrate_switch`` set).

        Raises :class:`FrameValueError` for a value outside its signal's range, NaN/inf, or a wrong number of
        channels; :class:`TypeError` for an object that is not a frame of :mod:`drivers.frames`.
        """
        try:
            encoder = self._encoders[type(value)]
        except KeyError:
            raise TypeError(f"not a frame type of drivers.frames: {type(value).__name__}") from None
        layout, values = encoder(value)
        data = self._pack[layout.name](values)
        return can.Message(
            arbitration_id=layout.frame_id, is_extended_id=False, data=data, dlc=layout.length,
            is_fd=layout.is_fd, bitrate_switch=layout.is_fd, is_rx=False,
        )

    def encode_data(self, value: Frame) -> tuple[int, bytes]:
        """``(frame_id, data)`` for ``value`` without building a :class:`can.Message`."""
        layout, values = self._encoders[type(value)](value)
        return layout.frame_id, self._pack[layout.name](values)

    def decode(self, msg: can.Message) -> Frame:
        """The typed value of ``msg``. Raises only :class:`FrameError` subclasses for any content of ``msg``."""
        if msg.is_error_frame or msg.is_remote_frame:
            raise FrameError(f"0x{msg.arbitration_id:03X}: {'error' if msg.is_error_frame else 'remote'} frame")
        return self.decode_data(msg.arbitration_id, msg.data, extended=msg.is_extended_id)

    def decode_data(self, frame_id: int, data: bytes | bytearray, *, extended: bool = False) -> Frame:
        """The typed value of a frame given as id and data bytes."""
        layout, decoder = self._lookup(frame_id, extended)
        if len(data) != layout.length:
            raise FrameLengthError(f"{layout.label}: expected {layout.length} data bytes, got {len(data)}")
        return decoder(layout, self._unpack[layout.name](data))

    def _lookup(self, frame_id: int, extended: bool) -> tuple[_Layout, _Decoder]:
        entry = None if extended else self._by_id.get(frame_id)
        if entry is None:
            kind = f"extended id 0x{frame_id:08X}" if extended else f"id 0x{frame_id:03X}"
            raise UnknownFrameError(f"unknown frame {kind}: not in {self.dbc_path.name}; known ids: {self._known}")
        return entry

    # -- encoders

    def _enc_sync(self, v: Sync) -> tuple[_Layout, list[Any]]:
        return self._layouts["SYNC"], [v.counter % SYNC_MODULO, v.period_us]

    def _enc_coil_cmd(self, v: CoilCommand) -> tuple[_Layout, list[Any]]:
        layout = self._layouts["COIL_CMD"]
        _channels(layout.label, "currents", v.currents_a, N_COILS)
        return layout, [v.counter % SYNC_MODULO, int(v.enable), *v.currents_a]

    def _enc_gap(self, v: GapSample) -> tuple[_Layout, list[Any]]:
        layout = self._layouts[_GAP_FRAME[Side(v.side)]]
        gaps = v.gaps_m
        _channels(layout.label, "gaps", gaps, N_PER_SIDE)
        mask = 0
        for k, g in enumerate(gaps):
            if g is not None:
                mask |= 1 << k
        return layout, [v.counter % SYNC_MODULO, mask, int(v.fault), *(0 if g is None else g for g in gaps)]

    def _enc_position(self, v: PositionSample) -> tuple[_Layout, list[Any]]:
        return self._layouts["POSITION"], [v.counter % SYNC_MODULO, v.x_m, int(v.moving), int(v.valid)]

    def _enc_coil_status(self, v: CoilStatus) -> tuple[_Layout, list[Any]]:
        layout = self._layouts[_COIL_STATUS_FRAME[Side(v.side)]]
        _channels(layout.label, "currents", v.currents_a, N_PER_SIDE)
        return layout, [v.last_counter % SYNC_MODULO, int(v.fault), *v.currents_a]

    def _enc_bench(self, v: BenchRequest) -> tuple[_Layout, list[Any]]:
        return self._layouts["BENCH_CMD"], [int(v.command), v.request_id, v.argument]

    def _enc_controller_status(self, v: ControllerStatus) -> tuple[_Layout, list[Any]]:
        return self._layouts["CONTROLLER_STATUS"], [
            int(v.state), v.fault_code, v.counter % SYNC_MODULO, v.request_id, v.deadline_misses,
        ]

    def _enc_drive(self, v: DriveCommand) -> tuple[_Layout, list[Any]]:
        return self._layouts["DRIVE_CMD"], [v.distance_m, v.duration_s, v.start_counter % SYNC_MODULO]

    def _enc_load(self, v: LoadCommand) -> tuple[_Layout, list[Any]]:
        return self._layouts["LOAD_CMD"], [v.mass_kg, v.x_m, v.y_m]

    def _enc_fault(self, v: FaultInjection) -> tuple[_Layout, list[Any]]:
        return self._layouts["FAULT_CMD"], [int(v.kind), v.channel, v.value]

    def _enc_heartbeat(self, v: Heartbeat) -> tuple[_Layout, list[Any]]:
        layout = self._layouts[f"HEARTBEAT_{NodeId(v.node).name}"]
        return layout, [int(v.state), v.fault_bits, v.sequence % SEQUENCE_MODULO]

    # -- decoders

    @staticmethod
    def _dec_sync(layout: _Layout, s: list[Any]) -> Sync:
        return Sync(counter=s[0], period_us=s[1])

    @staticmethod
    def _dec_coil_cmd(layout: _Layout, s: list[Any]) -> CoilCommand:
        return CoilCommand(counter=s[0], currents_a=tuple(s[2:]), enable=bool(s[1]))

    @staticmethod
    def _dec_gap(layout: _Layout, s: list[Any]) -> GapSample:
        mask = s[1]
        gaps = tuple(g if (mask >> k) & 1 else None for k, g in enumerate(s[3:]))
        side = Side.LEFT if layout.name == "GAP_LEFT" else Side.RIGHT
        return GapSample(side=side, counter=s[0], gaps_m=gaps, fault=SensorFault(s[2]))

    @staticmethod
    def _dec_position(layout: _Layout, s: list[Any]) -> PositionSample:
        return PositionSample(counter=s[0], x_m=s[1], moving=bool(s[2]), valid=bool(s[3]))

    @staticmethod
    def _dec_coil_status(layout: _Layout, s: list[Any]) -> CoilStatus:
        side = Side.LEFT if layout.name == "COIL_STATUS_LEFT" else Side.RIGHT
        return CoilStatus(side=side, currents_a=tuple(s[2:]), fault=CoilFault(s[1]), last_counter=s[0])

    @staticmethod
    def _dec_bench(layout: _Layout, s: list[Any]) -> BenchRequest:
        command = _enum(BenchCommand, s[0], layout.label, "command")
        return BenchRequest(command=command, argument=s[2], request_id=s[1])

    @staticmethod
    def _dec_controller_status(layout: _Layout, s: list[Any]) -> ControllerStatus:
        return ControllerStatus(state=s[0], fault_code=s[1], counter=s[2], request_id=s[3], deadline_misses=s[4])

    @staticmethod
    def _dec_drive(layout: _Layout, s: list[Any]) -> DriveCommand:
        return DriveCommand(distance_m=s[0], duration_s=s[1], start_counter=s[2])

    @staticmethod
    def _dec_load(layout: _Layout, s: list[Any]) -> LoadCommand:
        return LoadCommand(mass_kg=s[0], x_m=s[1], y_m=s[2])

    @staticmethod
    def _dec_fault(layout: _Layout, s: list[Any]) -> FaultInjection:
        return FaultInjection(kind=_enum(FaultKind, s[0], layout.label, "kind"), channel=s[1], value=s[2])

    @staticmethod
    def _dec_heartbeat(layout: _Layout, s: list[Any]) -> Heartbeat:
        node = NodeId(layout.frame_id - 0x700)
        state = _enum(NodeState, s[0], layout.label, "state")
        return Heartbeat(node=node, state=state, fault_bits=s[1], sequence=s[2])


@functools.cache
def _load(path: Path) -> Database:
    db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
    assert isinstance(db, Database)
    return db


@functools.cache
def default_codec() -> TrayCodec:
    """A shared codec on the packaged ``tray.dbc`` (loading the DBC takes tens of milliseconds)."""
    return TrayCodec()
