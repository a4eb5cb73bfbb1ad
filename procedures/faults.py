"""Loss tests (SPEC S2 "Loss tests"): lift, hover, inject one fault, and measure how the bench ends.

Every fault procedure injects its fault after the lift and records, from the truth of the run:
* ``landing_speed_mm_s``: the largest downward speed of any of the four pad corners within 0.5 mm above
  the floor, after the fault. Limits from the physics: a *controlled* landing (the loop still holds, the
  gap reference ramps down) touches down at a few mm/s and is held to the 20 mm/s of every procedure's
  landing; a *drop* (control lost: coils off, or the drivers' watchdog ramp) lets the tray fall the
  5 mm from the hover gap: level, at sqrt(2 g h) = 313 mm/s; but a drop that starts on one side (a
  tripped driver, the last magnets still pulling the other side) pivots the plate about its other edge,
  and an edge of a uniform plate pivoting on the opposite edge lands at sqrt(3 g h) = 384 mm/s. The pads
  are rated for that edge drop plus 25 % for the push of the side still energised: 480 mm/s.
* ``peak_current_a``: the largest true coil current after the fault, at most the driver limit.
* ``min_gap_mm``: no magnet contact (>= 1 mm) over the run.
* ``time_to_safe_s``: from the fault to the tray resting on its pads (every corner within 0.3 mm of the
  floor) with every current below 50 mA for the rest of the run. Bounded by the response: controlled
  landing = grace and detection (<= 0.1 s) + the 1.5 s ramp + 0.2 s coil-off ramp; watchdog landing =
  20 ms timeout + 8 A at 20 A/s (0.4 s) + the fall; a drop = the fall (~0.05 s) and the bounce.
* ``record_complete``: every period of the run is in the record (MIL: the trace; CAN levels: the rows
  files of both processes, readable) and the fault is in the events.
* ``cause``: what the record says happened (the controller's latched fault or the process death).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import openhtf as htf
from openhtf.util import units

from bench.config import BenchConfig
from bench.params import plant_params
from bench.trace import Trace
from procedures.common import MIN_SAFE_GAP_MM, ProcedureError, corner_heights, pad_floor_z, touchdown_speed
from procedures.plug import BenchPlug

LIFT_S = 0.5
FAULT_S = 3.0
OBSERVE_S = 3.0          # a controlled landing: grace + 1.5 s ramp + 0.2 s coil-off ramp, with margin
OBSERVE_DROP_S = 1.5     # a drop or a watchdog landing: well under 1 s
CONTROLLED_LANDING_MM_S = 20.0
DROP_MARGIN = 1.25
PAD_TOLERANCE_M = 0.3e-3
SAFE_CURRENT_A = 0.05
TIME_TO_SAFE_CONTROLLED_S = 2.5
TIME_TO_SAFE_DROP_S = 1.0
DETECTION_LIMIT_S = 0.1


def drop_speed_limit_mm_s(cfg: BenchConfig) -> float:
    """An edge drop from the hover gap (the plate pivoting on its other edge), plus 25 %: the pads' rating."""
    plant = plant_params(cfg)
    return round(math.sqrt(3 * 9.81 * (plant.gap_landed_m - plant.gap_nom_m)) * 1e3 * DROP_MARGIN, 1)


class Contains:
    """A validator for string measurements: the value contains one of the phrases."""

    def __init__(self, *phrases: str) -> None:
        self.phrases = phrases

    def __call__(self, value: Any) -> bool:
        return isinstance(value, str) and any(p in value for p in self.phrases)

    def __str__(self) -> str:
        return "contains " + " or ".join(repr(p) for p in self.phrases)


