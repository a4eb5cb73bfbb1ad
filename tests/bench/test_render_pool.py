"""The render pool (bench.render_pool): warm helper processes draw the same figures, byte for byte, as the run's
own process; a worker that dies costs the speed, not the figures; none is left behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from bench.figures import FIGURE_NAMES
from bench.render_pool import (
    FIGURE_GROUPS,
    InProcessRenderer,
    PoolRenderer,
    auto_render_workers,
    make_renderer,
    run_jobs,
)
from bench.trace import Trace
from tests.bench.test_figures import synthetic_trace

EVENTS = [(0.5, "lift"), (1.2, "state LEVITATING"), (2.0, "pose control on")]


def test_the_groups_cover_every_figure_once() -> None:
    names = [n for g in FIGURE_GROUPS for n in g]
    assert sorted(names) == sorted(FIGURE_NAMES)


def test_the_pool_draws_the_same_bytes_as_the_run_s_own_process(tmp_path: Path) -> None:
    trace = synthetic_trace(3000, travel=True)
    here = InProcessRenderer().figures(trace, tmp_path / "here", title="t", events=EVENTS, controller_kind="pose")
    pool = PoolRenderer(2)
    try:
        there = pool.figures(trace, tmp_path / "pool", title="t", events=EVENTS, controller_kind="pose")
    finally:
        pool.close()
    assert pool.fell_back == []
    assert sorted(p.name for p in there) == sorted(p.name for p in here)      # (the same figures)
    assert {p.stem for p in here} == set(FIGURE_NAMES)                 # (this trace travels and has virtual inputs)
    for a in here:
        assert a.read_bytes() == (tmp_path / "pool" / a.name).read_bytes(), a.name


def test_a_worker_that_dies_costs_the_speed_not_the_figures(tmp_path: Path) -> None:
    trace = synthetic_trace(2000, travel=False)
    pool = PoolRenderer(2)
    try:
        pids = pool.pids
        os.kill(pids[0], signal.SIGKILL)                     # (as a crash or an OOM kill would)
        paths = pool.figures(trace, tmp_path / "figs", title="t", events=EVENTS, controller_kind="pd")
    finally:
        pool.close()
    assert pool.fell_back and f"pid {pids[0]}" in pool.fell_back[0], pool.fell_back
    assert {p.stem for p in paths} == {"pose", "lift_landing", "gaps", "currents", "forces"}
    assert all(p.stat().st_size > 10_000 for p in paths)
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)                                  # (closed: both gone, the killed one reaped)


def test_closing_stops_every_worker(tmp_path: Path) -> None:
    pool = PoolRenderer(2)
    pids = pool.pids
    assert len(set(pids)) == 2 and os.getpid() not in pids
    pool.close()
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


def test_workers_end_with_a_killed_run(tmp_path: Path) -> None:
    """A run SIGKILLed while its pool is warm (the kill tests, a user's kill -9) leaves no worker behind:
    their job pipe closes and they exit."""
    script = tmp_path / "run.py"
    script.write_text(textwrap.dedent("""
        import sys, time
        from bench.render_pool import PoolRenderer
        if __name__ == "__main__":
            pool = PoolRenderer(2)
            print(*pool.pids, flush=True)
            time.sleep(600)
    """))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                            cwd=Path(__file__).resolve().parents[2])
    try:
        assert proc.stdout is not None
        pids = [int(p) for p in proc.stdout.readline().split()]
        assert len(pids) == 2
    finally:
        proc.kill()
        proc.wait(10)
    deadline = time.monotonic() + 20
    alive = pids
    while alive and time.monotonic() < deadline:
        alive = [p for p in pids if _alive(p)]
        time.sleep(0.1)
    assert not alive, f"workers {alive} outlived their killed run"


def test_an_error_in_a_job_is_the_run_s_error(tmp_path: Path) -> None:
    """What a job raises in a worker (a short trace, a refused write) is raised in the run's process, as the
    same job there would raise it; the worker goes on."""
    pool = PoolRenderer(1)
    try:
        with pytest.raises(ValueError, match="need at least 2"):
            pool.figures(Trace.allocate(10), tmp_path / "x", title="t", events=[], controller_kind="pd")
        assert pool.fell_back == []
        paths = pool.figures(synthetic_trace(500, travel=False), tmp_path / "y", title="t", events=[],
                             controller_kind="pd")
        assert len(paths) == 5
    finally:
        pool.close()


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"               # (a zombie is gone, waiting for init to reap it)
    except FileNotFoundError:
        return False


@pytest.mark.parametrize(("cpus", "load", "workers"), [(1, 0.0, 0), (2, 0.2, 2), (2, 1.5, 2), (2, 1.6, 0),
                                                     (2, 3.0, 0), (8, 7.5, 2), (8, 7.6, 0)])
def test_auto_takes_workers_only_when_a_core_is_idle(cpus: int, load: float, workers: int) -> None:
    assert auto_render_workers(cpus, load) == workers


def test_make_renderer_and_jobs() -> None:
    assert isinstance(make_renderer(0), InProcessRenderer)
    with pytest.raises(ValueError, match="at least one worker"):
        PoolRenderer(0)
    done: list[int] = []
    run_jobs(InProcessRenderer(), [lambda: done.append(1), lambda: done.append(2)])
    assert done == [1, 2]                                    # (in-process: one after the other, in order)

    def fails() -> None:
        raise OSError("disk refused")

    pool = PoolRenderer(1)
    try:
        with pytest.raises(OSError, match="disk refused"):
            run_jobs(pool, [lambda: done.append(3), fails])
    finally:
        pool.close()
    assert 3 in done
