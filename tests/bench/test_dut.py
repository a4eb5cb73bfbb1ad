"""An external device under test (``dut.kind = "external"``, docs/dut.md): a controller written against the
DBC alone (tests/dut_pd.py, another process) levitates and lands the tray at ``sil``, judged by the
levitation procedure; one that stops answering mid-hover is caught and the coil drivers' watchdogs land the
tray; the configuration is refused at the edge where there is no bus; the contract's tables are the DBC's.
"""

from __future__ import annotations

import ast
import contextlib
import json
import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from bench import dut_doc
from bench.config import BenchConfig, ConfigError, load_config
from bench.orchestrator import BenchStartError, CanBench
from bench.rt import apply_policy
from bench.runner import RunResult, run_procedure
from bench.trace_file import run_rows
from drivers.hub import CanHub

ROOT = Path(__file__).resolve().parents[2]
DUT = ROOT / "tests" / "dut_pd.py"
DBC = ROOT / "drivers" / "tray.dbc"
NAME = "pd-dut-py"
SHORT = ["levitation.lift_s=0.2", "levitation.hold_s=0.5", "telemetry.enabled=false"]
PROJECT_PACKAGES = {"bench", "controller", "drivers", "plantsim", "procedures", "tests"}


@contextlib.contextmanager
def external_dut(log: Path, *args: str, policy: BenchConfig | None = None) -> Iterator[CanHub]:
    """A hub and the DUT process on it (both ended by their own PIDs); yields the hub (the DUT connects with
    its token in the URL, as a plain python-can ``remote`` client does; the bench reads it from the hub's
    token file). ``policy``: the hub gets the scheduling the bench gives its own embedded hub (real time:
    SCHED_FIFO, bench/rt.py)."""
    with CanHub() as hub, log.open("wb") as out:
        if policy is not None:
            apply_policy(policy, "hub", pid=hub.pid)
        proc = subprocess.Popen([sys.executable, str(DUT), "--dbc", str(DBC), "--interface", "remote",
                                 "--channel", hub.client_url, *args], stdout=out, stderr=subprocess.STDOUT)
        try:
            yield hub
        finally:
            if proc.poll() is None:
                proc.terminate()
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)


def _run(tmp: Path, hub: CanHub, *extra: str) -> RunResult:
    return run_procedure("levitation", tmp / "run", progress=False, figures=False, overrides=[
        "dut.kind=external", f"dut.name={NAME}", "bus.interface=remote", f"bus.channel={hub.url}",
        f"bus.hub_token_file={hub.token_file}", *SHORT, *extra])


def _measurements(out: Path) -> tuple[dict[str, Any], dict[str, str], dict[str, Any]]:
    record = json.loads((out / "record.json").read_text())
    values = {n: m.get("measured_value") for ph in record["phases"] for n, m in ph["measurements"].items()}
    outcomes = {n: m.get("outcome") for ph in record["phases"] for n, m in ph["measurements"].items()}
    return values, outcomes, record


def _assert_names_the_dut(out: Path, record: dict[str, Any]) -> None:
    assert record["dut_id"] == NAME
    meta = record["metadata"]
    assert isinstance(meta, dict)
    assert meta["bench_config"]["dut"]["kind"] == "external"
    events = [e["event"] for e in json.loads((out / "events.json").read_text())]
    assert any(e.startswith(f"controller under test: external controller {NAME!r}") for e in events), events
    assert not (out / "controller.log").exists()          # the bench started no controller of its own


def test_dut_levitates_and_lands_in_lockstep(tmp_path: Path) -> None:
    """As a user runs it: the default configuration (telemetry, the recorder, the command plane on)."""
    with external_dut(tmp_path / "dut.log") as hub:
        res = _run(tmp_path, hub, "telemetry.enabled=true")
    values, outcomes, record = _measurements(res.out_dir)
    assert res.outcome == "PASS", {n: (values[n], o) for n, o in outcomes.items() if o != "PASS"}
    _assert_names_the_dut(res.out_dir, record)
    assert values["fault"] == "none" and values["landed"] is True
    assert values["deadline_misses"] == 0          # lockstep: every period answered
    # the bench's record of the DUT is the bus's: every period's COIL_CMD, the DUT's own states in order
    ctrl = run_rows(res.out_dir, "controller")
    assert np.all(np.diff(ctrl["n"]) == 1) and np.all(ctrl["missing"] == 0)
    states = [int(s) for i, s in enumerate(ctrl["state"]) if i == 0 or s != ctrl["state"][i - 1]]
    assert states == [0, 1, 2, 4, 0]               # IDLE LIFTING LEVITATING LANDING IDLE
    # and the COIL_CMD frames in the CAN log are the DUT's (the bench sent none)
    assert any(m.arbitration_id == 0x100 for m in can.LogReader(str(res.out_dir / "can.blf")))
    assert (res.out_dir / "telemetry.rrd").stat().st_size > 0         # the recorder ran without a controller process


