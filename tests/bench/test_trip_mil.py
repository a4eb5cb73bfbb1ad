"""The instability trip against the nonlinear MIL bench (issue 13(c)): it must tell an instability (an
error growing without bound, or beyond what the reference and a load explain) from a large converging
one. Heavy loads up to the configured maximum at the tray's edges and corners lift and hover without a
trip; the 500 Hz loop (unstable: the check's override) and a tripped coil driver still trip promptly;
and after the trip the estimator never puts NaN or inf in the trace (issue 12 section 1)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from bench.config import load_config
from bench.mil import MilBench
from bench.params import loop_spec
from bench.runner import run_procedure
from bench.trace_file import load_trace
from controller.stability import radius_of
from controller.statemachine import State
from drivers.frames import FaultInjection, FaultKind

MAX_LOAD_KG = 30.0          # load.mass_kg's configured range: 0-30 kg
SPOTS = [(0.5, 0.5), (-0.5, 0.5), (0.5, -0.5), (-0.5, -0.5), (0.5, 0.0), (-0.5, 0.0), (0.0, 0.5), (0.0, -0.5)]


def _fault_time(bench: MilBench) -> float | None:
    return next((t for t, e in bench.events if e.startswith("state FAULT")), None)


@pytest.mark.parametrize(("x", "y"), SPOTS)
def test_the_heaviest_load_at_an_edge_or_corner_lifts_without_a_trip(x: float, y: float) -> None:
    """30 kg at every corner and the middle of every edge: lifted off the pads and levelled to hover
    (LEVITATING, within 1 mm of the reference at the centre), no trip, the faces never approached."""
    cfg = load_config(overrides=["level=mil", f"load.mass_kg={MAX_LOAD_KG}", f"load.x_m={x}", f"load.y_m={y}"])
    bench = MilBench(cfg, capacity_s=4.0)
    bench.levitate()
    bench.run_until(2.5)           # the 1.5 s ramp and 1 s of hover
    assert _fault_time(bench) is None, bench.events
    assert bench.controller.state is State.LEVITATING
    tr = bench.trace.view()
    hover = tr.t > 2.0
    assert float(np.max(np.abs(tr.z[hover] - tr.z_ref[hover]))) < 1e-3
    assert float(np.nanmin(tr.gap)) > cfg.controller.trip_min_gap_m


@pytest.mark.parametrize("kind", ["pd", "pose"])
def test_the_heaviest_corner_load_lifts_with_the_other_controllers(kind: str) -> None:
    cfg = load_config(overrides=["level=mil", f"controller.kind={kind}", f"load.mass_kg={MAX_LOAD_KG}",
                                 "load.x_m=0.5", "load.y_m=-0.5"])
    bench = MilBench(cfg, capacity_s=3.0)
    bench.levitate()
    bench.run_until(2.2)
    assert _fault_time(bench) is None, bench.events
    assert bench.controller.state is State.LEVITATING


def test_the_unstable_500_hz_loop_still_trips_promptly() -> None:
    """500 Hz with one sample of delay (spectral radius ~1.06: the roll mode grows by e every
    T / ln(radius) ~ 32 ms) lifted through the override: a FAULT before the ramp ends, within two e-folds
    of the largest gap error passing 0.5 mm, before any gap closes to 1 mm."""
    overrides = ["level=mil", "control.rate_hz=500", "control.allow_unstable=true"]
    cfg = load_config(overrides=overrides)
    rho = radius_of(loop_spec(cfg))
    assert rho > 1.0
    e_fold_s = (1.0 / cfg.control.rate_hz) / math.log(rho)
    bench = MilBench(cfg, capacity_s=3.0)
    bench.levitate()
    bench.run_until(2.0)
    t_trip = _fault_time(bench)
    assert t_trip is not None and t_trip < cfg.controller.lift_duration_s, bench.events
    tr = bench.trace.view()
    gap_ref = bench.plant_params.gap_nom_m - tr.z_ref
    error = np.nanmax(np.abs(tr.gap - gap_ref[:, None]), axis=1)
    t_half_mm = float(tr.t[np.argmax(error > 0.5e-3)])
    assert 0.0 < t_trip - t_half_mm < 2 * e_fold_s, (t_half_mm, t_trip, e_fold_s)
    assert float(np.nanmin(tr.gap[tr.t <= t_trip])) > 1e-3
    print(f"500 Hz: radius {rho:.3f}, e-fold {e_fold_s * 1e3:.0f} ms; error 0.5 mm at {t_half_mm:.3f} s, "
          f"trip at {t_trip:.3f} s")


def test_a_tripped_coil_driver_trips_within_tens_of_ms() -> None:
    """The left driver off while hovering: the right side alone cannot hold the roll moment (no
    controller can): the trip within 50 ms."""
    bench = MilBench(load_config(overrides=["level=mil"]), capacity_s=3.0)
    bench.levitate()
    bench.run_until(2.0)
    bench.emulator.on_fault(FaultInjection(FaultKind.COIL_TRIP, 0, 0))
    bench.run_until(2.2)
    t_trip = _fault_time(bench)
    assert t_trip is not None and 0.0 < t_trip - 2.0 < 0.05, bench.events
    print(f"coil trip: FAULT {(t_trip - 2.0) * 1e3:.0f} ms after the driver tripped")


def test_no_nan_or_inf_reaches_the_trace_after_a_fault(tmp_path: Path) -> None:
    """``maglev-bench run fault-coil-trip --set level=mil``: before the lift, through the FAULT and after
    it (the estimator diverged to -4.9e6 m and 5.6e12 rad, then NaN), every value of the trace the
    telemetry and the figures draw on is finite (gaps excepted where the plate does not cover the magnet:
    those are NaN by the trace's definition), and the estimate after the fault follows the tray onto its
    pads."""
    res = run_procedure("fault-coil-trip", tmp_path / "r", overrides=["level=mil"], progress=False, figures=False)
    assert res.outcome == "PASS"
    tr = {k: v for k, v in vars(load_trace(res.out_dir)).items() if isinstance(v, np.ndarray)}
    for name in tr:
        a = tr[name]
        if a.dtype.kind == "f" and name not in ("gap", "gap_meas"):
            assert np.all(np.isfinite(a)), name
    covered = np.isfinite(tr["gap"])
    assert np.all(np.isfinite(tr["gap_meas"][covered]))
    events = json.loads((res.out_dir / "events.json").read_text())
    events = events if isinstance(events, list) else events["events"]
    t_fault = next(e["t_s"] for e in events if str(e["event"]).startswith("state FAULT"))
    rest = tr["t"] > t_fault + 0.5
    np.testing.assert_allclose(tr["z_hat"][rest], tr["z"][rest], atol=0.1e-3)
    np.testing.assert_allclose(tr["roll_hat"][rest], tr["roll"][rest], atol=0.3e-3)
    # every tray procedure records the stability check's margins (the runner's first phase)
    record = json.loads((res.out_dir / "record.json").read_text())
    values = {k: m["measured_value"] for ph in record["phases"] for k, m in ph["measurements"].items()}
    assert values["spectral_radius"] == pytest.approx(radius_of(loop_spec(load_config(overrides=["level=mil"]))))
    assert 0.0 < values["delay_margin_samples"] < 2.0 and values["gain_margin_up"] > 1.0 > values["gain_margin_down"]
