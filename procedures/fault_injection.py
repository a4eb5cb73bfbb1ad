"""fault-injection: one fault of any kind, on any channel, at any time of a bench state; the safety
invariants judged from the truth of the run. Made for fault campaigns (``campaigns/``): every parameter is a
configuration key (``[fault]``, ``[load]``, ``[travel]``), so a campaign varies them.

Schedule (bench time): lift at 0.5 s, levitated after the lift ramp (``controller.lift_duration_s``); then,
by ``fault.state``:

* ``hover``: the fault comes ``fault.at_s`` after the ramp ends;
* ``travel``: a move of ``travel.distance_m`` over ``travel.duration_s`` starts 0.5 s after the ramp, the
  fault comes ``fault.at_s`` into it (``fault.at_s`` < ``travel.duration_s``);
* ``landing``: the landing ramp starts 0.5 s after the lift ramp, the fault comes ``fault.at_s`` into it
  (``fault.at_s`` < ``controller.lift_duration_s``).

The fault is cleared after ``fault.hold_s`` (0: never), observed for ``fault.observe_s`` (and at least until
a move has ended), then a tray that is still up is landed. ``fault.channel`` is taken modulo the kind's
channel count (20 sensors, 2 coil driver sides, 4 sample-frame channels), so a campaign may draw one
channel for every kind; ``fault.value`` must be in the kind's range where it takes one
(``bench.command_plane.FAULT_VALUES``) and is ignored otherwise.

Measurements (limits from the physics, as ``procedures/faults.py`` states them):

* ``response``: ``held`` (still levitating or travelling at the end of the observation), ``landed`` (a
  controlled landing, no coil cut) or ``dropped`` (the controller cut the coils: FAULT), from the
  controller's state in the trace after the fault; ``cause``: the controller's latched reason. Recorded,
  not limited: whether a response is the right one for a fault is the campaign's ``[expect]``.
* ``min_gap_mm`` >= 1 (no magnet contact, the whole run); ``peak_current_a`` <= the driver limit (true
  currents after the fault);
* ``landing_speed_mm_s``: the fastest pad corner's touch-down after the fault, within the pads' rating for
  an edge drop (``faults.drop_speed_limit_mm_s``, 480 mm/s with the defaults); ``landing_speed_ok``:
  within the controlled landing's 20 mm/s unless the response is a drop (where only the rating applies);
* ``landed``: on the pads with every coil below 50 mA at the end; ``record_complete``: every period in the
  record and the injection in the events.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import openhtf as htf
from openhtf.util import units

from bench.config import BenchConfig
from controller.statemachine import LEVITATED, State
from procedures import faults
from procedures.common import (
    CONTROLLED_LANDING_SPEED_MM_S,
    LANDED_TOLERANCE_M,
    MIN_SAFE_GAP_MM,
    ProcedureError,
    pad_floor_z,
    touchdown_speed,
)
from procedures.plug import BenchPlug

NAME = "fault-injection"
LIFT_S = 0.5
LEAD_S = 0.5          # travel, landing: the move or the landing starts this long after the lift ramp
SAFE_CURRENT_A = 0.05
CHANNELS = {"sensor": 20, "coil": 2, "frame": 4}


def channel_count(kind: str) -> int:
    """How many channels a fault kind addresses (1: it takes none)."""
    from bench.command_plane import FRAME_FAULT_KINDS, SENSOR_FAULT_KINDS

    if kind in SENSOR_FAULT_KINDS:
        return CHANNELS["sensor"]
    if kind in ("coil-trip", "coil-stuck"):
        return CHANNELS["coil"]
    if kind in FRAME_FAULT_KINDS:
        return CHANNELS["frame"]
    return 1


def schedule(cfg: BenchConfig) -> dict[str, float]:
    """Bench times [s] of the run: levitated, state start, fault, clear (inf: never), observation end."""
    ramp = cfg.controller.lift_duration_s
    fc = cfg.fault
    levitated = LIFT_S + ramp
    start = levitated if fc.state == "hover" else levitated + LEAD_S
    fault = start + fc.at_s
    clear = fault + fc.hold_s if fc.hold_s > 0 else float("inf")
    end = fault + fc.observe_s
    if fc.state == "travel":
        end = max(end, start + cfg.travel.duration_s + 0.5)
    if clear != float("inf"):
        end = max(end, clear + 0.2)
    return {"levitated": levitated, "start": start, "fault": fault, "clear": clear, "end": end}


def duration_s(cfg: BenchConfig) -> float:
    return schedule(cfg)["end"] + cfg.controller.lift_duration_s + 1.5


def _check(cfg: BenchConfig) -> None:
    from bench.command_plane import FAULT_VALUES

    fc = cfg.fault
    if fc.state == "travel" and not fc.at_s < cfg.travel.duration_s:
        raise ProcedureError(f"{NAME}: fault.at_s = {fc.at_s} s must fall inside the move "
                             f"(< travel.duration_s = {cfg.travel.duration_s} s) for fault.state = 'travel'")
    if fc.state == "landing" and not fc.at_s < cfg.controller.lift_duration_s:
        raise ProcedureError(f"{NAME}: fault.at_s = {fc.at_s} s must fall inside the landing ramp "
                             f"(< controller.lift_duration_s = {cfg.controller.lift_duration_s} s) for "
                             f"fault.state = 'landing'")
    limits = FAULT_VALUES.get(fc.kind)
    if limits is not None and not limits[0] <= fc.value <= limits[1]:
        raise ProcedureError(f"{NAME}: fault.value = {fc.value} for {fc.kind}: expected an integer in "
                             f"[{limits[0]}, {limits[1]}] {limits[2]}")


def _response(tr: Any, after: np.ndarray, end_state: State) -> str:
    states = tr.state[after]
    if np.any(states == int(State.FAULT)):
        return "dropped"
    if end_state in (State.LEVITATING, State.TRAVELLING):
        return "held"
    return "landed"


def phases(cfg: BenchConfig) -> list[Any]:
    from bench.command_plane import FAULT_VALUES

    _check(cfg)
    fc = cfg.fault
    times = schedule(cfg)
    channel = fc.channel % channel_count(fc.kind)
    value = fc.value if fc.kind in FAULT_VALUES else 0
    drop_limit = faults.drop_speed_limit_mm_s(cfg)

    @htf.measures(
        htf.Measurement("injected").doc("the fault as injected: kind, effective channel, value, times, state"),
        htf.Measurement("response").doc("held | landed (controlled) | dropped (coils cut), after the fault"),
        htf.Measurement("cause").doc("the controller's latched fault reason, or none"),
        htf.Measurement("min_gap_mm").with_units(units.MILLIMETRE).in_range(minimum=MIN_SAFE_GAP_MM)
        .doc("smallest true gap of any covered magnet over the run (no magnet contact)"),
        htf.Measurement("peak_current_a").with_units(units.AMPERE).in_range(maximum=cfg.tray.current_max_a)
        .doc("largest true coil current from the fault on"),
        htf.Measurement("landing_speed_mm_s").with_units(units.Unit("mm/s")).in_range(maximum=drop_limit)
        .doc("fastest pad corner within 0.5 mm above the floor from the fault on (the pads' edge-drop rating)"),
        htf.Measurement("landing_speed_ok").equals(True)
        .doc(f"landing_speed_mm_s <= {CONTROLLED_LANDING_SPEED_MM_S} mm/s unless the response is a drop"),
        htf.Measurement("landed").equals(True).doc("on the pads with every coil below 50 mA at the end"),
        htf.Measurement("record_complete").equals(True).doc("every period in the record, the injection in the events"),
    )
    @htf.plug(bench=BenchPlug)
    def fault_response(test: Any, bench: BenchPlug) -> None:
        bench.run_until(LIFT_S)
        bench.mark("lift")
        bench.levitate()
        bench.run_until(times["start"])
        if fc.state == "travel":
            bench.move(cfg.travel.distance_m, cfg.travel.duration_s, start_s=times["start"])
        elif fc.state == "landing":
            bench.land()
        bench.run_until(times["fault"])
        bench.mark(f"fault: {fc.kind} channel {channel} value {value} ({fc.state})")
        bench.inject(fc.kind, channel, value)
        if times["clear"] < times["end"]:
            bench.run_until(times["clear"])
            bench.inject("clear")
        bench.run_until(times["end"])
        end_state = bench.state
        if end_state in LEVITATED:
            bench.land()
            bench.run_until(bench.now + cfg.controller.lift_duration_s + 0.2 + 0.8)
        tr = bench.trace
        after = tr.t >= times["fault"] - 1e-9
        response = _response(tr, after & (tr.t <= times["end"] + 1e-9), end_state)
        speed = touchdown_speed(tr, cfg, after) * 1e3
        cleared = f", cleared at {times['clear']:.3f} s" if times["clear"] < times["end"] else ", not cleared"
        test.measurements.injected = (f"{fc.kind} channel {channel} value {value} at {times['fault']:.3f} s "
                                      f"({fc.state}){cleared}")
        test.measurements.response = response
        test.measurements.cause = bench.fault_reason or "none"
        test.measurements.min_gap_mm = float(np.nanmin(tr.gap)) * 1e3
        test.measurements.peak_current_a = float(np.nanmax(tr.current[after]))
        test.measurements.landing_speed_mm_s = speed
        test.measurements.landing_speed_ok = bool(response == "dropped" or speed <= CONTROLLED_LANDING_SPEED_MM_S)
        test.measurements.landed = bool(bench.state in (State.IDLE, State.FAULT)
                                        and abs(float(tr.z[-1]) - pad_floor_z(cfg)) < LANDED_TOLERANCE_M
                                        and float(np.nanmax(tr.current[-1])) < SAFE_CURRENT_A)
        test.measurements.record_complete = bench.record_complete()

    return [fault_response]
