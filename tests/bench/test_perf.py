"""The benchmark's analysis helpers (the benchmark itself prints figures and is not a test)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from bench.perf import failed_measurements, loss_context
from bench.records import CONTROLLER_ROW, PLANT_ROW
from bench.rt import steal_seconds


def _rows(n: int, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    plant = np.zeros(n, dtype=PLANT_ROW)
    ctrl = np.zeros(n, dtype=CONTROLLER_ROW)
    plant["n"] = ctrl["n"] = np.arange(n)
    plant["t"] = ctrl["t"] = np.arange(n) * period_s
    ctrl["period_s"] = period_s
    return plant, ctrl


def test_loss_context_names_the_stall_before_the_loss() -> None:
    plant, ctrl = _rows(1000, 1e-3)
    ctrl["period_s"][480] = 0.0873      # the controller did not run for 87 ms, 20 ms before the loss
    ctrl["period_s"][100] = 0.5         # long before: outside the look-back
    text = loss_context(0.5, plant, ctrl, 1e-3)
    assert "0.500 s" in text and "87.3 ms" in text


def test_loss_context_without_a_stall_reports_the_normal_period() -> None:
    plant, ctrl = _rows(1000, 0.5e-3)
    ctrl["period_s"][100] = 0.05        # 400 ms before the loss at 2 kHz: outside the 200 ms look-back
    assert "0.5 ms" in loss_context(0.25, plant, ctrl, 0.5e-3)


def test_loss_context_looks_before_the_fault_when_it_came_first() -> None:
    plant, ctrl = _rows(1000, 1e-3)
    ctrl["period_s"][250] = 0.041       # a stall on the lift ramp; the controller gave up at period 260
    text = loss_context(0.6, plant, ctrl, 1e-3, n_fault=260)
    assert "gave up at period 260" in text and "41.0 ms" in text
    assert "1.0 ms" in loss_context(0.6, plant, ctrl, 1e-3, n_fault=700)   # the band exit came first


def test_steal_seconds_is_a_monotonic_counter_or_nan() -> None:
    a = steal_seconds()
    b = steal_seconds()
    assert math.isnan(a) or 0.0 <= a <= b


def test_failed_measurements_names_what_a_held_run_failed_on() -> None:
    """A real OpenHTF record: the failed measurements by name, in phase order; none for a pass."""
    import openhtf as htf
    from openhtf.core.test_record import TestRecord

    @htf.measures(htf.Measurement("latency_under_one_period").equals(True), htf.Measurement("periods"))
    def timing(test: Any) -> None:
        test.measurements.latency_under_one_period = False
        test.measurements.periods = 10

    @htf.measures(htf.Measurement("hover_gap_mm").in_range(maximum=5.0))
    def hover(test: Any) -> None:
        test.measurements.hover_gap_mm = 9.0

    records: list[TestRecord] = []
    test = htf.Test(timing, hover)
    test.add_output_callbacks(records.append)
    test.execute(test_start=lambda: "dut")
    assert records[0].outcome.name == "FAIL"
    assert failed_measurements(records[0]) == ["latency_under_one_period", "hover_gap_mm"]
    assert failed_measurements(None) == []
