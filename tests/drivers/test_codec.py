"""The CAN database drivers/tray.dbc and the pure codec drivers/codec.py.

cantools is the reference: the codec's fast path must produce cantools' bytes, cantools must decode what the
codec encodes to the signals the typed value means, and ``cantools decode`` must read a candump log of them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import cantools
import pytest
from cantools.database.can import Database
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.codec import (
    CURRENT_LSB_A,
    DBC_PATH,
    FAST_PATH_FRAMES,
    GAP_LSB_M,
    X_LSB_M,
    Frame,
    FrameError,
    FrameLengthError,
    FrameValueError,
    TrayCodec,
    UnknownFrameError,
    default_codec,
    quantize,
)
from drivers.frames import (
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

REPO = Path(__file__).resolve().parents[2]
FAST = TrayCodec()
REFERENCE = TrayCodec(fast=False)


def _load_db() -> Database:
    db = cantools.database.load_file(str(DBC_PATH))
    assert isinstance(db, Database)
    return db


DB = _load_db()

FD_FRAMES = {"SYNC", "COIL_CMD", "GAP_LEFT", "GAP_RIGHT", "POSITION", "COIL_STATUS_LEFT", "COIL_STATUS_RIGHT"}
LENGTHS = {
    "SYNC": 4, "COIL_CMD": 48, "GAP_LEFT": 32, "GAP_RIGHT": 32, "POSITION": 8, "COIL_STATUS_LEFT": 24,
    "COIL_STATUS_RIGHT": 24, "BENCH_CMD": 8, "CONTROLLER_STATUS": 8, "DRIVE_CMD": 8, "LOAD_CMD": 6,
    "FAULT_CMD": 4, **{f"HEARTBEAT_{n.name}": 4 for n in NodeId},
}
IDS = {
    "SYNC": 0x010, "COIL_CMD": 0x100, "GAP_LEFT": 0x110, "GAP_RIGHT": 0x111, "POSITION": 0x120,
    "COIL_STATUS_LEFT": 0x180, "COIL_STATUS_RIGHT": 0x181, "BENCH_CMD": 0x300, "CONTROLLER_STATUS": 0x308,
    "DRIVE_CMD": 0x310, "LOAD_CMD": 0x318, "FAULT_CMD": 0x320,
    **{f"HEARTBEAT_{n.name}": 0x700 + n.value for n in NodeId},
}

# ------------------------------------------------------------------------------------------------------------
# strategies: in-range values, quantised to the signal's LSB (the round trip is then exact)

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFF_FFFF)


def on_grid(lo: float, hi: float, lsb: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi).map(lambda v: quantize(v, lsb))


def raw_float(lo: float, hi: float) -> st.SearchStrategy[float]:
    """Unquantised in-range floats (the codec rounds them as cantools does)."""
    return st.floats(lo, hi)


def frames(q: bool = True) -> st.SearchStrategy[Frame]:
    cur = on_grid(0, 16.38375, CURRENT_LSB_A) if q else raw_float(0, 16.38375)
    gap = on_grid(0, 0.1048575, GAP_LSB_M) if q else raw_float(0, 0.1048575)
    x = on_grid(-2147.483648, 2147.483647, X_LSB_M) if q else raw_float(-2147.483648, 2147.483647)
    kg_s = on_grid(0, 65.535, 1e-3) if q else raw_float(0, 65.535)
    xy = on_grid(-3.2768, 3.2767, 1e-4) if q else raw_float(-3.2768, 3.2767)
    return st.one_of(
        st.builds(Sync, counter=u16, period_us=u16),
        st.builds(CoilCommand, counter=u16, currents_a=st.tuples(*[cur] * 20), enable=st.booleans()),
        st.builds(GapSample, side=st.sampled_from(Side), counter=u16,
                  gaps_m=st.tuples(*[st.none() | gap] * 10), fault=st.integers(0, 63).map(SensorFault)),
        st.builds(PositionSample, counter=u16, x_m=x, moving=st.booleans(), valid=st.booleans()),
        st.builds(CoilStatus, side=st.sampled_from(Side), currents_a=st.tuples(*[cur] * 10),
                  fault=u8.map(CoilFault), last_counter=u16),
        st.builds(Heartbeat, node=st.sampled_from(NodeId), state=st.sampled_from(NodeState), fault_bits=u16,
                  sequence=u8),
        st.builds(BenchRequest, command=st.sampled_from(BenchCommand), argument=u32, request_id=u8),
        st.builds(ControllerStatus, state=u8, fault_code=u8, counter=u16, request_id=u8, deadline_misses=u16),
        st.builds(DriveCommand, distance_m=x, duration_s=kg_s, start_counter=u16),
        st.builds(LoadCommand, mass_kg=kg_s, x_m=xy, y_m=xy),
        st.builds(FaultInjection, kind=st.sampled_from(FaultKind), channel=u8, value=st.integers(-32768, 32767)),
    )


def expected_signals(v: Frame) -> tuple[str, dict[str, Any]]:
    """The DBC message and physical signal values a typed frame means (written independently of the codec)."""
    if isinstance(v, Sync):
        return "SYNC", {"counter": v.counter, "period_us": v.period_us}
    if isinstance(v, CoilCommand):
        return "COIL_CMD", {"counter": v.counter, "enable": int(v.enable),
                            **{f"current_{k:02d}": c for k, c in enumerate(v.currents_a)}}
    if isinstance(v, GapSample):
        return ("GAP_LEFT" if v.side == Side.LEFT else "GAP_RIGHT"), {
            "counter": v.counter, "valid_mask": sum(1 << k for k, g in enumerate(v.gaps_m) if g is not None),
            "fault": int(v.fault), **{f"gap_{k}": (0 if g is None else g) for k, g in enumerate(v.gaps_m)}}
    if isinstance(v, PositionSample):
        return "POSITION", {"counter": v.counter, "x": v.x_m, "moving": int(v.moving), "valid": int(v.valid)}
    if isinstance(v, CoilStatus):
        return f"COIL_STATUS_{Side(v.side).name}", {
            "last_counter": v.last_counter, "fault": int(v.fault),
            **{f"current_{k}": c for k, c in enumerate(v.currents_a)}}
    if isinstance(v, Heartbeat):
        return f"HEARTBEAT_{NodeId(v.node).name}", {"state": int(v.state), "fault_bits": v.fault_bits,
                                                     "sequence": v.sequence}
    if isinstance(v, BenchRequest):
        return "BENCH_CMD", {"command": int(v.command), "request_id": v.request_id, "argument": v.argument}
    if isinstance(v, ControllerStatus):
        return "CONTROLLER_STATUS", {"state": v.state, "fault_code": v.fault_code, "counter": v.counter,
                                     "request_id": v.request_id, "deadline_misses": v.deadline_misses}
    if isinstance(v, DriveCommand):
        return "DRIVE_CMD", {"distance": v.distance_m, "duration": v.duration_s, "start_counter": v.start_counter}
    if isinstance(v, FaultInjection):
        return "FAULT_CMD", {"kind": int(v.kind), "channel": v.channel, "value": v.value}
    assert isinstance(v, LoadCommand)
    return "LOAD_CMD", {"mass": v.mass_kg, "x": v.x_m, "y": v.y_m}


def bits(v: Any) -> Any:
    """A value with every float replaced by its bit pattern (so that == is bitwise equality)."""
    if isinstance(v, float):
        return struct.pack("<d", v)
    if isinstance(v, tuple):
        return tuple(bits(x) for x in v)
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return (type(v), *(bits(getattr(v, f.name)) for f in dataclasses.fields(v)))
    return v


# ------------------------------------------------------------------------------------------------------------
# the database


def test_dbc_bus_nodes_and_messages() -> None:
    assert DB.dbc is not None and DB.dbc.attributes["BusType"].value == "CAN FD"
    assert DB.dbc.attributes["Baudrate"].value == 1_000_000
    assert DB.dbc.attributes["BaudrateCANFD"].value == 5_000_000
    assert [n.name for n in DB.nodes] == ["CONTROLLER", "GAP_LEFT", "GAP_RIGHT", "COIL_LEFT", "COIL_RIGHT",
                                          "TRAVEL_DRIVE", "LOAD_ACTUATOR", "SUPERVISOR"]
    assert {m.name: m.frame_id for m in DB.messages} == IDS
    for m in DB.messages:
        assert not m.is_extended_frame, m.name
        assert m.length == LENGTHS[m.name], m.name
        assert bool(m.is_fd) == (m.name in FD_FRAMES), m.name
        if m.is_fd:
            assert m.dbc is not None and m.dbc.attributes["CANFD_BRS"].value == 1, m.name
        assert m.comment, m.name
        assert len(m.senders) == 1, m.name
        for s in m.signals:
            assert s.byte_order == "little_endian", (m.name, s.name)
            assert s.comment and s.comment.endswith(")"), (m.name, s.name)   # "(unit)" at the end
            if s.scale != 1:
                assert s.unit and f"({s.unit})" in s.comment, (m.name, s.name)
    assert FAST.frame_ids == IDS
    assert DB.get_message_by_name("HEARTBEAT_TRAVEL_DRIVE").senders == ["TRAVEL_DRIVE"]


def test_dbc_choices_match_the_enums() -> None:
    def choices(msg: str, sig: str) -> dict[int, str]:
        c = DB.get_message_by_name(msg).get_signal_by_name(sig).choices
        assert c is not None
        return {int(k): str(v) for k, v in c.items()}

    assert choices("BENCH_CMD", "command") == {m.value: m.name for m in BenchCommand}
    assert choices("FAULT_CMD", "kind") == {m.value: m.name for m in FaultKind}
    for node in NodeId:
        assert choices(f"HEARTBEAT_{node.name}", "state") == {m.value: m.name for m in NodeState}
    state = pytest.importorskip("controller.statemachine").State
    assert choices("CONTROLLER_STATUS", "state") == {m.value: m.name for m in state}


def test_dbc_scales_and_ranges() -> None:
    coil = DB.get_message_by_name("COIL_CMD")
    assert [s.name for s in coil.signals][2:] == [f"current_{k:02d}" for k in range(20)]
    for msg, prefix, lsb, hi in (("COIL_CMD", "current_", CURRENT_LSB_A, 16.38375),
                                 ("COIL_STATUS_LEFT", "current_", CURRENT_LSB_A, 16.38375),
                                 ("GAP_RIGHT", "gap_", GAP_LSB_M, 0.1048575)):
        for s in DB.get_message_by_name(msg).signals:
            if s.name.startswith(prefix):
                assert (s.scale, s.offset, s.minimum, s.maximum) == (lsb, 0, 0, hi)
    x = DB.get_message_by_name("POSITION").get_signal_by_name("x")
    assert (x.scale, x.length, x.is_signed) == (X_LSB_M, 32, True)
    gap = DB.get_message_by_name("GAP_LEFT")
    assert [(s.name, s.start, s.length) for s in gap.signals][:4] == [
        ("counter", 0, 16), ("valid_mask", 16, 10), ("fault", 26, 6), ("gap_0", 32, 20)]


# ------------------------------------------------------------------------------------------------------------
# round trips and agreement with cantools


@pytest.mark.parametrize("codec", [FAST, REFERENCE], ids=["fast", "cantools"])
@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(value=frames())
def test_round_trip_is_exact_on_the_grid(codec: TrayCodec, value: Frame) -> None:
    msg = codec.encode(value)
    name, _ = expected_signals(value)
    assert msg.arbitration_id == IDS[name] and not msg.is_extended_id
    assert msg.is_fd == (name in FD_FRAMES) and msg.bitrate_switch == msg.is_fd
    assert msg.dlc == len(msg.data) == LENGTHS[name]
    back = codec.decode(msg)
    assert back == value
    assert bits(back) == bits(value)      # bitwise float equality, not just ==


@settings(max_examples=400, deadline=None)
@given(value=frames(q=False))
def test_fast_path_bytes_equal_cantools_encode(value: Frame) -> None:
    """Unquantised values: the fast path rounds exactly as cantools does, for every frame."""
    name, signals = expected_signals(value)
    reference = DB.get_message_by_name(name).encode(signals, scaling=True, strict=True)
    assert bytes(FAST.encode(value).data) == reference
    assert bytes(REFERENCE.encode(value).data) == reference
    decoded = FAST.decode(FAST.encode(value))
    assert bits(decoded) == bits(REFERENCE.decode(REFERENCE.encode(value)))


@settings(max_examples=300, deadline=None)
@given(value=frames())
def test_cantools_decodes_our_bytes_to_the_same_signals(value: Frame) -> None:
    msg = FAST.encode(value)
    name, signals = expected_signals(value)
    decoded = DB.decode_message(msg.arbitration_id, bytes(msg.data), decode_choices=False)
    assert isinstance(decoded, dict)
    assert DB.get_message_by_frame_id(msg.arbitration_id).name == name
    assert decoded == signals


@settings(max_examples=300, deadline=None)
@given(data=st.binary(min_size=48, max_size=48), frame_id=st.sampled_from(sorted(FAST_PATH_FRAMES)))
def test_fast_path_decode_equals_cantools_for_any_bytes(data: bytes, frame_id: str) -> None:
    layout_len = LENGTHS[frame_id]
    payload = data[:layout_len]
    fast, ref = FAST.decode_data(IDS[frame_id], payload), REFERENCE.decode_data(IDS[frame_id], payload)
    assert bits(fast) == bits(ref)
    # re-encoding what was decoded gives the bytes back, except bits the DBC leaves unused (and invalid gaps)
    if not isinstance(fast, GapSample):
        message = DB.get_message_by_name(frame_id)
        ones = {s.name: -1 if s.is_signed else (1 << s.length) - 1 for s in message.signals}
        used = message.encode(ones, scaling=False, strict=False)
        again = message.encode(expected_signals(fast)[1])
        assert bytes(a & m for a, m in zip(payload, used, strict=True)) == again


def test_quantize_matches_the_decoder() -> None:
    for lsb, values in ((GAP_LSB_M, [0.005, 0.0049999999, 1e-7 / 3, 0.1048575]),
                        (CURRENT_LSB_A, [3.0, 5.5, 0.1, 16.38375, 0.000125, 0.000375]),
                        (X_LSB_M, [0.1, -0.25, 3.09e-3, -2147.483648])):
        for v in values:
            q = quantize(v, lsb)
            assert q == round(v / lsb) * lsb
            assert abs(q - v) <= lsb / 2 * (1 + 1e-9)
            assert quantize(q, lsb) == q
    # the float the decoder returns is quantize()'s, bit for bit, including values that are not k * lsb exactly
    gaps = tuple(quantize(0.005 + k * 1.234567e-7, GAP_LSB_M) for k in range(10))
    sample = FAST.decode(FAST.encode(GapSample(Side.LEFT, 1, gaps)))
    assert isinstance(sample, GapSample) and bits(sample.gaps_m) == bits(gaps)
    assert 0.3 != 3 * 0.1 and quantize(0.3, 0.1) == 3 * 0.1   # quantize is raw * lsb, not the decimal


def test_the_nodes_quantize_is_the_same_float() -> None:
    """drivers/nodes.py quantises with numpy before building frames; it must land on the codec's grid."""
    nodes = pytest.importorskip("drivers.nodes")
    values = [0.005 + k * 1.2345678e-7 for k in range(200)] + [3.0001, 0.1048575, 16.38375, -0.25]
    for lsb in (GAP_LSB_M, CURRENT_LSB_A, X_LSB_M):
        for v in values:
            assert struct.pack("<d", float(nodes.quantize(v, lsb))) == struct.pack("<d", quantize(v, lsb))


