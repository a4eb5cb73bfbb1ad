"""The shipped small campaigns (``campaigns/*-small.toml``, the CI forms of the full ones): each runs at mil
on an embedded 2-worker cluster and every run meets its ``[expect]`` (exit 0, every row agrees)."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pyarrow.parquet as pq
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ("eccentric", "travel", "rate-delay", "faults", "ems-release")


#: A small campaign whose disagreement is a known, open defect: strict, so the day the defect is fixed
#: this test fails until the mark goes. (None open: faults' run 7, an undetected drop late in the landing
#: ramp, is fixed.)
KNOWN_DEFECTS: dict[str, str] = {}


def test_every_full_campaign_ships_with_its_small_form() -> None:
    for name in SHIPPED:
        assert (ROOT / "campaigns" / f"{name}.toml").is_file(), name
        assert (ROOT / "campaigns" / f"{name}-small.toml").is_file(), name


@pytest.mark.parametrize("name", [
    pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=KNOWN_DEFECTS[n])) if n in KNOWN_DEFECTS else n
    for n in SHIPPED])
def test_the_small_campaign_meets_its_expectation(tmp_path: Path, name: str) -> None:
    spec = ROOT / "campaigns" / f"{name}-small.toml"
    out = tmp_path / spec.stem
    proc = subprocess.run([sys.executable, "-m", "bench.cli", "campaign", str(spec), "--out", str(out),
                           "--workers", "2", "--quiet"], capture_output=True, text=True, timeout=600, cwd=ROOT,
                          check=False)
    assert proc.returncode == 0, f"{spec.name}: exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-2000:]}"
    rows = pq.read_table(out / "campaign.parquet").to_pylist()
    with spec.open("rb") as f:
        declared = tomllib.load(f)["campaign"]["runs"]
    assert len(rows) >= declared, f"{spec.name}: {len(rows)} rows"
    assert all(r["agrees"] for r in rows), f"{spec.name}: {[(r['run'], r['why']) for r in rows if not r['agrees']]}"
