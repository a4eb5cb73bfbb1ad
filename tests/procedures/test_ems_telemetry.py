"""The EMS rig's telemetry at sil: its sessions' nodes publish their rows on the plane, the recorder writes
each session's telemetry.rrd (the EMS layout) and recording.json; with telemetry off nothing of it, and the
trace is the same."""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

import numpy as np

from bench.config import load_config
from bench.ems_bench import initial_gap_scenario, simulate_mil
from bench.ems_can import simulate_sil
from bench.ems_records import EMS_CONTROLLER_ROW, EMS_PLANT_ROW, session_rows
from bench.recorder import (
    EMS_ENTITIES,
    EMS_LAYOUT,
    EMS_PLOT_VIEWS,
    EMS_SERIES,
    TRAY_LAYOUT,
    layout_of,
    read_recording_counts,
)
from bench.runner import run_procedure
from bench.telemetry_schema import EMS_BATCH_TOPICS, ems_controller_batches, ems_plant_batches

UNIT = re.compile(r"\[([^\]]+)\]")


def test_each_rig_names_its_layout_and_the_ems_plots_say_their_units() -> None:
    assert layout_of(load_config(overrides=["rig=ems"])) is EMS_LAYOUT
    assert layout_of(load_config()) is TRAY_LAYOUT
    for title, paths, _ in EMS_PLOT_VIEWS:
        units = UNIT.findall(title)
        assert len(units) == 1, title
        for path in paths:
            assert all(UNIT.findall(n) == units for n in EMS_SERIES[path][0]), (title, path)
    # every entity has one series name per column, within its topic's columns
    for topic, ents in EMS_ENTITIES.items():
        for path, c0, c1, _ in ents:
            assert len(EMS_SERIES[path][0]) == c1 - c0 and 1 <= c0 < c1 <= len(EMS_BATCH_TOPICS[topic]), path
    # the batchers give the documented columns
    plant = np.zeros(3, EMS_PLANT_ROW)
    ctrl = np.zeros(3, EMS_CONTROLLER_ROW)
    for topic, m in {**ems_plant_batches(plant), **ems_controller_batches(ctrl)}.items():
        assert m.shape == (3, len(EMS_BATCH_TOPICS[topic])), topic


def _rows_per_entity(session: Path, rate_hz: float | None = None) -> dict[str, int]:
    """What the rows say each EMS entity must hold (the journals, in the run's trace.parquet once it ran):
    one sample per row of its topic's process, or at ``rate_hz`` (telemetry.record_rate_hz) one per 1/rate
    interval of the rows' bench time."""
    t = {"plant": session_rows(session, "plant")["t"], "controller": session_rows(session, "controller")["t"]}
    n = {k: v.shape[0] if rate_hz is None else int(np.unique(np.floor(v * rate_hz + 1e-6)).size)
         for k, v in t.items()}
    return {path: int(n[topic.split("/")[0]]) for topic, ents in EMS_ENTITIES.items() for path, *_ in ents}


def test_an_ems_procedure_at_sil_records_every_session(tmp_path: Path) -> None:
    result = run_procedure("ems-initial-gap", tmp_path / "run", overrides=["ems.run_s=0.5", "level=sil"],
                           progress=False, figures=False)
    assert result.outcome == "PASS"
    sessions = sorted((result.out_dir / "sessions").iterdir())
    assert len(sessions) >= 2
    record = json.loads((result.out_dir / "record.json").read_text())
    timing = next(ph["measurements"] for ph in record["phases"] if ph["name"] == "loop_timing")
    assert timing["periods"]["measured_value"] == 500 * len(sessions)
    assert timing["latency_p50_ms"]["measured_value"] > 0
    rate = load_config().telemetry.record_rate_hz
    for session in sessions:
        assert set(_rows_per_entity(session).values()) == {500}, session.name
        expected = _rows_per_entity(session, rate)        # (the recording at telemetry.record_rate_hz)
        assert set(expected.values()) == {50}, session.name
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            counts = read_recording_counts(session / "telemetry.rrd")
        loop = {p for p, *_ in EMS_ENTITIES["controller/loop"]}      # (each interval's peaks: one per batch at most)
        assert {p: c for p, c in counts.items() if p in expected and p not in loop} == \
            {p: c for p, c in expected.items() if p not in loop}, session.name
        assert all(expected[p] <= counts[p] <= 2 * expected[p] for p in loop), session.name
        assert counts["events/bench"] == 1
        recording = json.loads((session / "recording.json").read_text())
        assert recording["ok"] is True and recording["missing_eos"] == [] and recording["bad_payloads"] == 0
        assert recording["samples"] == counts, session.name
        where = json.loads((session / "telemetry.json").read_text())
        assert where["recording"] == "telemetry.rrd" and where["endpoint"].startswith("tcp/127.0.0.1:")


def test_telemetry_off_records_nothing_and_changes_nothing(tmp_path: Path) -> None:
    cfg = load_config(overrides=["rig=ems", "level=sil", "bus.interface=remote", "telemetry.enabled=false"])
    sc = initial_gap_scenario(cfg, 4e-3, 0.1)
    sil = simulate_sil(cfg, "fl", sc, tmp_path / "s")
    mil = simulate_mil(cfg, "fl", sc)
    for name, arr in mil.arrays().items():
        np.testing.assert_array_equal(sil.arrays()[name], arr, err_msg=name)
    names = {p.name for p in (tmp_path / "s").iterdir()}
    assert {"ems_plant.bin", "ems_controller.bin", "can.blf"} <= names
    assert not names & {"telemetry.rrd", "recording.json", "telemetry.json", "recorder.log"}
