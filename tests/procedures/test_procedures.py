"""Closed-loop claims of SPEC section 2, checked on the real procedures at model-in-the-loop.

Each procedure runs once per module (figures off: they have their own tests) and the assertions read its
OpenHTF record and trace. Tolerances are stated where they are chosen.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench.runner import RunResult, run_procedure
from bench.trace_file import load_trace
from controller.statemachine import State
from procedures.common import ProcedureError
from procedures.travel import expected_switch_times


def _run(tmp: Path, name: str, *overrides: str) -> RunResult:
    """Model-in-the-loop (the SIL equality tests show the CAN levels give the same numbers)."""
    return run_procedure(name, tmp / name, overrides=["level=mil", *overrides], progress=False, figures=False)


def measurements(result: RunResult) -> dict[str, Any]:
    """Every measured value of the record, by name (names are unique within a procedure)."""
    record = json.loads((result.out_dir / "record.json").read_text())
    out: dict[str, Any] = {}
    for phase in record["phases"]:
        for name, m in phase["measurements"].items():
            out[name] = m.get("measured_value")
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, RunResult]:
    tmp = tmp_path_factory.mktemp("runs")
    return {
        "travel_b": _run(tmp / "b", "travel"),
        "travel_a": _run(tmp / "a", "travel", "controller.kind=pd"),
        "eccentric": _run(tmp / "c", "eccentric-load"),
    }


def test_travel_with_position_based_allocation_passes(runs: dict[str, RunResult]) -> None:
    assert runs["travel_b"].outcome == "PASS"


def test_travel_b_beats_a_by_an_order_of_magnitude(runs: dict[str, RunResult]) -> None:
    a, b = measurements(runs["travel_a"]), measurements(runs["travel_b"])
    for key in ("peak_pitch_mrad", "peak_heave_um", "switch_force_step_n"):
        assert a[key] >= 10 * b[key], f"{key}: (a) {a[key]:.4g} vs (b) {b[key]:.4g}"
    # SPEC: (b) keeps pitch well under 0.1 mrad and the switching force step under a few N.
    assert b["peak_pitch_mrad"] < 0.05
    assert b["switch_force_step_n"] < 3.0
    # ... and (a) fails the travel limits, as in the paper's Fig. 2.
    assert runs["travel_a"].outcome == "FAIL"


def test_switchings_near_paper_times(runs: dict[str, RunResult]) -> None:
    b = measurements(runs["travel_b"])
    # SPEC S2: about 5.40 s (#1 off, #5 on) and 7.21 s (#2 off, #6 on). The handover midpoint lies within
    # the edge band (1 mm margin + 2 mm hysteresis at ~0.12 m/s is ~30 ms wide): 50 ms is the tolerance.
    assert b["switch_times_s"] == pytest.approx([5.40, 7.21], abs=0.05)
    tr = runs["travel_b"].trace
    assert tr is not None
    events = [e for _, e in runs["travel_b"].events if e.startswith("L#")]
    assert events[:4] == ["L#1 off", "L#5 on", "L#2 off", "L#6 on"]


def test_expected_switch_times_from_trajectory() -> None:
    from bench.config import load_config

    assert expected_switch_times(load_config()) == pytest.approx([5.401, 7.209], abs=2e-3)


def test_eccentric_load_converges_and_returns(runs: dict[str, RunResult]) -> None:
    res = runs["eccentric"]
    m = measurements(res)
    assert res.outcome == "PASS", m
    # SPEC S3 tilted state: heave about -0.16 mm, pitch about +0.6 mrad, roll about -0.17 mrad.
    assert m["heave_off_um"] == pytest.approx(-160, rel=0.15)
    assert m["tilt_off_pitch_mrad"] == pytest.approx(0.6, rel=0.15)
    assert m["tilt_off_roll_mrad"] == pytest.approx(-0.17, rel=0.15)
    assert m["settle_time_s"] <= 5.5  # "within about 5 s" of pose control on
    assert m["levels_load"] is True
    assert m["returned_pitch_mrad"] == pytest.approx(m["tilt_off_pitch_mrad"], rel=0.02)
    # Virtual inputs converge to theory: F = (60 + 10) g / 4; alpha = m_l g y_l / (2 F W); F_q = -m_l g x_l / L.
    g = 9.81
    assert m["F_n"] == pytest.approx(70 * g / 4, rel=0.01)
    assert m["alpha"] == pytest.approx(10 * g * 0.25 / (2 * 70 * g / 4), rel=0.03)
    assert m["Fq_n"] == pytest.approx(-10 * g * 0.25, rel=0.03)


def test_eccentric_trace_shows_pose_control_window(runs: dict[str, RunResult]) -> None:
    tr = runs["eccentric"].trace
    assert tr is not None
    on = (tr.t > 20) & (tr.t < 38)
    off = (tr.t > 5) & (tr.t < 9)
    assert np.abs(tr.pitch[on]).mean() < 0.1 * np.abs(tr.pitch[off]).mean()
    assert np.all(tr.virt_f[off] == pytest.approx(60 * 9.81 / 4))  # integrators held at reset while off


def test_run_directory_contents(runs: dict[str, RunResult]) -> None:
    out = runs["travel_b"].out_dir
    for name in ("record.json", "junit.xml", "trace.parquet", "events.json"):
        assert (out / name).stat().st_size > 0, name
    suite = ET.parse(out / "junit.xml").getroot().find("testsuite")
    assert suite is not None and suite.get("failures") == "0" and int(suite.get("tests", "0")) >= 3
    failing = ET.parse(runs["travel_a"].out_dir / "junit.xml").getroot()
    messages = [f.get("message", "") for f in failing.iter("failure")]
    assert any("peak_pitch_mrad" in msg for msg in messages)
    assert load_trace(out).length == runs["travel_b"].trace.length  # type: ignore[union-attr]
    record = json.loads((out / "record.json").read_text())
    assert record["metadata"]["bench_config"]["controller"]["kind"] == "proposed"


def test_1khz_with_one_sample_delay_is_stable(tmp_path: Path) -> None:
    res = _run(tmp_path, "levitation")
    m = measurements(res)
    assert res.outcome == "PASS", m
    assert m["hover_heave_rms_um"] < 1.0


def test_500hz_with_one_sample_delay_detects_instability_and_lands(tmp_path: Path) -> None:
    """SPEC: about 650 Hz is the minimum with a one-sample delay: at 500 Hz the run is refused before
    anything is written, naming why; lifted anyway (control.allow_unstable) the loop must trip, not crash."""
    with pytest.raises(ProcedureError, match=r"control\.rate_hz = 500 with 1 sample of delay: closed-loop "
                                             r"spectral radius 1\.06\d > 1; stable from about 6\d\d Hz"):
        _run(tmp_path / "refused", "levitation", "control.rate_hz=500")
    assert not (tmp_path / "refused").exists()
    res = _run(tmp_path, "levitation", "control.rate_hz=500", "control.allow_unstable=true")
    m = measurements(res)
    assert res.outcome == "FAIL"
    assert m["spectral_radius"] > 1.0                      # recorded (and failing) before the lift
    assert "instability limit" in m["fault"]
    assert m["landed"] is True
    assert m["min_gap_mm"] > 1.0              # never reached a magnet
    assert m["run_peak_current_a"] <= 8.0
    tr = res.trace
    assert tr is not None
    assert State.FAULT in set(tr.state.tolist())
    assert tr.state[-1] == State.IDLE


def test_local_integrators_drift_apart(tmp_path: Path) -> None:
    """The paper's negative example: with sensor bias the per-magnet integrators fight; currents drift
    apart and some saturate at 0 A while the pose barely moves."""
    res = _run(tmp_path, "levitation", "controller.kind=local-integrators", "levitation.hold_s=15")
    tr = res.trace
    assert tr is not None
    lev = tr.state == State.LEVITATING

    def spread(t0: float, t1: float) -> float:
        rows = lev & (tr.t >= t0) & (tr.t < t1)
        cur = np.where(tr.active[rows], tr.current[rows], np.nan)
        return float(np.nanmean(np.nanmax(cur, axis=1) - np.nanmin(cur, axis=1)))

    early, late = spread(2.6, 3.0), spread(16.5, 17.0)
    assert late > early + 1.0, (early, late)
    last = lev & (tr.t >= 16.5) & (tr.t < 17.0)
    assert np.any(np.where(tr.active[last], tr.current[last], np.inf) < 0.01)  # some at 0 A
    assert np.ptp(tr.z[lev & (tr.t > 3.0)]) < 50e-6                           # the pose hardly moves


def test_every_concrete_plug_implements_its_rig_plug_whole() -> None:
    """The tray's and the EMS rig's plugs derive from procedures.rig_plug.RigPlug, not from each other: every
    concrete plug class is instantiable (no abstract method left), and an EMS plug has no tray methods."""
    from procedures.ems_plug import EmsBenchPlug, MilEmsPlug, SilEmsPlug
    from procedures.plug import BenchPlug, CanBenchPlug, MilBenchPlug
    from procedures.rig_plug import RigPlug

    for cls in (MilBenchPlug, CanBenchPlug, MilEmsPlug, SilEmsPlug):
        assert issubclass(cls, RigPlug) and not cls.__abstractmethods__, (cls, sorted(cls.__abstractmethods__))
    assert not issubclass(EmsBenchPlug, BenchPlug) and not hasattr(EmsBenchPlug, "levitate")
