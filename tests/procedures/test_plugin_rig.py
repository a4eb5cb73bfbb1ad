"""Rigs from other packages (bench.rigs.ENTRY_POINT_GROUP, docs/architecture.md "Adding a rig"): the shipped
tray and EMS rigs by name, an unknown rig refused with the known ones listed (exit 2, nothing written), and
the example package tests/data/toy_rig (a mass on a spring, its plug and one procedure) made visible with its
entry points: listed, configured, run through the bench's own runner at mil (record, events, trace, report)
without a line of bench code of its own, and refused at a level it does not have."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

import procedures
from bench import rigs
from bench.cli import main
from bench.config import ConfigError, load_config
from bench.records import estimate_run_bytes
from bench.runner import run_procedure
from procedures.common import ProcedureError
from tests.plugin_site import plugin_on_path, project_of

TOY = Path(__file__).resolve().parents[1] / "data" / "toy_rig"
BROKEN = {
    "not-a-rig": ("toy_rig:SPRING_SETTLE", "expected a bench.rigs.Rig"),
    "tray": ("toy_rig:TOY", "the name 'tray' is a shipped rig's"),
}


@pytest.fixture(scope="module", autouse=True)
def toy_rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    eps = dict(project_of(TOY)["entry-points"])  # type: ignore[call-overload]
    eps[rigs.ENTRY_POINT_GROUP] = {**eps[rigs.ENTRY_POINT_GROUP], **{n: v for n, (v, _) in BROKEN.items()}}
    with plugin_on_path(TOY, tmp_path_factory.mktemp("site"), entry_points=eps) as site:
        yield site


def test_the_shipped_rigs_by_name() -> None:
    tray, ems = rigs.get_rig("tray"), rigs.get_rig("ems")
    assert tray.levels == ("mil", "sil", "hil") and ems.levels == ("mil", "sil")
    assert tray.stability_phase and tray.safe_end and tray.loop_timing and tray.external_dut
    assert not (ems.stability_phase or ems.safe_end or ems.external_dut)
    assert ems.loop_timing      # (its sil sessions' controller loop records period and latency)
    assert (tray.telemetry, ems.telemetry) == ("bench.recorder:tray_layout", "bench.recorder:ems_layout")
    assert ems.level_problem("hil") == "the EMS rig runs at levels 'mil' and 'sil', not 'hil'"
    assert tray.level_problem("hil") is None
    assert ems.clock_problem("sil", "realtime") is None and tray.clock_problem("hil", "realtime") is None
    stepped = dataclasses.replace(ems, clocks=("lockstep",))     # (a rig whose CAN levels run lockstep only)
    assert stepped.clock_problem("sil", "realtime") == ("bus.clock = 'realtime': the EMS rig's CAN levels run "
                                                        "with bus.clock = 'lockstep'")
    assert stepped.clock_problem("mil", "realtime") is None and stepped.clock_problem("sil", "lockstep") is None
    assert rigs.rig_names()[:2] == ["tray", "ems"]
    # the EMS rig's estimate (bench.ems_records.ems_run_bytes): at sil its trace.parquet and, until they are
    # folded in, the sessions' journals, with their recordings and CAN logs; at mil the trace alone
    est = estimate_run_bytes(level="sil", rig="ems", rate_hz=1000.0, duration_s=2.0, figures=True,
                             telemetry_record=True)
    assert est.periods == 2001 and est.artefacts["sessions' journals"] == 2001 * (80 + 96)
    assert set(est.artefacts) == {"small files + reserve", "figures", "trace.parquet", "sessions' journals",
                                  "sessions' telemetry.rrd", "sessions' can.blf"}
    mil = estimate_run_bytes(level="mil", rig="ems", rate_hz=1000.0, duration_s=2.0, figures=False,
                             telemetry_record=True)
    assert set(mil.artefacts) == {"small files + reserve", "trace.parquet"}
    assert mil.artefacts["trace.parquet"] < est.artefacts["trace.parquet"]
    assert "can.blf" in estimate_run_bytes(level="sil", rig="tray", rate_hz=1000.0, duration_s=2.0,
                                           figures=False, telemetry_record=False).artefacts


def test_an_unknown_rig_lists_the_known_ones() -> None:
    with pytest.raises(rigs.RigError) as err:
        rigs.get_rig("tary")
    message = str(err.value)
    assert message.startswith("unknown rig 'tary': expected one of 'tray', 'ems', ") and "'toy'" in message
    assert message.endswith("did you mean 'tray'?"), message
    with pytest.raises(ConfigError) as cerr:
        load_config(overrides=["rig=tary"])
    assert "rig" in str(cerr.value) and "unknown rig 'tary'" in str(cerr.value), str(cerr.value)


def test_run_with_an_unknown_rig_exits_2_and_writes_nothing(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    assert main(["run", "levitation", "--out", str(out), "--set", "rig=nope", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "unknown rig 'nope': expected one of 'tray', 'ems'" in err and "Traceback" not in err, err
    assert not out.exists()


def test_the_entry_point_gives_the_rig_with_its_origin_and_the_broken_ones_are_named() -> None:
    toy = rigs.get_rig("toy")
    assert toy.levels == ("mil",) and toy.plug == "toy_rig.plug:make_plug"
    assert dict(toy.source) == {"plugin": True, "entry_point": f"{rigs.ENTRY_POINT_GROUP}:toy = toy_rig:TOY",
                                "distribution": "toy-rig", "version": "0.1.0"}
    known, problems = rigs.known_rigs()
    assert list(known) == ["tray", "ems", "toy"] and known["tray"] is rigs.RIGS["tray"]
    assert len(problems) == len(BROKEN)
    for name, (value, fragment) in BROKEN.items():
        assert any(f"entry point {name!r} = {value!r}" in p and fragment in p for p in problems), problems
    assert procedures.get_procedure("spring-settle").rig == "toy"


def test_a_plugin_procedure_on_an_unknown_rig_is_refused(tmp_path: Path) -> None:
    from importlib.metadata import EntryPoint

    from procedures import PluginProcedureError, _load_entry_point

    mod = tmp_path / "elsewhere_rig.py"
    mod.write_text("from procedures import Procedure\n"
                   "P = Procedure(name='p', module='x', summary='s', keys=(), rig='tory')\n")
    sys.path.insert(0, str(tmp_path))
    try:
        with pytest.raises(PluginProcedureError) as err:
            _load_entry_point(EntryPoint("p", "elsewhere_rig:P", procedures.ENTRY_POINT_GROUP))
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("elsewhere_rig", None)
    assert "rig = 'tory': unknown rig 'tory'" in str(err.value) and "did you mean 'toy'?" in str(err.value)


def test_the_toy_rig_runs_through_the_bench_runner(tmp_path: Path) -> None:
    res = run_procedure("spring-settle", tmp_path / "run", progress=False)
    assert res.outcome == "PASS", res.record
    out = res.out_dir
    record = json.loads((out / "record.json").read_text())
    assert record["outcome"] == "PASS" and record["dut_id"] == "toy-mil"
    meta = record["metadata"]
    assert meta["bench_config"]["rig"] == "toy" and meta["procedure_source"]["distribution"] == "toy-rig"
    assert [ph["name"] for ph in record["phases"]] == ["settle", "save_timeline"]   # no tray phases
    measured = {name: m for ph in record["phases"] for name, m in ph["measurements"].items()}
    assert 9.5 <= measured["final_x_mm"]["measured_value"] <= 10.5
    assert measured["overshoot_mm"]["outcome"] == "PASS"
    assert [e["event"] for e in json.loads((out / "events.json").read_text())] == ["step", "end"]
    with np.load(out / "trace.npz") as tr:
        assert len(tr["t"]) == 1501 and abs(float(tr["x"][-1]) - 0.010) < 1e-4
    assert "rig toy" in (out / "report.html").read_text()
    assert res.events == [(0.0, "step"), (1.5, "end")]


def test_the_toy_rig_refuses_a_level_it_does_not_have(tmp_path: Path) -> None:
    with pytest.raises(ProcedureError, match=r"the toy rig runs at level 'mil', not 'sil'"):
        run_procedure("spring-settle", tmp_path / "run", overrides=["level=sil"], progress=False)
    assert not (tmp_path / "run").exists()


def test_list_shows_the_toy_rig_and_its_procedure(tmp_path: Path) -> None:
    res = subprocess.run([sys.executable, "-m", "bench.cli", "list"], capture_output=True, text=True,
                         timeout=300, check=False, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "spring-settle   (from toy-rig 0.1.0: maglev_bench.procedures:spring-settle = toy_rig:SPRING_SETTLE)" \
        in res.stdout
    rigs_part = res.stdout.split("rigs (the rig key", 1)[1]
    assert "\n  tray\n" in rigs_part and "\n  ems\n" in rigs_part
    assert "\n  toy   (from toy-rig 0.1.0: maglev_bench.rigs:toy = toy_rig:TOY)\n" in rigs_part
    assert "entry point 'not-a-rig'" in res.stderr


@pytest.mark.parametrize("rig", ["ems", "toy"])
def test_an_external_controller_is_refused_on_a_rig_without_the_contract(rig: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_config(overrides=[f"rig={rig}", "dut.kind=external", "dut.name=x", "level=mil"])
    problems = err.value.args[0] if isinstance(err.value.args[0], list) else str(err.value).splitlines()
    assert [p.split(":")[0] for p in problems][:2] == ["dut.kind = 'external' with level = 'mil'",
                                                       f"dut.kind = 'external' with rig = '{rig}'"], problems
    assert "the external-controller contract (docs/dut.md) is the tray rig's; expected rig = 'tray'" \
        in str(err.value)
    load_config(overrides=["dut.kind=external", "dut.name=x", "level=sil", "bus.interface=remote"])   # the tray's