@pytest.mark.xdist_group("realtime")   # (wall-clock verdicts: tests/conftest.py REALTIME)
def test_dut_levitates_and_lands_in_real_time(tmp_path: Path) -> None:
    """Real time: the bench paces SYNC on the wall clock (SCHED_FIFO, as for its own controller) and the DUT,
    another Python process behind python-can-remote's stock client, answers through the hub. On this
    loaded 2-core machine the chain SYNC -> emulator -> hub -> DUT -> hub takes a little more than a period
    (measured p50 1.2-1.5 ms; the bench's own controller misses ~10 % of its deadlines here), so the
    procedure's limits are judged and recorded but not all required; required: real-time pacing, the DUT in
    the loop through its whole state machine, the tray lifted off its pads, hovering near the nominal gap,
    and landed (IDLE, on the pads, coils off)."""
    realtime = ["bus.clock=realtime", "dut.lost_after_s=2.0"]
    with external_dut(tmp_path / "dut.log", "--sched-fifo", "50", policy=load_config(overrides=realtime)) as hub:
        res = _run(tmp_path, hub, *realtime)
    values, outcomes, record = _measurements(res.out_dir)
    assert res.outcome in ("PASS", "FAIL"), outcomes          # ran to the end, judged (no bench error)
    _assert_names_the_dut(res.out_dir, record)
    assert values["fault"] == "none", values["fault"]        # it never stopped answering
    period_ms = 1e3 / load_config(overrides=SHORT).control.rate_hz
    assert abs(float(values["loop_period_p50_ms"]) - period_ms) < 0.1 * period_ms    # SYNC paced in real time
    ctrl = run_rows(res.out_dir, "controller")
    states = [int(s) for i, s in enumerate(ctrl["state"]) if i == 0 or s != ctrl["state"][i - 1]]
    assert states == [0, 1, 2, 4, 0], states                 # IDLE LIFTING LEVITATING LANDING IDLE, reported
    sync = cmd = 0
    for m in can.LogReader(str(res.out_dir / "can.blf")):
        sync += m.arbitration_id == 0x010
        cmd += m.arbitration_id == 0x100
    assert cmd > 0.5 * sync, (cmd, sync)                     # the DUT answered (in time or late)
    plant = run_rows(res.out_dir, "plant")
    z = plant["pose"][:, 0]
    assert float(np.max(z)) > float(z[0]) + 2e-3             # lifted off its pads (they hold it 5 mm low)
    assert abs(float(values["hover_gap_mm"]) - 5.0) < 1.0, values   # hovered near 5 mm (pads: 10, magnets: 0)
    assert values["landed"] is True                          # and back on them, IDLE, coils off


def test_dut_that_stops_mid_hover_is_caught_and_the_watchdogs_land_the_tray(tmp_path: Path) -> None:
    """The DUT stops answering at 2.0 s (hovering since 1.7 s): the bench records it by name, runs the plant
    on, the coil drivers' watchdogs ramp the coils to zero and the tray lands on its pads."""
    die_s = 2.0
    with external_dut(tmp_path / "dut.log", "--die-after-s", str(die_s)) as hub:
        res = _run(tmp_path, hub, "dut.answer_timeout_s=0.5")
    values, _, record = _measurements(res.out_dir)
    assert res.outcome == "FAIL"                       # the DUT failed: the procedure says so, it is no bench error
    _assert_names_the_dut(res.out_dir, record)
    fault = str(values["fault"])
    assert fault.startswith(f"external controller {NAME!r} stopped answering at bench time"), fault
    t_lost = float(fault.split("bench time ")[1].split(" s")[0])
    assert die_s <= t_lost < die_s + 0.05
    assert "watchdogs" in str(values["teardown"]) and values["landed"] is False
    plant = run_rows(res.out_dir, "plant")
    t, setpoint, z = plant["t"], plant["setpoint"], plant["pose"][:, 0]
    hovering = (t > die_s - 0.25) & (t < die_s)
    assert np.nanmax(setpoint[hovering]) > 1.0         # it was carrying the tray
    # 10 ms watchdog, then 400 A/s from at most 8 A: de-energised 30 ms after the last command at the latest
    off = t >= die_s + 0.03 + 1e-9
    assert np.all(setpoint[off] == 0.0), float(np.max(setpoint[off]))
    z_end = float(z[-1])
    assert z_end < float(np.mean(z[hovering])) - 4e-3, z_end            # dropped ~5 mm onto the pads
    assert abs(float(np.mean(z[-100:])) - z_end) < 1e-4                # and lies there
    ctrl = run_rows(res.out_dir, "controller")
    assert int(ctrl["state"][-1]) == 5                                   # FAULT: the bench's view from then on
    assert math.isnan(float(ctrl["current_cmd"][-1][0]))                 # no command came


