"""Fault injection and the bench's responses at MIL (the same device models and fault-insertion unit as
the emulator process): the loss-test procedures, the per-fault responses, and a CI-sized soak."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bench.config import load_config
from bench.mil import MilBench
from bench.runner import run_procedure
from controller.statemachine import State
from drivers.frames import FaultInjection, FaultKind, FrameChannel, GapSample, Side
from drivers.nodes import FaultInsertion
from procedures import faults
from procedures.faults import drop_speed_limit_mm_s
from procedures.soak import soak_mil


def _values(out: Path) -> dict[str, object]:
    record = json.loads((out / "record.json").read_text())
    return {k: m["measured_value"] for ph in record["phases"] for k, m in ph["measurements"].items()}


@pytest.mark.parametrize(("name", "cause"), [("fault-sensor-loss", "valid gap sensors"),
                                             ("fault-coil-trip", "gap error"),
                                             ("fault-bus-silent", "valid gap sensors")])
def test_fault_procedures_pass_at_mil(tmp_path: Path, name: str, cause: str) -> None:
    res = run_procedure(name, tmp_path / name, overrides=["level=mil"], progress=False, figures=False)
    assert res.outcome == "PASS"
    v = _values(res.out_dir)
    assert cause in str(v["cause"]) and v["record_complete"] is True
    print(name, {k: v[k] for k in ("landing_speed_mm_s", "peak_current_a", "time_to_safe_s", "min_gap_mm")})


def test_crash_procedure_refuses_mil(tmp_path: Path) -> None:
    from procedures.common import ProcedureError

    with pytest.raises(ProcedureError, match="needs level 'sil'"):
        run_procedure("fault-controller-crash", tmp_path / "x", overrides=["level=mil"], progress=False)
    assert not (tmp_path / "x").exists()


def test_drop_limit_is_the_edge_drop_of_the_pads() -> None:
    cfg = load_config(overrides=["level=mil"])
    assert drop_speed_limit_mm_s(cfg) == pytest.approx(np.sqrt(3 * 9.81 * 5e-3) * 1e3 * 1.25, abs=0.1)


def test_drop_limit_includes_the_load() -> None:
    """Without a load the uniform plate's edge drop (3 g h); a load near a pivot edge swings the far edge
    faster (30 kg at rho = 0.29 of the 1 m tray from the right edge: +7 % on the 60 kg tray, the most over
    rho); a load at an edge pivots as the unloaded plate about that edge (still 3 g h); never below."""
    def limit(*sets: str) -> float:
        return drop_speed_limit_mm_s(load_config(overrides=["level=mil", *sets]))

    unloaded = limit()
    near = limit("load.mass_kg=30", "load.x_m=0", "load.y_m=-0.21")
    assert near == pytest.approx(unloaded * np.sqrt((1 + 2 * 0.5 * 0.29) / (1 / 3 + 0.5 * 0.29**2) / 3), abs=0.2)
    assert near > 1.06 * unloaded
    assert limit("load.mass_kg=30", "load.x_m=0.5", "load.y_m=0.5") == pytest.approx(unloaded, abs=0.1)
    assert limit("load.mass_kg=5", "load.x_m=0.1", "load.y_m=0.3") >= unloaded


def test_fault_timing_follows_the_configuration() -> None:
    """The defaults keep the figures the limits were set with (fault at 3 s, safe within 2.5 s / 1.0 s,
    observed 3.0 s / 1.5 s); a slower lift ramp moves the fault and lengthens the controlled landing."""
    cfg = load_config(overrides=["level=mil"])
    assert (faults.fault_s(cfg), faults.time_to_safe_limit_s(cfg, True), faults.time_to_safe_limit_s(cfg, False),
            faults.observe_s(cfg, True), faults.observe_s(cfg, False)) == pytest.approx((3.0, 2.5, 1.0, 3.0, 1.5))
    slow = load_config(overrides=["level=mil", "controller.lift_duration_s=4"])
    assert faults.fault_s(slow) == pytest.approx(5.5) and faults.time_to_safe_limit_s(slow, True) == pytest.approx(5.0)


def test_a_load_the_pd_tilts_to_the_trip_is_refused_before_the_run(tmp_path: Path) -> None:
    from procedures.common import ProcedureError

    # (the trip's envelope explains loads up to controller.trip_load_kg: computed for 5 kg, 30 kg at a corner
    # tilts the tray beyond it at the hover, and the run would end in the lift, not in the fault)
    with pytest.raises(ProcedureError, match=r"load\.mass_kg = 30 kg.*at the hover.*controller\.trip_load_kg = 5"):
        run_procedure("fault-coil-trip", tmp_path / "x", progress=False, figures=False,
                      overrides=["level=mil", "load.mass_kg=30", "load.x_m=0.45", "load.y_m=0.45",
                                 "controller.trip_load_kg=5"])
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize(("name", "sets"), [
    ("fault-sensor-loss", ["controller.lift_duration_s=3"]),          # (the fault once came during the lift)
    ("fault-coil-trip", ["load.mass_kg=12", "load.x_m=-0.3", "load.y_m=-0.25", "sensors.seed=5"]),
])
def test_fault_procedures_pass_off_the_defaults(tmp_path: Path, name: str, sets: list[str]) -> None:
    res = run_procedure(name, tmp_path / name, overrides=["level=mil", *sets], progress=False, figures=False)
    v = _values(res.out_dir)
    assert res.outcome == "PASS", v


def _hover() -> MilBench:
    b = MilBench(load_config(overrides=["level=mil", "controller.kind=proposed"]), capacity_s=8)
    b.run_until(0.2)
    b.levitate()
    b.run_until(2.0)
    return b


@pytest.mark.parametrize(("fault", "masked"), [(FaultInjection(FaultKind.SENSOR_BIAS, 1, 500), {1}),
                                               (FaultInjection(FaultKind.SENSOR_NOISY, 2, 300), {2}),
                                               (FaultInjection(FaultKind.SENSOR_LOST, 12), set()),
                                               (FaultInjection(FaultKind.FRAME_DROP, 3, 2), set()),
                                               (FaultInjection(FaultKind.FRAME_CORRUPT, 2, 3), set())])
def test_faults_the_loop_rides_out(fault: FaultInjection, masked: set[int]) -> None:
    """Biased or noisy sensors are masked by the plausibility gate, a lost one runs on the estimate,
    a few missing frames are held: the pose is held."""
    b = _hover()
    b.emulator.on_fault(fault)
    b.run_until(3.0)
    tr = b.trace.view()
    assert b.controller.state is State.LEVITATING
    assert b.controller.masked == masked
    after = tr.t >= 2.0
    assert np.nanmin(tr.gap[after]) > 4.4e-3 and np.nanmax(tr.current[after]) < 8.0


def test_encoder_lost_lands_on_the_ramp() -> None:
    b = _hover()
    b.emulator.on_fault(FaultInjection(FaultKind.ENCODER_LOST))
    b.run_until(4.5)
    assert b.controller.state is State.IDLE and "position encoder" in str(b.controller.supervisor.fault_reason)
    assert not np.any(b.trace.view().state == int(State.FAULT))   # landed, not dropped


def test_a_stuck_coil_driver_is_cut_off_by_its_contactor() -> None:
    b = _hover()
    b.emulator.on_fault(FaultInjection(FaultKind.COIL_STUCK, 0))
    b.run_until(3.0)
    assert b.emulator.coils[0].setpoints(b.emulator.t).max() == 0.0   # TRIPPED by the contactor
    assert np.nanmin(b.trace.view().gap) > 1e-3


def test_fault_values_out_of_range_are_refused() -> None:
    b = _hover()
    for bad in (FaultInjection(FaultKind.SENSOR_NOISY, 1, 0), FaultInjection(FaultKind.FRAME_DROP, 7, 1),
                FaultInjection(FaultKind.BUS_SILENT, 0, -5), FaultInjection(FaultKind.SENSOR_BIAS, 25, 10)):
        with pytest.raises(ValueError, match="expected"):
            b.emulator.on_fault(bad)


def test_fault_insertion_unit_drops_delays_corrupts_and_silences() -> None:
    fi = FaultInsertion()
    frame = GapSample(Side.LEFT, 5, (None,) * 10)
    fi.drop[FrameChannel.GAP_LEFT] = 1
    assert fi.outgoing(5, 0.0, [(FrameChannel.GAP_LEFT, frame)]) == []
    fi.corrupt[FrameChannel.ALL] = 1
    assert fi.outgoing(6, 0.0, [(FrameChannel.GAP_LEFT, frame)]) == [(frame, True)]
    fi.delay[FrameChannel.GAP_LEFT] = 2
    assert fi.outgoing(7, 0.0, [(FrameChannel.GAP_LEFT, frame)]) == []
    assert fi.outgoing(9, 0.0, []) == [(frame, False)]
    fi.clear()
    fi.silent_until_s = 1.0
    assert fi.outgoing(10, 0.5, [(FrameChannel.POSITION, frame)]) == [] and fi.silent(0.5) and not fi.silent(1.0)
    assert fi.counts() == {"dropped": 1, "delayed": 1, "corrupted": 1, "silenced": 1}


def test_soak_ci_sized_has_no_unsafe_outcome() -> None:
    """The eccentric-load set-up with seeded random faults (python -m procedures.soak for the full one)."""
    res = soak_mil(runs=2, events_per_run=12, seed=11)
    d = res.as_dict()
    print(json.dumps({k: d[k] for k in ("fault_events", "events_by_kind", "outcomes", "min_gap_mm",
                                        "peak_current_a", "wall_s")}))
    assert d["fault_events"] == 24
    assert d["unsafe_outcomes"] == 0, d["unsafe"]