def response_figures(tr: Trace, cfg: BenchConfig, t_fault: float) -> dict[str, float]:
    """Landing speed, peak current, min gap and time to safe state after ``t_fault`` (pure)."""
    z_floor = pad_floor_z(cfg)
    corners = corner_heights(tr, cfg)
    after = tr.t >= t_fault - 1e-9
    speed = touchdown_speed(tr, cfg, after) * 1e3
    currents = np.nan_to_num(tr.current, nan=0.0)
    safe = (np.all(np.abs(corners - z_floor) < PAD_TOLERANCE_M, axis=1)
            & (np.max(currents, axis=1) < SAFE_CURRENT_A))
    # first index from which every later period is safe
    unsafe_after = np.flatnonzero(after & ~safe)
    first_safe = (unsafe_after[-1] + 1) if unsafe_after.size else int(np.argmax(after))
    t_safe = float(tr.t[first_safe] - t_fault) if first_safe < tr.length and safe[first_safe:].all() else math.inf
    return {"landing_speed_mm_s": speed, "peak_current_a": float(np.nanmax(tr.current[after])),
            "min_gap_mm": float(np.nanmin(tr.gap)) * 1e3, "time_to_safe_s": t_safe}


def make_fault_phases(cfg: BenchConfig, *, name: str, controlled: bool, cause: tuple[str, ...],
                      inject: Callable[[BenchPlug], float | None], needs_processes: bool = False) -> list[Any]:
    """Lift, hover, ``inject`` at FAULT_S (returns the detection time of a provoked death, or None),
    observe, judge. ``controlled``: the fault must end in a ramp landing, else a drop is allowed."""
    if needs_processes and cfg.level == "mil":
        raise ProcedureError(f"{name} kills a bench process, so it needs level 'sil' (got 'mil')")
    speed_limit = CONTROLLED_LANDING_MM_S if controlled else drop_speed_limit_mm_s(cfg)
    safe_limit = TIME_TO_SAFE_CONTROLLED_S if controlled else TIME_TO_SAFE_DROP_S
    extra = [htf.Measurement("detection_s").with_units(units.SECOND).in_range(maximum=DETECTION_LIMIT_S)
             .doc("from the kill to the supervisor noticing the death")] if needs_processes else []

    @htf.measures(
        htf.Measurement("landing_speed_mm_s").with_units(units.Unit("mm/s")).in_range(maximum=speed_limit)
        .doc("largest downward speed of a pad corner within 0.5 mm above the floor, after the fault"),
        htf.Measurement("peak_current_a").with_units(units.AMPERE).in_range(maximum=cfg.tray.current_max_a)
        .doc("largest true coil current after the fault"),
        htf.Measurement("min_gap_mm").with_units(units.MILLIMETRE).in_range(minimum=MIN_SAFE_GAP_MM)
        .doc("smallest true gap over the run (no magnet contact)"),
        htf.Measurement("time_to_safe_s").with_units(units.SECOND).in_range(maximum=safe_limit)
        .doc("fault to tray on its pads with every current below 50 mA"),
        htf.Measurement("record_complete").equals(True)
        .doc("every period of the run readable in the record, the fault in the events"),
        htf.Measurement("cause").with_validator(Contains(*cause)).doc("what the record says happened"),
        *extra,
    )
    @htf.plug(bench=BenchPlug)
    def fault_response(test: Any, bench: BenchPlug) -> None:
        bench.run_until(LIFT_S)
        bench.mark("lift")
        bench.levitate()
        bench.run_until(FAULT_S)
        bench.mark(f"fault: {name}")
        detection = inject(bench)
        bench.run_until(FAULT_S + (OBSERVE_S if controlled else OBSERVE_DROP_S))
        tr = bench.trace
        for key, value in response_figures(tr, cfg, FAULT_S).items():
            setattr(test.measurements, key, value)
        test.measurements.record_complete = bench.record_complete()
        test.measurements.cause = bench.fault_reason or "none recorded"
        if needs_processes:
            test.measurements.detection_s = detection if detection is not None else math.inf

    return [fault_response]


def duration_s(cfg: BenchConfig) -> float:
    return FAULT_S + OBSERVE_S + 0.5
