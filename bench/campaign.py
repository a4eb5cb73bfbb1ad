"""``maglev-bench campaign SPEC.toml --out DIR``: many procedure runs on Dask, judged against ``[expect]``.

The engine: the spec is validated and planned first (every run's configuration checked; a bad spec exits 2
and writes nothing); then the runs go to a Dask cluster, the embedded default a ``LocalCluster`` on
127.0.0.1 (one single-threaded worker process per core, no dashboard) or an existing one
(``--scheduler tcp://host:8786``). The client keeps two runs in flight per worker thread (one
running, the next ready on the worker), so a Ctrl-C finds at most two runs per worker under way: the
first lets them finish and submits no more, a second stops the workers at once. Each finished run is
appended (one JSON line, flushed and fsynced)
to ``DIR/results.jsonl``, written only by this process; ``DIR/campaign.parquet`` and ``DIR/report.html``
are rewritten from it atomically (temporary file, fsync, rename). Re-running with the same ``--out``
resumes: a run whose row is in the journal is not run again, after checking that ``DIR/campaign.json``
holds the same spec hash (a different spec is refused, exit 2).

Output of a campaign directory::

    DIR/campaign.json      spec (as read), its hash, the plan (every run's values and re-run line), status
    DIR/results.jsonl      one row per finished run (the journal; a torn last line is ignored)
    DIR/campaign.parquet   one row per run: varied values, measurements, outcome, expected, agrees, ...
    DIR/report.html        counts, verdict maps, histograms with limits, the runs that disagree
    DIR/runs/NNNN/         each run's record (lean: record.json, junit.xml, events.json; full when kept)
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import shlex
import signal
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from bench.campaign_spec import CampaignSpec, Keep, RunPlan, SpecError, load_spec, plan
from bench.config import BenchConfig
from bench.records import atomic_write
from bench.stop_signal import StopSignal, note_from_handler

EXIT_OK, EXIT_DISAGREE, EXIT_SPEC = 0, 1, 2
CAMPAIGN_JSON = "campaign.json"
JOURNAL = "results.jsonl"
PARQUET = "campaign.parquet"
REPORT = "report.html"
PARQUET_EVERY_S = 5.0
IN_FLIGHT_PER_THREAD = 2
WORKER_WAIT_S = 60.0
CAPACITY_REFRESH_S = 5.0
# The embedded cluster's workers run CPU-bound Python for seconds per task: Dask's statistical profiler
# (a stack sample of the running task every 10 ms) and its half-second system and GIL monitors cost CPU
# the runs need and tell a campaign nothing (python -m bench.perf_campaign measures the difference).
EMBEDDED_DASK_CONFIG = {"distributed.worker.profile.enabled": False,
                        "distributed.admin.system-monitor.interval": "5s",
                        "distributed.admin.system-monitor.gil.enabled": False}
FIXED_COLUMNS = ("run", "outcome", "expected", "agrees", "reason", "why", "wall_s", "cpu_s", "run_dir", "rerun", "seed",
                 "kept", "worker", "worker_run", "started", "ended")


class CampaignError(RuntimeError):
    """The campaign could not run (a cluster that cannot be reached, an output directory in the way)."""


# --------------------------------------------------------------------------------------------------
# Files: atomic writes, the journal
# --------------------------------------------------------------------------------------------------


class Journal:
    """``DIR/results.jsonl``: one JSON row per finished run, appended and fsynced by the campaign process."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def read(self) -> dict[int, dict[str, Any]]:
        """Rows by run index (the last one of an index wins); a torn or unreadable line is skipped."""
        rows: dict[int, dict[str, Any]] = {}
        if not self.path.exists():
            return rows
        for line in self.path.read_bytes().split(b"\n"):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except ValueError:
                continue
            if isinstance(row, dict) and isinstance(row.get("run"), int):
                rows[row["run"]] = row
        return rows

    def append(self, row: Mapping[str, Any]) -> None:
        data = (json.dumps(row, default=str) + "\n").encode()
        with open(self.path, "ab") as fh:
            if fh.tell() > 0:
                # A line torn by a killed campaign must not swallow this one: start on a fresh line.
                with open(self.path, "rb") as rd:
                    rd.seek(-1, os.SEEK_END)
                    if rd.read(1) != b"\n":
                        data = b"\n" + data
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())


