"""A real-time plant emulator that the host did not schedule (SIGSTOP from outside, as a VM pause does):
the overrun is counted in DIR/plant_overruns.json, and with ``rt.emulator_overrun = "pause"`` the plant
time waits for it, with ``run-on`` the physics jumps across it."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest

from bench.config import load_config
from bench.orchestrator import CanBench
from bench.records import PLANT_ROW, read_rows

STOPPED_S = 0.08


@pytest.mark.parametrize("policy", ["pause", "run-on"])
def test_an_emulator_overrun_is_counted_and_the_policy_applied(tmp_path: Path, policy: str) -> None:
    cfg = load_config(overrides=["level=sil", "bus.clock=realtime", f"rt.emulator_overrun={policy}",
                                 "telemetry.enabled=false"])
    with CanBench(cfg, tmp_path) as bench:
        bench.run_until(0.3)
        plant = next(c for c in bench._children if c.name == "plant-emulator")
        os.kill(plant.proc.pid, signal.SIGSTOP)
        try:
            time.sleep(STOPPED_S)
        finally:
            os.kill(plant.proc.pid, signal.SIGCONT)
        bench.run_until(0.6)
    report = json.loads((tmp_path / "plant_overruns.json").read_text())
    assert report["policy"] == policy and report["overrun_s"] == pytest.approx(3e-3)
    assert report["overruns"] >= 1 and report["longest_gap_s"] >= STOPPED_S * 0.95, report
    rows = read_rows(tmp_path / "plant.bin", PLANT_ROW)
    # One row per SYNC; the SYNCs sent while the emulator was stopped wait in its socket and are served
    # in a burst on SIGCONT: the plant time between two rows jumps across the stop only with run-on.
    longest_step_s = float((rows["t"][1:] - rows["t"][:-1]).max())
    if policy == "pause":
        assert report["paused_s"] >= STOPPED_S * 0.95 - 1e-3, report   # the whole stop less one period
        assert longest_step_s < 0.02, longest_step_s
    else:
        assert report["paused_s"] == 0.0
        assert longest_step_s >= STOPPED_S * 0.95, longest_step_s
