"""The EMS rig's ``DIR/trace.parquet`` (bench.ems_records): every case of a run in one table, read back bit
for bit (NaN included); at sil the sessions' journals in it, removed only when it reproduces them byte for
byte; a killed run's sessions recovered the same way; an older run's trace.npz still read."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from bench.ems_records import (
    EMS_CONTROLLER_ROW,
    EMS_PLANT_ROW,
    SIGNALS,
    TRACE_FIELDS,
    EmsCase,
    EmsTrace,
    cases_from_table,
    finalize_ems_records,
    load_ems_cases,
    merge_ems_rows,
    read_ems_table,
    recover_ems_records,
    session_case,
    session_dirs,
    session_rows,
    write_ems_trace,
)
from bench.trace_file import TRACE_FILE, TraceFileError, load_trace, trace_rig
from tests.journals import write_journal

META = {"level": "sil", "rate_hz": "1000.0", "rig": "ems"}


def _journals(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A session's rows as its processes write them: random values at every scale, NaN where a sample was
    missing (and in the first loop period), the controller's clock mostly the plant's."""
    plant = np.zeros(n, dtype=EMS_PLANT_ROW)
    ctrl = np.zeros(n, dtype=EMS_CONTROLLER_ROW)
    plant["n"] = ctrl["n"] = np.arange(n)
    plant["t"] = np.arange(n) * 1e-3
    for rows in (plant, ctrl):
        for name in rows.dtype.names:
            if name not in ("n", "t"):
                rows[name] = rng.normal(size=n) * rng.choice([1e-6, 1e-3, 1.0, 300.0])
    miss = rng.random(n) < 0.1
    ctrl["gap_meas"][miss] = ctrl["current_meas"][miss] = np.nan
    ctrl["missing"] = miss.astype(float)
    ctrl["u"][rng.random(n) < 0.05] = np.nan
    plant["gap"][rng.random(n) < 0.02] = -np.nan              # (a NaN with the sign bit: its bits kept too)
    ctrl["t"] = plant["t"]
    ctrl["t"][rng.random(n) < 0.2] += 1e-12                   # (its own clock: not always bit-equal)
    if n:
        ctrl["period_s"][0] = np.nan
    return plant, ctrl


def _session(run: Path, k: int, design: str, tag: str, plant: np.ndarray, ctrl: np.ndarray) -> Path:
    d = run / "sessions" / f"{k:02d}-{design}-{tag}"
    d.mkdir(parents=True)
    for name, rows in (("ems_plant.bin", plant), ("ems_controller.bin", ctrl)):
        write_journal(d / name, rows)
    (d / "session.json").write_text(json.dumps({"design": design, "label": f"{design}/{tag}",
                                                "scenario": {"duration_s": len(plant) * 1e-3},
                                                "config": {"control": {"rate_hz": 1000.0}}}))
    return d


SESSIONS = [("fl", "p6mm", 700), ("fl-i", "p6mm_42v", 0), ("pid", "mass", 333)]


def _sil_run(tmp_path: Path, seed: int = 0) -> tuple[Path, dict[str, tuple[np.ndarray, np.ndarray]]]:
    rng = np.random.default_rng(seed)
    run = tmp_path / "run"
    journals = {}
    for k, (design, tag, n) in enumerate(SESSIONS):
        plant, ctrl = _journals(n, rng)
        d = _session(run, k, design, tag, plant, ctrl)
        journals[d.relative_to(run).as_posix()] = (plant, ctrl)
    return run, journals


def _same(a: EmsTrace, b: EmsTrace) -> None:
    assert a.length == b.length
    for name in TRACE_FIELDS:
        x, y = getattr(a, name)[: a.length], getattr(b, name)[: b.length]
        assert x.dtype == y.dtype == np.float64 and x.tobytes() == y.tobytes(), name