# --------------------------------------------------------------------------------------------------
# Rows -> parquet
# --------------------------------------------------------------------------------------------------


def table_columns(rows: Sequence[Mapping[str, Any]], value_keys: Sequence[str]) -> dict[str, list[Any]]:
    """Columns of the campaign table: the fixed ones, the varied/derived keys, ``m.<measurement>``, and
    ``lo.<measurement>``/``hi.<measurement>`` for range-limited ones (rows sorted by run)."""
    rows = sorted(rows, key=lambda r: r["run"])
    m_names: dict[str, None] = {}
    l_names: dict[str, None] = {}
    for r in rows:
        m_names.update(dict.fromkeys(r.get("measurements", {})))
        l_names.update(dict.fromkeys(r.get("limits", {})))
    cols: dict[str, list[Any]] = {c: [r.get(c) for r in rows] for c in FIXED_COLUMNS}
    for k in value_keys:
        cols[k] = [r.get("values", {}).get(k) for r in rows]
    for m in m_names:
        cols[f"m.{m}"] = [r.get("measurements", {}).get(m) for r in rows]
    for m in l_names:
        cols[f"lo.{m}"] = [(r.get("limits", {}).get(m) or [None, None])[0] for r in rows]
        cols[f"hi.{m}"] = [(r.get("limits", {}).get(m) or [None, None])[1] for r in rows]
    return cols


