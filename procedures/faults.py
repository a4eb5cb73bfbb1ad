"""Loss tests (docs/physics.md, Scenarios: "Loss tests"): lift, hover, inject one fault, and measure how the bench ends.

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
  floor) with every current below 50 mA for the rest of the run. Bounded by the response
  (:func:`time_to_safe_limit_s`): controlled landing = grace and detection (<= 0.1 s) + the landing ramp
  (``controller.lift_duration_s``) + 0.2 s coil-off ramp + 0.7 s; watchdog landing = 10 ms timeout +
  ``tray.current_max_a`` at 400 A/s + the fall; a drop = the fall (~0.05 s) and the bounce (1 s at least).

For any configuration inside the declared ranges: the fault comes 1 s after the lift ramp ends
(:func:`fault_s`), the run observes the limit plus 0.5 s, the drop's speed limit includes the load
(:func:`drop_speed_limit_mm_s`), and a load the PD alone tilts beyond the instability trip at the hover is
refused (exit 2: ``procedures.travel.check_load``), since the run would end in the lift, not in the fault.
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
HOVER_BEFORE_FAULT_S = 1.0   # levitated this long before the fault (the lift ramp is controller.lift_duration_s)
CONTROLLED_LANDING_MM_S = 20.0
DROP_MARGIN = 1.25
PAD_TOLERANCE_M = 0.3e-3
SAFE_CURRENT_A = 0.05
COIL_OFF_RAMP_S = 0.2        # the controller's coil-off ramp after a landing
SAFE_MARGIN_CONTROLLED_S = 0.7
DROP_SETTLE_S = 0.58         # a drop: the fall (~0.05 s) and the bounce on the pads, with margin
DETECTION_LIMIT_S = 0.1


def fault_s(cfg: BenchConfig) -> float:
    """The fault's time: the lift at LIFT_S, its ramp, then HOVER_BEFORE_FAULT_S of hover (3 s by default)."""
    return LIFT_S + cfg.controller.lift_duration_s + HOVER_BEFORE_FAULT_S


def time_to_safe_limit_s(cfg: BenchConfig, controlled: bool) -> float:
    """Controlled landing: detection (<= 0.1 s) + the landing ramp (``controller.lift_duration_s``) + the
    coil-off ramp + 0.7 s (2.5 s by default); a drop or a watchdog landing: the watchdog's timeout and its
    ramp of ``tray.current_max_a`` to zero, plus the fall and the bounce (1.0 s by default)."""
    if controlled:
        return round(DETECTION_LIMIT_S + cfg.controller.lift_duration_s + COIL_OFF_RAMP_S + SAFE_MARGIN_CONTROLLED_S,
                     3)
    from drivers.nodes import CoilDriverParams
    node = CoilDriverParams()
    ramp = cfg.tray.current_max_a / node.watchdog_ramp_a_per_s
    return round(max(1.0, node.watchdog_timeout_s + ramp + DROP_SETTLE_S), 3)


def observe_s(cfg: BenchConfig, controlled: bool) -> float:
    """How long the run goes on after the fault: the time-to-safe limit plus 0.5 s (3.0 / 1.5 s by default)."""
    return time_to_safe_limit_s(cfg, controlled) + 0.5


def drop_speed_limit_mm_s(cfg: BenchConfig) -> float:
    """An edge drop from the hover gap (the plate pivoting on one of its edges), plus 25 %: the pads' rating.

    A rigid plate of mass M (uniform, span D across the pivot) with the point load m at rho D from the
    pivot edge, released from the hover gap h at the far edge: energy g h (M / 2 + m rho) = omega^2 D^2
    (M / 3 + m rho^2) / 2, so the far edge lands at v^2 = g h (M + 2 m rho) / (M / 3 + m rho^2): 3 g h
    without a load (384 mm/s at h = 5 mm), more with a load near the pivot (a heavy load there swings the
    light far edge: 30 kg at rho = 0.29 on the 60 kg tray, +7 %), never less than the level drop 2 g h. The
    largest over the four edges."""
    plant = plant_params(cfg)
    h = plant.gap_landed_m - plant.gap_nom_m
    big_m, m = plant.mass_kg, cfg.load.mass_kg
    worst = 3.0
    for span, pos in ((plant.width_m, cfg.load.y_m), (plant.length_m, cfg.load.x_m)):
        for rho in (0.5 + pos / span, 0.5 - pos / span):
            worst = max(worst, (big_m + 2 * m * rho) / (big_m / 3 + m * rho**2))
    return round(math.sqrt(worst * 9.81 * h) * 1e3 * DROP_MARGIN, 1)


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
    from procedures import travel
    travel.check_load(cfg, travel.hover_plan(cfg))
    speed_limit = CONTROLLED_LANDING_MM_S if controlled else drop_speed_limit_mm_s(cfg)
    safe_limit = time_to_safe_limit_s(cfg, controlled)
    t_fault = fault_s(cfg)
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
        bench.run_until(t_fault)
        bench.mark(f"fault: {name}")
        detection = inject(bench)
        bench.run_until(t_fault + observe_s(cfg, controlled))
        tr = bench.trace
        for key, value in response_figures(tr, cfg, t_fault).items():
            setattr(test.measurements, key, value)
        test.measurements.record_complete = bench.record_complete()
        test.measurements.cause = bench.fault_reason or "none recorded"
        if needs_processes:
            test.measurements.detection_s = detection if detection is not None else math.inf

    return [fault_response]


def duration_s(cfg: BenchConfig) -> float:
    return fault_s(cfg) + observe_s(cfg, True) + 0.5
