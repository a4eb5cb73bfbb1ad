"""``maglev-bench export DIR --format csv|parquet``: the trace as a table that reads back equal."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench.cli import main as cli_main
from bench.export import COLUMNS, read_back
from bench.trace import Trace


def _run_dir(tmp_path: Path, n: int = 300) -> tuple[Path, dict[str, np.ndarray]]:
    """A run directory with a trace.npz as the runner writes it (random values, NaN where a signal has
    none, booleans and the state code)."""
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
    d = tmp_path / "run"
    d.mkdir()
    np.savez(d / "trace.npz", **arrays)
    return d, arrays


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_export_reads_back_equal_to_the_trace(tmp_path: Path, fmt: str) -> None:
    d, arrays = _run_dir(tmp_path)
    assert cli_main(["export", str(d), "--format", fmt]) == 0
    table = read_back(d / f"trace.{fmt}")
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

        field = pq.read_schema(d / "trace.parquet").field("force_L3_n")
        assert field.metadata[b"unit"] == b"n" and b"magnet L3" in field.metadata[b"meaning"]


def test_bad_export_requests_are_refused_with_nothing_written(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["export", str(tmp_path / "nope"), "--format", "csv"]) == 2
    assert "not a directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert cli_main(["export", str(tmp_path / "empty"), "--format", "csv"]) == 2
    assert "no trace.npz" in capsys.readouterr().err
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
