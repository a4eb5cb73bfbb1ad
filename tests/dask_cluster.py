"""A Dask scheduler and single-threaded workers on 127.0.0.1 (free ports) started as processes of the `dask`
command, as a user's own cluster would be, and stopped by PID afterwards (the tests' `--scheduler` path)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _scheduler_address(sched_file: Path, scheduler: subprocess.Popen[bytes], timeout_s: float) -> str:
    """The address in the scheduler's file once the file is whole: the scheduler creates the file before it
    writes it, so an empty or half-written file is waited past, not parsed (CI once read it empty)."""
    deadline = time.monotonic() + timeout_s
    while True:
        assert scheduler.poll() is None, f"dask scheduler exited {scheduler.returncode}"
        try:
            return str(json.loads(sched_file.read_text())["address"])
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            if time.monotonic() > deadline:
                raise
        time.sleep(0.1)


@contextmanager
def dask_cluster(workdir: Path, workers: int) -> Iterator[str]:
    """The scheduler's address (``tcp://127.0.0.1:PORT``) while the context lasts, with ``workers`` workers
    connected before it is given (a campaign spreads its runs over the workers it finds)."""
    dask = Path(sys.executable).with_name("dask")
    sched_file = workdir / "scheduler.json"
    procs: list[subprocess.Popen[bytes]] = []
    try:
        procs.append(subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port", "0",
                                       "--no-dashboard", "--scheduler-file", str(sched_file)],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT))
        address = _scheduler_address(sched_file, procs[0], timeout_s=60.0)
        assert address.startswith("tcp://127.0.0.1:"), address
        for _ in range(workers):
            procs.append(subprocess.Popen([str(dask), "worker", "--scheduler-file", str(sched_file), "--nthreads",
                                           "1", "--no-nanny", "--no-dashboard", "--host", "127.0.0.1"],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT))
        subprocess.run([sys.executable, "-c", "import sys; from distributed import Client; "
                        "c = Client(sys.argv[1], timeout='60s'); c.wait_for_workers(int(sys.argv[2]), timeout=120); "
                        "c.close()", address, str(workers)], check=True, timeout=180, cwd=ROOT, capture_output=True)
        yield address
    finally:
        # The workers first, and waited for, then the scheduler: a worker closing while the scheduler is
        # already gone waits out its connect timeout (30 s: the suite's 60 s tear-down of two workers).
        for group in (procs[1:], procs[:1]):
            for p in group:
                p.terminate()
            for p in group:
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