def test_counters_wrap_and_gaps_none_is_invalid() -> None:
    assert FAST.decode(FAST.encode(Sync(counter=65536 + 5, period_us=1000))) == Sync(5, 1000)
    assert FAST.decode(FAST.encode(CoilCommand(-1, (0.0,) * 20))) == CoilCommand(65535, (0.0,) * 20)
    hb = REFERENCE.decode(REFERENCE.encode(Heartbeat(NodeId.GAP_LEFT, NodeState.OPERATIONAL, 3, 256 + 7)))
    assert hb == Heartbeat(NodeId.GAP_LEFT, NodeState.OPERATIONAL, 3, 7)
    grid = [quantize(g, GAP_LSB_M) for g in (0.0, 0.005, 0.1048575, 1e-7)]
    gaps = (None, grid[0], grid[1], None, None, grid[2], None, None, None, grid[3])
    msg = FAST.encode(GapSample(Side.RIGHT, 70000, gaps, SensorFault.SENSOR_LOST))
    assert msg.arbitration_id == 0x111
    signals = DB.decode_message(0x111, bytes(msg.data))
    assert isinstance(signals, dict)
    assert signals["valid_mask"] == 0b10_0010_0110
    assert signals["gap_0"] == 0 and signals["gap_1"] == 0
    assert FAST.decode(msg) == GapSample(Side.RIGHT, 70000 % 65536, gaps, SensorFault.SENSOR_LOST)
    # a raw value under a clear valid bit is ignored
    data = bytearray(msg.data)
    data[4] = 0xFF
    decoded = FAST.decode_data(0x111, data)
    assert isinstance(decoded, GapSample) and decoded.gaps_m[0] is None


