"""The travel procedure's parts that need no run: the move it accepts (the track span, the drive's limits),
the switching-step measure, and the reduced model against a known static equilibrium."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.cli import main
from bench.config import describe_keys, load_config
from procedures import equilibrium, get_procedure, travel, tray_model
from procedures.analysis import SwitchEvent
from procedures.common import ProcedureError


def _cfg(*sets: str) -> object:
    return load_config(None, ["level=mil", *sets], base=dict(get_procedure("travel").defaults))


def test_the_distance_key_declares_the_track_span() -> None:
    """The configuration's range for travel.distance_m is the span the geometry allows, not a guess."""
    rng = next(r for k, r, _, _ in describe_keys() if k == "travel.distance_m")
    lo, hi = travel.travel_span_m(load_config())
    assert (lo, hi) == pytest.approx((-0.125, 1.625))
    assert f"{lo:g}" in rng and f"{hi:g}" in rng


@pytest.mark.parametrize(("sets", "named"), [
    (["travel.distance_m=1", "travel.duration_s=0.5"], "travel.max_speed_m_s = 1.5"),
    (["travel.distance_m=0.3", "travel.duration_s=0.3", "travel.max_speed_m_s=10"], "travel.max_accel_m_s2 = 5"),
    (["travel.distance_m=-0.5"], "travel.distance_m"),
])
def test_a_move_the_track_or_drive_cannot_do_is_exit_2_and_writes_nothing(tmp_path: Path, sets: list[str],
                                                                         named: str) -> None:
    out = tmp_path / "run"
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(["run", "travel", "--out", str(out), "--set", "level=mil", *[a for s in sets
                                                                                for a in ("--set", s)]])
    assert code == 2 and named in err.getvalue(), err.getvalue()
    assert not out.exists()


def test_the_paper_move_and_the_drives_fastest_one_are_accepted() -> None:
    travel.check_move(_cfg())                                           # type: ignore[arg-type]
    travel.check_move(_cfg("travel.distance_m=1.5", "travel.duration_s=1.875"))  # type: ignore[arg-type]
    with pytest.raises(ProcedureError, match=r"expected duration_s >= 1\.88"):
        travel.check_move(_cfg("travel.distance_m=1.5", "travel.duration_s=1.87"))  # type: ignore[arg-type]


@settings(max_examples=25, deadline=None)
@given(slope=st.floats(-400.0, 400.0), jump=st.floats(-50.0, 50.0), on=st.booleans())
def test_a_ramp_is_no_step_and_a_jump_is_its_size(slope: float, jump: float, on: bool) -> None:
    """(The previous measure, |f(t+10 ms) - f(t-1 ms)|, took a fast move's share ramp for a step: 4.6 N at
    1 m in 2 s for a ramp of 2.8 N.)"""
    t = np.arange(0.0, 0.1, 1e-3)
    ts = 0.05
    f = 10.0 + slope * (t - ts) + np.where(t >= ts + 2e-3, jump, 0.0)    # the jump settles within 10 ms
    steps = travel.force_steps(t, f[:, None], [SwitchEvent(0, ts, on)])
    assert steps[0] == pytest.approx(abs(jump), abs=1e-6 * (1 + abs(slope)))


@pytest.mark.parametrize("kind", ["proposed", "pd"])
def test_the_reduced_model_rests_at_the_static_equilibrium(kind: str) -> None:
    """At rest (no move) the model holds the pose procedures.equilibrium solves, load and biases included:
    its dynamics and the static solve agree."""
    cfg = _cfg(f"controller.kind={kind}", "load.mass_kg=10", "load.x_m=0.25", "load.y_m=-0.3", "sensors.seed=7")
    t = np.arange(0.0, 0.3, 1e-3)
    x = np.zeros_like(t)
    case = equilibrium.case_from_config(cfg)                            # type: ignore[arg-type]
    active = np.zeros((t.shape[0], 20), dtype=bool)
    active[:, case.magnets] = True
    run = tray_model.simulate(cfg, t, x, active, load=(10.0, 0.25, -0.3), biased=True)  # type: ignore[arg-type]
    eq = equilibrium.solve(case, pose_control=False)
    assert np.max(np.abs(run.pose - eq.pose), axis=0) == pytest.approx(np.zeros(3), abs=1e-8)


def test_pose_control_needs_the_loops_converged_before_the_window_before_the_move() -> None:
    """(The check once ordered start - 0.2 s before levitated + 15 s: lift at 0.5 s, start at 17.5 s was
    refused although the loops had 0.3 s to spare, and start at 17.6 s with the default lift was accepted.)"""
    travel.phases(_cfg("controller.kind=pose-qp", "travel.pose_control=true", "travel.lift_s=0.5",  # type: ignore[arg-type]
                       "travel.start_s=17.5"))
    with pytest.raises(ProcedureError, match="pose loops converged"):
        travel.phases(_cfg("controller.kind=pose-qp", "travel.pose_control=true", "travel.lift_s=1.0",  # type: ignore[arg-type]
                           "travel.start_s=17.6"))
