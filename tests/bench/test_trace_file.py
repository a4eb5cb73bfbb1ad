"""``DIR/trace.parquet`` (bench.trace_file): the journals' every field in it, read back byte for byte; the
journals removed only when they are; the BLF log read back frame for frame; the size of a short run."""

from __future__ import annotations

from pathlib import Path

import can
import numpy as np
import pyarrow.parquet as pq
import pytest

from bench.framelog import FrameLog, finish_bus_log
from bench.records import CONTROLLER_ROW, PLANT_ROW, merge_trace, read_rows
from bench.trace_file import (
    TRACE_FILE,
    TraceFileError,
    finalize_records,
    load_trace,
    read_table,
    records_from_rows,
    rows_from_table,
    run_rows,
    write_trace_file,
)
from tests.journals import write_journal


def _journals(n: int, *, ctrl_stops: int | None = None, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Rows as the processes write them: random values (NaN where a gap is uncovered or a frame missing),
    the setpoint applied = the previous period's command, the sensor samples = what the controller measured,
    except where a frame was lost or late."""
    rng = np.random.default_rng(seed)
    plant = np.zeros(n, dtype=PLANT_ROW)
    ctrl = np.zeros(n, dtype=CONTROLLER_ROW)
    plant["n"] = ctrl["n"] = np.arange(n)
    plant["t"] = np.arange(n) * 1e-3
    ctrl["t"] = plant["t"] + rng.normal(size=n) * 1e-12           # its own clock: not bit-equal
    for name in ("x_cg", "pose", "gap", "current", "force", "x_sample"):
        plant[name] = rng.normal(size=plant[name].shape)
    plant["gap"][rng.random((n, 20)) < 0.1] = np.nan
    for name in ("estimate", "z_ref", "gap_meas", "virtual", "latency_s", "period_s", "cpu_s"):
        ctrl[name] = rng.normal(size=ctrl[name].shape)
    ctrl["current_cmd"] = np.round(rng.normal(size=(n, 20)), 3)
    ctrl["gap_meas"][rng.random((n, 20)) < 0.05] = np.nan
    ctrl["state"] = rng.integers(0, 6, n)
    ctrl["active"] = rng.random((n, 20)) < 0.5
    ctrl["missing"] = rng.integers(0, 2, n)
    plant["gap_sample"] = ctrl["gap_meas"]
    plant["gap_sample"][17, 3] = 0.004                       # a frame the controller did not see in time
    plant["setpoint"][1:] = ctrl["current_cmd"][:-1]
    plant["setpoint"][40:45] = 0.0                           # a lost command: the drivers held zero
    if ctrl_stops is not None:
        ctrl = ctrl[:ctrl_stops]
    return plant, ctrl


def _write(d: Path, plant: np.ndarray, ctrl: np.ndarray) -> None:
    d.mkdir()
    for name, rows in (("plant.bin", plant), ("controller.bin", ctrl)):
        write_journal(d / name, rows)


@pytest.mark.parametrize("ctrl_stops", [None, 600])
def test_the_journals_come_back_byte_for_byte_and_go(tmp_path: Path, ctrl_stops: int | None) -> None:
    """Every field of both journals (ctrl_stops: the controller died there, the plant's watchdog landing
    after it kept), NaN and all; the trace as merge_trace makes it; the journals removed."""
    plant, ctrl = _journals(1000, ctrl_stops=ctrl_stops)
    d = tmp_path / "run"
    _write(d, plant, ctrl)
    done = finalize_records(d, meta={"level": "sil"})
    assert done.removed == ["plant.bin", "controller.bin"] and done.kept == [] and done.rows == 1000
    assert not (d / "plant.bin").exists() and not (d / "controller.bin").exists()
    assert run_rows(d, "plant").tobytes() == plant.tobytes()
    assert run_rows(d, "controller").tobytes() == ctrl.tobytes()
    want = merge_trace(plant, ctrl, keep_plant_tail=True).view()
    got = load_trace(d)
    for name, a in vars(want).items():
        if isinstance(a, np.ndarray):
            assert np.ascontiguousarray(getattr(got, name)).tobytes() == np.ascontiguousarray(a).tobytes(), name
    schema = pq.read_schema(d / TRACE_FILE)
    assert schema.metadata[b"level"] == b"sil" and schema.metadata[b"rows"] == b"1000"
    f = schema.field("applied_setpoint_L3_a").metadata
    assert f[b"same_as"] == b"current_setpoint_L3_a" and f[b"lag_rows"] == b"1" and f[b"unit"] == b"a"
    # stored as differences: null where it equals its reference, the value where it does not
    if ctrl_stops is None:
        table = read_table(d / TRACE_FILE)
        assert table.column("applied_setpoint_L1_a").null_count == 1000 - 1 - 5      # row 0, the lost command
        assert table.column("gap_sample_L4_m").null_count == 999                    # the late frame
        assert table.column("gap_sample_L5_m").null_count == 1000


def test_a_journal_the_file_does_not_reproduce_stays(tmp_path: Path) -> None:
    """Controller rows the plant never recorded (a plant that died first) are not in the merged trace:
    controller.bin stays, plant.bin (all in the file) goes."""
    plant, ctrl = _journals(500)
    d = tmp_path / "run"
    _write(d, plant[:400], ctrl)
    done = finalize_records(d, meta={})
    assert done.removed == ["plant.bin"] and len(done.kept) == 1 and "controller.bin: 500 rows" in done.kept[0]
    assert read_rows(d / "controller.bin", CONTROLLER_ROW).tobytes() == ctrl.tobytes()
    assert run_rows(d, "plant").tobytes() == plant[:400].tobytes()
    _, ctrl_back = rows_from_table(read_table(d / TRACE_FILE))
    assert ctrl_back.shape[0] == 400


def test_a_mil_trace_and_the_bad_files(tmp_path: Path) -> None:
    plant, ctrl = _journals(50)
    rec = records_from_rows(plant, ctrl)
    rec.plant = rec.ctrl = rec.ctrl_present = None       # (a mil trace: no journals)
    d = tmp_path / "mil"
    d.mkdir()
    write_trace_file(d / TRACE_FILE, rec)
    assert rows_from_table(read_table(d / TRACE_FILE))[1].shape[0] == 0
    assert load_trace(d).length == 50
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / TRACE_FILE).write_bytes(b"PAR1 not really")
    with pytest.raises(TraceFileError, match="not a readable trace"):
        load_trace(tmp_path / "bad")
    with pytest.raises(TraceFileError, match=r"no trace\.parquet"):
        load_trace(tmp_path)


def test_the_blf_log_reads_back_frame_for_frame(tmp_path: Path) -> None:
    """bus.log = "blf": the supervisor's candump text and the controller's frames.bin merged into can.blf
    (both removed): every id (11- and 29-bit), data byte, FD/BRS flag and direction as recorded, in time
    order, the timestamps to 1 us (BLF keeps ns; a float64 Unix time holds about 0.24 us)."""
    t0 = 1_798_168_287.895764
    log = can.Logger(str(tmp_path / "can.log"))
    own = [can.Message(timestamp=t0 + 0.0105, arbitration_id=0x701, is_extended_id=False, data=b"\x02\x00",
                       is_rx=True),
           can.Message(timestamp=t0 + 0.5, arbitration_id=0x1ABCDE0, is_extended_id=True, data=b"\x01", is_rx=True)]
    for m in own:
        log.on_message_received(m)
    log.stop()
    frames = FrameLog(tmp_path / "frames.bin", buffered=3)
    sent = [can.Message(timestamp=t0 + k * 1e-3 + 1.3e-7, arbitration_id=0x100 + (k % 3), is_extended_id=False,
                        data=bytes(range(k, k + 48)), is_fd=True, bitrate_switch=k % 2 == 0) for k in range(20)]
    for k, m in enumerate(sent):
        frames.add(m, rx=k % 3 == 1)
    frames.close()
    assert finish_bus_log(tmp_path, "blf") == tmp_path / "can.blf"
    assert not (tmp_path / "frames.bin").exists() and not (tmp_path / "can.log").exists()
    back = list(can.LogReader(str(tmp_path / "can.blf")))
    want = sorted([*own, *sent], key=lambda m: m.timestamp)
    rx = {id(m): m.is_rx for m in own} | {id(m): k % 3 == 1 for k, m in enumerate(sent)}
    assert len(back) == len(want) == 22
    for got, w in zip(back, want, strict=True):
        assert (got.arbitration_id, got.is_extended_id, bytes(got.data), got.is_fd, got.bitrate_switch, got.is_rx) \
            == (w.arbitration_id, w.is_extended_id, bytes(w.data), w.is_fd, w.bitrate_switch, rx[id(w)])
        assert abs(got.timestamp - w.timestamp) <= 1e-6


def test_a_short_sil_run_writes_at_most_its_bytes_per_period(tmp_path: Path) -> None:
    """The records of a short sil run (telemetry on, figures off), per control period: each within what the
    free-space estimate (bench.records.tray_run_bytes) counts for it, the journals gone; and the records
    (trace.parquet + can.blf + telemetry.rrd) below what the issue allows: 20 MB for the 45 s
    eccentric-load run less its 0.9 MB of figures, over its 45 001 periods: 424 bytes a period."""
    from bench.config import load_config
    from bench.records import RRD_STATIC_BYTES, tray_run_bytes
    from bench.runner import run_procedure

    overrides = ["level=sil", "levitation.hold_s=2.0"]
    res = run_procedure("levitation", tmp_path / "run", progress=False, figures=False, overrides=overrides)
    assert res.outcome == "PASS" and res.trace is not None
    out, n = res.out_dir, res.trace.length
    assert not any((out / name).exists() for name in ("plant.bin", "controller.bin", "frames.bin", "trace.npz"))
    cfg = load_config(overrides=overrides)
    est = tray_run_bytes(level="sil", rate_hz=cfg.control.rate_hz, duration_s=(n - 1) / cfg.control.rate_hz,
                         figures=False, telemetry_record=True, record_rate_hz=cfg.telemetry.record_rate_hz)
    sizes = {name: (out / name).stat().st_size for name in ("trace.parquet", "can.blf", "telemetry.rrd")}
    print(f"{n} periods:", {k: f"{v / n:.0f} B/period" for k, v in sizes.items()})
    for name, size in sizes.items():
        assert size <= est.artefacts[name], (name, size, est.artefacts[name])
    # (the recording's static part is not per period: a short run pays it over few periods)
    per_period = (sizes["trace.parquet"] + sizes["can.blf"] + sizes["telemetry.rrd"] - RRD_STATIC_BYTES) / n
    assert per_period < (20e6 - 0.9e6) / 45_001, (per_period, sizes)


def test_a_hil_run_without_plant_rows(tmp_path: Path) -> None:
    """hil: no emulator, no plant.bin; the trace is the controller's view and controller.bin comes back from
    trace.parquet byte for byte (and goes)."""
    _, ctrl = _journals(300)
    d = tmp_path / "hil"
    d.mkdir()
    (d / "controller.bin").write_bytes(ctrl.tobytes())
    done = finalize_records(d, meta={"level": "hil"})
    assert done.removed == ["controller.bin"] and done.rows == 300
    assert run_rows(d, "controller").tobytes() == ctrl.tobytes()
    assert run_rows(d, "plant").shape[0] == 0
    assert not any(f.name.startswith("applied_setpoint") for f in pq.read_schema(d / TRACE_FILE))
    np.testing.assert_array_equal(load_trace(d).z, ctrl["estimate"][:, 0])


def test_one_mechanism_for_any_rigs_signals(tmp_path: Path) -> None:
    """The generic part, with signals a rig declares: every float's bits back (NaN, -0.0, infinities), a
    signal stored as differences from a lagged reference, a dictionary-encoded column, the schema's rig
    checked on reading, and the tray's reader refusing another rig's file by name."""
    from bench.trace_file import Column, Signal, field_values, make_table, signal_columns, trace_rig, write_table

    rng = np.random.default_rng(9)
    n = 500
    x = rng.normal(size=n) * 1e-3
    x[::13] = np.nan
    x[5], x[6], x[7] = -0.0, np.inf, -np.inf
    cmd = np.round(rng.normal(size=(n, 2)), 2)
    applied = np.empty_like(cmd)
    applied[0], applied[1:] = 0.0, cmd[:-1]
    applied[200:203] = 7.0                                        # (where it differs: stored)
    signals = {"x": Signal("position", "m", "a position"), "cmd": Signal("command", "a", "a command", split=False,
                                                                       parts=("left", "right"))}
    cols = signal_columns({"x": x, "cmd": cmd}, signals)
    refs = {"cmd": [c for c in cols if c.meta["field"] == "cmd"]}
    cols += signal_columns({"applied": applied}, {"applied": Signal("applied", "a", "applied", same_as="cmd",
                                                                     lag_rows=1, parts=("left", "right"))},
                           prefix="rows", refs=refs)
    kind = np.repeat(np.arange(5, dtype=np.int16), n // 5)
    cols.append(Column("kind_code", kind, {"unit": "code", "meaning": "a kind", "field": "kind"}, False))
    table, split = make_table(cols, {"format": "maglev-bench trace 1", "rig": "toy", "level": "mil"})
    assert split == {"position_m", "applied_left_a", "applied_right_a"}      # (the command: split=False)
    d = tmp_path / "toy"
    d.mkdir()
    write_table(d / TRACE_FILE, table, split, dictionary=["kind_code"])
    back = read_table(d / TRACE_FILE, rig="toy")
    assert field_values(back, "x").tobytes() == x.tobytes()
    assert field_values(back, "cmd").tobytes() == cmd.tobytes()
    assert np.ascontiguousarray(field_values(back, "rows.applied")).tobytes() == applied.tobytes()
    assert back.column("applied_left_a").null_count == n - 1 - 3        # (row 0 and the three that differ)
    assert field_values(back, "kind").tobytes() == kind.tobytes()
    encodings = pq.ParquetFile(d / TRACE_FILE).metadata.row_group(0).column(table.column_names.index("kind_code"))
    assert "RLE_DICTIONARY" in encodings.encodings
    assert trace_rig(d) == "toy"
    with pytest.raises(TraceFileError, match="the toy rig's trace"):
        read_table(d / TRACE_FILE, rig="tray")
    with pytest.raises(TraceFileError, match="the toy rig's trace"):
        load_trace(d)
