"""spring-settle's phase: step the set point by 10 mm and judge the settling (the toy rig's procedure)."""

from __future__ import annotations

from typing import Any

import numpy as np
import openhtf as htf
from openhtf.util import units

from bench.config import BenchConfig
from toy_rig.plug import ToyPlug

STEP_M = 0.010
RUN_S = 1.5


def duration_s(cfg: BenchConfig) -> float:
    """Bench time of a run [s]."""
    return RUN_S


def phases(cfg: BenchConfig) -> list[Any]:
    @htf.measures(
        htf.Measurement("final_x_mm").with_units(units.MILLIMETRE).in_range(9.5, 10.5)
        .doc("position of the mass at the end of the run"),
        htf.Measurement("overshoot_mm").with_units(units.MILLIMETRE).in_range(maximum=0.5)
        .doc("largest excursion beyond the set point"),
    )
    @htf.plug(bench=ToyPlug)
    def settle(test: Any, bench: ToyPlug) -> None:
        bench.mark("step")
        bench.step(STEP_M, RUN_S)
        bench.mark("end")
        x = np.array(bench.x)
        test.measurements.final_x_mm = float(x[-1]) * 1e3
        test.measurements.overshoot_mm = max(0.0, float(x.max()) - STEP_M) * 1e3

    return [settle]
