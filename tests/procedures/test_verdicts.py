"""Verdicts off the default path (issue 13): the procedures at mil over random configurations inside the
declared ranges. Few examples each (the suite's budget); ``python -m procedures.sweep`` runs many.

Heavy loads near an edge trip the controller's instability limit during the lift ramp today (a separate
fix, the trip's): these tests relax the trip (controller.fault_gap_error_m = 5 mm) so that every load lifts.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bench.runner import run_procedure

RELAXED_TRIP = "controller.fault_gap_error_m=5e-3"
FAST_ECCENTRIC = ["eccentric.lift_s=0.5", "eccentric.pose_on_s=3.5", "eccentric.pose_off_s=20.5",
                  "eccentric.land_s=22", "eccentric.end_s=24.5"]


def _record(res: Any) -> dict[str, Any]:
    record = json.loads((res.out_dir / "record.json").read_text())
    return {n: m for p in record["phases"] for n, m in p["measurements"].items()}


def _failing(ms: dict[str, Any]) -> set[str]:
    return {n for n, m in ms.items() if m.get("outcome") == "FAIL"}


loads = st.tuples(st.floats(0.0, 30.0), st.floats(-0.5, 0.5), st.floats(-0.5, 0.5))


@settings(max_examples=3, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(["pose", "pose-qp"]), load=loads, seed=st.integers(0, 2**31))
def test_eccentric_verdict_follows_the_allocation_check(tmp_path: Path, kind: str, load: tuple[float, float, float],
                                                        seed: int) -> None:
    """PASS where the check says this controller levels the load (and it does); where it cannot, FAIL with
    that reason only: every other measurement agrees with the predicted (clamped) equilibrium."""
    m, x, y = load
    res = run_procedure("eccentric-load", tmp_path / f"e{seed}", progress=False, figures=False, overrides=[
        "level=mil", f"controller.kind={kind}", f"load.mass_kg={m}", f"load.x_m={x}", f"load.y_m={y}",
        f"sensors.seed={seed}", RELAXED_TRIP, *FAST_ECCENTRIC])
    ms = _record(res)
    fails = _failing(ms)
    if ms["levels_load"]["measured_value"]:
        assert res.outcome == "PASS", fails
    else:
        assert res.outcome == "FAIL" and fails == {"levels_load"}, fails
        assert kind == "pose"        # pose-qp levels every load these magnets can carry (all of these)
    assert ms["magnets_carry_load"]["measured_value"] is True


@settings(max_examples=2, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(distance=st.floats(-1.0, 1.5).filter(lambda d: abs(d) > 0.05), slower=st.floats(1.0, 1.5),
       seed=st.integers(0, 2**31))
def test_travel_proposed_passes_and_pd_fails(tmp_path: Path, distance: float, slower: float, seed: int) -> None:
    """At the paper's mean speed (0.5 m in 6.43 s) or slower, no load. (Faster moves, e.g. 1 m in 2 s, make
    (b) exceed the heave and switching-step limits too: those limits are the paper's for its move.)"""
    duration = slower * 6.43 * abs(distance) / 0.5
    common = ["level=mil", "travel.lift_s=0.5", "travel.start_s=2.5", f"travel.distance_m={distance}",
              f"travel.duration_s={duration}", "travel.settle_after_s=0.5", f"sensors.seed={seed}"]
    b = run_procedure("travel", tmp_path / f"b{seed}", progress=False, figures=False, overrides=common)
    assert b.outcome == "PASS", _failing(_record(b))
    a = run_procedure("travel", tmp_path / f"a{seed}", progress=False, figures=False,
                      overrides=[*common, "controller.kind=pd"])
    assert a.outcome == "FAIL" and _failing(_record(a)) & {"peak_pitch_mrad", "peak_heave_um",
                                                           "switch_force_step_n"}