def test_decoded_types() -> None:
    status = FAST.decode(FAST.encode(CoilStatus(Side.RIGHT, (1.0,) * 10, CoilFault.TRIPPED | CoilFault.STUCK, 9)))
    assert isinstance(status, CoilStatus) and status.side is Side.RIGHT
    assert status.fault == CoilFault.TRIPPED | CoilFault.STUCK and isinstance(status.fault, CoilFault)
    req = FAST.decode(FAST.encode(BenchRequest(BenchCommand.RUN_UNTIL, 2**32 - 1, 255)))
    assert isinstance(req, BenchRequest) and req.command is BenchCommand.RUN_UNTIL
    pos = FAST.decode(FAST.encode(PositionSample(3, -0.5, moving=True, valid=False)))
    assert pos == PositionSample(3, -0.5, True, False) and isinstance(pos, PositionSample)
    assert pos.moving is True and type(pos.counter) is int
    hb = FAST.decode(FAST.encode(Heartbeat(NodeId.LOAD_ACTUATOR, NodeState.FAULT, 0xBEEF, 1)))
    assert isinstance(hb, Heartbeat) and hb.node is NodeId.LOAD_ACTUATOR and hb.state is NodeState.FAULT
    assert FAST.encode(Heartbeat(NodeId.LOAD_ACTUATOR, NodeState.FAULT, 0, 1)).arbitration_id == 0x707
    assert default_codec() is default_codec()
    assert FAST.message_name(0x308) == "CONTROLLER_STATUS"


