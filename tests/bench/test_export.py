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
