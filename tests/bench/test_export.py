"""``maglev-bench export DIR --format csv|parquet``: the trace as a table that reads back equal."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench.cli import main as cli_main
from bench.export import COLUMNS, read_back
from bench.trace import Trace
from bench.trace_file import Records, load_trace, write_trace_file


def _run_dir(tmp_path: Path, n: int = 300, legacy: bool = False) -> tuple[Path, dict[str, np.ndarray]]:
    """A run directory with a trace.parquet as the runner writes it (random values, NaN where a signal has
    none, booleans and the state code; ``legacy``: an older run's trace.npz)."""
    rng = np.random.default_rng(3)
    tr = Trace.allocate(n)
    for arr in vars(tr).values():
        if isinstance(arr, np.ndarray) and arr.dtype == float:
            arr[:] = rng.normal(size=arr.shape) * rng.choice([1e-6, 1e-3, 1.0, 150.0])
            arr[rng.random(arr.shape) < 0.05] = np.nan
    tr.t[:] = np.arange(n) * 1e-3
    tr.active[:] = rng.random(tr.active.shape) < 0.4
    tr.state[:] = rng.integers(0, 6, n)
    arrays = {k: v for k, v in vars(tr).items() if isinstance(v, np.ndarray)}
    d = tmp_path / ("legacy" if legacy else "run")
    d.mkdir()
    if legacy:
        np.savez(d / "trace.npz", **arrays)
    else:
        tr.length = n
        write_trace_file(d / "trace.parquet", Records(tr))
    return d, arrays


@pytest.mark.parametrize("legacy", [False, True])
@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_export_reads_back_equal_to_the_trace(tmp_path: Path, fmt: str, legacy: bool) -> None:
    d, arrays = _run_dir(tmp_path, legacy=legacy)
    assert cli_main(["export", str(d), "--format", fmt]) == 0
    exported = "trace.csv" if fmt == "csv" else "trace-export.parquet"
    table = read_back(d / exported)
    assert list(table)[:3] == ["t_s", "x_cg_m", "heave_m"]
    assert "gap_L1_m" in table and "current_setpoint_R10_a" in table and "state_code" in table
    n_cols = sum(a.shape[1] if a.ndim == 2 else 1 for a in arrays.values())
    assert len(table) == n_cols
    for key, (name, unit, _) in COLUMNS.items():
        a = arrays[key]
        cols = [a] if a.ndim == 1 else [a[:, k] for k in range(a.shape[1])]
        names = [f"{name}_{unit}"] if a.ndim == 1 else [f"{name}_{'L' if k < 10 else 'R'}{k % 10 + 1}_{unit}"
                                                        for k in range(a.shape[1])]
        for col, cname in zip(cols, names, strict=True):
            np.testing.assert_array_equal(np.asarray(table[cname], dtype=float), col.astype(float), err_msg=cname)
    if fmt == "parquet":
        import pyarrow.parquet as pq

        field = pq.read_schema(d / exported).field("force_L3_n")
        assert field.metadata[b"unit"] == b"n" and b"magnet L3" in field.metadata[b"meaning"]


def test_bad_export_requests_are_refused_with_nothing_written(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["export", str(tmp_path / "nope"), "--format", "csv"]) == 2
    assert "not a directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert cli_main(["export", str(tmp_path / "empty"), "--format", "csv"]) == 2
    assert "no trace.parquet" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        cli_main(["export", str(tmp_path / "empty"), "--format", "xlsx"])
    assert exc.value.code == 2
    d, _ = _run_dir(tmp_path)
    (d / "trace.csv").write_text("mine")
    assert cli_main(["export", str(d), "--format", "csv"]) == 2
    assert "exists" in capsys.readouterr().err and (d / "trace.csv").read_text() == "mine"
    (d / "bad").mkdir()
    np.savez(d / "bad" / "trace.npz", t=np.zeros(3))
    assert cli_main(["export", str(d / "bad"), "--format", "parquet"]) == 2
    assert "lacks" in capsys.readouterr().err
    assert sorted(p.name for p in (d / "bad").iterdir()) == ["trace.npz"]
    assert sorted(p.name for p in tmp_path.joinpath("empty").iterdir()) == []


def test_the_run_trace_reads_back_bit_for_bit(tmp_path: Path) -> None:
    """trace.parquet holds every signal exactly: NaN where it had NaN, every float's bits, the flags, the
    state (what load_trace gives the figures, compare, export and replay)."""
    d, arrays = _run_dir(tmp_path)
    back = load_trace(d)
    assert back.length == arrays["t"].shape[0]
    for key, a in arrays.items():
        b = getattr(back, key)
        assert b.dtype == a.dtype and b.shape == a.shape, key
        assert np.ascontiguousarray(b).tobytes() == np.ascontiguousarray(a).tobytes(), key


def test_export_rrd_writes_every_period(tmp_path: Path) -> None:
    """``--format rrd``: a recording with every period of the trace (telemetry.rrd keeps record_rate_hz)."""
    from bench.recorder import read_recording_counts

    d, arrays = _run_dir(tmp_path)
    assert cli_main(["export", str(d), "--format", "rrd"]) == 0
    counts = read_recording_counts(d / "telemetry-full.rrd")
    n = arrays["t"].shape[0]
    assert counts["plant/gap_mm"] == counts["controller/command_a"] == counts["controller/state"] == n


def _ems_run_dir(tmp_path: Path, legacy: bool) -> tuple[Path, list]:
    """An EMS run directory: three cases (one of a single period) of random values, NaN where a sample was
    missing; ``legacy``: an older run's trace.npz, its rig in its record."""
    from bench.ems_records import TRACE_FIELDS, EmsCase, EmsTrace, write_ems_trace

    rng = np.random.default_rng(5)
    cases = []
    for design, tag, n in (("fl", "p6mm", 120), ("pid", "mass_42v", 1), ("fl-i", "bump", 75)):
        tr = EmsTrace.allocate(n)
        for name in TRACE_FIELDS:
            getattr(tr, name)[:] = rng.normal(size=n) * 10.0 ** rng.integers(-7, 3)
        tr.gap_meas[::4] = np.nan
        tr.length = n
        cases.append(EmsCase(f"{design}/{tag}", design, tag, tr))
    d = tmp_path / ("ems-legacy" if legacy else "ems")
    d.mkdir()
    if legacy:
        np.savez_compressed(d / "trace.npz", **{f"{c.design}__{c.tag}__{k}": getattr(c.trace, k)
                                                for c in cases for k in TRACE_FIELDS})
        (d / "record.json").write_text('{"metadata": {"bench_config": {"rig": "ems"}}}')
    else:
        write_ems_trace(d / "trace.parquet", cases, {"level": "mil", "rate_hz": "1000.0", "rig": "ems"})
    return d, cases


@pytest.mark.parametrize("legacy", [False, True])
@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_an_ems_runs_export_gives_its_cases_columns_with_units(tmp_path: Path, fmt: str, legacy: bool) -> None:
    """The EMS rig's columns (its trace_columns hook): case_code, then every signal named with its unit, the
    cases' rows one after the other, bit for bit; in Parquet each field's unit and meaning."""
    from bench.ems_records import SIGNALS

    d, cases = _ems_run_dir(tmp_path, legacy)
    assert cli_main(["export", str(d), "--format", fmt]) == 0
    exported = d / ("trace.csv" if fmt == "csv" else "trace-export.parquet")
    table = read_back(exported)
    assert list(table) == ["case_code", *(f"{s.name}_{s.unit}" for s in SIGNALS.values())]
    assert list(table)[:6] == ["case_code", "t_s", "gap_m", "velocity_m_s", "flux_wb", "current_a"]
    assert "voltage_command_v" in table and "sample_missing_1" in table
    np.testing.assert_array_equal(np.asarray(table["case_code"], dtype=float), [0] * 120 + [1] + [2] * 75)
    for key, sig in SIGNALS.items():
        want = np.concatenate([getattr(c.trace, key) for c in cases])
        got = np.asarray(table[f"{sig.name}_{sig.unit}"], dtype=np.float64)
        assert got.tobytes() == want.tobytes(), key
    if fmt == "parquet":
        import pyarrow.parquet as pq

        schema = pq.read_schema(exported)
        assert schema.field("voltage_command_v").metadata[b"unit"] == b"v"
        assert b"2 fl-i/bump" in schema.field("case_code").metadata[b"meaning"]
        assert all(f.metadata[b"unit"] and f.metadata[b"meaning"] for f in schema)


def test_an_ems_run_has_no_rrd_export(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d, _ = _ems_run_dir(tmp_path, legacy=False)
    assert cli_main(["export", str(d), "--format", "rrd"]) == 2
    assert "a run of the ems rig (csv or parquet export its trace)" in capsys.readouterr().err
    assert sorted(p.name for p in d.iterdir()) == ["trace.parquet"]
