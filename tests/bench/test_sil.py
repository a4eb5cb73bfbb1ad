"""The CAN bench (level sil): the same procedures over the embedded hub (separate processes) and over the
in-process virtual bus, against model-in-the-loop.

Equality is exact: MIL runs the same device models, quantisation and command timing as the emulator, and
the frames encode already-quantised values losslessly, so the only thing SIL adds (the wire) changes no bit.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench.config import load_config
from bench.orchestrator import BenchProcessError, CanBench
from bench.replay import replay
from bench.runner import RunResult, run_procedure
from bench.trace_file import run_rows

SHORT = ["levitation.hold_s=1.0"]
TIMING = {"periods", "deadline_misses", "latency_under_one_period"}


def _values(result: RunResult) -> dict[str, Any]:
    record = json.loads((result.out_dir / "record.json").read_text())
    return {name: m.get("measured_value") for ph in record["phases"] for name, m in ph["measurements"].items()
            if not (name in TIMING or name.startswith(("loop_period", "latency")))}


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, RunResult]:
    tmp = tmp_path_factory.mktemp("sil")
    out = {}
    for key, level in (("mil", ["level=mil"]), ("hub", ["level=sil", "bus.interface=remote"]),
                       ("virtual", ["level=sil", "bus.interface=virtual", "bus.log=candump"])):
        out[key] = run_procedure("levitation", tmp / key, overrides=[*SHORT, *level], progress=False, figures=False)
    return out


@pytest.mark.parametrize("transport", ["hub", "virtual"])
def test_lockstep_sil_equals_mil_exactly(runs: dict[str, RunResult], transport: str) -> None:
    mil, sil = runs["mil"], runs[transport]
    assert sil.outcome == mil.outcome == "PASS"
    assert _values(sil) == _values(mil)
    assert sil.trace is not None and mil.trace is not None
    n = mil.trace.length
    assert sil.trace.length == n
    for name in ("z", "roll", "pitch", "current", "current_cmd", "gap_meas", "force"):
        np.testing.assert_array_equal(getattr(sil.trace, name)[:n], getattr(mil.trace, name)[:n], err_msg=name)


def test_run_directory_of_a_sil_run(runs: dict[str, RunResult]) -> None:
    out = runs["hub"].out_dir
    for name in ("can.blf", "config.json", "trace.parquet", "record.json", "junit.xml"):
        assert (out / name).stat().st_size > 0, name
    # the journals and the frames went once trace.parquet and can.blf held them; the supervisor's text too
    assert not any((out / name).exists() for name in ("plant.bin", "controller.bin", "frames.bin", "can.log"))
    assert (runs["virtual"].out_dir / "can.log").exists() and not (runs["virtual"].out_dir / "can.blf").exists()
    record = json.loads((out / "record.json").read_text())
    timing = {k: m["measured_value"] for ph in record["phases"] for k, m in ph["measurements"].items()}
    assert timing["periods"] == runs["hub"].trace.length  # type: ignore[union-attr]
    assert timing["deadline_misses"] == 0                  # lockstep waits: nothing is late
    assert timing["latency_p50_ms"] > 0


def test_the_trace_read_back_is_the_trace_in_memory(runs: dict[str, RunResult]) -> None:
    """trace.parquet of a sil run is the run's trace bit for bit (NaN included), and the journals it
    replaced come back from it with every field, as many rows as the run's periods."""
    from dataclasses import fields

    from bench.trace_file import load_trace

    for key in ("hub", "mil"):
        mem = runs[key].trace
        assert mem is not None
        back = load_trace(runs[key].out_dir)
        assert back.length == mem.length
        for f in fields(mem):
            if f.name != "length":
                a, b = getattr(back, f.name), getattr(mem, f.name)[: mem.length]
                assert a.dtype == b.dtype and np.ascontiguousarray(a).tobytes() == np.ascontiguousarray(b).tobytes(), \
                    f.name
    out = runs["hub"].out_dir
    plant, ctrl = run_rows(out, "plant"), run_rows(out, "controller")
    assert plant.shape[0] == ctrl.shape[0] == runs["hub"].trace.length  # type: ignore[union-attr]
    assert np.all(np.diff(plant["n"]) == 1) and np.all(ctrl["missing"] == 0)
    assert np.all(np.isfinite(ctrl["latency_s"])) and np.all(ctrl["cpu_s"] >= 0)


