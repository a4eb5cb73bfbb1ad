"""Deaths at the CAN level (sil, over the hub): every process SIGKILLed mid-run is noticed by the
supervisor within a bounded time, the procedure aborts with the cause in its record, and the record
(rows files, events, telemetry.rrd) stays readable up to the crash. A dead recorder does not abort."""

from __future__ import annotations

import json
import os
import signal
import time
import warnings
from pathlib import Path

import pytest

from bench.config import load_config
from bench.orchestrator import WATCH_PERIOD_S, BenchProcessError, CanBench
from bench.recorder import read_recording_counts
from bench.records import CONTROLLER_ROW, PLANT_ROW, read_rows
from bench.runner import run_procedure

DETECTION_LIMIT_S = 0.25   # WATCH_PERIOD_S = 20 ms polling, plus the load of a shared 2-core machine


def _rrd_counts(path: Path) -> dict[str, int]:
    with warnings.catch_warnings():   # a killed recorder leaves no footer: Rerun falls back to a scan
        warnings.simplefilter("ignore")
        return read_recording_counts(path)


@pytest.mark.parametrize("victim", ["controller", "plant-emulator", "recorder", "hub"])
def test_a_killed_process_is_noticed_and_the_record_stays_readable(tmp_path: Path, victim: str) -> None:
    cfg = load_config(overrides=["level=sil", "levitation.hold_s=1.0"])
    with CanBench(cfg, tmp_path) as bench:
        bench.levitate()
        bench.run_until(1.5)
        time.sleep(0.4)                      # the recorder's flush period (0.25 s)
        pid = bench._hub.pid if victim == "hub" else next(  # type: ignore[union-attr]
            c.proc.pid for c in [*bench._children, bench._recorder] if c is not None and c.name == victim)
        t0 = time.monotonic()
        os.kill(pid, signal.SIGKILL)        # from outside, as a crash would
        while victim not in bench.deaths:
            assert time.monotonic() - t0 < 5.0, "the supervisor never noticed"
            time.sleep(0.001)
        detection = bench.deaths[victim].wall_s - t0
        assert detection < DETECTION_LIMIT_S, detection
        assert WATCH_PERIOD_S <= 0.05
        if victim == "recorder":
            bench.check_alive()              # not a reason to abort: the rows files are the record
            bench.run_until(2.0)
            assert bench.recorder_lost is not None and "telemetry.rrd ends there" in bench.recorder_lost
        else:
            with pytest.raises(BenchProcessError, match=victim.replace("plant-emulator", "plant-emulator process")
                               .replace("hub", "hub process")):
                bench.check_alive()
    plant = read_rows(tmp_path / "plant.bin", PLANT_ROW)
    ctrl = read_rows(tmp_path / "controller.bin", CONTROLLER_ROW)
    assert plant.shape[0] >= 1400 and ctrl.shape[0] >= 1400     # everything up to the crash (1.5 s)
    assert (plant["n"][1:] - plant["n"][:-1] == 1).all()
    counts = _rrd_counts(tmp_path / "telemetry.rrd")
    assert counts["plant/pose/heave_mm"] >= 1000, counts
    print(f"{victim}: detected after {detection * 1e3:.1f} ms")


def test_a_death_aborts_the_procedure_and_the_record_names_it(tmp_path: Path) -> None:
    """kill -9 of the plant emulator while a procedure runs: record.json still written, outcome ERROR
    with the death as the cause; no earlier run directory is touched."""
    def killer(plug: object) -> None:
        import threading

        def later() -> None:
            time.sleep(3.0)
            bench = plug.bench  # type: ignore[attr-defined]
            for c in bench._children:
                if c.name == "plant-emulator":
                    os.kill(c.proc.pid, signal.SIGKILL)
        threading.Thread(target=later, daemon=True).start()

    res = run_procedure("levitation", tmp_path / "run", overrides=["levitation.hold_s=20"], progress=False,
                        figures=False, on_plug=killer)
    assert res.outcome == "ERROR"
    record = json.loads((res.out_dir / "record.json").read_text())
    text = json.dumps(record["outcome_details"]) + json.dumps(record["phases"])
    assert "plant-emulator process" in text and "-9" in text
    assert read_rows(res.out_dir / "controller.bin", CONTROLLER_ROW).shape[0] > 0


def test_fault_controller_crash_lands_on_the_watchdogs(tmp_path: Path) -> None:
    res = run_procedure("fault-controller-crash", tmp_path / "crash", progress=False, figures=False)
    assert res.outcome == "PASS", res.record.outcome_details if res.record else None
    values = {k: m["measured_value"] for ph in json.loads((res.out_dir / "record.json").read_text())["phases"]
              for k, m in ph["measurements"].items()}
    assert values["detection_s"] < 0.1 and values["time_to_safe_s"] < 1.0
    print({k: values[k] for k in ("landing_speed_mm_s", "peak_current_a", "time_to_safe_s", "detection_s")})
