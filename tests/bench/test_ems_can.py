"""bench.ems_can: the EMS rig's CAN session on the bench's shared machinery: its processes in the process set
(registered, watched every 20 ms, each death named), the hub hosted by its emulator at sil (or a hub process
of its own, bus.hub_server = fast), the CAN log as bus.log says."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from bench.config import load_config
from bench.ems_bench import initial_gap_scenario, simulate_mil
from bench.ems_can import EmsCanSession, simulate_sil
from bench.ems_records import session_case, session_journals
from bench.errors import BenchProcessError
from bench.records import process_alive


def _cfg(*extra: str):  # type: ignore[no-untyped-def]
    return load_config(overrides=["rig=ems", "level=sil", "bus.interface=remote", "telemetry.enabled=false",
                                  *extra])


def _left(out: Path) -> list[str]:
    owner = json.loads((out / "orchestrator.json").read_text())
    return [n for n, p in owner["processes"].items() if process_alive(p["pid"], p["start_ticks"])]


@pytest.mark.parametrize("server", ["auto", "fast"])
def test_a_session_runs_over_either_hub_and_logs_every_frame(tmp_path: Path, server: str) -> None:
    cfg = _cfg(f"bus.hub_server={server}")
    sc = initial_gap_scenario(cfg, 4e-3, 0.1)
    out = tmp_path / "s"
    sil = simulate_sil(cfg, "fl", sc, out)
    mil = simulate_mil(cfg, "fl", sc)
    for name, arr in mil.arrays().items():         # (lockstep: bit for bit the model-in-the-loop run)
        np.testing.assert_array_equal(sil.arrays()[name], arr, err_msg=name)
    owner = json.loads((out / "orchestrator.json").read_text())
    assert {"ems-plant", "ems-controller"} <= set(owner["processes"])
    # hosted (auto at sil): the emulator is the hub, no process or log of its own; fast: a hub process
    assert ("hub" in owner["processes"]) == (server == "fast") and (out / "hub.log").exists() == (server == "fast")
    frames = list(can.LogReader(str(out / "can.blf")))   # (bus.log = blf, the default)
    ids = {m.arbitration_id for m in frames}
    periods = round(sc.duration_s * cfg.control.rate_hz)
    assert len(frames) >= 3 * periods and len(ids) >= 4, (len(frames), sorted(map(hex, ids)))
    assert not (out / "can.log").exists()
    assert _left(out) == []
    # its journals stay for the run's end (the plug folds them into trace.parquet, bench.ems_records): the
    # case they hold is the trace, and session.json names it
    case = session_case(tmp_path, out)
    assert (case.label, case.design, case.tag, case.session) == ("fl/s", "fl", "s", "s")
    for name, arr in sil.arrays().items():
        assert case.trace.arrays()[name].tobytes() == arr.tobytes(), name


def test_bus_log_candump_keeps_the_text_log(tmp_path: Path) -> None:
    cfg = _cfg("bus.log=candump")
    simulate_sil(cfg, "fl", initial_gap_scenario(cfg, 4e-3, 0.05), tmp_path / "s")
    assert (tmp_path / "s" / "can.log").stat().st_size > 0 and not (tmp_path / "s" / "can.blf").exists()


@pytest.mark.parametrize("victim", ["ems-plant", "ems-controller"])
def test_a_killed_node_is_noticed_named_and_leaves_nothing_running(tmp_path: Path, victim: str) -> None:
    """SIGKILL from outside (as a crash) mid-run: the watch notices it within its period, run() raises
    BenchProcessError naming the process (a dead emulator is the cause even though the hub it hosted died
    with it), the session's events say so, and no process is left."""
    cfg = _cfg()
    sc = initial_gap_scenario(cfg, 4e-3, 60.0)        # (far longer than the test waits)
    out = tmp_path / "s"
    with EmsCanSession(cfg, "fl", sc, out) as session:
        pid = next(c.proc.pid for c in session.procs.children if c.name == victim)

        def later() -> None:
            deadline = time.monotonic() + 60
            while session._done < 200 and time.monotonic() < deadline:
                time.sleep(0.005)
            os.kill(pid, signal.SIGKILL)

        threading.Thread(target=later, daemon=True).start()
        t0 = time.monotonic()
        with pytest.raises(BenchProcessError, match=f"{victim} process \\(pid {pid}\\) exited with code -9"):
            session.run()
        assert time.monotonic() - t0 < 30
        assert victim in session.procs.deaths and not session.procs.deaths[victim].after_hub
        labels = [label for _, label in session.events]
        assert labels[0].startswith(f"process death: {victim} process (pid {pid}) exited with code -9"), labels
        if victim == "ems-plant":
            assert any("the CAN hub died with the ems-plant process that hosts it" in e for e in labels), labels
    assert _left(out) == []
    # what the crash leaves: both journals readable up to it (flushed every 50 periods), the periods both
    # recorded a case of their own
    plant, ctrl = session_journals(out)
    case = session_case(tmp_path, out, complete=False)
    assert min(plant.shape[0], ctrl.shape[0]) >= 150 and case.trace.length >= 150, (plant.shape, ctrl.shape)
    np.testing.assert_array_equal(case.trace.gap, plant["gap"][: case.trace.length])


