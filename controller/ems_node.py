"""The EMS controller as a CAN node: a typed sample in, a typed voltage command out (no bus, no clock)."""

from __future__ import annotations

import math

from controller.ems import EmsController, EmsOutput
from drivers.codec import quantize
from drivers.ems_codec import VOLTAGE_LSB_V, EmsSample, VoltageCommand

VOLTAGE_FRAME_LIMIT_V = 8388.0   # what EMS_VOLTAGE_CMD can carry (the driver clips to its supply)


class EmsControllerNode:
    """Adapts :class:`EmsController` to the frames of ``drivers/ems.dbc``; a missing sample is passed as None
    and the core holds its last measurement."""

    def __init__(self, controller: EmsController) -> None:
        self.controller = controller
        self.last_output: EmsOutput | None = None
        self.last_sample: EmsSample | None = None
        self.missing_samples = 0

    def step(self, counter: int, sample: EmsSample | None) -> VoltageCommand:
        if sample is None:
            self.missing_samples += 1
            gap, cur = math.nan, math.nan
        else:
            gap = sample.gap_m if sample.gap_valid else math.nan
            cur = sample.current_a if sample.current_valid else math.nan
        self.last_sample = sample
        out = self.controller.step(gap, cur)
        self.last_output = out
        v = out.voltage_v if math.isfinite(out.voltage_v) else 0.0
        v = min(VOLTAGE_FRAME_LIMIT_V, max(-VOLTAGE_FRAME_LIMIT_V, v))
        return VoltageCommand(counter=counter, voltage_v=quantize(v, VOLTAGE_LSB_V), enable=True)
