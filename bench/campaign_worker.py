"""One campaign run on a Dask worker: a normal procedure run (:func:`bench.runner.run_procedure`), judged
against the spec's ``[expect]``, its heavy artefacts pruned in lean mode; returns the run's row.

This module imports the bench (OpenHTF, the procedures, the numba kernels) at import time, so a worker
pays for it once, when it first unpickles a task or the :class:`WarmBench` plugin; :class:`WarmBench`
also makes one short MIL run, so the first real run finds every first-call path warm.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import socket
import threading
import time
import traceback
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from distributed.diagnostics.plugin import WorkerPlugin

from bench.campaign_spec import Expectation, Keep
from bench.config import BenchConfig, config_to_dict, flatten
from bench.runner import resolve_config, run_procedure
from procedures import get_procedure

# Artefacts a lean run does not keep (everything a report of the run would be drawn from; record.json,
# junit.xml, events.json and the process logs stay).
HEAVY_ARTEFACTS = ("trace.parquet", "trace.npz", "telemetry.rrd", "plant.bin", "controller.bin", "frames.bin",
                   "can.blf", "can.log")
# ... and of each EMS session (DIR/sessions/NN-design-tag/; its journals are in trace.parquet once it is written)
SESSION_HEAVY_ARTEFACTS = ("ems_plant.bin", "ems_controller.bin", "telemetry.rrd", "can.blf", "can.log")
# Campaign-only overrides for a lean run: they change what is written, never what is measured.
LEAN_OVERRIDES = ("telemetry.record=false",)
WARM_PLUGIN = "maglev-bench-warm"


@dataclass(frozen=True)
class RunTask:
    """Everything a worker needs for one run (picklable; the expectation travels parsed)."""

    index: int
    procedure: str
    overrides: tuple[str, ...]           # the run's configuration, as its re-run command gives it
    isolation: tuple[str, ...]           # campaign-only overrides (lean recording, the bench id at sil)
    out_dir: str
    keep: Keep
    expect: Expectation
    values: Mapping[str, Any]
    rerun: str


class WarmBench(WorkerPlugin):
    """Makes a worker warm once: the bench's imports (by unpickling this class) and one short MIL run
    (:func:`warm_up`), so numba's cached kernels are loaded and every first-call path has run.
    ``setup_s`` and ``runs`` are read back by the campaign (the benchmark reports them)."""

    name = WARM_PLUGIN

    def __init__(self, ignore_sigint: bool = False) -> None:
        self.ignore_sigint = ignore_sigint
        self.setup_s = math.nan
        self.runs = 0
        self.lock = threading.Lock()

    def __getstate__(self) -> dict[str, Any]:
        return {"ignore_sigint": self.ignore_sigint}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["ignore_sigint"])  # type: ignore[misc]

    def setup(self, worker: Any) -> None:
        if self.ignore_sigint and threading.current_thread() is threading.main_thread():
            # The embedded cluster's workers leave Ctrl-C to the campaign (a terminal sends it to the
            # whole process group): the campaign stops them itself.
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        t0 = time.perf_counter()
        warm_up()
        self.setup_s = time.perf_counter() - t0

    def next_run(self) -> int:
        with self.lock:
            self.runs += 1
            return self.runs


WARM_UP_OVERRIDES = ("level=mil", "levitation.lift_s=0", "controller.lift_duration_s=0.1", "levitation.hold_s=0.5",
                     *LEAN_OVERRIDES)


def warm_up() -> None:
    """One short lean levitation at mil into a temporary directory (removed): the first run of a process
    pays for OpenHTF's first test, the first record and the kernels' first calls, and this is it."""
    import tempfile

    quiet_openhtf()
    with tempfile.TemporaryDirectory(prefix="maglev-warm-") as tmp:
        run_procedure("levitation", Path(tmp) / "run", overrides=WARM_UP_OVERRIDES, progress=False, figures=False)


def quiet_openhtf() -> None:
    """This process's OpenHTF prints no banner per test and logs only warnings (a worker's output is the
    cluster's log, not a terminal)."""
    from openhtf.util import console_output

    console_output.CLI_QUIET = True
    logging.getLogger("openhtf").setLevel(logging.WARNING)


def _worker_info() -> tuple[str, int]:
    """(worker address or host:pid, how many runs this worker had started, this one included)."""
    try:
        from distributed import get_worker

        worker = get_worker()
    except ValueError:
        return f"{socket.gethostname()}:{os.getpid()}", 0
    plugin = worker.plugins.get(WARM_PLUGIN)
    return str(worker.address), plugin.next_run() if isinstance(plugin, WarmBench) else 0