def write_parquet(path: Path, rows: Sequence[Mapping[str, Any]], value_keys: Sequence[str]) -> None:
    """The campaign table as parquet (pyarrow), written atomically. A column whose values do not share
    one type (e.g. a number in some runs, a text in others) is written as text."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays = {}
    for name, values in table_columns(rows, value_keys).items():
        try:
            arrays[name] = pa.array(values)
        except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, OverflowError):
            arrays[name] = pa.array([None if v is None else json.dumps(v, default=str) for v in values],
                                    type=pa.string())
    table = pa.table(arrays) if arrays else pa.table({"run": pa.array([], type=pa.int64())})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    atomic_write(path, sink.getvalue().to_pybytes())


# --------------------------------------------------------------------------------------------------
# Progress
# --------------------------------------------------------------------------------------------------


class CampaignProgress:
    """Runs done, disagreeing, errors, runs per minute and ETA: one rewritten line on a terminal, a line
    every 10 % (at most every 30 s) otherwise."""

    def __init__(self, total: int, done: int, disagree: int, stream: TextIO | None = None,
                 enabled: bool = True) -> None:
        self.total, self.done, self.disagree, self.errors = total, done, disagree, 0
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.tty = self.stream.isatty()
        self.t0 = time.monotonic()
        self.new = 0
        self._last_line = -math.inf
        self._last_done = done

    def update(self, row: Mapping[str, Any]) -> None:
        self.done += 1
        self.new += 1
        self.disagree += 0 if row.get("agrees") else 1
        self.errors += 1 if row.get("outcome") == "ERROR" else 0
        self.render()

    def line(self) -> str:
        elapsed = time.monotonic() - self.t0
        rate = self.new / elapsed * 60 if elapsed > 0 and self.new else math.nan
        left = self.total - self.done
        known = rate == rate and rate > 0
        eta = f"{left / rate:.1f} min" if known else "?"
        bar = "#" * int(24 * self.done / max(1, self.total))
        return (f"[campaign] {bar:<24} {self.done}/{self.total} runs, {self.disagree} disagree, {self.errors} "
                f"errors, {f'{rate:.1f}' if known else '?'} runs/min, ETA {eta}")

    def render(self, force: bool = False) -> None:
        if not self.enabled:
            return
        if self.tty:
            self.stream.write("\r" + self.line() + "\x1b[K")
            self.stream.flush()
            return
        now = time.monotonic()
        step = max(1, self.total // 10)
        due = self.done - self._last_done >= step or (now - self._last_line >= 30 and self.done > self._last_done)
        if force or due:
            self._last_line, self._last_done = now, self.done
            self.stream.write(self.line() + "\n")
            self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


# --------------------------------------------------------------------------------------------------
# The campaign
# --------------------------------------------------------------------------------------------------


@dataclass
class CampaignOutcome:
    total: int
    rows: dict[int, dict[str, Any]] = field(default_factory=dict)
    interrupted: bool = False
    workers: int = 0
    wall_s: float = 0.0
    warm_setup_s: list[float] = field(default_factory=list)
    stages_s: dict[str, float] = field(default_factory=dict)   # wall time of start, warm-up, runs, finish
    client_cpu_runs_s: float = 0.0   # this process's CPU while the runs went (client, and an embedded scheduler)

    @property
    def disagreeing(self) -> list[dict[str, Any]]:
        return [r for _, r in sorted(self.rows.items()) if not r.get("agrees")]

    @property
    def exit_code(self) -> int:
        complete = len(self.rows) == self.total and not self.interrupted
        return EXIT_OK if complete and not self.disagreeing else EXIT_DISAGREE


def rerun_command(procedure: str, out_dir: Path, run: RunPlan, width: int) -> str:
    """The ``maglev-bench run`` line that repeats ``run`` alone (same configuration, seed included)."""
    parts = ["maglev-bench", "run", procedure, "--out", str(out_dir / "rerun" / run.name(width))]
    for o in run.overrides:
        parts += ["--set", o]
    return " ".join(shlex.quote(p) for p in parts)


def isolation_overrides(cfg: BenchConfig, spec_hash: str, run: RunPlan, width: int) -> tuple[str, ...]:
    """Campaign-only overrides that keep parallel runs apart and change nothing they measure: at the CAN
    levels each run has its own bench id and a free telemetry port (its hub port is always a free one)."""
    if cfg.level == "mil":
        return ()
    return (f"telemetry.bench_id=c{spec_hash[:8]}-{run.name(width)}", "telemetry.listen_port=0",
            "telemetry.viewer=none")


def _plan_record(spec: CampaignSpec, plans: Sequence[RunPlan], out: Path, width: int) -> dict[str, Any]:
    return {"spec_path": spec.path, "spec_hash": spec.spec_hash, "procedure": spec.procedure,
            "description": spec.description, "spec": spec.source, "cli_set": list(spec.cli_set),
            "seed": spec.seed, "runs_per_point": spec.runs, "grid": spec.grid_size, "total_runs": len(plans),
            "varied": list(spec.varied_keys), "derived": [k for k, _ in spec.derive],
            "expect": [c.describe() for c in spec.expect.cases],
            "plan": [{"run": p.index, "values": dict(p.values), "seed": p.seed,
                      "rerun": rerun_command(spec.procedure, out, p, width)} for p in plans]}


def prepare_out_dir(out: Path, spec: CampaignSpec) -> bool:
    """Check ``out`` can take this campaign; True when it resumes one. SpecError (nothing written) if it
    holds another campaign or something that is not a campaign."""
    meta = out / CAMPAIGN_JSON
    if meta.exists():
        try:
            stored = json.loads(meta.read_text())
        except ValueError as exc:
            raise SpecError(f"--out {out}: {CAMPAIGN_JSON} is unreadable ({exc}); use another --out") from None
        if stored.get("spec_hash") != spec.spec_hash:
            raise SpecError(f"--out {out} holds another campaign (spec hash {str(stored.get('spec_hash'))[:12]}, "
                            f"this spec {spec.spec_hash[:12]}): resume it with its own spec, or use another --out")
        return True
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise SpecError(f"--out {out} exists and is not a campaign directory (no {CAMPAIGN_JSON}): use a new "
                        f"or empty directory")
    return False


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    """SIGINT ignored for a while (processes spawned meanwhile inherit the ignore, so a terminal's Ctrl-C,
    sent to the whole process group, reaches only the campaign, which stops its workers itself)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def dask_client(scheduler: str | None, workers: int | None) -> Iterator[tuple[Any, bool]]:
    """A Dask client on ``scheduler``, or on an embedded LocalCluster (127.0.0.1, one single-threaded
    worker process per core, no dashboard); closed (and the cluster's workers stopped) on exit."""
    from distributed import Client, LocalCluster

    logging.getLogger("distributed").setLevel(logging.ERROR)
    cluster = client = None
    try:
        if scheduler:
            try:
                client = Client(scheduler, timeout="20s")
            except OSError as exc:
                raise CampaignError(f"--scheduler {scheduler}: cannot connect: {exc}") from None
            try:
                client.wait_for_workers(1, timeout=WORKER_WAIT_S)
            except TimeoutError:
                raise CampaignError(f"--scheduler {scheduler}: no worker joined within {WORKER_WAIT_S:.0f} s") from None
        else:
            import dask

            n = workers or os.cpu_count() or 1
            with _sigint_ignored(), dask.config.set(EMBEDDED_DASK_CONFIG):
                cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                       scheduler_port=0, dashboard_address=None, silence_logs=logging.ERROR,
                                       memory_limit=0)
                client = Client(cluster)
        yield client, cluster is not None
    finally:
        with _sigint_ignored():
            if client is not None:
                client.close(timeout=10)
            if cluster is not None:
                cluster.close(timeout=30)


