"""Run one procedure: build the OpenHTF test, execute it on the configured bench, write the run directory.

``DIR/record.json`` (OpenHTF's JSON record, written by its output callback), ``DIR/junit.xml``,
``DIR/trace.npz`` (every per-period signal), ``DIR/events.json``, ``DIR/figures/*.png`` and
``DIR/telemetry.rrd`` (the Rerun recording: from the live plane at the CAN levels, from the trace at mil).
"""

from __future__ import annotations

import contextlib
import json
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import openhtf as htf
from openhtf.core.test_record import TestRecord
from openhtf.output.callbacks import json_factory

from bench.config import BenchConfig, config_to_dict, load_config
from bench.junit import write_junit
from bench.params import lift_refusal
from bench.records import fresh_run_dir
from bench.trace import Trace
from procedures import Procedure, get_procedure
from procedures.common import ProcedureError, make_loop_timing_phase, make_stability_phase
from procedures.plug import DE_ENERGISED, BenchPlug, ConsoleOperator, OperatorPlug, make_plug


@dataclass
class RunResult:
    """What a run produced."""

    outcome: str
    out_dir: Path
    record: TestRecord | None
    trace: Trace | None
    events: list[tuple[float, str]] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def passed(self) -> bool:
        return self.outcome == "PASS"


def resolve_config(procedure: Procedure, config_path: str | None, overrides: Sequence[str]) -> BenchConfig:
    """The procedure's defaults, then the operator's file, then --set overrides (ConfigError on bad input)."""
    return load_config(config_path, overrides, base=dict(procedure.defaults))


