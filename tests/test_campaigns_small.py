"""The shipped small campaigns (``campaigns/*-small.toml``, the CI forms of the full ones): each runs at mil
on an embedded 2-worker cluster and every run meets its ``[expect]`` (exit 0, every row agrees)."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ("eccentric", "travel", "rate-delay", "faults", "ems-release")


def test_every_small_campaign_meets_its_expectation(tmp_path: Path) -> None:
    smalls = sorted((ROOT / "campaigns").glob("*-small.toml"))
    assert {p.name for p in smalls} >= {f"{n}-small.toml" for n in SHIPPED}
    for name in SHIPPED:                 # each full spec ships with its small form
        assert (ROOT / "campaigns" / f"{name}.toml").is_file()
    failed = []
    for spec in smalls:
        out = tmp_path / spec.stem
        proc = subprocess.run([sys.executable, "-m", "bench.cli", "campaign", str(spec), "--out", str(out),
                               "--workers", "2", "--quiet"], capture_output=True, text=True, timeout=600, cwd=ROOT,
                              check=False)
        if proc.returncode != 0:
            failed.append(f"{spec.name}: exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-2000:]}")
            continue
        rows = pq.read_table(out / "campaign.parquet").to_pylist()
        with spec.open("rb") as f:
            declared = tomllib.load(f)["campaign"]["runs"]
        assert len(rows) >= declared, f"{spec.name}: {len(rows)} rows"
        assert all(r["agrees"] for r in rows), f"{spec.name}: {[(r['run'], r['why']) for r in rows if not r['agrees']]}"
    assert not failed, "\n\n".join(failed)
