"""The shipped small campaigns (``campaigns/*-small.toml``, the CI forms of the full ones): each runs at mil
on a 2-worker cluster and every run meets its ``[expect]`` (exit 0, every row agrees). One cluster (a
scheduler and two single-threaded workers on 127.0.0.1, started here) serves them all, as a lab's
cluster serves one campaign after another: each embedded cluster would cost its workers' start-up
(tests/bench/test_campaign.py runs the embedded one)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pyarrow.parquet as pq
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ("eccentric", "travel", "rate-delay", "faults", "ems-release")


#: A small campaign whose disagreement is a known, open defect: strict, so the day the defect is fixed
#: this test fails until the mark goes. (None open: faults' run 7, an undetected drop late in the landing
#: ramp, is fixed.)
KNOWN_DEFECTS: dict[str, str] = {}


@pytest.fixture(scope="module")
def scheduler(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The address of a Dask scheduler with two single-threaded workers (free ports), stopped by PID."""
    dask = Path(sys.executable).with_name("dask")
    sched_file = tmp_path_factory.mktemp("cluster") / "scheduler.json"
    procs: list[subprocess.Popen[bytes]] = []
    try:
        procs.append(subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port", "0",
                                       "--no-dashboard", "--scheduler-file", str(sched_file)],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT))
        deadline = time.monotonic() + 60
        while not sched_file.exists() and time.monotonic() < deadline:
            assert procs[0].poll() is None, f"dask scheduler exited {procs[0].returncode}"
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:"), address
        for _ in range(2):
            procs.append(subprocess.Popen([str(dask), "worker", "--scheduler-file", str(sched_file), "--nthreads",
                                           "1", "--no-nanny", "--no-dashboard", "--host", "127.0.0.1"],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT))
        # (both workers in before the first campaign: it spreads its runs over the workers it finds)
        subprocess.run([sys.executable, "-c", "import sys; from distributed import Client; "
                        "c = Client(sys.argv[1], timeout='60s'); c.wait_for_workers(2, timeout=120); c.close()",
                        address], check=True, timeout=180, cwd=ROOT, capture_output=True)
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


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
