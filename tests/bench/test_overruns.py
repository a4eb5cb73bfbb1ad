"""A real-time plant emulator that the host did not schedule (SIGSTOP from outside, as a VM pause does):
the overrun is counted in DIR/plant_overruns.json, and with ``rt.emulator_overrun = "pause"`` the plant
time waits for it, with ``run-on`` the physics jumps across it."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from bench.config import load_config
from bench.orchestrator import CanBench
from bench.trace_file import run_rows

STOPPED_S = 0.2


@pytest.mark.xdist_group("realtime")   # (wall-clock verdicts: tests/conftest.py REALTIME)
@pytest.mark.parametrize("policy", ["pause", "run-on"])
def test_an_emulator_overrun_is_counted_and_the_policy_applied(tmp_path: Path, policy: str) -> None:
    cfg = load_config(overrides=["level=sil", "bus.clock=realtime", f"rt.emulator_overrun={policy}",
                                 "telemetry.enabled=false"])
    with CanBench(cfg, tmp_path) as bench:
        bench.run_until(0.3)
        plant = next(c for c in bench.procs.children if c.name == "plant-emulator")
        os.kill(plant.proc.pid, signal.SIGSTOP)
        try:
            time.sleep(STOPPED_S)
        finally:
            os.kill(plant.proc.pid, signal.SIGCONT)
        bench.run_until(0.6)
    report = json.loads((tmp_path / "plant_overruns.json").read_text())
    assert report["policy"] == policy and report["overrun_s"] == pytest.approx(3e-3)
    assert report["overruns"] >= 1 and report["longest_gap_s"] >= STOPPED_S * 0.95, report
    # The stop as the physics saw it: the step in plant time between the last row (one per SYNC) before
    # the overrun and the first after it. (Other steps between rows may be long too: a controller the
    # host did not schedule sends no SYNC while the plant runs on.)
    stop = next(o for o in report["first"] if o["gap_s"] >= STOPPED_S * 0.95)
    t = run_rows(tmp_path, "plant")["t"]
    after = int(np.searchsorted(t, stop["t_s"] - 1e-6))   # (the report rounds to 1 us)
    assert 1 <= after < t.shape[0], (after, stop)
    step_s = float(t[after] - t[after - 1])
    if policy == "pause":
        assert report["paused_s"] >= STOPPED_S * 0.95 - 1e-3, report   # the whole stop less one period
        assert step_s < STOPPED_S / 2, (step_s, stop)
    else:
        assert report["paused_s"] == 0.0
        assert step_s >= STOPPED_S * 0.95, (step_s, stop)
