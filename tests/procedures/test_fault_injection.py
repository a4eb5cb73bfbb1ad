"""fault-injection at mil: the schedule per bench state, the response it records, the channel taken modulo
the kind's channel count, and a schedule outside the state refused before anything runs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from bench.config import load_config
from bench.runner import run_procedure
from procedures import fault_injection
from procedures.common import ProcedureError


def measured(result: Any) -> dict[str, Any]:
    return {name: m.measured_value.value for phase in result.record.phases for name, m in phase.measurements.items()
            if m.measured_value.is_value_set}


def run(tmp_path: Path, *sets: str) -> tuple[str, dict[str, Any]]:
    res = run_procedure("fault-injection", tmp_path / "run", overrides=["level=mil", "telemetry.record=false", *sets],
                        progress=False, figures=False)
    return res.outcome, measured(res)


def test_a_coil_trip_while_hovering_is_a_bounded_drop(tmp_path: Path) -> None:
    outcome, m = run(tmp_path, "fault.kind=coil-trip", "fault.channel=7")     # 7 % 2 = right side
    assert m["injected"].startswith("coil-trip channel 1 value 0 at 2.500 s (hover)")
    assert m["response"] == "dropped" and "gap error" in m["cause"]
    assert 313 * 0.8 < m["landing_speed_mm_s"] < fault_injection.faults.drop_speed_limit_mm_s(load_config())
    assert m["landing_speed_ok"] and m["landed"] and m["min_gap_mm"] > 1.0
    assert outcome == "PASS"


def test_an_encoder_loss_during_the_move_lands_under_control(tmp_path: Path) -> None:
    outcome, m = run(tmp_path, "fault.kind=encoder-lost", "fault.state=travel", "fault.at_s=1.0",
                     "travel.distance_m=0.3", "travel.duration_s=3.0", "load.mass_kg=10", "load.x_m=0.2")
    assert m["injected"].startswith("encoder-lost channel 0 value 0 at 3.500 s (travel)")
    assert m["response"] == "landed" and "encoder" in m["cause"]
    assert m["landing_speed_mm_s"] <= 20.0 and m["landed"] and m["record_complete"]
    assert outcome == "PASS"


def test_one_lost_sensor_during_the_landing_is_held(tmp_path: Path) -> None:
    outcome, m = run(tmp_path, "fault.kind=sensor-lost", "fault.channel=1", "fault.state=landing", "fault.at_s=0.5")
    assert m["injected"].startswith("sensor-lost channel 1 value 0 at 3.000 s (landing)")
    assert m["response"] == "landed" and m["cause"] == "none"       # the landing it was in, completed
    assert outcome == "PASS"


@pytest.mark.parametrize("side, state, at_s, load_kg", [
    (0, "hover", 0.5, 10.0),       # dropped the tray at 445 mm/s (the side's magnets switched off)
    (1, "landing", 1.09, 10.0),    # touched down at 74 mm/s, then a 'drop' seen in the reading's return
    (0, "landing", 0.85, 0.0),
])
def test_twenty_lost_frames_of_one_sides_gaps_are_ridden_through(tmp_path: Path, side: int, state: str, at_s: float,
                                                                  load_kg: float) -> None:
    """A whole side's gap frame missing for 20 periods (roll unobservable from the other side alone): its
    magnets stay on the predicted gap with their last feedback, and the loop holds or lands the tray."""
    outcome, m = run(tmp_path, "fault.kind=frame-drop", f"fault.channel={side}", "fault.value=20",
                     f"fault.state={state}", f"fault.at_s={at_s}", f"load.mass_kg={load_kg}", "load.x_m=0.25",
                     "load.y_m=0.25", "fault.hold_s=0.3", "fault.observe_s=2.0")
    assert m["response"] == ("held" if state == "hover" else "landed") and m["cause"] == "none", m
    assert m["landing_speed_mm_s"] <= 20.0 and m["landed"] and m["min_gap_mm"] > 1.0
    assert outcome == "PASS"


def test_a_driver_tripping_late_in_the_landing_ramp_is_recognised_as_a_drop(tmp_path: Path) -> None:
    """0.48 mm above the pads the side falls for 8 ms and touches down at ~110 mm/s: the controller must
    say it dropped (its gaps opened faster than a controlled landing), not that it landed."""
    outcome, m = run(tmp_path, "fault.kind=coil-trip", "fault.channel=0", "fault.state=landing", "fault.at_s=1.145",
                     "fault.hold_s=0.3", "fault.observe_s=2.0")
    assert m["response"] == "dropped" and m["cause"].startswith("dropping: the gaps at left magnet"), m
    assert 20.0 < m["landing_speed_mm_s"] < fault_injection.faults.drop_speed_limit_mm_s(load_config())
    assert m["landing_speed_ok"] and m["landed"] and outcome == "PASS"


@pytest.mark.parametrize("sets, message", [
    (("fault.state=travel", "fault.at_s=7.0"), "inside the move"),
    (("fault.state=landing", "fault.at_s=1.5"), "inside the landing ramp"),
    (("fault.kind=sensor-noisy", "fault.value=0"), "expected an integer in [1, 5000] um rms"),
])
def test_a_fault_outside_its_state_or_range_is_refused_before_the_run(tmp_path: Path, sets: tuple[str, ...],
                                                                       message: str) -> None:
    with pytest.raises(ProcedureError, match=message.replace("[", r"\[").replace("]", r"\]")):
        run_procedure("fault-injection", tmp_path / "r", overrides=["level=mil", *sets], progress=False)
    assert not (tmp_path / "r").exists()


def test_schedule_per_state() -> None:
    cfg = load_config(overrides=["fault.state=travel", "fault.at_s=1.0", "travel.duration_s=3.0"])
    times = fault_injection.schedule(cfg)
    assert times["start"] == pytest.approx(2.5) and times["fault"] == pytest.approx(3.5)
    assert times["end"] >= times["start"] + 3.0          # the observation covers the whole move
