"""The EMS procedures end to end (mil and sil), MIL = SIL in lockstep, rig selection, the CLI."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench.cli import main
from bench.config import load_config
from bench.ems_bench import initial_gap_scenario, simulate_mil
from bench.ems_can import simulate_sil
from bench.ems_records import EMS_CONTROLLER_ROW, EMS_PLANT_ROW, load_ems_cases, session_rows
from bench.records import FIGURES_BYTES, RESERVE_BYTES, estimate_run_bytes
from bench.runner import RunResult, run_procedure
from procedures import get_procedure
from procedures.common import ProcedureError

SHORT = ["ems.run_s=0.5"]


def _ran(result: RunResult) -> list[str]:
    """The cases a run ran, in order, as its events say (``ran design/tag``)."""
    return [e["event"][4:] for e in json.loads((result.out_dir / "events.json").read_text())
            if e["event"].startswith("ran ")]


def _values(result: RunResult, *, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    record = json.loads((result.out_dir / "record.json").read_text())
    return {n: m.get("measured_value") for ph in record["phases"] if ph["name"] not in skip
            for n, m in ph["measurements"].items()}


def test_mil_equals_sil_over_the_hub_processes(tmp_path: Path) -> None:
    """Lockstep: the emulator and the controller as processes over the embedded hub give the in-process
    trace bit for bit (the frames carry already-quantised values losslessly)."""
    cfg = load_config(overrides=["rig=ems", "level=sil", "bus.interface=remote", "ems.design=fl-i"])
    sc = initial_gap_scenario(cfg, 6e-3, 0.25)
    mil = simulate_mil(cfg, "fl-i", sc)
    sil = simulate_sil(cfg, "fl-i", sc, tmp_path / "s")
    assert sil.length == mil.length == 250
    for name, arr in mil.arrays().items():
        np.testing.assert_array_equal(sil.arrays()[name], arr, err_msg=name)
    assert (tmp_path / "s" / "can.blf").stat().st_size > 0      # (bus.log = blf, the default)


def test_initial_gap_mil_and_sil_virtual_identical(tmp_path: Path) -> None:
    mil = run_procedure("ems-initial-gap", tmp_path / "mil", overrides=[*SHORT, "level=mil"], progress=False)
    sil = run_procedure("ems-initial-gap", tmp_path / "sil", overrides=[*SHORT, "level=sil",
                                                                         "bus.interface=virtual"], progress=False)
    assert mil.outcome == sil.outcome == "PASS"
    # (the CAN level adds the loop-timing phase, over every session: wall-clock figures, not physics)
    assert _values(mil) == _values(sil, skip=("loop_timing",))
    timing = _values(sil)
    assert timing["periods"] == sum(1 for _ in (sil.out_dir / "sessions").iterdir()) * 500
    assert timing["deadline_misses"] == 0 and timing["latency_p50_ms"] > 0 and timing["loop_period_p50_ms"] > 0
    v = _values(mil)
    assert v["fl_p6mm_42v_captured"] is False and v["fl_p6mm_captured"] is True
    for out in (mil.out_dir, sil.out_dir):
        assert {"record.json", "junit.xml", "trace.parquet", "events.json"} <= {p.name for p in out.iterdir()}
        assert not (out / "trace.npz").exists()
        assert (out / "figures" / "p6mm.png").stat().st_size > 0
    # the records: every case in trace.parquet, MIL = SIL bit for bit there too; at sil the sessions'
    # journals in it (each session's rows as its processes wrote them) and gone from the sessions
    mil_cases, sil_cases = load_ems_cases(mil.out_dir), load_ems_cases(sil.out_dir)
    assert [c.label for c in mil_cases] == [c.label for c in sil_cases] == list(_ran(mil))
    assert "fl/p6mm" in [c.label for c in mil_cases]
    for m, c in zip(mil_cases, sil_cases, strict=True):
        assert c.complete and c.session.startswith("sessions/") and m.session == ""
        assert m.trace.length == c.trace.length == 500
        for name, arr in m.trace.arrays().items():
            assert c.trace.arrays()[name].tobytes() == arr.tobytes(), (c.label, name)
        assert session_rows(sil.out_dir / c.session, "controller")["latency_s"].shape == (500,)
    assert not list(sil.out_dir.rglob("*.bin"))
    # the space the run was checked against covers its peak: what it left, plus the journals it removed
    cfg = load_config(overrides=[*SHORT, "rig=ems", "level=sil", "bus.interface=virtual"])
    est = estimate_run_bytes(level="sil", rig="ems", rate_hz=cfg.control.rate_hz,
                             duration_s=get_procedure("ems-initial-gap").duration_s(cfg), figures=True,
                             telemetry_record=cfg.telemetry.enabled and cfg.telemetry.record)
    left = sum(p.stat().st_size for p in sil.out_dir.rglob("*") if p.is_file())
    journals = sum(c.trace.length for c in sil_cases) * (EMS_PLANT_ROW.itemsize + EMS_CONTROLLER_ROW.itemsize)
    assert left + journals <= est.total <= 2 * (left + journals) + RESERVE_BYTES + FIGURES_BYTES, (
        left, journals, est.describe())


def test_mass_step_and_rail_bump(tmp_path: Path) -> None:
    for design in ("linear", "linear-i"):
        r = run_procedure("ems-mass-step", tmp_path / design, overrides=["level=mil", f"ems.design={design}"],
                          progress=False, figures=False)
        assert r.outcome == "PASS", design
    bump = run_procedure("ems-rail-bump", tmp_path / "bump", overrides=["level=mil"], progress=False)
    assert bump.outcome == "PASS"
    assert _values(bump)["fl_bump_peak_deviation_mm"] > 0.5


def test_compare_with_coarse_sweep(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["run", "ems-compare", "--out", str(tmp_path / "x"), "--quiet", "--set", "ems.roa_step_mm=6",
                 "--set", "ems.roa_run_s=0.6"])
    assert code == 0, capsys.readouterr().out[-3000:]
    out = tmp_path / "x"
    figs = {p.name for p in (out / "figures").iterdir()}
    assert {"region_of_attraction.png", "mass.png", "bump.png", "p0p2mm.png", "m6mm_42v.png"} <= figs
    v = _values_from(out)
    for d in ("fl", "linear", "fl_i", "linear_i", "pid"):
        for key in ("settle_time_s", "peak_deviation_mm", "steady_error_mm", "peak_voltage_v"):
            assert f"{d}_mass_{key}" in v
    roa = json.loads((out / "roa.json").read_text())
    assert set(roa) >= {"fl/unlimited", "pid/42V"}
    record = json.loads((out / "record.json").read_text())
    assert any(a == "region_of_attraction.png" for ph in record["phases"] for a in ph.get("attachments", {}))


def _values_from(out: Path) -> dict[str, Any]:
    record = json.loads((out / "record.json").read_text())
    return {n: m.get("measured_value") for ph in record["phases"] for n, m in ph["measurements"].items()}


def test_forcing_the_tray_rig_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ProcedureError, match="runs on rig 'ems', but the configuration selects rig='tray'"):
        run_procedure("ems-compare", tmp_path / "x", overrides=["rig=tray"], progress=False)
    assert not (tmp_path / "x").exists()


def test_bad_gains_are_a_usage_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["run", "ems-initial-gap", "--out", str(tmp_path / "x"), "--set", "ems.gains=explicit",
                 "--set", "ems.explicit_kp=1e7"])
    assert code == 2
    assert "kA kV > kP" in capsys.readouterr().err


def test_list_shows_the_ems_procedures(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["list"]) == 0
    text = capsys.readouterr().out
    for name in ("ems-initial-gap", "ems-mass-step", "ems-rail-bump", "ems-compare"):
        assert name in text


def test_a_session_s_write_error_reaches_the_run_s_record(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """What a session could not write (its CAN log on a full disk) is named in the run's record, with the
    session it came from, and the run is not a PASS (it was dropped before: the session kept it to itself)."""
    import procedures.ems_plug as ems_plug
    from bench.ems_can import EmsCanSession

    lost = "can.blf not written: No space left on device (errno 28, 0.0 MB free on /x)"

    class Lossy(EmsCanSession):
        def run(self):  # type: ignore[no-untyped-def]
            trace = super().run()
            self.write_errors.append(lost)
            return trace

    monkeypatch.setattr(ems_plug, "EmsCanSession", Lossy)
    res = run_procedure("ems-rail-bump", tmp_path / "r", overrides=[*SHORT, "level=sil", "bus.interface=virtual"],
                        progress=False)
    record = json.loads((tmp_path / "r" / "record.json").read_text())
    details = " ".join(d["description"] for d in record["outcome_details"] if d["code"] == "RECORD_INCOMPLETE")
    assert res.outcome == record["outcome"] == "ERROR"
    assert f"sessions/00-fl-bump: {lost}" in details, details
    assert sorted(p.name for p in (tmp_path / "r" / "sessions" / "00-fl-bump").glob("*.bin")), \
        "a write failed: the journals stay beside trace.parquet"