def test_the_sessions_journals_come_back_byte_for_byte_and_go(tmp_path: Path) -> None:
    run, journals = _sil_run(tmp_path)
    cases = [session_case(run, d) for d in session_dirs(run)]
    assert [c.label for c in cases] == ["fl/p6mm", "fl-i/p6mm_42v", "pid/mass"]
    done = finalize_ems_records(run, cases, meta=META)
    assert done.kept == [] and done.rows == 700 + 333
    assert sorted(done.removed) == sorted(f"{s}/{j}" for s in journals for j in ("ems_plant.bin", "ems_controller.bin"))
    assert not list(run.rglob("*.bin"))
    for session, (plant, ctrl) in journals.items():
        assert session_rows(run / session, "plant").tobytes() == plant.tobytes(), session
        assert session_rows(run / session, "controller").tobytes() == ctrl.tobytes(), session
    back = load_ems_cases(run)
    assert [(c.label, c.design, c.tag, c.session, c.complete) for c in back] == \
        [(c.label, c.design, c.tag, c.session, True) for c in cases]
    for want, got in zip(cases, back, strict=True):
        _same(want.trace, got.trace)
        tr, _, _ = merge_ems_rows(*journals[want.session])
        _same(tr.view(), got.trace)


def test_the_file_says_what_it_holds(tmp_path: Path) -> None:
    """Names with units, each field's unit and meaning, the schema's format, rig, level, rate and cases;
    the controller's clock stored as null where it is the plant's; one table, the case as a column."""
    run, _ = _sil_run(tmp_path)
    finalize_ems_records(run, [session_case(run, d) for d in session_dirs(run)], meta=META)
    schema = pq.read_schema(run / TRACE_FILE)
    meta = {k.decode(): v.decode() for k, v in schema.metadata.items()}
    assert meta["format"] == "maglev-bench trace 1" and meta["rig"] == "ems" and meta["level"] == "sil"
    assert meta["rate_hz"] == "1000.0" and meta["rows"] == "1033"
    cases = json.loads(meta["cases"])
    assert [(c["label"], c["rows"], c["session"]) for c in cases] == [
        ("fl/p6mm", 700, "sessions/00-fl-p6mm"), ("fl-i/p6mm_42v", 0, "sessions/01-fl-i-p6mm_42v"),
        ("pid/mass", 333, "sessions/02-pid-mass")]
    names = schema.names
    assert names[:3] == ["case_code", "t_s", "gap_m"]
    assert {"voltage_command_v", "velocity_estimate_m_s", "sample_missing_1", "period_n", "t_controller_s",
            "latency_s", "period_s"} <= set(names)
    for f in schema:
        m = f.metadata
        assert m[b"unit"] and m[b"meaning"] and f.name.endswith("_" + m[b"unit"].decode()), f.name
    assert b"1 fl-i/p6mm_42v" in schema.field("case_code").metadata[b"meaning"]
    assert trace_rig(run) == "ems"
    table = read_ems_table(run / TRACE_FILE)
    assert table.column("case_code").to_pylist() == [0] * 700 + [2] * 333
    t_ctrl = table.column("t_controller_s")
    assert 0 < t_ctrl.null_count < table.num_rows                # (where bit-equal to t_s: null)
    assert len({f.name for f in schema}) == len(SIGNALS) + 5


def test_a_journal_the_file_does_not_reproduce_stays(tmp_path: Path) -> None:
    """A session killed mid-way: the plant's last row, which the controller never recorded, and a torn
    half row at the end of the controller's journal. The file holds the periods both recorded; each journal
    stays (what it has beyond them is on the disk still), and reads as before."""
    rng = np.random.default_rng(1)
    run = tmp_path / "run"
    plant, ctrl = _journals(120, rng)
    d = _session(run, 0, "fl", "p6mm", plant, ctrl[:119])
    with (d / "ems_controller.bin").open("ab") as f:
        f.write(ctrl[119:].tobytes()[:40])
    done = finalize_ems_records(run, [session_case(run, d, complete=False)], meta=META)
    assert done.removed == [] and len(done.kept) == 2, done
    assert "reproduces 119 rows" in done.kept[0]
    assert session_rows(d, "plant").tobytes() == plant.tobytes()
    assert session_rows(d, "controller").tobytes() == ctrl[:119].tobytes()
    (case,) = load_ems_cases(run)
    assert case.trace.length == 119 and not case.complete
    np.testing.assert_array_equal(case.trace.gap, plant["gap"][:119])