def _plain(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    return value


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def record_measurements(record: Any) -> tuple[dict[str, Any], dict[str, list[float | None]], list[str]]:
    """(measurement values, (low, high) limits of range-limited ones, failing ones described) of an
    OpenHTF record. A name measured by one phase only is keyed by its name, else by ``phase.name``."""
    counts: dict[str, int] = {}
    for phase in record.phases:
        for name in phase.measurements:
            counts[name] = counts.get(name, 0) + 1
    values: dict[str, Any] = {}
    limits: dict[str, list[float | None]] = {}
    failing: list[str] = []
    for phase in record.phases:
        for name, m in phase.measurements.items():
            key = name if counts[name] == 1 else f"{phase.name}.{name}"
            value = _plain(m.measured_value.value) if m.measured_value.is_value_set else None
            values[key] = value
            for v in m.validators if _is_number(value) else ():
                lo, hi = getattr(v, "minimum", None), getattr(v, "maximum", None)
                if lo is not None or hi is not None:
                    limits[key] = [None if lo is None else float(lo), None if hi is None else float(hi)]
            if m.outcome is not None and m.outcome.name == "FAIL":
                shown = f"{value:.4g}" if isinstance(value, float) else repr(value)
                failing.append(f"{key} = {shown} ({'; '.join(str(v) for v in m.validators) or 'no value'})")
    return values, limits, failing


def expectation_env(cfg: BenchConfig, measurements: Mapping[str, Any], record: Any) -> dict[str, Any]:
    """Names an expectation may read: every configuration key, every measurement by its column name and,
    for every phase, ``phase.name``."""
    env: dict[str, Any] = flatten(config_to_dict(cfg))
    env.update(measurements)
    if record is not None:
        for phase in record.phases:
            for name, m in phase.measurements.items():
                env[f"{phase.name}.{name}"] = _plain(m.measured_value.value) if m.measured_value.is_value_set \
                    else None
    return env


def run_one(task: RunTask) -> dict[str, Any]:
    """Run, judge and prune one run; never raises for a run that goes wrong (its row says ERROR and why)."""
    worker, nth = _worker_info()
    started = time.time()
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    full = task.keep == "all"
    overrides = [*task.overrides, *task.isolation, *(() if full else LEAN_OVERRIDES)]
    row: dict[str, Any] = {"run": task.index, "values": dict(task.values), "run_dir": task.out_dir,
                           "rerun": task.rerun, "worker": worker, "worker_run": nth, "started": started}
    record = result = None
    try:
        result = run_procedure(task.procedure, Path(task.out_dir), overrides=overrides, progress=False,
                               figures=full)
        record = result.record
        row["run_dir"] = str(result.out_dir)
        outcome = result.outcome
        measurements, limits, failing = record_measurements(record) if record is not None else ({}, {}, [])
        if outcome == "PASS":
            reason = ""
        elif record is not None and record.outcome_details:
            reason = "; ".join(f"{d.code}: {d.description}" for d in record.outcome_details)
        else:
            reason = "; ".join(failing) or f"outcome {outcome}"
        if outcome == "FAIL" and failing:
            reason = "; ".join(failing)
    except Exception as exc:    # a run that cannot even start is an ERROR of that run, not of the campaign
        outcome = "ERROR"
        measurements, limits = {}, {}
        reason = f"{type(exc).__name__}: {exc}"
        row["traceback"] = traceback.format_exc(limit=8)
    wall = time.perf_counter() - t0
    cfg = resolve_config(get_procedure(task.procedure), None, task.overrides)   # valid: the plan checked it
    try:
        judgement = task.expect.judge(expectation_env(cfg, measurements, record), outcome, reason)
        expected, agrees, why = judgement.expected, judgement.agrees, judgement.why
    except Exception as exc:  # pragma: no cover - the plan validated the configuration
        expected, agrees, why = "?", False, f"the expectation could not be judged: {exc}"
    kept = full or (task.keep == "disagreeing" and not agrees)
    if result is not None:
        _finish_artefacts(result, task, kept, full, cfg)
    cpu = time.process_time() - cpu0      # this worker process's CPU for the run (its Dask threads included)
    row.update(outcome=outcome, expected=expected, agrees=agrees, reason=reason, why=why,
               measurements=measurements, limits=limits, wall_s=wall, cpu_s=cpu, kept=kept, ended=time.time())
    return row


def _finish_artefacts(result: Any, task: RunTask, kept: bool, full: bool, cfg: BenchConfig) -> None:
    """Lean mode: a kept run gets the figures and recording it skipped; any other run loses its heavy files."""
    out = Path(result.out_dir)
    if full:
        return
    if not kept:
        from bench.ems_records import session_dirs

        heavy = [out / name for name in HEAVY_ARTEFACTS]
        heavy += [d / name for d in session_dirs(out) for name in SESSION_HEAVY_ARTEFACTS]
        for path in heavy:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
        return
    trace = result.trace
    if trace is None or trace.length < 2:
        return
    try:
        from bench.figures import write_figures
        from bench.recorder import write_trace_recording
        from bench.telemetry_schema import trace_batches

        events = list(result.events)
        write_figures(trace, out / "figures", title=f"{task.procedure} ({cfg.level}, {cfg.controller.kind}) "
                                                    f"campaign run {task.index}",
                      events=[e for e in events if not e[1].startswith(("L#", "R#"))])
        if not (out / "telemetry.rrd").exists() and cfg.telemetry.enabled and cfg.telemetry.record:
            write_trace_recording(out / "telemetry.rrd", cfg, trace_batches(trace), events, recording_id=out.name)
    except Exception as exc:   # figures are a convenience; the record stands without them
        (out / "campaign_artefacts_error.txt").write_text(f"{type(exc).__name__}: {exc}\n")
