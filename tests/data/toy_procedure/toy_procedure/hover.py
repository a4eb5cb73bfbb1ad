"""hover-hold's phases: lift, hold, judge the hover gap and its drift, land (the bench's own landing phase)."""

from __future__ import annotations

from typing import Any

import numpy as np
import openhtf as htf
from openhtf.util import units

from bench.config import BenchConfig
from procedures import analysis
from procedures.common import check_schedule, make_land_phase
from procedures.plug import BenchPlug

DRIFT_LIMIT_UM = 2.0


def duration_s(cfg: BenchConfig) -> float:
    """Bench time of a run [s]: the lift ramp twice (up and down), the hold, 1.5 s of landing and margin."""
    return cfg.levitation.lift_s + 2 * cfg.controller.lift_duration_s + cfg.levitation.hold_s + 1.5


def phases(cfg: BenchConfig) -> list[Any]:
    lift_s, ramp_s, hold_s = cfg.levitation.lift_s, cfg.controller.lift_duration_s, cfg.levitation.hold_s
    check_schedule("hover-hold", [("levitation.lift_s", lift_s), ("end of hold", lift_s + ramp_s + hold_s)])

    @htf.measures(
        htf.Measurement("hover_gap_mm").with_units(units.MILLIMETRE).in_range(4.95, 5.05)
        .doc("mean true gap of the active magnets over the hold"),
        htf.Measurement("heave_drift_um").with_units(units.Unit("µm")).in_range(maximum=DRIFT_LIMIT_UM)
        .doc("|mean heave of the hold's second half - mean of its first half|"),
    )
    @htf.plug(bench=BenchPlug)
    def hold(test: Any, bench: BenchPlug) -> None:
        bench.run_until(lift_s)
        bench.levitate()
        start, end = lift_s + ramp_s, lift_s + ramp_s + hold_s
        bench.run_until(end)
        tr = bench.trace
        window = analysis.window(tr, start, end)
        gaps = np.where(tr.active[window], tr.gap[window], np.nan)
        test.measurements.hover_gap_mm = float(np.nanmean(gaps)) * 1e3
        z = tr.z[window]
        half = len(z) // 2
        test.measurements.heave_drift_um = abs(float(np.mean(z[half:]) - np.mean(z[:half]))) * 1e6

    return [hold, make_land_phase(cfg)]