@pytest.mark.xdist_group("realtime")
def test_a_realtime_session_levitates_as_the_model_says_on_the_wall_clock(tmp_path: Path) -> None:
    """bus.clock = realtime: SYNC on the wall clock, the emulator's physics on its plant clock, each command
    acting from its arrival. Against the model-in-the-loop run of the same release (4 mm below z0): the same
    settled gap (the loop's equilibrium does not depend on timing: within 1 um, the sensor's quantum), the
    transient within 5 % of the release (a command acts 0.3-0.9 ms after its SYNC instead of one period,
    and samples are taken at the SYNCs' arrival: measured 72 um), the periods paced at the rate, and
    few samples late (2 % measured on a loaded machine; at most 10 %: CI runs other tests beside it)."""
    cfg = _cfg("bus.clock=realtime")
    sc = initial_gap_scenario(cfg, 4e-3, 0.5)
    out = tmp_path / "s"
    t0 = time.monotonic()
    sil = simulate_sil(cfg, "fl", sc, out)
    wall = time.monotonic() - t0
    mil = simulate_mil(cfg, "fl", sc)
    a, b = sil.arrays(), mil.arrays()
    periods = round(sc.duration_s * cfg.control.rate_hz)
    missing = float(np.sum(a["missing"]))
    transient = float(np.max(np.abs(np.interp(b["t"], a["t"], a["gap"]) - b["gap"])))
    spacing = np.diff(a["t"])           # (the plant's truth at each SYNC's arrival: the wall clock's pace)
    seen = (f"{a['t'].shape[0]} periods, {missing:g} samples missing, final gap {a['gap'][-1] * 1e3:.5f} mm "
            f"(mil {b['gap'][-1] * 1e3:.5f}), transient difference {transient * 1e6:.1f} um, median spacing "
            f"{float(np.median(spacing)) * 1e3:.4f} ms")
    assert a["t"].shape[0] >= periods - 2, seen
    assert abs(a["gap"][-1] - b["gap"][-1]) < 1e-6, seen
    assert transient < 0.05 * 4e-3, seen
    assert missing <= 0.10 * periods, seen
    assert abs(float(np.median(spacing)) - 1.0 / cfg.control.rate_hz) < 0.1 / cfg.control.rate_hz, seen
    assert wall >= sc.duration_s
    overruns = json.loads((out / "plant_overruns.json").read_text())
    assert overruns["policy"] == cfg.rt.emulator_overrun and overruns["overruns"] >= 0
    if os.geteuid() == 0:            # (SCHED_FIFO needs root or CAP_SYS_NICE; the log says which it got)
        assert "real-time scheduling" in (out / "ems_controller.log").read_text()
    assert _left(out) == []
