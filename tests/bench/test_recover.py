"""A SIGKILLed orchestrator leaves no process behind and a readable record that says so.

``maglev-bench run`` is killed (SIGKILL, so no handler of its own runs) at start-up, while the tray
levitates, and during the tear-down's landing. Every process of the run (the PIDs it registered in
``DIR/orchestrator.json``, and any process whose command line names the run directory or the hub's
channel) must be gone within a few seconds: each got the parent-death signal. ``record.json`` is the
provisional one (outcome INCOMPLETE, naming the phase that ran), and ``maglev-bench recover DIR`` turns it
into the final record (outcome KILLED) from the rows the processes wrote.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from bench.records import CONTROLLER_ROW, PLANT_ROW, process_alive, read_owner, read_rows
from bench.trace_file import run_rows

SURVIVOR_WAIT_S = 10.0


def _run(out: Path, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "bench.cli", "run", "levitation", "--out", str(out), "--quiet",
                             "--no-figures", "--set", "levitation.hold_s=30", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait(what: str, cond: object, proc: subprocess.Popen[str], timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():  # type: ignore[operator]
        assert proc.poll() is None, f"the run ended before {what}: {proc.stderr.read() if proc.stderr else ''}"
        assert time.monotonic() < deadline, f"never {what}"
        time.sleep(0.01)


def _text(path: Path) -> str:
    try:
        return path.read_text(errors="replace")
    except OSError:
        return ""


def _provisional(out: Path) -> dict:
    try:
        record = json.loads((out / "record.json").read_text())
    except (OSError, ValueError):
        return {}
    return record.get("provisional") or {}


def _processes_of(out: Path, orchestrator: int) -> dict[int, str]:
    """Every live process (by /proc) whose command line names the run directory or the run's hub channel."""
    found = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state not in ("Z", "X") and (str(out) in cmd or f"maglev-hub-{orchestrator}-" in cmd):
            found[int(entry)] = cmd[:160]
    return found


MOMENTS = {
    # moment: (when to kill, the phase the provisional record names)
    "start-up": (lambda out: {"plant-emulator", "controller", "recorder"} <= set(read_owner(out).get("processes")
                                                                                  or {}), "start-up"),
    "mid-run": (lambda out: "state LEVITATING" in _text(out / "controller_events.jsonl"), "lift_and_hover"),
    "tear-down": (lambda out: _provisional(out).get("running") == "safe_end", "safe_end"),
}


@pytest.mark.parametrize("moment", list(MOMENTS))
def test_a_killed_orchestrator_leaves_no_process_and_a_record_that_says_so(tmp_path: Path, moment: str) -> None:
    out = tmp_path / "run"
    proc = _run(out)
    registered: dict[str, dict] = {}
    try:
        when, phase = MOMENTS[moment]
        if moment == "tear-down":      # Ctrl-C while levitating: the tear-down lands the tray (1.7 s)
            _wait("levitating", lambda: MOMENTS["mid-run"][0](out), proc)
            proc.send_signal(signal.SIGINT)
        _wait(moment, lambda: when(out), proc)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        owner = read_owner(out)
        registered = owner.get("processes") or {}
        # (the hub: hosted by the plant emulator, bus.hub_server = auto at sil; no process of its own)
        assert owner["pid"] == proc.pid and {"plant-emulator", "controller", "recorder"} <= set(registered)
        # More SIGTERMs on top of the parent-death one, as a user's `kill` (or a second stop) sends them: a
        # handler signalled inside its own stop once hung the plant emulator for ever (bench.stop_signal)
        for _ in range(3):
            for p in registered.values():
                if process_alive(p["pid"], p["start_ticks"]):
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(p["pid"], signal.SIGTERM)
        deadline = time.monotonic() + SURVIVOR_WAIT_S
        while True:
            alive = {n: p["pid"] for n, p in registered.items() if process_alive(p["pid"], p["start_ticks"])}
            found = _processes_of(out, proc.pid)
            if not alive and not found:
                break
            assert time.monotonic() < deadline, f"still running {SURVIVOR_WAIT_S:.0f} s after the kill: {alive} {found}"
            time.sleep(0.05)
        record = json.loads((out / "record.json").read_text())
        assert record["outcome"] == "INCOMPLETE" and record["provisional"]["orchestrator_pid"] == proc.pid
        assert record["provisional"]["running"] == phase, record["provisional"]
        assert "if that process is gone the run was killed there" in record["outcome_details"][0]["description"]

        journals = {n: read_rows(out / f"{n}.bin", dtype) for n, dtype in (("plant", PLANT_ROW),
                                                                            ("controller", CONTROLLER_ROW))
                    if (out / f"{n}.bin").exists()}
        rec = _recover(out)
        assert rec.returncode == 1 and "Traceback" not in rec.stderr, rec.stderr
        final = json.loads((out / "record.json").read_text())
        assert final["outcome"] == "KILLED"
        description = final["outcome_details"][0]["description"]
        assert f"the orchestrator (pid {proc.pid}) was killed while {phase!r} ran" in description
        ET.parse(out / "junit.xml")
        if moment != "start-up":
            assert "the controller's last row: period" in description
            assert (out / "trace.parquet").exists() and not (out / "frames.bin").exists()
            # a journal is removed only when trace.parquet holds its every row (read back byte for byte); one
            # with rows the other process had not recorded (the kill cut them apart) stays
            assert journals and "plant" in journals
            assert not (out / "plant.bin").exists()
            for n, rows in journals.items():
                assert run_rows(out, n).tobytes() == rows.tobytes(), n
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for p in registered.values():      # (only if the test failed: what this run started, by PID)
            if process_alive(p["pid"], p["start_ticks"]):
                os.kill(p["pid"], signal.SIGKILL)