class _Interrupt:
    """First Ctrl-C: submit no more runs, let those in flight finish. Second: stop now."""

    def __init__(self, stream: TextIO) -> None:
        self.stop = StopSignal()     # (set in a signal handler: lock-free, see bench.stop_signal)
        self.now = StopSignal()
        self.stream = stream
        self.in_flight: Callable[[], int] = lambda: 0

    def __call__(self, signum: int, frame: Any) -> None:
        if not self.stop.is_set():
            self.stop.set()
            note_from_handler(self.stream, f"\n[campaign] Ctrl-C: no new runs; waiting for the {self.in_flight()} "
                              "in flight (Ctrl-C again stops them now; a re-run with the same --out resumes)\n")
        else:
            self.now.set()
            note_from_handler(self.stream, "\n[campaign] Ctrl-C again: stopping the workers now\n")

    @contextlib.contextmanager
    def installed(self) -> Iterator[None]:
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = signal.signal(signal.SIGINT, self)
        try:
            yield
        finally:
            signal.signal(signal.SIGINT, previous)


def run_campaign(spec: CampaignSpec, out: Path, *, workers: int | None = None, scheduler: str | None = None,
                 keep: Keep | None = None, progress: bool = True, stream: TextIO | None = None,
                 plans_configs: tuple[list[RunPlan], list[BenchConfig]] | None = None) -> CampaignOutcome:
    """Run (or resume) a validated campaign into ``out``. SpecError before anything is written if the spec
    does not plan or ``out`` is taken; CampaignError if the cluster cannot be reached."""
    from bench.campaign_worker import RunTask, WarmBench, run_one

    err = stream if stream is not None else sys.stderr
    plans, configs = plans_configs if plans_configs is not None else plan(spec)
    resume = prepare_out_dir(out, spec)
    width = max(4, len(str(len(plans) - 1)))
    keep_mode: Keep = keep or spec.keep
    journal = Journal(out / JOURNAL)
    result = CampaignOutcome(total=len(plans), rows={k: v for k, v in journal.read().items() if k < len(plans)})
    pending = deque((p, c) for p, c in zip(plans, configs, strict=True) if p.index not in result.rows)
    if resume:
        print(f"[campaign] resuming {out}: {len(result.rows)} of {len(plans)} runs recorded, {len(pending)} to run",
              file=err, flush=True)
    bar = CampaignProgress(len(plans), len(result.rows), len(result.disagreeing), err, enabled=progress)
    interrupt = _Interrupt(err)
    value_keys = [*spec.varied_keys, *(k for k, _ in spec.derive)]
    t_start = time.monotonic()
    last_parquet = time.monotonic()

    def task(p: RunPlan, cfg: BenchConfig) -> RunTask:
        return RunTask(index=p.index, procedure=spec.procedure, overrides=p.overrides,
                       isolation=isolation_overrides(cfg, spec.spec_hash, p, width),
                       out_dir=str(out / "runs" / p.name(width)), keep=keep_mode, expect=spec.expect,
                       values=p.values, rerun=rerun_command(spec.procedure, out, p, width))

    def start_writing() -> None:
        """Only once the cluster answers: a campaign that cannot start writes nothing."""
        out.mkdir(parents=True, exist_ok=True)
        if not resume:
            record = _plan_record(spec, plans, out, width) | {"status": "running"}
            atomic_write(out / CAMPAIGN_JSON, json.dumps(record, indent=1, default=str).encode())

    with interrupt.installed():
        if not pending:
            start_writing()
        else:
            from distributed import wait

            t_stage = time.monotonic()
            with dask_client(scheduler or spec.scheduler, workers or spec.workers) as (client, embedded):
                result.stages_s["cluster_start"] = time.monotonic() - t_stage
                start_writing()
                t_stage = time.monotonic()
                client.register_plugin(WarmBench(ignore_sigint=embedded))
                result.warm_setup_s = [float(v) for v in client.run(_warm_setup_s).values() if v == v]
                result.stages_s["warm_up"] = time.monotonic() - t_stage
                t_stage = time.monotonic()
                cpu_stage = time.process_time()
                in_flight: dict[str, tuple[Any, RunPlan]] = {}
                interrupt.in_flight = lambda: len(in_flight)

                threads = [sum(client.nthreads().values()), time.monotonic()]

                def capacity() -> int:
                    """Runs kept in flight: two per worker thread (one running, the next one ready on the
                    worker, so it never waits for the client between runs). The cluster's size is asked
                    of the scheduler every few seconds (it may grow or shrink), not at every step."""
                    if time.monotonic() - threads[1] > CAPACITY_REFRESH_S:
                        threads[:] = [sum(client.nthreads().values()), time.monotonic()]
                    return IN_FLIGHT_PER_THREAD * max(1, int(threads[0]))

                result.workers = sum(client.nthreads().values())
                bar.render(force=True)
                while (pending or in_flight) and not interrupt.now.is_set():
                    if interrupt.stop.is_set():
                        pending.clear()
                    while pending and len(in_flight) < capacity():
                        p, cfg = pending.popleft()
                        fut = client.submit(run_one, task(p, cfg), key=f"run-{spec.spec_hash[:8]}-{p.name(width)}",
                                            pure=False, retries=0)
                        in_flight[fut.key] = (fut, p)
                    if not in_flight:
                        break
                    with contextlib.suppress(TimeoutError):
                        wait([f for f, _ in in_flight.values()], timeout=0.25, return_when="FIRST_COMPLETED")
                    for key in [k for k, (f, _) in in_flight.items() if f.done()]:
                        fut, p = in_flight.pop(key)
                        row = _row_of(fut, p, out, width, spec)
                        journal.append(row)
                        result.rows[p.index] = row
                        bar.update(row)
                    if time.monotonic() - last_parquet > PARQUET_EVERY_S:
                        write_parquet(out / PARQUET, list(result.rows.values()), value_keys)
                        last_parquet = time.monotonic()
                result.stages_s["runs"] = time.monotonic() - t_stage
                result.client_cpu_runs_s = time.process_time() - cpu_stage
                if in_flight:
                    client.cancel([f for f, _ in in_flight.values()], force=True)
                t_stage = time.monotonic()
            result.stages_s["cluster_close"] = time.monotonic() - t_stage
        bar.close()
        result.interrupted = interrupt.stop.is_set() and len(result.rows) < len(plans)
        result.wall_s = time.monotonic() - t_start
        t_stage = time.monotonic()
        with _sigint_ignored():
            finish(out, spec, result, value_keys)
        result.stages_s["finish"] = time.monotonic() - t_stage
    return result


