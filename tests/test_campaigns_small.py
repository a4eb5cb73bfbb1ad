"""The shipped small campaigns (``campaigns/*-small.toml``, the CI forms of the full ones): each runs at mil
on a 2-worker cluster and every run meets its ``[expect]`` (exit 0, every row agrees). One cluster (a
scheduler and two single-threaded workers on 127.0.0.1, started here) serves them all, as a lab's
cluster serves one campaign after another: each embedded cluster would cost its workers' start-up
(tests/bench/test_campaign.py runs the embedded one)."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from tests.dask_cluster import dask_cluster

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ("eccentric", "travel", "rate-delay", "faults", "ems-release")


#: A small campaign whose disagreement is a known, open defect: strict, so the day the defect is fixed
#: this test fails until the mark goes. (None open: faults' run 7, an undetected drop late in the landing
#: ramp, is fixed.)
KNOWN_DEFECTS: dict[str, str] = {}


@pytest.fixture(scope="module")
def scheduler(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The address of a Dask scheduler with two single-threaded workers (free ports), stopped by PID."""
    with dask_cluster(tmp_path_factory.mktemp("cluster"), workers=2) as address:
        yield address


def test_every_full_campaign_ships_with_its_small_form() -> None:
    for name in SHIPPED:
        assert (ROOT / "campaigns" / f"{name}.toml").is_file(), name
        assert (ROOT / "campaigns" / f"{name}-small.toml").is_file(), name


@pytest.mark.parametrize("name", [
    pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=KNOWN_DEFECTS[n])) if n in KNOWN_DEFECTS else n
    for n in SHIPPED])
def test_the_small_campaign_meets_its_expectation(tmp_path: Path, scheduler: str, name: str) -> None:
    spec = ROOT / "campaigns" / f"{name}-small.toml"
    out = tmp_path / spec.stem
    proc = subprocess.run([sys.executable, "-m", "bench.cli", "campaign", str(spec), "--out", str(out),
                           "--scheduler", scheduler, "--quiet"], capture_output=True, text=True, timeout=600, cwd=ROOT,
                          check=False)
    assert proc.returncode == 0, f"{spec.name}: exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-2000:]}"
    rows = pq.read_table(out / "campaign.parquet").to_pylist()
    with spec.open("rb") as f:
        declared = tomllib.load(f)["campaign"]["runs"]
    assert len(rows) >= declared, f"{spec.name}: {len(rows)} rows"
    assert all(r["agrees"] for r in rows), f"{spec.name}: {[(r['run'], r['why']) for r in rows if not r['agrees']]}"