def _recover(out: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "bench.cli", "recover", str(out)], capture_output=True, text=True,
                          timeout=120, check=False)


def test_a_killed_run_at_mil_is_recovered_as_killed_and_a_live_one_is_not_touched(tmp_path: Path) -> None:
    """recover refuses a run whose orchestrator is alive; once it is killed, the record says KILLED and
    that at mil nothing of the signals remains (they were in its memory)."""
    out = tmp_path / "run"
    proc = _run(out, "--set", "level=mil", "--set", "levitation.hold_s=120")
    try:
        _wait("levitating", lambda: _provisional(out).get("bench", {}).get("state") == "LEVITATING", proc)
        live = _recover(out)
        assert live.returncode == 2, live.stderr
        assert f"the run is not over: still running: orchestrator (pid {proc.pid})" in live.stderr
        assert json.loads((out / "record.json").read_text())["outcome"] == "INCOMPLETE"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    rec = _recover(out)
    assert rec.returncode == 1 and "Traceback" not in rec.stderr, rec.stderr
    final = json.loads((out / "record.json").read_text())
    assert final["outcome"] == "KILLED"
    assert "at mil the signals were in the orchestrator's memory" in final["outcome_details"][0]["description"]


def test_a_killed_ems_run_is_recovered_from_its_sessions_journals(tmp_path: Path) -> None:
    """An EMS run at sil killed in its second session: the first session's journals and the second's, as far
    as it got, become trace.parquet's cases (the first complete, the second not); each journal the file
    reproduces goes; no process of any session is left."""
    from bench.ems_records import load_ems_cases, session_dirs, session_journals

    out = tmp_path / "ems"
    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "run", "ems-initial-gap", "--out", str(out),
                             "--quiet", "--no-figures", "--set", "level=sil", "--set", "ems.run_s=20",
                             "--set", "telemetry.enabled=false"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    registered: list[dict] = []
    second = out / "sessions"

    def in_second_session() -> bool:
        dirs = session_dirs(out)
        return len(dirs) >= 2 and _size(dirs[1] / "ems_controller.bin") >= 4 * 50 * 96   # (200 periods)

    try:
        # (ems.run_s=20: the first session runs 20 s of bench time; the kill comes in the second, long before
        # it ends; the first must have finished, as the sessions run one after the other)
        _wait("in its second session", in_second_session, proc, timeout_s=240.0)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        registered = [p for d in session_dirs(out) for p in (read_owner(d).get("processes") or {}).values()]
        assert registered
        deadline = time.monotonic() + SURVIVOR_WAIT_S
        while any(process_alive(p["pid"], p["start_ticks"]) for p in registered):
            assert time.monotonic() < deadline, "a session's process outlived the orchestrator"
            time.sleep(0.05)
        journals = {d.name: session_journals(d) for d in session_dirs(out)}
        rec = _recover(out)
        assert rec.returncode == 1 and "Traceback" not in rec.stderr, rec.stderr
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for p in registered:      # (only if the test failed: what this run started, by PID)
            if process_alive(p["pid"], p["start_ticks"]):
                os.kill(p["pid"], signal.SIGKILL)
    final = json.loads((out / "record.json").read_text())
    assert final["outcome"] == "KILLED"
    description = final["outcome_details"][0]["description"]
    assert "the last session, 01-fl-p6mm: the controller's last row period" in description, description
    assert final["recovered"]["rows"]["00-fl-p0p2mm/ems_controller.bin"] == 20_000
    cases = load_ems_cases(out)
    assert [c.label for c in cases][:2] == ["fl/p0p2mm", "fl/p6mm"] and len(cases) == len(journals)
    assert cases[0].complete and cases[0].trace.length == 20_000
    assert not cases[1].complete and 200 <= cases[1].trace.length < 20_000
    for case in cases:
        plant, ctrl = journals[Path(case.session).name]
        n = case.trace.length
        np.testing.assert_array_equal(case.trace.gap, plant["gap"][:n])
        np.testing.assert_array_equal(case.trace.voltage_cmd, ctrl["voltage_cmd"][:n])
    assert not (second / "00-fl-p0p2mm" / "ems_plant.bin").exists()
    assert not (second / "00-fl-p0p2mm" / "ems_controller.bin").exists()


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0