def test_dut_that_heartbeats_but_stops_commanding_is_caught_in_lockstep(tmp_path: Path) -> None:
    """Alive (its heartbeat comes) but no COIL_CMD: three periods in a row without one is stopped answering."""
    with external_dut(tmp_path / "dut.log", "--mute-after-s", "2.0") as hub:
        res = _run(tmp_path, hub, "dut.answer_timeout_s=0.2")
    values, _, _ = _measurements(res.out_dir)
    assert res.outcome == "FAIL"
    fault = str(values["fault"])
    assert f"external controller {NAME!r} stopped answering" in fault
    assert "no COIL_CMD for 3 periods in a row" in fault and "its heartbeat still comes" in fault, fault
    plant = run_rows(res.out_dir, "plant")
    assert np.all(plant["setpoint"][plant["t"] >= 2.0 + 0.03 + 1e-9] == 0.0)    # the watchdogs: coils off


def test_bench_start_names_a_dut_that_never_comes_up(tmp_path: Path) -> None:
    with CanHub() as hub:
        cfg = load_config(overrides=["dut.kind=external", "dut.name=ghost", "bus.interface=remote",
                                     f"bus.channel={hub.url}", f"bus.hub_token_file={hub.token_file}",
                                     "telemetry.enabled=false",
                                     "dut.heartbeat_timeout_s=0.5"])
        with pytest.raises(BenchStartError) as err, CanBench(cfg, tmp_path / "run"):
            pass
    msg = str(err.value)
    assert "no heartbeat from the external controller 'ghost' within dut.heartbeat_timeout_s = 0.5 s" in msg
    assert "HEARTBEAT_CONTROLLER" in msg and hub.url in msg


@pytest.mark.parametrize(("overrides", "expected"), [
    (["level=mil", "dut.name=x"], "dut.kind = 'external' with level = 'mil': refused: level 'mil' runs everything "
                                  "in one process: there is no bus"),
    (["level=hil", "dut.name=x"], "with level = 'hil': refused"),
    (["bus.interface=virtual", "dut.name=x"], "with bus.interface = 'virtual': refused"),
    ([], "dut.name = '': dut.kind = 'external' needs the controller's identity"),
    (["dut.name=has space"], "dut.name = 'has space': expected 1-64 letters"),
])
def test_external_configuration_is_checked_at_the_edge(overrides: list[str], expected: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_config(overrides=["dut.kind=external", *overrides])
    assert expected in str(err.value)


def test_cli_refuses_external_at_mil_with_exit_2_and_writes_nothing(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from bench.cli import main

    out = tmp_path / "run"
    code = main(["run", "levitation", "--out", str(out), "--quiet", "--set", "level=mil", "--set",
                 "dut.kind=external", "--set", "dut.name=x"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "level 'mil' runs everything in one process: there is no bus" in err
    assert not out.exists()


def test_dut_script_imports_nothing_of_the_project() -> None:
    """tests/dut_pd.py is what any DUT would be: the DBC, python-can, cantools, the standard library."""
    tree = ast.parse(DUT.read_text())
    imported: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, "relative import"
            imported.add((node.module or "").split(".")[0])
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name | ast.Attribute):
            called = node.func.id if isinstance(node.func, ast.Name) else node.func.attr
            assert called not in ("__import__", "import_module", "exec", "eval"), f"dynamic import: {called}"
    assert imported, "no imports found"
    foreign = imported - {"can", "cantools"} - set(sys.stdlib_module_names)
    assert not foreign, f"tests/dut_pd.py imports {sorted(foreign)}: only python-can, cantools and the stdlib"
    assert not imported & PROJECT_PACKAGES
    assert "sys.path" not in DUT.read_text()


def test_contract_tables_are_the_dbc() -> None:
    doc = (ROOT / "docs" / "dut.md").read_text()
    assert dut_doc.generated_part(doc) == dut_doc.render(), "docs/dut.md is stale: run python -m bench.dut_doc"
    db = dut_doc.load_dbc()
    for m in db.messages:                               # every frame is in the table with its id
        assert f"| {m.name} | 0x{m.frame_id:03X} | {m.length} |" in doc


def test_contract_tables_catch_a_changed_dbc(tmp_path: Path) -> None:
    """The drift check can fail: a DBC with one signal moved renders different tables."""
    changed = tmp_path / "tray.dbc"
    changed.write_text(DBC.read_text().replace(" SG_ enable : 16|1@1+", " SG_ enable : 17|1@1+"))
    assert dut_doc.render(dut_doc.load_dbc(changed)) != dut_doc.render()
    added = tmp_path / "added.dbc"
    added.write_text(DBC.read_text().replace("BO_ 1793 HEARTBEAT_CONTROLLER", "BO_ 1800 NEW_FRAME: 1 CONTROLLER\n"
                                             " SG_ x : 0|8@1+ (1,0) [0|255] \"\" SUPERVISOR\n\nBO_ 1793 "
                                             "HEARTBEAT_CONTROLLER"))
    with pytest.raises(dut_doc.DocError, match="NEW_FRAME"):
        dut_doc.render(dut_doc.load_dbc(added))
