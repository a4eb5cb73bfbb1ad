"""Ctrl-C while the tray levitates at ``sil``: the tear-down lands it under control before the processes stop,
and the run's record (events.json, record.json, trace.parquet, can.blf) says so.

The run is aborted the way an operator aborts it (SIGINT to ``maglev-bench run``, twice). OpenHTF gives an
aborted phase ``cancel_timeout_s`` (2 s) to end and then runs the tear-down whether it has or not; the phase
is then usually still inside a ``run-until`` query, its command still running in the command plane's worker.
The run here sets that timeout to 0.05 s so this overlap (what a slow, shared machine produces, and what
used to drop the tray: two threads drained the controller's replies) happens on every run.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench.config import load_config
from bench.trace_file import run_rows
from controller.statemachine import State
from procedures.common import CONTROLLED_LANDING_SPEED_MM_S, pad_floor_z

# The CLI, with OpenHTF's cancel timeout shortened (see the module docstring).
CLI_WITH_SHORT_CANCEL = ("import sys; from openhtf.util import configuration; "
                         "configuration.CONF.load(cancel_timeout_s=0.05); "
                         "from bench.cli import main; sys.exit(main(sys.argv[1:]))")


def touchdown_speed_mm_s(t: np.ndarray, z: np.ndarray, after_s: float) -> float:
    """Largest downward speed within 0.5 mm above the pads after ``after_s`` (as the landing phase judges)."""
    vz = np.gradient(z, t)
    near = (z < pad_floor_z(load_config()) + 0.5e-3) & (t >= after_s)
    assert near.any(), "the tray never came down to its pads"
    return float(max(0.0, -np.min(vz[near]))) * 1e3


def test_ctrl_c_at_sil_lands_the_tray_under_control_and_records_it(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-c", CLI_WITH_SHORT_CANCEL, "run", "levitation", "--out", str(out),
                             "--quiet", "--no-figures", "--set", "level=sil", "--set", "levitation.hold_s=60"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        events_path = out / "controller_events.jsonl"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None and not (
                events_path.exists() and "state LEVITATING" in events_path.read_text()):
            time.sleep(0.05)
        time.sleep(0.5)                     # hovering, a run-until step in flight
        proc.send_signal(signal.SIGINT)
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)     # ignored: it must neither hang nor cut the landing short
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 1, err
    assert "Ctrl-C: aborting" in err and "Traceback" not in err

    record = json.loads((out / "record.json").read_text())
    assert record["outcome"] == "ABORTED"
    teardown = {ph["name"]: ph for ph in record["phases"]}["safe_end"]
    assert teardown["measurements"]["teardown"]["measured_value"].startswith("landed under control")

    # The controller ran through a controlled landing (LANDING -> IDLE) and was stopped only then.
    ctrl = run_rows(out, "controller")
    states = [State(int(s)) for s in ctrl["state"][np.r_[0, np.flatnonzero(np.diff(ctrl["state"])) + 1]]]
    assert states[-3:] == [State.LEVITATING, State.LANDING, State.IDLE], states
    t_landing = float(ctrl["t"][np.flatnonzero(ctrl["state"] == State.LANDING)[0]])
    controller_events = (out / "controller_events.jsonl").read_text()
    assert "stopped with the tray levitated" not in controller_events

    # The plant's truth: a touch-down at landing speed, not a drop (a fall of the 5 mm hover gap hits the
    # pads at sqrt(2 g h) = 313 mm/s), the tray on its pads and the coils off at the end.
    plant = run_rows(out, "plant")
    z = plant["pose"][:, 0]
    speed = touchdown_speed_mm_s(plant["t"], z, t_landing)
    assert speed <= CONTROLLED_LANDING_SPEED_MM_S < 0.1 * math.sqrt(2 * 9.81 * 5e-3) * 1e3, speed
    assert abs(z[-1] - pad_floor_z(load_config())) < 0.3e-3
    assert float(np.nanmax(plant["current"][-1])) < 0.05
    assert plant["n"][-1] >= ctrl["n"][-1] - 1 and np.all(np.diff(plant["n"]) == 1)

    # events.json holds the tear-down, in order, and no spurious "process death" from the stop.
    events = [e["event"] for e in json.loads((out / "events.json").read_text())]
    order = [next(i for i, e in enumerate(events) if e.startswith(prefix)) for prefix in (
        "tear-down: the procedure left the tray LEVITATING", "land", "state LANDING", "state IDLE",
        "tear-down: landed under control")]
    assert order == sorted(order), events
    assert not any(e.startswith("process death") for e in events), events
    assert (out / "can.blf").stat().st_size > 0 and (out / "trace.parquet").exists()


def test_sigterm_aborts_like_ctrl_c_the_tray_lands_and_the_record_is_written(tmp_path: Path) -> None:
    """`kill PID` (SIGTERM) of `maglev-bench run` while the tray levitates (mil): not a silent death, but the
    Ctrl-C path: the phases abort, the tear-down lands the tray, record.json says ABORTED, exit 1."""
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "run", "levitation", "--out", str(out), "--quiet",
                             "--no-figures", "--set", "level=mil", "--set", "levitation.hold_s=300"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while True:
            assert proc.poll() is None and time.monotonic() < deadline, "never levitating"
            try:
                state = json.loads((out / "record.json").read_text())["provisional"]["bench"].get("state")
            except (OSError, ValueError, KeyError):
                state = None
            if state == "LEVITATING":
                break
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 1 and "SIGTERM: aborting" in err and "Traceback" not in err, err
    record = json.loads((out / "record.json").read_text())
    assert record["outcome"] == "ABORTED"
    teardown = {ph["name"]: ph for ph in record["phases"]}["safe_end"]["measurements"]["teardown"]
    assert teardown["measured_value"].startswith("landed under control"), teardown
