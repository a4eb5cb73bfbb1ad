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
