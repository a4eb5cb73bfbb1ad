"""Run one procedure: build the OpenHTF test, execute it on the configured bench, write the run directory.

``DIR/record.json`` (OpenHTF's JSON record), ``DIR/junit.xml``, ``DIR/trace.parquet`` (every per-period
signal, and at the CAN levels every field of the processes' rows: :mod:`bench.trace_file`),
``DIR/events.json``, ``DIR/figures/*.png``, ``DIR/telemetry.rrd`` (the Rerun recording: from
the live plane at the CAN levels, from the trace at mil) and ``DIR/report.html`` (:mod:`bench.report`:
the verdict, the figures, the timeline, links to the rest).

Nothing lost: before anything is written the run's size is estimated and checked against the free space
(:func:`bench.records.estimate_run_bytes`); the run directory is claimed atomically; ``record.json`` is
provisional from the start (outcome ``INCOMPLETE``, rewritten atomically when each phase starts and ends,
naming the orchestrator's PID and what ran), so a SIGKILLed run leaves a readable record that
``maglev-bench recover DIR`` turns into its final one (outcome ``KILLED``). Every file is written
atomically; one that cannot be written (a full disk) is named in the record, which is written last, from
the space reserve if need be.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import openhtf as htf
from openhtf.core.test_record import Outcome as HtfOutcome
from openhtf.core.test_record import OutcomeDetails, TestRecord
from openhtf.output.callbacks import json_factory
from openhtf.util import data as htf_data

from bench.config import BenchConfig, config_to_dict, load_config
from bench.junit import write_junit
from bench.params import lift_refusal
from bench.records import (
    atomic_write,
    atomic_write_json,
    check_out_path,
    check_room,
    claim_run_dir,
    describe_write_error,
    estimate_run_bytes,
    make_reserve,
    release_reserve,
)
from bench.render_pool import make_renderer, run_jobs
from bench.report import REPORT_NAME
from bench.rigs import Rig, RigError, get_rig
from bench.rigs import hook as rig_hook
from bench.stop_signal import note_from_handler
from bench.trace import Trace
from procedures import Procedure, get_procedure
from procedures.common import ProcedureError, make_loop_timing_phase, make_stability_phase
from procedures.plug import DE_ENERGISED, BenchPlug, ConsoleOperator, OperatorPlug, make_plug
from procedures.rig_plug import RigPlug


@dataclass
class RunResult:
    """What a run produced."""

    outcome: str
    out_dir: Path
    record: TestRecord | None
    trace: Trace | None
    events: list[tuple[float, str]] = field(default_factory=list)
    wall_s: float = 0.0
    """Wall time of the procedure itself (OpenHTF's execution) [s]."""
    figures_s: float = 0.0
    """Wall time of the figures, the report and (at mil, written beside the figures) the recording [s]."""
    write_errors: list[str] = field(default_factory=list)   # records the disk refused (record.json says so)
    record_written: bool = True
    provisional_writes: list[tuple[str, float]] = field(default_factory=list)  # (what ran, wall s of the write)

    @property
    def passed(self) -> bool:
        return self.outcome == "PASS"


def resolve_config(procedure: Procedure, config_path: str | None, overrides: Sequence[str]) -> BenchConfig:
    """The procedure's defaults, then the operator's file, then --set overrides (ConfigError on bad input)."""
    return load_config(config_path, overrides, base=dict(procedure.defaults))


def check_run(procedure: Procedure, cfg: BenchConfig) -> list[Any]:
    """The run's phases, once the configuration fits the procedure (ProcedureError otherwise): its rig, its
    level, and the procedure's own checks of its schedule. Nothing is written."""
    name = procedure.name
    if cfg.rig != procedure.rig:
        raise ProcedureError(f"procedure {name!r} runs on rig {procedure.rig!r}, but the configuration selects "
                             f"rig={cfg.rig!r} (leave rig unset: the procedure selects its own)")
    rig = _rig_of(cfg)
    wrong_level = rig.level_problem(cfg.level)
    if wrong_level is not None:
        raise ProcedureError(wrong_level)
    wrong_clock = rig.clock_problem(cfg.level, cfg.bus.clock)
    if wrong_clock is not None:
        raise ProcedureError(wrong_clock)
    if cfg.level == "hil":
        if cfg.bus.clock != "realtime":
            raise ProcedureError("level 'hil' drives real hardware, which runs in real time: set bus.clock=realtime")
        if not cfg.bus.channel:
            raise ProcedureError("level 'hil' needs the real bus in bus.channel (e.g. bus.interface=socketcan "
                                 "bus.channel=can0); the bench starts only the controller on it")
    phases = procedure.phases(cfg)          # validates the schedule before any output exists
    if rig.stability_phase:
        refusal = None if cfg.control.allow_unstable else lift_refusal(cfg)
        if refusal is not None:             # (the controller would refuse the lift: say so before anything runs)
            raise ProcedureError(refusal)
        phases = [make_stability_phase(cfg), *phases]
    if cfg.level != "mil" and rig.loop_timing:
        phases = [*phases, make_loop_timing_phase(cfg)]
    return phases


def _rig_of(cfg: BenchConfig) -> Rig:
    """The configuration's rig (bench.rigs; ProcedureError for one that is gone or broken since the check)."""
    try:
        return get_rig(cfg.rig)
    except RigError as exc:
        raise ProcedureError(str(exc)) from None


def _keep_bytes(cfg: BenchConfig) -> int:
    """The free space [bytes] a run keeps besides its estimate: the rig's ``keep_bytes`` at the CAN levels."""
    hook_name = _rig_of(cfg).keep_bytes
    return int(rig_hook(hook_name)(cfg)) if cfg.level != "mil" and hook_name is not None else 0


class Progress:
    """The run's progress: one line redrawn in place on a terminal (at most every ``TTY_EVERY_S`` of wall
    time), one line per ``LOG_EVERY_S`` of wall time otherwise (logs, CI), and a line whenever the state
    changes. ``clock`` is the wall clock [s] (a parameter so tests can step it)."""

    TTY_EVERY_S = 0.2
    LOG_EVERY_S = 1.0

    def __init__(self, name: str, total_s: float, stream: TextIO | None = None,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.name = name
        self.total_s = total_s
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty()
        self._clock = clock
        self._t0 = clock()
        self._last_wall = -1e9
        self._last_state: str | None = None
        self._width = 0

    def __call__(self, now_s: float, state: str) -> None:
        wall = self._clock() - self._t0
        every = self.TTY_EVERY_S if self.tty else self.LOG_EVERY_S
        if wall - self._last_wall < every and state == self._last_state:
            return
        self._last_wall, self._last_state = wall, state
        frac = min(1.0, now_s / self.total_s) if self.total_s > 0 else 1.0
        speed = now_s / wall if wall > 0 else float("nan")
        if self.tty:
            bar = "#" * int(30 * frac)
            line = (f"[{self.name}] {bar:<30} {now_s:6.1f}/{self.total_s:.1f} s bench  {state:<11} "
                    f"{speed:5.1f}x real time")
            self.stream.write("\r" + line.ljust(self._width))
            self._width = len(line)
        else:
            self.stream.write(f"[{self.name}] {now_s:.1f}/{self.total_s:.1f} s bench, {state}, "
                              f"{speed:.1f}x real time\n")
        self.stream.flush()

    def note(self, text: str) -> None:
        """A step after the run (figures, report): on the progress line, or a line of its own."""
        line = f"[{self.name}] {text}"
        if self.tty:
            self.stream.write("\r" + line.ljust(self._width))
            self._width = len(line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def done(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def run_procedure(name: str, out_dir: Path | str, *, config_path: str | None = None, overrides: Sequence[str] = (),
                  progress: bool = True, figures: bool = True,
                  on_plug: Callable[[RigPlug], None] | None = None,
                  operator: type[OperatorPlug] = ConsoleOperator,
                  display: Progress | None = None, render_workers: int = 0) -> RunResult:
    """Run a procedure end to end. Bad names and config raise (UnknownProcedureError, ConfigError,
    ProcedureError) before anything is written. ``display``: the progress display to use (default: a
    :class:`Progress` on stderr when ``progress``). ``render_workers``: at ``mil``, processes started with
    the run that draw its figures and write its recording at the end (:mod:`bench.render_pool`; 0: this
    process draws them)."""
    procedure = get_procedure(name)
    cfg = resolve_config(procedure, config_path, overrides)
    phases = check_run(procedure, cfg)
    total_s = procedure.duration_s(cfg)
    requested = check_out_path(out_dir)                     # RunDirError: nothing written
    check_room(requested, estimate_run_bytes(              # NoRoomError: nothing written
        level=cfg.level, rig=cfg.rig, rate_hz=cfg.control.rate_hz, duration_s=total_s, figures=figures,
        telemetry_record=cfg.telemetry.enabled and cfg.telemetry.record,
        record_rate_hz=cfg.telemetry.record_rate_hz, can_log=cfg.bus.log),
        keep_bytes=_keep_bytes(cfg))
    out = claim_run_dir(requested, {"procedure": name, "level": cfg.level})
    make_reserve(out)
    plugs: list[RigPlug] = []
    keeper = RecordKeeper(out, name, cfg, plugs)
    keeper.write("start-up")
    if display is None and progress:
        display = Progress(name, total_s)
    try:
        return _execute(name, procedure, cfg, phases, total_s, out, plugs, keeper, progress=progress,
                        figures=figures, on_plug=on_plug, operator=operator, display=display,
                        render_workers=render_workers)
    finally:
        keeper.stop()
        release_reserve(out)


def _execute(name: str, procedure: Procedure, cfg: BenchConfig, phases: list[Any], total_s: float, out: Path,
             plugs: list[RigPlug], keeper: RecordKeeper, *, progress: bool, figures: bool,
             on_plug: Callable[[RigPlug], None] | None, operator: type[OperatorPlug],
             display: Progress | None, render_workers: int = 0) -> RunResult:
    write_errors: list[str] = []

    def created(plug: RigPlug) -> None:
        plugs.append(plug)
        telemetry = out / "telemetry.json"
        if progress and telemetry.exists():
            where = json.loads(telemetry.read_text())
            print(f"[{name}] live telemetry at {where['endpoint']} (bench id {where['bench_id']}): "
                  f"maglev-bench watch --endpoint {where['endpoint']} --bench-id {where['bench_id']}",
                  file=sys.stderr, flush=True)
            if where.get("web_viewer"):
                print(f"[{name}] live viewer: {where['web_viewer']}", file=sys.stderr, flush=True)
        if on_plug is not None:
            on_plug(plug)

    plug_cls = make_plug(cfg, capacity_s=total_s + 1.0, out_dir=out, progress=display, on_create=created)
    # A plug that draws through the runner's renderer (the tray's figures, its mil recording): at mil, helper
    # processes started now import what that takes while the run goes on (bench.render_pool).
    pool = plug_cls.renders_in_pool and cfg.level == "mil" and (
        figures or (cfg.telemetry.enabled and cfg.telemetry.record))

    def save(path: Path, what: Callable[[], object]) -> bool:
        try:
            what()
        except OSError as exc:
            write_errors.append(describe_write_error(path, exc))
            return False
        return True

    @htf.measures(htf.Measurement("teardown").with_validator(LandedOrNothingToLand()).doc(
        "what the tear-down found and did: nothing to land, landed under control, or why the coils were "
        "de-energised (an aborted or failed procedure that left the tray up)"))
    @htf.plug(bench=BenchPlug)
    def safe_end(test: Any, bench: BenchPlug) -> None:
        """Teardown, first: whatever the phases left (an abort, an error), a levitated tray lands under
        control before anything is saved, so the landing is in the events, the trace and the record."""
        outcome = bench.safe_end()
        test.measurements.teardown = outcome
        test.logger.info("tear-down: %s", outcome)

    @htf.plug(bench=RigPlug)
    def save_timeline(test: Any, bench: RigPlug) -> None:
        """Teardown: the run's events and signals go to the run directory even if a phase failed."""
        bench.save_timeline(out, test, save)

    teardown = [safe_end, save_timeline] if _rig_of(cfg).safe_end else [save_timeline]
    group = htf.PhaseGroup(main=phases, teardown=teardown).with_plugs(bench=plug_cls, operator=operator)
    test = htf.Test(group, test_name=name, test_description=procedure.summary, procedure=name,
                    level=cfg.level, bench_config=config_to_dict(cfg),
                    controller_under_test=_controller_under_test(cfg), procedure_source=dict(procedure.source))
    # The record names the controller under test: an external one by its dut.name (docs/dut.md).
    test.configure(default_dut_id=cfg.dut.name if cfg.dut.kind == "external" else f"{cfg.rig}-{cfg.level}")
    records: list[TestRecord] = []
    test.add_output_callbacks(records.append)      # (record.json is written last, below: it names what failed)
    keeper.watch(test)
    t0 = time.perf_counter()
    restore_sigint = _one_ctrl_c(name)
    record: TestRecord | None = None
    result: RunResult | None = None
    t_fig = time.perf_counter()
    renderer = make_renderer(render_workers if pool else 0)
    try:
        # On Ctrl-C OpenHTF aborts the phases, runs the tear-down (the plug lands) and writes the record.
        with contextlib.suppress(KeyboardInterrupt):
            test.execute()
        wall = time.perf_counter() - t0
        record = records[0] if records else None
        outcome = record.outcome.name if record is not None and record.outcome is not None else "ERROR"
        keeper.stop()
        if record is not None:
            keeper.write("saving the record", record.phases, final=True)
        plug = plugs[0] if plugs else None
        t_fig = time.perf_counter()
        if plug is not None:
            # After the plug's tear-down (the processes stopped): what came after save_timeline, then what is
            # drawn (after a write error the journals all stay).
            plug.finish_records(out, save, remove_journals=not write_errors)
            jobs = plug.render_jobs(out, renderer, save, figures=figures, title=f"{name} ({cfg.level})")
            if jobs and figures and display is not None:
                display.note("figures ...")
            t_fig = time.perf_counter()
            run_jobs(renderer, jobs)
        result = RunResult(outcome=outcome, out_dir=out, record=record,
                           trace=plug.run_trace if plug is not None else None,
                           events=plug.events if plug is not None else [], wall_s=wall, write_errors=write_errors)
        return result
    finally:
        renderer.close()
        restore_sigint()
        keeper.stop()
        bench_errors = list(plugs[0].write_errors) if plugs else []
        write_errors[:0] = bench_errors
        written = record is not None and _final_record(out, name, record, write_errors)
        if written and result is not None:
            # The report reads the final record (and so comes after it); one that cannot be written is
            # named in the record too.
            before = len(write_errors)
            save(out / REPORT_NAME, lambda: _report(out, display))
            if len(write_errors) > before and record is not None:
                _final_record(out, name, record, write_errors)
        if display is not None:
            display.done()
        if result is not None:
            result.record_written = written
            result.figures_s = time.perf_counter() - t_fig
            result.provisional_writes = list(keeper.writes)
            if record is not None and record.outcome is not None:
                result.outcome = record.outcome.name


def _controller_under_test(cfg: BenchConfig) -> dict[str, Any]:
    """The record's ``controller_under_test``: the kind, and for a plugin law (controller.laws) its
    ``module:Class``, distribution and version; an external DUT by its ``dut.name``."""
    if cfg.dut.kind == "external":
        return {"kind": "external", "plugin": False, "dut_name": cfg.dut.name}
    from controller.laws import describe

    return describe(cfg.controller.kind)


def _final_record(out: Path, name: str, record: TestRecord, write_errors: list[str]) -> bool:
    """record.json and junit.xml, last (from the space reserve if the disk is full): a record that could not
    write some of its files says which, and is not a PASS."""
    if write_errors:
        record.outcome_details[:] = [d for d in record.outcome_details if d.code != "RECORD_INCOMPLETE"]
        record.outcome_details.append(OutcomeDetails("RECORD_INCOMPLETE", "; ".join(write_errors)))
        if record.outcome is HtfOutcome.PASS:
            record.outcome = HtfOutcome.ERROR
    serialised = "".join(json_factory.OutputToJSON(str(out / "record.json"), indent=2).serialize_test_record(record))
    try:
        atomic_write(out / "record.json", serialised, reserve=True)
    except OSError as exc:
        write_errors.append(describe_write_error(out / "record.json", exc) + " (the provisional record remains)")
        return False
    try:
        write_junit(out / "junit.xml", record, suite=name)
    except OSError as exc:
        write_errors.append(describe_write_error(out / "junit.xml", exc))
    return True


class RecordKeeper:
    """The provisional ``record.json`` of a run in progress: written atomically at start, whenever a
    phase starts or ends (polled every ``POLL_S``) and every ``REFRESH_S`` between (the bench time and
    state move on), outcome ``INCOMPLETE``, with the phases done so far
    (OpenHTF's own phase records), the one running, the bench time and state, and who writes it (the
    orchestrator's PID). It never uses the space reserve (that is for the final record); a write the disk
    refuses is skipped. ``stop`` before the final record is written."""

    POLL_S = 0.02
    REFRESH_S = 2.0

    def __init__(self, out: Path, name: str, cfg: BenchConfig, plugs: Sequence[BenchPlug]) -> None:
        self.out = out
        self.name = name
        self.cfg = cfg
        self.plugs = plugs
        self.started_ms = int(time.time() * 1000)
        self.writes: list[tuple[str, float]] = []   # (what ran, wall time of the write): the benchmark prints them
        self.errors: list[str] = []                 # provisional writes that failed (a full disk)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._done = False

    def watch(self, test: htf.Test) -> None:
        self._thread = threading.Thread(target=self._poll, args=(test,), name="record-keeper", daemon=True)
        self._thread.start()

    def _poll(self, test: htf.Test) -> None:
        last: tuple[int, str | None] | None = None
        last_s = time.monotonic()
        while not self._stop.wait(self.POLL_S):
            state = test.state
            if state is None:
                continue
            running = state.running_phase_state
            key = (len(state.test_record.phases), running.name if running is not None else None)
            if key != last or time.monotonic() - last_s >= self.REFRESH_S:
                last, last_s = key, time.monotonic()
                self.write(key[1] or ("tear-down" if key[0] else "start-up"), list(state.test_record.phases))

    def write(self, running: str, phases: Sequence[Any] = (), *, final: bool = False) -> None:
        """``final``: one more after stop (the phases are done; the files are being written)."""
        with self._lock:
            if self._done and not final:
                return
            t0 = time.perf_counter()
            try:
                atomic_write_json(self.out / "record.json", self.provisional(running, phases), indent=1,
                                  reserve=False)
            except (OSError, TypeError, ValueError) as exc:   # (never the run's end: the next write may do)
                self.errors.append(f"{running}: {type(exc).__name__}: {exc}")
            self.writes.append((running, time.perf_counter() - t0))

    def provisional(self, running: str, phases: Sequence[Any]) -> dict[str, Any]:
        bench: dict[str, Any] = {}
        if self.plugs:
            with contextlib.suppress(Exception):    # (what is known; a dead process's plug may not answer)
                bench = {"t_s": round(self.plugs[0].now, 6), "state": self.plugs[0].state.name}
        done = []
        for ph in phases:
            as_dict = htf_data.convert_to_base_types(ph, json_safe=True)
            as_dict["attachments"] = sorted(getattr(ph, "attachments", {}))
            done.append(as_dict)
        return {
            "dut_id": f"{self.cfg.rig}-{self.cfg.level}", "outcome": "INCOMPLETE",
            "outcome_details": [{"code": "INCOMPLETE", "description": (
                f"provisional record, written by the orchestrator (pid {os.getpid()}) while {running!r} ran; "
                f"if that process is gone the run was killed there: `maglev-bench recover {self.out}` writes "
                f"its final record from what the run left")}],
            "start_time_millis": self.started_ms, "end_time_millis": None,
            "metadata": {"test_name": self.name, "procedure": self.name, "level": self.cfg.level,
                         "bench_config": config_to_dict(self.cfg)},
            "provisional": {"orchestrator_pid": os.getpid(), "running": running,
                            "written_unix_s": round(time.time(), 3), "bench": bench},
            "phases": done,
        }

    def stop(self) -> None:
        """No more provisional writes (the final record follows)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(2.0)
        with self._lock:
            self._done = True


#: Signals that abort a run as Ctrl-C does (a `kill`, a closed terminal): the tray lands, the record is written.
ABORT_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def _report(out: Path, display: Progress | None) -> None:
    """``DIR/report.html`` from what the run directory holds (the last file written)."""
    from bench.report import write_report

    if display is not None:
        display.note("report ...")
    write_report(out)


def _one_ctrl_c(name: str) -> Callable[[], None]:
    """Ctrl-C (or SIGTERM, SIGHUP) aborts the procedure once: OpenHTF stops the phases, runs the tear-down
    (which lands the tray and stops the processes) and writes the record; every later one is ignored until
    the run is written (a second one inside OpenHTF's handler would deadlock it and lose the record).
    Returns the restorer."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = {sig: signal.getsignal(sig) for sig in ABORT_SIGNALS}

    def on_sigint(signum: int, frame: Any) -> None:
        for sig in ABORT_SIGNALS:
            signal.signal(sig, signal.SIG_IGN)
        what = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
        note_from_handler(sys.stderr, f"\n[{name}] {what}: aborting; the tray lands and the record is written "
                          "(further Ctrl-C are ignored until then)\n")
        htf.Test.handle_sig_int(signal.SIGINT, frame)

    for sig in ABORT_SIGNALS:
        signal.signal(sig, on_sigint)
    previous_hook = threading.excepthook

    def quiet_kill(args: Any) -> None:
        """OpenHTF ends an aborted phase by raising ThreadTerminationError in its thread: no traceback."""
        if args.exc_type is not None and args.exc_type.__name__ == "ThreadTerminationError":
            return
        previous_hook(args)

    threading.excepthook = quiet_kill

    def restore() -> None:
        for sig, handler in previous.items():
            if handler is not None:
                signal.signal(sig, handler)
        threading.excepthook = previous_hook

    return restore


class LandedOrNothingToLand:
    """The tear-down's limit: it did not have to de-energise a levitated tray (a landing it could not
    complete is a drop, and fails the run even if every phase before it passed)."""

    def __call__(self, value: object) -> bool:
        return isinstance(value, str) and not value.startswith(DE_ENERGISED)

    def __str__(self) -> str:
        return "the tear-down did not have to de-energise a levitated tray"


def measurement_rows(record: TestRecord) -> list[tuple[str, str, str, str, str]]:
    """(phase, measurement, value with unit, limits, outcome) for every measurement of the record."""
    rows = []
    for phase in record.phases:
        for m in phase.measurements.values():
            value = m.measured_value.value if m.measured_value.is_value_set else None
            unit = m.units.suffix if m.units is not None and m.units.suffix else ""
            rows.append((phase.name, m.name, _fmt(value) + (f" {unit}" if unit else ""),
                         "; ".join(str(v) for v in m.validators), m.outcome.name if m.outcome else "?"))
    return rows


def record_values(record: TestRecord) -> dict[str, Any]:
    """Every measured value of the record by name (unset: None)."""
    return {m.name: m.measured_value.value if m.measured_value.is_value_set else None
            for phase in record.phases for m in phase.measurements.values()}


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    return str(value)


def format_table(rows: Sequence[tuple[str, ...]], header: tuple[str, ...]) -> str:
    widths = [max(len(header[i]), *(len(r[i]) for r in rows)) if rows else len(header[i])
              for i in range(len(header))]
    line = "  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))
    sep = "  ".join("-" * w for w in widths)
    body = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join([line, sep, *body])