# ------------------------------------------------------------------------------------------------------------
# errors


def test_error_hierarchy() -> None:
    for cls in (UnknownFrameError, FrameLengthError, FrameValueError):
        assert issubclass(cls, FrameError)
    assert issubclass(FrameError, ValueError)


@pytest.mark.parametrize("codec", [FAST, REFERENCE], ids=["fast", "cantools"])
def test_unknown_and_length_errors(codec: TrayCodec) -> None:
    with pytest.raises(UnknownFrameError) as e:
        codec.decode(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\0"))
    text = str(e.value)
    assert "0x123" in text and "0x010 SYNC" in text and "0x100 COIL_CMD" in text and "0x707" in text
    with pytest.raises(UnknownFrameError, match="extended id 0x00000100"):
        codec.decode(can.Message(arbitration_id=0x100, is_extended_id=True, data=bytes(48)))
    with pytest.raises(FrameLengthError) as length_error:
        codec.decode(can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes(8)))
    text = str(length_error.value)
    assert "COIL_CMD" in text and "expected 48" in text and "got 8" in text
    with pytest.raises(FrameLengthError, match=r"SYNC \(0x010\): expected 4 data bytes, got 5"):
        codec.decode_data(0x010, bytes(5))
    with pytest.raises(FrameError):
        codec.decode(can.Message(arbitration_id=0x010, is_extended_id=False, is_remote_frame=True, dlc=4))


