"""The EMS frames through ems.dbc (cantools): round trips, quantisation, errors."""

from __future__ import annotations

import math

import can
import cantools
import pytest

from drivers.codec import FrameLengthError, FrameValueError, UnknownFrameError, quantize
from drivers.ems_codec import (
    CURRENT_LSB_A,
    DBC_PATH,
    GAP_LSB_M,
    VOLTAGE_LSB_V,
    EmsBenchCommand,
    EmsBenchRequest,
    EmsCodec,
    EmsNode,
    EmsSample,
    EmsStatus,
    VoltageCommand,
)
from drivers.frames import NodeState, Sync


@pytest.mark.parametrize("frame", [
    Sync(counter=65535, period_us=1000),
    EmsSample(counter=7, gap_m=quantize(0.0290256, GAP_LSB_M), current_a=quantize(5.0123, CURRENT_LSB_A)),
    EmsSample(counter=8, gap_m=quantize(0.1048, GAP_LSB_M), current_a=quantize(-0.004, CURRENT_LSB_A)),
    VoltageCommand(counter=12, voltage_v=quantize(-123.4567, VOLTAGE_LSB_V), enable=True),
    VoltageCommand(counter=0, voltage_v=quantize(8000.0, VOLTAGE_LSB_V), enable=False),
    EmsBenchRequest(EmsBenchCommand.RUN_UNTIL, 123456),
    EmsBenchRequest(EmsBenchCommand.STOP, 0),
    EmsStatus(EmsNode.DRIVER, NodeState.OPERATIONAL, 6, 200, 99999),
    EmsStatus(EmsNode.CONTROLLER, NodeState.FAULT, 0, 1, 0),
])
def test_round_trip_bit_exact(frame: object) -> None:
    codec = EmsCodec()
    msg = codec.encode(frame)  # type: ignore[arg-type]
    assert codec.decode(msg) == frame
    # and cantools alone decodes every frame from the DBC file
    db = cantools.database.load_file(str(DBC_PATH))
    assert db.decode_message(msg.arbitration_id, msg.data)


def test_invalid_sample_decodes_as_nan() -> None:
    codec = EmsCodec()
    out = codec.decode(codec.encode(EmsSample(3, math.nan, 1.0, gap_valid=False)))
    assert isinstance(out, EmsSample) and math.isnan(out.gap_m) and out.current_a == 1.0


def test_errors() -> None:
    codec = EmsCodec()
    with pytest.raises(FrameValueError, match="EMS_VOLTAGE_CMD"):
        codec.encode(VoltageCommand(1, 1e5))
    with pytest.raises(FrameValueError, match="finite"):
        codec.encode(VoltageCommand(1, math.inf))
    with pytest.raises(UnknownFrameError):
        codec.decode(can.Message(arbitration_id=0x5FF, data=bytes(8), is_extended_id=False))
    with pytest.raises(FrameLengthError):
        codec.decode(can.Message(arbitration_id=0x120, data=bytes(4), is_extended_id=False))