def _warm_setup_s(dask_worker: Any) -> float:
    plugin = dask_worker.plugins.get("maglev-bench-warm")
    return float(getattr(plugin, "setup_s", math.nan))


def _row_of(fut: Any, p: RunPlan, out: Path, width: int, spec: CampaignSpec) -> dict[str, Any]:
    """The worker's row, or an ERROR row when the task itself failed (a worker that died, a lost task)."""
    if fut.status == "finished":
        row: dict[str, Any] = fut.result()
    else:
        try:
            exc = fut.exception()
            why = f"{type(exc).__name__}: {exc}"
        except Exception as e:  # a cancelled future has no exception to fetch
            why = f"{type(e).__name__}: {e}"
        row = {"run": p.index, "values": dict(p.values), "outcome": "ERROR", "expected": "?", "agrees": False,
               "reason": f"the run's task failed on the cluster: {why}", "why": "the run did not complete",
               "measurements": {}, "limits": {}, "wall_s": math.nan, "kept": True,
               "run_dir": str(out / "runs" / p.name(width)), "rerun": rerun_command(spec.procedure, out, p, width)}
    row["seed"] = p.seed
    return row


def finish(out: Path, spec: CampaignSpec, result: CampaignOutcome, value_keys: Sequence[str]) -> None:
    """Parquet, report and campaign.json from the rows (each written atomically)."""
    from bench.campaign_report import write_report

    rows = list(result.rows.values())
    write_parquet(out / PARQUET, rows, value_keys)
    write_report(out / REPORT, spec=spec, rows=rows, total=result.total, interrupted=result.interrupted,
                 value_keys=value_keys)
    meta = json.loads((out / CAMPAIGN_JSON).read_text())
    counts = Counter(r["outcome"] for r in rows)
    status = "complete" if len(rows) == result.total else ("interrupted" if result.interrupted else "incomplete")
    meta.update(status=status, done=len(rows), agree=sum(1 for r in rows if r.get("agrees")),
                disagree=len(result.disagreeing), outcomes=dict(counts), wall_s=round(result.wall_s, 3))
    atomic_write(out / CAMPAIGN_JSON, json.dumps(meta, indent=1, default=str).encode())