def test_cantools_decodes_every_frame_of_the_log(runs: dict[str, RunResult]) -> None:
    log = runs["virtual"].out_dir / "can.log"
    dbc = Path(__file__).resolve().parents[2] / "drivers" / "tray.dbc"
    with log.open() as stdin:
        proc = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(dbc)],
                              stdin=stdin, capture_output=True, text=True, timeout=120, check=True)
    lines = proc.stdout.splitlines()
    assert len(lines) == len(log.read_text().splitlines()) > 5 * 1000
    undecoded = [ln for ln in lines if " :: " not in ln or "Unknown" in ln]
    assert undecoded == []
    names = {ln.split(" :: ")[1].split("(")[0] for ln in lines}
    assert {"SYNC", "GAP_LEFT", "GAP_RIGHT", "POSITION", "COIL_CMD", "BENCH_CMD", "HEARTBEAT_CONTROLLER"} <= names


def test_replay_reproduces_the_recorded_commands(runs: dict[str, RunResult]) -> None:
    """From the BLF log (the default) and from candump text: every command, every period the run had
    (counted from trace.parquet's controller rows: the journal is gone)."""
    for key, name in (("hub", "can.blf"), ("virtual", "can.log")):
        res = replay(runs[key].out_dir / name)
        assert res.identical, (name, res)
        assert res.expected_periods == res.compared == runs[key].trace.length  # type: ignore[union-attr]


def test_the_blf_log_holds_every_frame_of_the_candump_one(runs: dict[str, RunResult]) -> None:
    """Same run, the two formats: the same frames in the same order (ids, data, FD and BRS flags,
    direction); timestamps equal to the candump text's microsecond."""
    import can

    blf = list(can.LogReader(str(runs["hub"].out_dir / "can.blf")))
    text = list(can.LogReader(str(runs["virtual"].out_dir / "can.log")))
    periodic = {0x010, 0x100, 0x110, 0x111, 0x120}       # SYNC, COIL_CMD, GAP_LEFT, GAP_RIGHT, POSITION
    pick = lambda ms: [(m.arbitration_id, bytes(m.data), m.is_fd, m.bitrate_switch, m.is_rx)  # noqa: E731
                       for m in ms if m.arbitration_id in periodic]
    assert len(pick(blf)) == len(pick(text)) > 5 * 1000
    assert [p[:4] for p in pick(blf)] == [p[:4] for p in pick(text)]


def test_replay_detects_a_changed_controller(runs: dict[str, RunResult], tmp_path: Path) -> None:
    src = runs["hub"].out_dir
    (tmp_path / "can.blf").write_bytes((src / "can.blf").read_bytes())
    cfg = json.loads((src / "config.json").read_text())
    cfg["controller"]["kp_a_per_m"] = 1600.0
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    res = replay(tmp_path / "can.blf")
    assert not res.identical
    assert res.mismatches > 0.5 * res.compared


def test_a_killed_controller_is_noticed_and_named(tmp_path: Path) -> None:
    cfg = load_config(overrides=["level=sil", "bus.interface=remote"])
    with CanBench(cfg, tmp_path / "run") as bench:
        bench.run_until(0.2)
        bench.levitate()
        bench.run_until(2.0)                                    # lifted by 1.7 s
        controller = next(c for c in bench.procs.children if c.name == "controller")
        os.kill(controller.proc.pid, signal.SIGKILL)
        with pytest.raises(BenchProcessError, match=r"controller process \(pid \d+\) exited with code -9"):
            bench.run_until(5.0)
        levitated = bench.trace()
        assert levitated.length >= 2000 and abs(levitated.z[-1]) < 50e-6   # the record so far is readable, lifted
        bench.run_plant_without_controller(1.5)
    plant = run_rows(tmp_path / "run", "plant")
    # The coil drivers' watchdogs (10 ms, then 400 A/s) brought the currents to zero: the tray is on its pads.
    assert np.all(plant["current"][-1] < 1e-3)
    assert plant["pose"][-1, 0] == pytest.approx(-5.07e-3, abs=0.2e-3)
    assert np.nanmin(plant["gap"]) > 1e-3                     # never touched a magnet on the way