def test_a_killed_runs_sessions_are_recovered(tmp_path: Path) -> None:
    """recover: every session with journals becomes a case, the finished ones complete, the one cut short
    not; the journals it reproduces go."""
    run, _ = _sil_run(tmp_path)
    last = run / "sessions" / "02-pid-mass"
    spec = json.loads((last / "session.json").read_text())
    spec["scenario"]["duration_s"] = 0.5                      # (it would have run 500 periods)
    (last / "session.json").write_text(json.dumps(spec))
    done = recover_ems_records(run, meta={"level": "sil", "recovered": "yes"})
    assert done is not None and done.kept == [] and len(done.removed) == 6
    cases = load_ems_cases(run)
    assert [c.complete for c in cases] == [True, True, False]
    assert pq.read_schema(run / TRACE_FILE).metadata[b"recovered"] == b"yes"
    empty = tmp_path / "nothing"
    (empty / "sessions" / "00-fl-p6mm").mkdir(parents=True)
    (empty / "sessions" / "00-fl-p6mm" / "session.json").write_text("{}")
    assert recover_ems_records(empty, meta={}) is None and not (empty / TRACE_FILE).exists()


def test_mil_cases_round_trip_bit_for_bit(tmp_path: Path) -> None:
    """At mil (no journals) the traces as the plug holds them: allocated longer than they ran, NaN and
    infinities, a case of one period."""
    rng = np.random.default_rng(2)
    cases = []
    for k, n in enumerate((400, 1, 250)):
        tr = EmsTrace.allocate(n + 7)
        for name in TRACE_FIELDS:
            getattr(tr, name)[:n] = rng.normal(size=n) * 10.0 ** rng.integers(-9, 4)
            getattr(tr, name)[: n : 11] = np.nan
        tr.voltage[n // 2] = np.inf
        tr.length = n
        cases.append(EmsCase(f"d{k}/t{k}", f"d{k}", f"t{k}", tr))
    run = tmp_path / "mil"
    run.mkdir()
    write_ems_trace(run / TRACE_FILE, cases, {"level": "mil", "rate_hz": "1000.0"})
    back = load_ems_cases(run)
    assert [(c.label, c.session, c.plant) for c in back] == [(c.label, "", None) for c in cases]
    for want, got in zip(cases, back, strict=True):
        _same(want.trace.view(), got.trace)
    assert "period_n" not in pq.read_schema(run / TRACE_FILE).names


def test_an_older_runs_trace_npz_still_reads(tmp_path: Path) -> None:
    """trace.npz as the EMS plug wrote it before trace.parquet (one array per design__tag__signal)."""
    rng = np.random.default_rng(3)
    arrays, want = {}, {}
    for design, tag in (("fl", "p6mm"), ("fl-i", "m6mm_42v")):
        values = {name: rng.normal(size=90) for name in TRACE_FIELDS}
        values["gap_meas"][::7] = np.nan
        want[f"{design}/{tag}"] = values
        arrays |= {f"{design}__{tag}__{name}": v for name, v in values.items()}
    run = tmp_path / "old"
    run.mkdir()
    np.savez_compressed(run / "trace.npz", **arrays)
    cases = load_ems_cases(run)
    assert [c.label for c in cases] == list(want) and all(c.complete for c in cases)
    for c in cases:
        for name in TRACE_FIELDS:
            assert getattr(c.trace, name).tobytes() == want[c.label][name].tobytes(), (c.label, name)


def test_the_bad_files(tmp_path: Path) -> None:
    run, _ = _sil_run(tmp_path)
    finalize_ems_records(run, [session_case(run, d) for d in session_dirs(run)], meta=META)
    with pytest.raises(TraceFileError, match="the ems rig's trace"):
        load_trace(run)                                      # (the tray's reader refuses it, naming the rig)
    table = read_ems_table(run / TRACE_FILE)
    broken = table.replace_schema_metadata({**table.schema.metadata, b"cases": b"[{}]"})
    with pytest.raises(TraceFileError, match="lists no cases"):
        cases_from_table(broken)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / TRACE_FILE).write_bytes(b"PAR1 not really")
    with pytest.raises(TraceFileError, match="not a readable trace"):
        load_ems_cases(tmp_path / "bad")
    with pytest.raises(TraceFileError, match=r"no trace\.parquet"):
        load_ems_cases(tmp_path)
    (tmp_path / "npz").mkdir()
    np.savez(tmp_path / "npz" / "trace.npz", fl__p6mm__t=np.zeros(3))
    with pytest.raises(TraceFileError, match="lacks gap"):
        load_ems_cases(tmp_path / "npz")
    with pytest.raises(ValueError, match="some cases have their journals"):
        write_ems_trace(tmp_path / "x.parquet", [*load_ems_cases(run)[:1],
                                                 EmsCase("a/b", "a", "b", EmsTrace.allocate(2))], META)