def summary(result: CampaignOutcome, out: Path, limit: int = 20) -> str:
    rows = list(result.rows.values())
    counts = Counter(r["outcome"] for r in rows)
    lines = [f"campaign: {len(rows)}/{result.total} runs ({', '.join(f'{k} {v}' for k, v in sorted(counts.items()))}), "
             f"{len(rows) - len(result.disagreeing)} agree with [expect], {len(result.disagreeing)} disagree"
             + ("; interrupted (re-run with the same --out to resume)" if result.interrupted else "")]
    for r in result.disagreeing[:limit]:
        values = ", ".join(f"{k}={_short(v)}" for k, v in r.get("values", {}).items())
        lines.append(f"  run {r['run']} ({values}): {r['outcome']}, expected {r['expected']}: {r.get('why') or ''}"
                     + (f" [{r['reason']}]" if r.get("reason") else ""))
        lines.append(f"    re-run: {r['rerun']}")
    if len(result.disagreeing) > limit:
        lines.append(f"  ... and {len(result.disagreeing) - limit} more (see {out / REPORT})")
    lines.append(f"table {out / PARQUET}, report {out / REPORT}")
    return "\n".join(lines)


def _short(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def main(spec_path: str, out: Path, *, cli_set: Sequence[str] = (), workers: int | None = None,
         scheduler: str | None = None, keep: Keep | None = None, progress: bool = True) -> int:
    """The CLI verb. Exit 0: every run met its expectation; 1: some did not (or the campaign was
    interrupted); 2: a bad spec, an --out that holds something else, or a --scheduler that cannot be
    reached (nothing written)."""
    try:
        spec = load_spec(spec_path, cli_set)
        plans_configs = plan(spec)
        prepare_out_dir(out, spec)
    except SpecError as exc:
        print(f"maglev-bench campaign: {exc}", file=sys.stderr)
        return EXIT_SPEC
    n = len(plans_configs[0])
    print(f"[campaign] {spec.procedure}: {n} runs ({spec.grid_size} grid points x {spec.runs}), seed {spec.seed}, "
          f"into {out}", file=sys.stderr, flush=True)
    try:
        result = run_campaign(spec, out, workers=workers, scheduler=scheduler, keep=keep, progress=progress,
                              plans_configs=plans_configs)
    except CampaignError as exc:      # raised before anything is written
        print(f"maglev-bench campaign: {exc}", file=sys.stderr)
        return EXIT_SPEC
    print(summary(result, out))
    return result.exit_code