class Progress:
    """A one-line progress display on a terminal, sparse lines otherwise (logs, CI)."""

    def __init__(self, name: str, total_s: float, stream: TextIO | None = None) -> None:
        self.name = name
        self.total_s = total_s
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty()
        self._last_line_s = -1e9
        self._t0 = time.perf_counter()

    def __call__(self, now_s: float, state: str) -> None:
        frac = min(1.0, now_s / self.total_s) if self.total_s > 0 else 1.0
        wall = time.perf_counter() - self._t0
        speed = now_s / wall if wall > 0 else float("nan")
        if self.tty:
            bar = "#" * int(30 * frac)
            self.stream.write(f"\r[{self.name}] {bar:<30} {now_s:6.1f}/{self.total_s:.1f} s bench  "
                              f"{state:<11} {speed:5.1f}x real time")
            self.stream.flush()
        elif now_s - self._last_line_s >= max(5.0, self.total_s / 5):
            self._last_line_s = now_s
            self.stream.write(f"[{self.name}] {now_s:.1f}/{self.total_s:.1f} s bench, {state}, "
                              f"{speed:.1f}x real time\n")
            self.stream.flush()

    def done(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def run_procedure(name: str, out_dir: Path, *, config_path: str | None = None, overrides: Sequence[str] = (),
                  progress: bool = True, figures: bool = True,
                  on_plug: Callable[[BenchPlug], None] | None = None,
                  operator: type[OperatorPlug] = ConsoleOperator) -> RunResult:
    """Run a procedure end to end. Bad names and config raise (UnknownProcedureError, ConfigError,
    ProcedureError) before anything is written."""
    procedure = get_procedure(name)
    cfg = resolve_config(procedure, config_path, overrides)
    if cfg.rig != procedure.rig:
        raise ProcedureError(f"procedure {name!r} runs on rig {procedure.rig!r}, but the configuration selects "
                             f"rig={cfg.rig!r} (leave rig unset: the procedure selects its own)")
    if cfg.rig == "ems" and cfg.level not in ("mil", "sil"):
        raise ProcedureError(f"the EMS rig runs at levels 'mil' and 'sil', not {cfg.level!r}")
    if cfg.level == "hil":
        if cfg.bus.clock != "realtime":
            raise ProcedureError("level 'hil' drives real hardware, which runs in real time: set bus.clock=realtime")
        if not cfg.bus.channel:
            raise ProcedureError("level 'hil' needs the real bus in bus.channel (e.g. bus.interface=socketcan "
                                 "bus.channel=can0); the bench starts only the controller on it")
    phases = procedure.phases(cfg)          # validates the schedule before any output exists
    if cfg.rig == "tray":
        refusal = None if cfg.control.allow_unstable else lift_refusal(cfg)
        if refusal is not None:             # (the controller would refuse the lift: say so before anything runs)
            raise ProcedureError(refusal)
        phases = [make_stability_phase(cfg), *phases]
    if cfg.level != "mil" and cfg.rig == "tray":
        phases = [*phases, make_loop_timing_phase(cfg)]
    total_s = procedure.duration_s(cfg)
    out = fresh_run_dir(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    plugs: list[BenchPlug] = []
    display = Progress(name, total_s) if progress else None

    def created(plug: BenchPlug) -> None:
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

    saved_rows: list[int] = []      # the trace length save_timeline wrote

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

    @htf.plug(bench=BenchPlug)
    def save_timeline(test: Any, bench: BenchPlug) -> None:
        """Teardown: the run's events and signals go to the run directory even if a phase failed."""
        rig_saver = getattr(bench, "save_timeline", None)
        if rig_saver is not None:      # a rig with its own trace layout (EMS)
            rig_saver(out, test)
            return
        saved_rows.append(bench.trace.length)
        _save_trace(out / "trace.npz", bench.trace)
        _save_events(out / "events.json", bench.events)
        test.attach("events.json", json.dumps(bench.events), "application/json")

    teardown = [safe_end, save_timeline] if cfg.rig == "tray" else [save_timeline]
    group = htf.PhaseGroup(main=phases, teardown=teardown).with_plugs(bench=plug_cls, operator=operator)
    test = htf.Test(group, test_name=name, test_description=procedure.summary, procedure=name,
                    level=cfg.level, bench_config=config_to_dict(cfg))
    test.configure(default_dut_id=f"{cfg.rig}-{cfg.level}")
    records: list[TestRecord] = []
    test.add_output_callbacks(json_factory.OutputToJSON(str(out / "record.json"), indent=2), records.append)
    t0 = time.perf_counter()
    restore_sigint = _one_ctrl_c(name)
    try:
        # On Ctrl-C OpenHTF aborts the phases, runs the tear-down (the plug lands) and writes the record.
        with contextlib.suppress(KeyboardInterrupt):
            test.execute()
        wall = time.perf_counter() - t0
        if display is not None:
            display.done()
        record = records[0] if records else None
        outcome = record.outcome.name if record is not None and record.outcome is not None else "ERROR"
        if record is not None:
            write_junit(out / "junit.xml", record, suite=name)
        rig_figures = getattr(plugs[0], "write_figures", None) if plugs else None
        if rig_figures is not None:        # a rig with its own figures (EMS)
            if figures:
                rig_figures(out / "figures", f"{name} ({cfg.level})")
            return RunResult(outcome=outcome, out_dir=out, record=record, trace=None, events=plugs[0].events,
                             wall_s=wall)
        trace = plugs[0].trace if plugs else None
        events = plugs[0].events if plugs else []
        if plugs and saved_rows:
            # After the plug's tear-down (the processes stopped): whatever came after save_timeline too.
            _save_events(out / "events.json", events)
            if trace is not None and trace.length != saved_rows[-1]:
                _save_trace(out / "trace.npz", trace)
        if cfg.level == "mil" and cfg.telemetry.enabled and cfg.telemetry.record and trace is not None \
                and trace.length >= 2:
            # No processes at mil, so no live plane: the same recording, written from the trace.
            from bench.recorder import write_trace_recording
            from bench.telemetry_schema import trace_batches

            write_trace_recording(out / "telemetry.rrd", cfg, trace_batches(trace), events, recording_id=out.name)
        if figures and trace is not None and trace.length >= 2:
            from bench.figures import write_figures

            write_figures(trace, out / "figures", title=f"{name} ({cfg.level}, {cfg.controller.kind})",
                          events=[e for e in events if not e[1].startswith(("L#", "R#"))])
        return RunResult(outcome=outcome, out_dir=out, record=record, trace=trace, events=events, wall_s=wall)
    finally:
        restore_sigint()


def _one_ctrl_c(name: str) -> Callable[[], None]:
    """Ctrl-C aborts the procedure once: OpenHTF stops the phases, runs the tear-down (which lands the tray
    and stops the processes) and writes the record; every later Ctrl-C is ignored until the run is written
    (a second one inside OpenHTF's handler would deadlock it and lose the record). Returns the restorer."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = signal.getsignal(signal.SIGINT)

    def on_sigint(signum: int, frame: Any) -> None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        print(f"\n[{name}] Ctrl-C: aborting; the tray lands and the record is written (further Ctrl-C are "
              f"ignored until then)", file=sys.stderr, flush=True)
        htf.Test.handle_sig_int(signum, frame)

    signal.signal(signal.SIGINT, on_sigint)
    previous_hook = threading.excepthook

    def quiet_kill(args: Any) -> None:
        """OpenHTF ends an aborted phase by raising ThreadTerminationError in its thread: no traceback."""
        if args.exc_type is not None and args.exc_type.__name__ == "ThreadTerminationError":
            return
        previous_hook(args)

    threading.excepthook = quiet_kill

    def restore() -> None:
        signal.signal(signal.SIGINT, previous)
        threading.excepthook = previous_hook

    return restore


def _save_events(path: Path, events: Sequence[tuple[float, str]]) -> None:
    path.write_text(json.dumps([{"t_s": round(t, 6), "event": e} for t, e in events], indent=1))


class LandedOrNothingToLand:
    """The tear-down's limit: it did not have to de-energise a levitated tray (a landing it could not
    complete is a drop, and fails the run even if every phase before it passed)."""

    def __call__(self, value: object) -> bool:
        return isinstance(value, str) and not value.startswith(DE_ENERGISED)

    def __str__(self) -> str:
        return "the tear-down did not have to de-energise a levitated tray"


def _save_trace(path: Path, trace: Trace) -> None:
    """Every per-period signal, uncompressed (about 1 MB per simulated second at 1 kHz). Deflate took
    about 0.9 s for a 45 s procedure against 0.03 s (measured), more than a tenth of a MIL run; the
    other records of a run (plant.bin, controller.bin, can.log) are uncompressed too."""
    arrays: dict[str, Any] = {k: v for k, v in vars(trace).items() if isinstance(v, np.ndarray)}
    np.savez(path, **arrays)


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
