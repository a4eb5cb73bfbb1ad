"""A full disk: refused before anything is written when the run cannot fit; when something else fills the
disk mid-run, the control loops go on, the supervisor aborts the procedure while the landing still fits
(the tray lands under control), and the record, written last from the space reserve, says what filled and
what could not be written. Never a traceback, never a torn file.

Each test mounts a tmpfs of a chosen size as ``--out`` (root only; skipped elsewhere). "Something else"
is a filler process that waits for a moment of the run (the run directory claimed, the tray levitating)
and then writes a file until it has left the room it was asked to leave (0: none at all).
"""

from __future__ import annotations

import json
import subprocess
import sys
import xml.etree.ElementTree as ET
from collections.abc import Callable
from pathlib import Path

import numpy as np

from bench.config import load_config
from bench.orchestrator import low_water_bytes
from bench.records import SPACE_MARGIN, estimate_run_bytes
from bench.trace_file import run_rows
from controller.statemachine import State
from procedures import get_procedure
from procedures.common import CONTROLLED_LANDING_SPEED_MM_S

_FILLER = """
import os, sys, time
from pathlib import Path
run, filler, wait_file, wait_text = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], sys.argv[4]
leave = int(sys.argv[5])
deadline = time.monotonic() + 240
def ready():
    p = run / wait_file
    try:
        return p.exists() and wait_text in p.read_text(errors="replace")
    except OSError:
        return False
while not ready():
    assert time.monotonic() < deadline, "the moment never came"
    time.sleep(0.005)
with filler.open("wb", buffering=0) as f:   # (unbuffered: a write the disk refuses leaves nothing to flush at close)
    try:
        while True:
            st = os.statvfs(filler.parent)
            room = st.f_bavail * st.f_frsize - leave
            if room <= 0:
                break
            f.write(b"\\0" * min(room, 1 << 20))
            f.flush()
    except OSError:
        pass
print("filled", flush=True)
"""


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], capture_output=True, text=True, timeout=300,
                          check=False)


def _filler(run: Path, filler: Path, wait_file: str, wait_text: str, leave: int) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-c", _FILLER, str(run), str(filler), wait_file, wait_text, str(leave)],
                            stdout=subprocess.PIPE, text=True)


