"""Benchmark: campaign throughput at ``mil`` against N times a single warm run's speed.

    python -m bench.perf_campaign [--workers 2] [--runs 24] [--rounds 2] [--set KEY=VALUE ...]

Each round measures, back to back: (1) a single warm run's wall time in this process (imports and one run
first, then the median of ``--single`` runs), and (2) a campaign of ``--runs`` runs on an embedded cluster
of ``--workers`` workers (lean mode, no figures), and (3) the same warm runs in ``--workers`` plain
processes at once, no Dask (what the machine gives when its cores work in parallel). It prints the
campaign's steady throughput (runs finished between the first run's start and the last run's end, from the
journal's timestamps), the same including the cluster's start, the ratio to ``workers x`` the single speed,
and where the rest goes: the runs' own wall time on the workers against the single run's (CPU contention:
the campaign process, the scheduler and the nannies share the cores), the idle gap between a worker's
consecutive runs (scheduling, result transfer, the client's loop and journal), each worker's warm-up, the
parquet and report writing, and the campaign's ratio to the machine's own parallel speed (3).
Figures are printed, never asserted.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bench.campaign import EMBEDDED_DASK_CONFIG, CampaignOutcome, run_campaign, write_parquet
from bench.campaign_expr import parse_expr
from bench.campaign_spec import parse_spec, plan
from drivers.hub import python_argv

BASE = ("level=mil", "levitation.hold_s=0.5")


def single_run_s(overrides: Sequence[str], repeats: int) -> tuple[list[float], list[float]]:
    """(wall, CPU) seconds of ``repeats`` lean levitation runs in this (warm) process, after one unmeasured
    run."""
    from bench.campaign_worker import LEAN_OVERRIDES, quiet_openhtf, warm_up
    from bench.runner import run_procedure

    warm_up()
    quiet_openhtf()
    times, cpus = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(repeats + 1):
            t0, c0 = time.perf_counter(), time.process_time()
            run_procedure("levitation", Path(tmp) / f"r{i}", overrides=[*overrides, *LEAN_OVERRIDES],
                          progress=False, figures=False)
            if i:
                times.append(time.perf_counter() - t0)
                cpus.append(time.process_time() - c0)
    return times, cpus


def campaign_round(workers: int, runs: int, seed: int, extra: Sequence[str]) -> tuple[CampaignOutcome, float, Path]:
    data: dict[str, Any] = {"campaign": {"procedure": "levitation", "runs": runs, "seed": seed},
                            "set": dict(o.split("=", 1) for o in (*BASE, *extra)),
                            "vary": {"controller.kd_a_s_per_m": {"uniform": [9.0, 11.0]}}}
    for k, v in data["set"].items():
        data["set"][k] = json.loads(v) if v[:1].isdigit() or v[:1] in "-[" else v
    spec = parse_spec(data)
    tmp = Path(tempfile.mkdtemp(prefix="perf-campaign-"))
    t0 = time.perf_counter()
    result = run_campaign(spec, tmp / "c", workers=workers, progress=False, plans_configs=plan(spec))
    return result, time.perf_counter() - t0, tmp / "c"


def analyse(result: CampaignOutcome, wall_s: float, out: Path, single_s: float, single_cpu_s: float,
            workers: int) -> dict[str, float]:
    rows = [r for r in result.rows.values() if r.get("started")]
    first, last = min(r["started"] for r in rows), max(r["ended"] for r in rows)
    steady = len(rows) / (last - first) * 60
    run_walls = [r["wall_s"] for r in rows]
    by_worker: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by_worker.setdefault(r["worker"], []).append(r)
    gaps = []
    first_runs, later_runs = [], []
    for wrows in by_worker.values():
        wrows.sort(key=lambda r: r["started"])
        gaps += [b["started"] - a["ended"] for a, b in itertools.pairwise(wrows)]
        first_runs.append(wrows[0]["wall_s"])
        later_runs += [r["wall_s"] for r in wrows[1:]]
    t0 = time.perf_counter()
    write_parquet(out / "bench.parquet", rows, ["controller.kd_a_s_per_m"])
    parquet_s = time.perf_counter() - t0
    ideal = workers * 60 / single_s
    worker_cpu = statistics.median(r["cpu_s"] for r in rows)
    client_cpu = result.client_cpu_runs_s / len(rows)
    # On `workers` cores of our own: each run costs its worker's CPU plus its share of this process's
    # (client and scheduler), so the throughput would be workers / (worker_cpu + client_cpu) per second.
    cpu_ratio = single_cpu_s / (worker_cpu + client_cpu)
    return {"single_run_s": single_s, "ideal_runs_per_min": ideal, "steady_runs_per_min": steady,
            "ratio_steady": steady / ideal, "total_runs_per_min": len(rows) / wall_s * 60,
            "ratio_total": len(rows) / wall_s * 60 / ideal, "campaign_wall_s": wall_s, "span_s": last - first,
            "run_wall_median_s": statistics.median(run_walls),
            "first_run_on_worker_median_s": statistics.median(first_runs),
            "later_runs_median_s": statistics.median(later_runs) if later_runs else float("nan"),
            "gap_between_runs_median_ms": statistics.median(gaps) * 1e3 if gaps else float("nan"),
            "gap_between_runs_max_ms": max(gaps) * 1e3 if gaps else float("nan"),
            "warm_up_s_per_worker": max(result.warm_setup_s) if result.warm_setup_s else float("nan"),
            "single_run_cpu_s": single_cpu_s, "worker_cpu_per_run_s": worker_cpu,
            "client_and_scheduler_cpu_per_run_s": client_cpu, "ratio_by_cpu": cpu_ratio,
            "start_and_finish_s": wall_s - (last - first), "parquet_write_s": parquet_s,
            **{f"stage_{k}_s": v for k, v in result.stages_s.items()}}


def task_wrapper_overhead(overrides: Sequence[str], repeats: int) -> tuple[float, float]:
    """Median CPU seconds of a run through the campaign's task function (no Dask: judging, measurements,
    pruning included) and of the same run by run_procedure alone, interleaved in this warm process."""
    from bench.campaign_spec import Case, Expectation
    from bench.campaign_worker import LEAN_OVERRIDES, RunTask, run_one
    from bench.runner import run_procedure

    expect = Expectation((Case(outcome=parse_expr("PASS")),))
    direct, wrapped = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(repeats):
            c0 = time.process_time()
            run_procedure("levitation", Path(tmp) / f"d{i}", overrides=[*overrides, *LEAN_OVERRIDES],
                          progress=False, figures=False)
            direct.append(time.process_time() - c0)
            task = RunTask(index=i, procedure="levitation", overrides=tuple(overrides), isolation=(),
                           out_dir=str(Path(tmp) / f"w{i}"), keep="disagreeing", expect=expect, values={}, rerun="")
            c0 = time.process_time()
            run_one(task)
            wrapped.append(time.process_time() - c0)
    return statistics.median(direct), statistics.median(wrapped)


def worker_cpu_per_run(config: dict[str, Any], overrides: Sequence[str], repeats: int) -> tuple[float, float]:
    """(median CPU seconds of the worker process per run, idle CPU seconds per second) of one embedded
    worker with ``config``: Dask's own threads (profiler, monitors, heartbeats) are in the difference to
    a run in a plain process."""
    import dask
    from distributed import Client, LocalCluster

    from bench.campaign_spec import Case, Expectation
    from bench.campaign_worker import RunTask, WarmBench, run_one

    def cpu(dask_worker: Any) -> float:
        return time.process_time()

    expect = Expectation((Case(outcome=parse_expr("PASS")),))
    with tempfile.TemporaryDirectory() as tmp, dask.config.set(config), \
            LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None,
                         memory_limit=0) as cluster, Client(cluster) as client:
        client.register_plugin(WarmBench())
        (a,) = client.run(cpu).values()
        time.sleep(5.0)
        (b,) = client.run(cpu).values()
        cpus = []
        for i in range(repeats):
            task = RunTask(index=i, procedure="levitation", overrides=tuple(overrides), isolation=(),
                           out_dir=str(Path(tmp) / f"w{i}"), keep="disagreeing", expect=expect, values={}, rerun="")
            cpus.append(client.submit(run_one, task, pure=False).result()["cpu_s"])
    return statistics.median(cpus), (b - a) / 5.0


def parallel_plain_runs(workers: int, overrides: Sequence[str], repeats: int) -> tuple[float, float]:
    """(median wall, median CPU) seconds per run of ``workers`` plain processes (no Dask) each doing
    ``repeats`` warm runs at the same time: what the machine itself gives when its cores work in parallel
    (shared caches, memory bandwidth, the hypervisor), the ceiling any campaign engine can reach here."""
    argv = python_argv("-m", "bench.perf_campaign", "--plain-child", str(repeats),
                       *(a for o in overrides for a in ("--set", o)))
    children = [subprocess.Popen(argv, stdout=subprocess.PIPE, text=True) for _ in range(workers)]
    walls, cpus = [], []
    for child in children:
        out, _ = child.communicate(timeout=900)
        if child.returncode != 0:
            raise RuntimeError(f"plain child exited {child.returncode}")
        result = json.loads(out.strip().splitlines()[-1])
        walls += result["wall"]
        cpus += result["cpu"]
    return statistics.median(walls), statistics.median(cpus)


def cold_import_s() -> float:
    """Seconds a fresh interpreter takes to import the worker module (what a cold worker pays per process)."""
    code = "import time; t=time.perf_counter(); import bench.campaign_worker; print(time.perf_counter()-t)"
    out = subprocess.run([*python_argv("-c", code)], capture_output=True, text=True, check=True, timeout=300)
    return float(out.stdout.strip().splitlines()[-1])


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.perf_campaign", description=__doc__.split("\n\n")[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--runs", type=int, default=24, help="runs per campaign")
    ap.add_argument("--single", type=int, default=5, help="single runs per round (median)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--set", dest="extra", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--overheads", action="store_true",
                    help="also: the task function's CPU against run_procedure's (interleaved), and an idle "
                         "worker's CPU per second with Dask's defaults and with the campaign's settings")
    ap.add_argument("--plain-child", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.plain_child:
        walls, cpus = single_run_s(args.extra, args.plain_child)
        print(json.dumps({"wall": walls, "cpu": cpus}))
        return 0
    if args.overheads:
        direct, wrapped = task_wrapper_overhead([*BASE, *args.extra], max(3, args.single))
        print(f"CPU per run: run_procedure {direct:.3f} s, the campaign's task function {wrapped:.3f} s "
              f"(+{(wrapped - direct) * 1e3:.0f} ms)")
        for label, config in (("Dask defaults", {}), ("campaign settings", EMBEDDED_DASK_CONFIG)):
            per_run, idle = worker_cpu_per_run(config, [*BASE, *args.extra], max(3, args.single))
            print(f"worker, {label}: {per_run:.3f} s CPU per run (idle: {idle * 1e3:.1f} ms CPU per second)")
    print(f"cold import of the worker module: {cold_import_s():.2f} s (paid once per worker process)")
    overrides = [*BASE, *args.extra]
    for k in range(args.rounds):
        singles, cpus = single_run_s(overrides, args.single)
        single = statistics.median(singles)
        result, wall, out = campaign_round(args.workers, args.runs, k + 1, args.extra)
        singles_after, cpus_after = single_run_s(overrides, args.single)
        plain_wall, plain_cpu = parallel_plain_runs(args.workers, overrides, args.single)
        figs = analyse(result, wall, out, statistics.median([*singles, *singles_after]),
                       statistics.median([*cpus, *cpus_after]), args.workers)
        print(f"round {k + 1}: single warm run {single:.3f} s before, {statistics.median(singles_after):.3f} s after; "
              f"load average {os.getloadavg()[0]:.1f}")
        single_cpu = statistics.median([*cpus, *cpus_after])
        figs |= {"plain_parallel_run_wall_s": plain_wall, "plain_parallel_run_cpu_s": plain_cpu,
                 "machine_parallel_ratio": single_cpu / plain_cpu,
                 "ratio_steady_to_machine": figs["ratio_steady"] * plain_cpu / single_cpu}
        for name, value in figs.items():
            print(f"  {name:32s} {value:10.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