@pytest.mark.parametrize("codec", [FAST, REFERENCE], ids=["fast", "cantools"])
def test_value_errors(codec: TrayCodec) -> None:
    currents = [1.0] * 20
    currents[3] = 17.0
    with pytest.raises(FrameValueError) as e:
        codec.encode(CoilCommand(1, tuple(currents)))
    text = str(e.value)
    assert "COIL_CMD" in text and "current_03" in text and "17.0" in text and "[0, 16.38375] A" in text
    currents[3] = -0.001
    with pytest.raises(FrameValueError, match=r"current_03 = -0\.001 A is outside"):
        codec.encode(CoilCommand(1, tuple(currents)))
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(FrameValueError, match=r"POSITION \(0x120\): signal x = .* not a finite number"):
            codec.encode(PositionSample(1, bad))
    with pytest.raises(FrameValueError, match=r"GAP_LEFT.*gap_2 = nan"):
        codec.encode(GapSample(Side.LEFT, 1, (0.005, None, math.nan, *(None,) * 7)))
    with pytest.raises(FrameValueError, match=r"gap_0 = 0\.2 m is outside its allowed range"):
        codec.encode(GapSample(Side.LEFT, 1, (0.2, *(None,) * 9)))
    with pytest.raises(FrameValueError, match=r"COIL_CMD.*expected 20 currents, got 19"):
        codec.encode(CoilCommand(1, (1.0,) * 19))
    with pytest.raises(FrameValueError, match=r"GAP_RIGHT.*expected 10 gaps, got 11"):
        codec.encode(GapSample(Side.RIGHT, 1, (None,) * 11))
    with pytest.raises(FrameValueError, match=r"COIL_STATUS_LEFT.*expected 10 currents, got 20"):
        codec.encode(CoilStatus(Side.LEFT, (1.0,) * 20, CoilFault.NONE, 0))
    with pytest.raises(FrameValueError, match=r"HEARTBEAT_CONTROLLER \(0x701\): signal fault_bits = 65536"):
        codec.encode(Heartbeat(NodeId.CONTROLLER, NodeState.BOOT, 65536, 0))
    with pytest.raises(FrameValueError, match="deadline_misses = 70000 is outside its allowed range"):
        codec.encode(ControllerStatus(0, 0, 0, 0, 70000))
    with pytest.raises(FrameValueError, match=r"LOAD_CMD.*signal x = 4.0 m .*\[-3.2768, 3.2767\] m"):
        codec.encode(LoadCommand(10.0, 4.0, 0.0))
    # cantools' own tolerance at the limits: a millionth of an LSB
    codec.encode(LoadCommand(65.535 + 1e-10, 3.2767, -3.2768))
    with pytest.raises(TypeError):
        codec.encode("SYNC")  # type: ignore[arg-type]


