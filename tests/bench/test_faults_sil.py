"""Deaths at the CAN level (sil, over the hub): every process SIGKILLed mid-run is noticed by the
supervisor within a bounded time, the procedure aborts with the cause in its record, and the record
(rows files, events, telemetry.rrd) stays readable up to the crash. A dead recorder does not abort."""

from __future__ import annotations

import json
import os
import re
import signal
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import pytest

from bench.config import load_config
from bench.orchestrator import WATCH_PERIOD_S, BenchProcessError, CanBench
from bench.recorder import FILE_CHUNK_S, read_recording_counts
from bench.records import process_alive
from bench.runner import run_procedure
from bench.trace_file import run_rows

DETECTION_LIMIT_S = 0.25   # WATCH_PERIOD_S = 20 ms polling, plus the load of a shared 2-core machine


def _rrd_counts(path: Path) -> dict[str, int]:
    with warnings.catch_warnings():   # a killed recorder leaves no footer: Rerun falls back to a scan
        warnings.simplefilter("ignore")
        return read_recording_counts(path)


@pytest.mark.xdist_group("realtime")   # (wall-clock verdicts: tests/conftest.py REALTIME)
@pytest.mark.parametrize("victim", ["controller", "plant-emulator", "recorder", "hub"])
def test_a_killed_process_is_noticed_and_the_record_stays_readable(tmp_path: Path, victim: str) -> None:
    # (the hub victim: the hub in a process of its own; the hosted hub dies with the plant emulator, below)
    cfg = load_config(overrides=["level=sil", "levitation.hold_s=1.0",
                                 *(["bus.hub_server=fast"] if victim == "hub" else [])])
    with CanBench(cfg, tmp_path) as bench:
        bench.levitate()
        # (the recorder holds FILE_CHUNK_S of bench time before a chunk goes to the file: killed later)
        t_kill = 1.5 + (FILE_CHUNK_S if victim == "recorder" else 0.0)
        bench.run_until(t_kill)
        time.sleep(0.4)                      # the recorder's flush period (0.25 s)
        pid = bench.procs.hub.pid if victim == "hub" else next(  # type: ignore[union-attr]
            c.proc.pid for c in [*bench.procs.children, bench.procs.recorder] if c is not None and c.name == victim)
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
            bench.run_until(t_kill + 0.5)
            assert bench.recorder_lost is not None and "telemetry.rrd ends there" in bench.recorder_lost
        else:
            with pytest.raises(BenchProcessError, match=victim.replace("plant-emulator", "plant-emulator process")
                               .replace("hub", "hub process")):
                bench.check_alive()
    plant = run_rows(tmp_path, "plant")
    ctrl = run_rows(tmp_path, "controller")
    assert plant.shape[0] >= 1400 and ctrl.shape[0] >= 1400     # everything up to the crash (1.5 s)
    assert (plant["n"][1:] - plant["n"][:-1] == 1).all()
    counts = _rrd_counts(tmp_path / "telemetry.rrd")
    # the recording at its rate up to the crash (a killed recorder's file lacks what it held for its next
    # chunk, FILE_CHUNK_S of bench time at most; every other death leaves the recorder to close it whole)
    expected = (t_kill - (FILE_CHUNK_S if victim == "recorder" else 0.0)) * cfg.telemetry.record_rate_hz * 0.9
    assert counts.get("plant/pose/heave_mm", 0) >= expected, counts
    print(f"{victim}: detected after {detection * 1e3:.1f} ms")


def test_a_death_aborts_the_procedure_and_the_record_names_it(tmp_path: Path) -> None:
    """kill -9 of the plant emulator while a procedure runs: record.json still written, outcome ERROR
    with the death as the cause; no earlier run directory is touched."""
    def killer(plug: object) -> None:
        import threading

        def later() -> None:
            time.sleep(3.0)
            bench = plug.bench  # type: ignore[attr-defined]
            for c in bench.procs.children:
                if c.name == "plant-emulator":
                    os.kill(c.proc.pid, signal.SIGKILL)
        threading.Thread(target=later, daemon=True).start()

    res = run_procedure("levitation", tmp_path / "run", overrides=["levitation.hold_s=20"], progress=False,
                        figures=False, on_plug=killer)
    assert res.outcome == "ERROR"
    record = json.loads((res.out_dir / "record.json").read_text())
    text = json.dumps(record["outcome_details"]) + json.dumps(record["phases"])
    assert "plant-emulator process" in text and "-9" in text
    assert run_rows(res.out_dir, "controller").shape[0] > 0


@pytest.mark.xdist_group("realtime")   # (wall-clock verdicts: tests/conftest.py REALTIME)
def test_fault_controller_crash_lands_on_the_watchdogs(tmp_path: Path) -> None:
    res = run_procedure("fault-controller-crash", tmp_path / "crash", progress=False, figures=False)
    assert res.outcome == "PASS", res.record.outcome_details if res.record else None
    values = {k: m["measured_value"] for ph in json.loads((res.out_dir / "record.json").read_text())["phases"]
              for k, m in ph["measurements"].items()}
    assert values["detection_s"] < 0.1 and values["time_to_safe_s"] < 1.0
    print({k: values[k] for k in ("landing_speed_mm_s", "peak_current_a", "time_to_safe_s", "detection_s")})