def test_sil_over_udp_multicast_inside_a_namespace(runs: dict[str, RunResult], tmp_path: Path, netns: str) -> None:
    """The whole bench (orchestrator, emulator and controller processes) inside a network namespace this
    test creates, over python-can's udp_multicast: the same numbers as MIL."""
    out = tmp_path / "udp"
    proc = subprocess.run(
        ["ip", "netns", "exec", netns, sys.executable, "-m", "bench.cli", "run", "levitation", "--out", str(out),
         "--quiet", "--no-figures", "--set", "level=sil", "--set", "bus.interface=udp_multicast",
         *[a for o in SHORT for a in ("--set", o)]],
        capture_output=True, text=True, timeout=300, check=False, cwd=Path(__file__).resolve().parents[2])
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    record = json.loads((out / "record.json").read_text())
    values = {name: m.get("measured_value") for ph in record["phases"] for name, m in ph["measurements"].items()
              if not (name in TIMING or name.startswith(("loop_period", "latency")))}
    assert values == _values(runs["mil"])


@pytest.mark.xdist_group("realtime")   # (wall-clock verdicts: tests/conftest.py REALTIME)
def test_hil_runs_only_the_controller_and_asks_the_operator(tmp_path: Path) -> None:
    """level hil against a stand-in for real hardware: a hub and a plant-emulator process this test starts
    itself. The bench must start only the controller, wait for the rig's nodes, and turn the emulator's own
    step (placing the eccentric load) into an operator request. Real time on this 2-core machine cannot
    hold the loop, so this checks the mechanics and the record, not the physics' limits."""
    from bench.config import config_to_dict
    from drivers.hub import CanHub
    from procedures.plug import AutoOperator

    asked: list[str] = []
    operator = type("RecordingOperator", (AutoOperator,), {"confirm": lambda self, msg: asked.append(msg)})
    # (the shortest schedule eccentric-load accepts: 12 s for the pose loops to converge, a 5 s residual window)
    schedule = ["eccentric.lift_s=0.2", "eccentric.pose_on_s=2.9", "eccentric.pose_off_s=20.0",
                "eccentric.land_s=21.5", "eccentric.end_s=24.0"]
    with CanHub() as hub:
        # (the stand-in hardware publishes no telemetry: the bench's plane is the bench's, not the rig's)
        rig_cfg = load_config(overrides=["bus.clock=realtime", "load.mass_kg=10", "load.x_m=0.25", "load.y_m=0.25",
                                         "telemetry.enabled=false"])
        rig_dir = tmp_path / "rig"
        rig_dir.mkdir()
        (rig_dir / "config.json").write_text(json.dumps(
            {**config_to_dict(rig_cfg), "bus": {"interface": "remote", "channel": hub.url, "clock": "realtime",
                                                "hub_token_file": hub.token_file}}))
        rig = subprocess.Popen([sys.executable, "-P", "-m", "bench.hosts.plant_process",
                                "--config", str(rig_dir / "config.json"), "--out", str(rig_dir)],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            res = run_procedure("eccentric-load", tmp_path / "hil", progress=False, figures=False,
                                overrides=["level=hil", "bus.interface=remote", f"bus.channel={hub.url}",
                                           f"bus.hub_token_file={hub.token_file}", "bus.clock=realtime", *schedule],
                                operator=operator)
        finally:
            rig.terminate()
            rig.wait(10)
    assert asked and "10 kg" in asked[0] and "x = +0.250 m" in asked[0]
    assert res.outcome in ("PASS", "FAIL")               # ran to the end (not an error)
    out = res.out_dir
    assert (out / "controller.log").exists() and not (out / "plant.log").exists()   # only the controller
    assert not (out / "plant.bin").exists()
    assert res.trace is not None and res.trace.length > 5000   # the controller's view is the record
    assert (rig_dir / "plant.bin").stat().st_size > 0          # the "hardware" did run
    # A real-time result is read with its machine: the steal over the run and a scheduling probe per CPU.
    record = json.loads((out / "record.json").read_text())
    timing = {k: m["measured_value"] for ph in record["phases"] for k, m in ph["measurements"].items()}
    cpus = sorted(os.sched_getaffinity(0))
    assert all(f"CPU {c} (" in timing["machine_probe"] for c in cpus), timing["machine_probe"]
    assert 0.0 <= timing["machine_wakeup_late_p99_ms"] <= timing["machine_wakeup_late_max_ms"]
    assert timing["steal_s"] is None or timing["steal_s"] >= 0.0     # (NaN is written as null)


def test_hil_needs_realtime_and_a_bus(tmp_path: Path) -> None:
    from procedures.common import ProcedureError

    with pytest.raises(ProcedureError, match="realtime"):
        run_procedure("levitation", tmp_path / "x", overrides=["level=hil"], progress=False)
    with pytest.raises(ProcedureError, match=r"bus\.channel"):
        run_procedure("levitation", tmp_path / "x", overrides=["level=hil", "bus.clock=realtime"], progress=False)