@pytest.mark.parametrize("codec", [FAST, REFERENCE], ids=["fast", "cantools"])
def test_unknown_enum_values_on_decode(codec: TrayCodec) -> None:
    with pytest.raises(FrameValueError, match=r"BENCH_CMD \(0x300\): signal command = 200 is not a BenchCommand"):
        codec.decode_data(0x300, bytes([200, 0, 0, 0, 0, 0, 0, 0]))
    with pytest.raises(FrameValueError, match="state = 9 is not a NodeState"):
        codec.decode_data(0x704, bytes([9, 0, 0, 0]))


KNOWN_IDS = sorted(IDS.values())


@pytest.mark.parametrize("codec", [FAST, REFERENCE], ids=["fast", "cantools"])
@settings(max_examples=500, deadline=None)
@given(frame_id=st.sampled_from(KNOWN_IDS), data=st.binary(max_size=64), extended=st.booleans(),
       fd=st.booleans())
def test_arbitrary_bytes_raise_only_frame_errors(codec: TrayCodec, frame_id: int, data: bytes,
                                                 extended: bool, fd: bool) -> None:
    msg = can.Message(arbitration_id=frame_id, is_extended_id=extended, data=data, is_fd=fd)
    with contextlib.suppress(FrameError):
        codec.decode(msg)