def _kill_when_levitating(victim: str, out: list[Path], *, crash: bool = False) -> Callable[[object], None]:
    """on_plug: SIGKILL ``victim`` (by the bench's kill, by PID) half a second into the hover; ``crash``:
    from outside instead (os.kill of its PID, as a crash would: not provoked)."""
    def on_plug(plug: object) -> None:
        import threading

        bench = plug.bench  # type: ignore[attr-defined]
        out.append(bench.out_dir)

        def later() -> None:
            events = bench.out_dir / "controller_events.jsonl"
            deadline = time.monotonic() + 120
            while not (events.exists() and "state LEVITATING" in events.read_text()):
                if time.monotonic() > deadline:
                    return
                time.sleep(0.02)
            time.sleep(0.5)
            if crash:
                os.kill(next(c.proc.pid for c in bench.procs.children if c.name == victim), signal.SIGKILL)
            else:
                bench.kill(victim)
        threading.Thread(target=later, daemon=True).start()
    return on_plug


def test_a_hub_death_mid_run_ends_in_a_defined_safe_state_said_once(tmp_path: Path) -> None:
    """The CAN hub SIGKILLed while the tray levitates: nothing can reach the nodes any more, so the tear-down
    does not try (no TransportError): it says which safe state the bench is in (the coil drivers' watchdogs
    de-energise the coils, the tray drops from its last state) once, the teardown measurement is set (and
    fails: a levitated tray was de-energised), and the record's cause is the hub, not the deaths it caused."""
    res = run_procedure("levitation", tmp_path / "run", overrides=["levitation.hold_s=20", "bus.hub_server=fast"],
                        progress=False, figures=False, on_plug=_kill_when_levitating("hub", []))
    assert res.outcome in ("ERROR", "FAIL")
    record = json.loads((res.out_dir / "record.json").read_text())
    safe_end = {ph["name"]: ph for ph in record["phases"]}["safe_end"]
    teardown = safe_end["measurements"]["teardown"]
    assert teardown["outcome"] == "FAIL" and safe_end["outcome"] == "FAIL", safe_end
    value = teardown["measured_value"]
    assert value.startswith("coils de-energised: the CAN hub died at bench time"), value
    assert "with the tray LEVITATING" in value and "watchdogs ramp the coils to zero" in value
    events = [e["event"] for e in json.loads((res.out_dir / "events.json").read_text())]
    assert len([e for e in events if e.startswith("tear-down:")]) == 1, events
    causes = " ".join(d["description"] for d in record["outcome_details"])
    assert "after the CAN hub process died" in causes, causes
    assert (res.out_dir / "recording.json").exists()


def test_the_hosted_hub_dies_with_its_plant_emulator_and_the_record_names_the_plant(tmp_path: Path) -> None:
    """bus.hub_server = hosted (the default at sil): the plant emulator SIGKILLed while the tray levitates takes
    the hub with it. The record's cause is the plant emulator's death (the hub's and the controller's are its
    consequences), the tear-down says once that the emulated rig is gone and does not try to land it, and no
    process is left."""
    res = run_procedure("levitation", tmp_path / "run", overrides=["levitation.hold_s=20"], progress=False,
                        figures=False, on_plug=_kill_when_levitating("plant-emulator", [], crash=True))
    assert res.outcome in ("ERROR", "FAIL")
    record = json.loads((res.out_dir / "record.json").read_text())
    causes = " ".join(d["description"] for d in record["outcome_details"])
    assert "plant-emulator process" in causes and "exited with code -9" in causes, causes
    safe_end = {ph["name"]: ph for ph in record["phases"]}["safe_end"]
    value = safe_end["measurements"]["teardown"]["measured_value"]
    assert value.startswith("coils de-energised: the CAN hub died with the plant-emulator process that hosts it "
                            "at bench time"), value
    assert "with the tray LEVITATING" in value and "nothing is left to land" in value, value
    events = [e["event"] for e in json.loads((res.out_dir / "events.json").read_text())]
    assert len([e for e in events if e.startswith("tear-down:")]) == 1, events
    deaths = [e for e in events if e.startswith("process death:")]
    assert deaths[0].startswith("process death: plant-emulator process"), deaths
    assert any("the CAN hub died with the plant-emulator process" in e for e in deaths), deaths
    owner = json.loads((res.out_dir / "orchestrator.json").read_text())
    assert "hub" not in owner["processes"]          # (no process of its own)
    alive = [name for name, p in owner["processes"].items() if process_alive(p["pid"], p["start_ticks"])]
    assert not alive, f"outlived their run: {alive}"


def test_a_recorder_death_still_leaves_recording_json_with_what_the_file_holds(tmp_path: Path) -> None:
    """The README promises recording.json: after a SIGKILL of the recorder it says so (ok false, the error
    naming the process and where telemetry.rrd ends) and counts what the file holds, read back."""
    res = run_procedure("levitation", tmp_path / "run", overrides=["levitation.hold_s=1"], progress=False,
                        figures=False, on_plug=_kill_when_levitating("recorder", []))
    assert res.outcome == "PASS"          # a dead recorder does not abort a run
    recording = json.loads((res.out_dir / "recording.json").read_text())
    assert recording["ok"] is False
    assert "recorder process" in recording["error"] and "telemetry.rrd ends there" in recording["error"]
    t_death = float(re.search(r"at bench time ([0-9.]+) s: telemetry.rrd ends there", recording["error"])[1])
    # at its rate up to the death, less the chunk it held (FILE_CHUNK_S of bench time at most)
    rate = load_config().telemetry.record_rate_hz
    assert recording["samples"].get("plant/pose/heave_mm", 0) >= (t_death - FILE_CHUNK_S) * rate * 0.9, recording
    assert recording["samples"] == _rrd_counts(res.out_dir / "telemetry.rrd")
    assert recording["rows"]["controller.bin"] == run_rows(res.out_dir, "controller").shape[0]