def _reap(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.communicate()


def _estimate(procedure: str, overrides: list[str], *, figures: bool) -> int:
    proc = get_procedure(procedure)
    cfg = load_config(overrides=overrides, base=dict(proc.defaults))
    return estimate_run_bytes(level=cfg.level, rig=cfg.rig, rate_hz=cfg.control.rate_hz,
                              duration_s=proc.duration_s(cfg), figures=figures,
                              telemetry_record=cfg.telemetry.enabled and cfg.telemetry.record).total


def _no_torn_files(run: Path) -> None:
    """Every file of the record whole: the JSON parses, the XML parses, nothing empty, no temporary left."""
    for path in run.rglob("*"):
        if path.is_file():
            assert path.stat().st_size > 0 or path.name.endswith(".log"), f"{path.name} is empty"
            assert ".tmp-" not in path.name, path
            if path.suffix == ".json":
                json.loads(path.read_text())
            if path.suffix == ".xml":
                ET.parse(path)


def test_a_run_that_cannot_fit_is_refused_before_anything_is_written(small_disk: Callable[[int], Path]) -> None:
    """The issue's case: eccentric-load at mil (45 s: about 10 MB of trace.parquet plus 3 MB of .rrd, the
    figures and the reserve) on 12 MB."""
    disk = small_disk(12 * 1024 * 1024)
    proc = _cli("run", "eccentric-load", "--out", str(disk / "run"), "--set", "level=mil", "--quiet")
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "MB free on its filesystem, the run needs about" in proc.stderr and "trace.parquet" in proc.stderr
    assert str(disk / "run") in proc.stderr
    assert list(disk.iterdir()) == []


def test_a_disk_filled_by_another_writer_at_mil_gives_a_record_that_says_so(
        small_disk: Callable[[int], Path]) -> None:
    """The estimate passes; another process fills the disk as soon as the run directory is claimed. The
    run's big files do not fit: each is named, none is left torn; record.json, junit.xml and events.json
    come from the space reserve; the outcome is ERROR (not PASS), exit 1."""
    overrides = ["level=mil"]
    size = int(_estimate("levitation", overrides, figures=True) * SPACE_MARGIN) + (2 << 20)
    disk = small_disk(size)
    filler = _filler(disk / "run", disk / "filler", "record.json", "INCOMPLETE", 0)
    try:
        proc = _cli("run", "levitation", "--out", str(disk / "run"), "--set", "level=mil", "--quiet")
        assert filler.wait(60) == 0
    finally:
        _reap(filler)
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    assert "maglev-bench: trace.parquet not written: No space left on device" in proc.stderr
    assert "levitation: ERROR  (record in" in proc.stdout
    run = disk / "run"
    record = json.loads((run / "record.json").read_text())
    assert record["outcome"] == "ERROR"
    detail = {d["code"]: d["description"] for d in record["outcome_details"]}["RECORD_INCOMPLETE"]
    assert "trace.parquet not written" in detail
    assert not (run / "trace.parquet").exists()
    _no_torn_files(run)
    assert {"record.json", "junit.xml", "events.json"} <= {p.name for p in run.iterdir()}


def _sil_fill(small_disk: Callable[[int], Path], leave: Callable[[int], int]) -> tuple[Path, dict, str]:
    """A sil levitation whose disk is filled once the tray levitates, leaving ``leave(low_water)`` bytes."""
    overrides = ["level=sil", "levitation.hold_s=3"]
    low_water = low_water_bytes(load_config(overrides=overrides))
    size = int(_estimate("levitation", overrides, figures=False) * SPACE_MARGIN) + low_water + (4 << 20)
    disk = small_disk(size)
    filler = _filler(disk / "run", disk / "filler", "controller_events.jsonl", "state LEVITATING", leave(low_water))
    try:
        proc = _cli("run", "levitation", "--out", str(disk / "run"), *(a for o in overrides for a in ("--set", o)),
                    "--quiet", "--no-figures")
        assert filler.wait(60) == 0
    finally:
        _reap(filler)
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    run = disk / "run"
    record = json.loads((run / "record.json").read_text())
    assert record["outcome"] == "ERROR"
    details = " ".join(d["description"] for d in record["outcome_details"])
    assert "is nearly full" in details and "the procedure is aborted and the tray lands" in details, details
    teardown = {ph["name"]: ph for ph in record["phases"]}["safe_end"]["measurements"]["teardown"]
    assert teardown["measured_value"].startswith("landed under control"), teardown
    events = [e["event"] for e in json.loads((run / "events.json").read_text())]
    assert any(e.startswith("disk full: ") for e in events)
    assert not any(e.startswith("process death") for e in events), events   # the loops never died
    _no_torn_files(run)
    return run, record, proc.stderr


def test_a_disk_filled_mid_run_at_sil_aborts_while_the_landing_still_fits(
        small_disk: Callable[[int], Path]) -> None:
    """Another writer leaves less than the low-water mark: the supervisor aborts, the tray lands under
    control (the plant's own rows show the touch-down), and every row of the run is in the record."""
    run, _, _ = _sil_fill(small_disk, lambda low_water: int(low_water * 0.8))
    plant = run_rows(run, "plant")
    ctrl = run_rows(run, "controller")
    assert np.all(np.diff(plant["n"]) == 1) and np.all(np.diff(ctrl["n"]) == 1)     # nothing lost
    states = ctrl["state"][np.r_[0, np.flatnonzero(np.diff(ctrl["state"])) + 1]]
    assert [State(int(s)) for s in states[-3:]] == [State.LEVITATING, State.LANDING, State.IDLE]
    z, t = plant["pose"][:, 0], plant["t"]
    t_land = float(ctrl["t"][np.flatnonzero(ctrl["state"] == State.LANDING)[0]])
    vz = np.gradient(z, t)
    near = (t >= t_land) & (z < z.min() + 0.5e-3)
    assert float(max(0.0, -np.min(vz[near]))) * 1e3 <= CONTROLLED_LANDING_SPEED_MM_S
    assert float(np.nanmax(plant["current"][-1])) < 0.05


def test_a_disk_filled_to_the_last_byte_at_sil_still_lands_and_records(
        small_disk: Callable[[int], Path]) -> None:
    """Nothing left at all: the processes' writes fail (their loops go on, rows are counted as lost), the
    tray still lands under control (the supervisor reads the controller's state from its status frames
    when the rows stop), and record.json, junit.xml and events.json come from the reserve."""
    run, record, stderr = _sil_fill(small_disk, lambda low_water: 0)
    assert "not written" in stderr
    assert (run / "junit.xml").exists() and (run / "events.json").exists()
    details = " ".join(d["description"] for d in record["outcome_details"])
    assert "of the" in details and "periods the bench ran: the disk refused the others" in details, details
    recording = json.loads((run / "recording.json").read_text())
    assert recording["ok"] is False and "the disk filled" in recording["error"]