@pytest.mark.parametrize("codec", [FAST, REFERENCE], ids=["fast", "cantools"])
@settings(max_examples=500, deadline=None)
@given(name=st.sampled_from(sorted(IDS)), data=st.data())
def test_arbitrary_bytes_of_the_right_length_decode(codec: TrayCodec, name: str, data: st.DataObject) -> None:
    payload = data.draw(st.binary(min_size=LENGTHS[name], max_size=LENGTHS[name]))
    try:
        value = codec.decode_data(IDS[name], payload)
    except FrameValueError:   # only an unknown enumeration value is refused
        assert name in ("BENCH_CMD", "FAULT_CMD") or name.startswith("HEARTBEAT_")
        return
    assert type(codec.decode(codec.encode(value))) is type(value)
    wrong = data.draw(st.binary(max_size=64).filter(lambda b: len(b) != LENGTHS[name]))
    with pytest.raises(FrameLengthError):
        codec.decode_data(IDS[name], wrong)


@settings(max_examples=200, deadline=None)
@given(frame_id=st.integers(0, 0x7FF).filter(lambda i: i not in IDS.values()), data=st.binary(max_size=64))
def test_unknown_ids(frame_id: int, data: bytes) -> None:
    with pytest.raises(UnknownFrameError, match=f"0x{frame_id:03X}"):
        FAST.decode_data(frame_id, data)


# ------------------------------------------------------------------------------------------------------------
# `cantools decode` on a candump log


def one_of_each() -> list[Frame]:
    return [
        Sync(7, 1000),
        CoilCommand(7, tuple(quantize(0.25 * k, CURRENT_LSB_A) for k in range(20))),
        GapSample(Side.LEFT, 7, (0.005, None, *(0.0051,) * 8), SensorFault.NONE),
        GapSample(Side.RIGHT, 7, (None,) * 10, SensorFault.SENSOR_LOST),
        PositionSample(7, 0.123456, moving=True),
        CoilStatus(Side.LEFT, (3.0,) * 10, CoilFault.NONE, 6),
        CoilStatus(Side.RIGHT, (3.0,) * 10, CoilFault.WATCHDOG, 6),
        BenchRequest(BenchCommand.LEVITATE, 0, 1),
        ControllerStatus(2, 0, 7, 1, 0),
        DriveCommand(0.5, 6.43, 3090),
        LoadCommand(10.0, 0.25, 0.25),
        FaultInjection(FaultKind.SENSOR_LOST, 12),
        *(Heartbeat(node, NodeState.OPERATIONAL, 0, 1) for node in NodeId),
    ]


HAND_WRITTEN_LOG = """\
(1700000000.000000) can0 010#0100E803
(1700000000.000100) can0 010##10200E803
(1700000000.000200) can0 701#02000005
"""


def test_cantools_decode_reads_a_candump_log(tmp_path: Path) -> None:
    log = tmp_path / "candump.log"
    with can.CanutilsLogWriter(log, channel="vcan0") as writer:   # what `candump -L` writes
        for k, value in enumerate(one_of_each()):
            msg = FAST.encode(value)
            msg.timestamp = 1700000000.0 + 1e-4 * k
            writer.on_message_received(msg)
    text = log.read_text()
    assert "100##1" in text and "010##1" in text and "701#" in text
    text += HAND_WRITTEN_LOG
    log.write_text(text)
    out = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC_PATH)],
                         input=text, capture_output=True, text=True, cwd=REPO, check=True, timeout=120).stdout
    lines = out.splitlines()
    assert len(lines) == len(text.splitlines())
    names = [expected_signals(v)[0] for v in one_of_each()] + ["SYNC", "SYNC", "HEARTBEAT_CONTROLLER"]
    for line, name in zip(lines, names, strict=True):
        assert f":: {name}(" in line, line
    assert "COIL_CMD(counter: 7, enable: 1, current_00: 0.0 A, current_01: 0.25 A" in out
    assert "POSITION(counter: 7, x: 0.123456 m, moving: 1, valid: 1)" in out
    assert "BENCH_CMD(command: LEVITATE, request_id: 1, argument: 0)" in out
    assert "SYNC(counter: 1, period_us: 1000 us)" in lines[-3] and "SYNC(counter: 2," in lines[-2]
    assert "HEARTBEAT_CONTROLLER(state: OPERATIONAL, fault_bits: 0, sequence: 5)" in lines[-1]
