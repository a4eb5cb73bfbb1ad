"""Verdicts off the default path (issue 13): the procedures at mil over random configurations inside the
declared ranges. One or two derandomized draws each (the suite's budget: under a minute on an idle core);
``python -m bench.sweep`` runs the campaigns.

The instability trip explains the tilt of any load up to controller.trip_load_kg (30 kg) anywhere on the
tray (its envelope comes from the model), so every load of the declared ranges lifts; travel refuses a load
whose planned move the trip would not explain or that brings the tray near the magnet faces (exit 2, from its
reduced model).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bench.config import load_config
from bench.runner import run_procedure
from procedures import get_procedure, travel
from procedures.common import ProcedureError

FAST_ECCENTRIC = ["eccentric.lift_s=0.5", "eccentric.pose_on_s=3.5", "eccentric.pose_off_s=20.5",
                  "eccentric.land_s=22", "eccentric.end_s=24.5"]


def _record(res: Any) -> dict[str, Any]:
    record = json.loads((res.out_dir / "record.json").read_text())
    return {n: m for p in record["phases"] for n, m in p["measurements"].items()}


def _failing(ms: dict[str, Any]) -> set[str]:
    return {n for n, m in ms.items() if m.get("outcome") == "FAIL"}


loads = st.tuples(st.floats(0.0, 30.0), st.floats(-0.5, 0.5), st.floats(-0.5, 0.5))


def _draws(n: int, seed: int, mass: tuple[float, float] = (0.0, 30.0)) -> list[tuple[float, float, float, int]]:
    """n random (mass [kg], x [m], y [m], sensor seed) over the declared ranges, fixed by ``seed``."""
    rng = np.random.default_rng(seed)
    return [(float(rng.uniform(*mass)), float(rng.uniform(-0.5, 0.5)), float(rng.uniform(-0.5, 0.5)),
             int(rng.integers(0, 2**31))) for _ in range(n)]


# (a hypothesis draw, derandomized, starts with the empty load: numpy draws instead, one per kind, the
# heavier for pose, whose clamped family cannot level every load)
@pytest.mark.parametrize(("kind", "draw"), [("pose", _draws(1, 13, (15.0, 30.0))[0]), ("pose-qp", _draws(1, 14)[0])])
def test_eccentric_verdict_follows_the_allocation_check(tmp_path: Path, kind: str,
                                                        draw: tuple[float, float, float, int]) -> None:
    """PASS where the check says this controller levels the load (and it does); where it cannot, FAIL with
    that reason only: every other measurement agrees with the predicted (clamped) equilibrium."""
    *load, seed = draw
    m, x, y = load
    res = run_procedure("eccentric-load", tmp_path / f"e{seed}", progress=False, figures=False, overrides=[
        "level=mil", f"controller.kind={kind}", f"load.mass_kg={m}", f"load.x_m={x}", f"load.y_m={y}",
        f"sensors.seed={seed}", *FAST_ECCENTRIC])
    ms = _record(res)
    fails = _failing(ms)
    if ms["levels_load"]["measured_value"]:
        assert res.outcome == "PASS", fails
    else:
        assert res.outcome == "FAIL" and fails == {"levels_load"}, fails
        assert kind == "pose"        # pose-qp levels every load these magnets can carry (all of these)
    assert ms["magnets_carry_load"]["measured_value"] is True


SPAN = (-0.125, 1.625)
MOVE_MEASUREMENTS = {"peak_pitch_mrad", "peak_roll_mrad", "peak_heave_um", "switch_force_step_n"}
# heavy loads: the draws lean on the upper third of the mass range (where the handover jolts are) while
# still reaching any position and distance
heavy_loads = st.tuples(st.floats(10.0, 30.0), st.floats(-0.5, 0.5), st.floats(-0.5, 0.5))


def _duration(distance: float, slower: float) -> float:
    """A duration the drive can do (default 1.5 m/s, 5 m/s^2), ``slower`` times its shortest."""
    shortest = max(15 / 8 * abs(distance) / 1.5, (10 / 3**0.5 * abs(distance) / 5.0) ** 0.5)
    return round(slower * shortest + 1e-3, 3)


def _value(ms: dict[str, Any], name: str) -> Any:
    return ms[name]["measured_value"]


def _travel_sets(load: tuple[float, float, float], distance: float, duration: float, seed: int) -> list[str]:
    m, x, y = load
    return ["level=mil", "travel.lift_s=0.5", "travel.start_s=2.5", f"travel.distance_m={distance}",
            f"travel.duration_s={duration}", "travel.settle_after_s=0.3", f"load.mass_kg={m}", f"load.x_m={x}",
            f"load.y_m={y}", f"sensors.seed={seed}"]


@settings(max_examples=1, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(load=heavy_loads, distance=st.floats(*SPAN).filter(lambda d: abs(d) > 0.13), slower=st.floats(1.0, 3.0),
       seed=st.integers(0, 2**31))
def test_travel_proposed_passes_and_pd_fails_with_any_load(tmp_path: Path, load: tuple[float, float, float],
                                                          distance: float, slower: float, seed: int) -> None:
    """A load, a distance over the track span, a speed up to the drive's limits: (b) PASSes (the jolt of the
    PD's current at a handover under the load's tilt is the model's to take off, within its tolerance) and
    (a) FAILs on the move's measures; the model reproduces the run (residual a few um and urad). Trip
    relaxed so that heavy corner loads are accepted (at the default trip they are refused: below)."""
    common = [*_travel_sets(load, distance, _duration(distance, slower), seed)]
    b = run_procedure("travel", tmp_path / "b", progress=False, figures=False, overrides=common)
    mb = _record(b)
    assert b.outcome == "PASS", _failing(mb)
    assert _value(mb, "model_residual_heave_um") < 5.0
    assert _value(mb, "model_residual_pitch_mrad") < 0.02 and _value(mb, "model_residual_roll_mrad") < 0.02
    a = run_procedure("travel", tmp_path / "a", progress=False, figures=False,
                      overrides=[*common, "controller.kind=pd"])
    assert a.outcome == "FAIL" and _failing(_record(a)) & MOVE_MEASUREMENTS


def test_travel_refuses_a_load_the_trip_does_not_explain_or_that_nears_the_magnets() -> None:
    """14.6 kg at (0.48, 0.46) m: accepted at the default trip (its envelope explains loads up to 30 kg),
    refused before the run with a trip computed for 5 kg (naming the load, the axis and the trip); 30 kg at
    (0.45, 0.45) m over 1.5 m brings the tray to 0.63 mm of the magnets in the model: refused naming the
    gap and the trip's floor; a central load is accepted."""
    base = dict(get_procedure("travel").defaults)
    sets = _travel_sets((14.6, 0.48, 0.46), 1.14, 2.977, 7)
    travel.phases(load_config(None, sets, base=base))
    with pytest.raises(ProcedureError, match=r"load\.mass_kg = 14\.6 kg.*heave 0\.\d\d mm.*instability trip's "
                                             r"0\.\d\d mm.*controller\.trip_load_kg = 5 kg"):
        travel.phases(load_config(None, [*sets, "controller.trip_load_kg=5"], base=base))
    with pytest.raises(ProcedureError, match=r"load\.mass_kg = 30 kg.*gap of 0\.\d\d mm along the move.*"
                                             r"controller\.trip_min_gap_m"):
        travel.phases(load_config(None, _travel_sets((30.0, 0.45, 0.45), 1.5, 3.0, 7), base=base))
    travel.phases(load_config(None, _travel_sets((14.6, 0.05, 0.05), 1.14, 2.977, 7), base=base))


@settings(max_examples=1, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(load=loads, distance=st.floats(*SPAN).filter(lambda d: abs(d) > 0.13), seed=st.integers(0, 2**31))
def test_travel_with_pose_control_levels_the_load_through_the_move(tmp_path: Path, load: tuple[float, float, float],
                                                                   distance: float, seed: int) -> None:
    """pose-qp with pose control on: every load the magnets carry is level before and during the move (the
    load's part within the move's limits too) and the run passes."""
    m, x, y = load
    res = run_procedure("travel", tmp_path / "q", progress=False, figures=False, overrides=[
        "level=mil", "controller.kind=pose-qp", "travel.pose_control=true", "travel.lift_s=0.5",
        "travel.start_s=17.5", f"travel.distance_m={distance}", f"travel.duration_s={_duration(distance, 1.5)}",
        "travel.settle_after_s=0.3", f"load.mass_kg={m}", f"load.x_m={x}", f"load.y_m={y}", f"sensors.seed={seed}",
        ])
    ms = _record(res)
    assert res.outcome == "PASS", _failing(ms)
    assert _value(ms, "load_motion_pitch_mrad") <= 0.1 and ms["load_motion_pitch_mrad"]["outcome"] == "PASS"
