"""The bench as an OpenHTF plug: what a procedure may ask of any bench, and its model-in-the-loop form.

Phases are written against :class:`BenchPlug` (an automatic placeholder); a run substitutes the concrete
plug for its level (``mil`` in-process, ``sil`` over CAN through the orchestrator) with ``with_plugs``.
Whatever a procedure leaves behind (an aborted or failed run), :meth:`BenchPlug.safe_end` brings the bench to
a safe state: a levitated tray lands under control on the ramp (LANDING -> IDLE, bounded by
:func:`landing_timeout_s`); if that cannot complete, the coils are de-energised and the events say why. The
runner calls it in a tear-down phase (so the landing is in the run's events and record); the plug's
tear-down calls it again (a no-op by then) before it stops the processes.
"""

from __future__ import annotations

import abc
import contextlib
import errno
import json
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from openhtf.core import base_plugs
from openhtf.plugs import user_input

from bench.command_plane import BenchClient
from bench.config import BenchConfig
from bench.mil import MilBench, Move
from bench.orchestrator import MIN_LOCKSTEP_SPEED, REQUEST_TIMEOUT_S, BenchError, CanBench
from bench.records import save_events, whole_or_nothing
from bench.rendering import Renderer, Saver
from bench.telemetry import TelemetryError
from bench.trace import Trace
from bench.trace_file import TRACE_FILE, Records, finalize_records, trace_meta, write_trace_file
from controller.statemachine import LEVITATED, State, SupervisorParams
from procedures.analysis import loop_statistics, switch_events
from procedures.rig_plug import ProgressFn, RigPlug

WATCHDOG_LANDING_S = 1.0   # 10 ms watchdog + a ramp from 8 A at 400 A/s + the fall and bounce, with margin
SAFE_END_STEP_S = 0.25     # bench seconds per step while a tear-down landing waits for IDLE
SAFE_END_WAIT_S = 30.0     # wall seconds a tear-down waits for an aborted phase to let go of the bench
SAFE_END_MARGIN_S = 1.0    # bench seconds beyond the landing ramp and the coil-off ramp before giving up
DE_ENERGISED = "coils de-energised"   # how a tear-down outcome starts when it could not land under control


def landing_timeout_s(cfg: BenchConfig) -> float:
    """Bench seconds a tear-down landing may take: the cosine ramp, the coil-off ramp, a margin."""
    return cfg.controller.lift_duration_s + SupervisorParams.coil_off_ramp_s + SAFE_END_MARGIN_S


class SafeEndError(RuntimeError):
    """A tear-down landing that could not complete (the message says why; the coils were de-energised)."""


class BenchPlug(RigPlug):
    """The tray rig's bench for procedures (MIL in-process, or the CAN levels). Times are bench time [s]."""

    auto_placeholder = True

    @property
    @abc.abstractmethod
    def now(self) -> float: ...

    @property
    @abc.abstractmethod
    def state(self) -> State: ...

    @property
    @abc.abstractmethod
    def fault_reason(self) -> str | None: ...

    @property
    @abc.abstractmethod
    def trace(self) -> Trace:
        """The run so far (filled rows)."""

    # --- what the run leaves in its directory (procedures.rig_plug.RigPlug) ------------------------------
    renders_in_pool = True
    _saved_rows: int | None = None      # the trace's length when save_timeline wrote it

    @property
    def run_trace(self) -> Trace | None:
        return self.trace

    def save_timeline(self, out: Path, test: Any, save: Saver) -> None:
        """``trace.parquet`` (at mil: the trace in memory; at the CAN levels the journals are the record until
        the processes stopped, see :meth:`finish_records`) and ``events.json``."""
        self._saved_rows = self.trace.length
        if self.config.level == "mil":
            save(out / TRACE_FILE, lambda: write_trace_file(out / TRACE_FILE,
                                                            Records(self.trace, meta=trace_meta(self.config))))
        save(out / "events.json", lambda: save_events(out / "events.json", self.events))
        test.attach("events.json", json.dumps(self.events), "application/json")

    def finish_records(self, out: Path, save: Saver, *, remove_journals: bool) -> None:
        """The events once more (whatever came after the tear-down's save), then at the CAN levels the
        journals' every row in ``trace.parquet`` and the journals gone (each only if the file read back
        reproduces it byte for byte; with ``remove_journals`` false all stay); at mil the trace again if it
        grew since."""
        if self._saved_rows is None:      # (the tear-down never ran: nothing of the run to finish)
            return
        events_saved = save(out / "events.json", lambda: save_events(out / "events.json", self.events))
        if self.config.level != "mil":
            save(out / TRACE_FILE, lambda: _finalize_journals(out, self.config,
                                                              remove=remove_journals and events_saved))
        elif self.trace.length != self._saved_rows:
            save(out / TRACE_FILE, lambda: write_trace_file(out / TRACE_FILE,
                                                            Records(self.trace, meta=trace_meta(self.config))))

    def render_jobs(self, out: Path, renderer: Renderer, save: Saver, *, figures: bool,
                    title: str) -> list[Callable[[], object]]:
        """The figures (``title``, the controller kind added) and, at mil, the Rerun recording written from
        the trace (no processes, so no live plane: the same recording), through the runner's renderer."""
        cfg, trace, events = self.config, self.trace, self.events
        if trace.length < 2:
            return []
        jobs: list[Callable[[], object]] = []
        if cfg.level == "mil" and cfg.telemetry.enabled and cfg.telemetry.record:
            rrd = out / "telemetry.rrd"
            jobs.append(lambda: save(rrd, lambda: whole_or_nothing(
                rrd, lambda path: renderer.recording(path, cfg, trace, events, out.name))))
        if figures:
            kind = cfg.controller.kind
            marks = [e for e in events if not e[1].startswith(("L#", "R#"))]    # (not every switching)
            jobs.append(lambda: save(out / "figures", lambda: whole_or_nothing(
                out / "figures", lambda path: renderer.figures(trace, path, title=f"{title.removesuffix(')')}, "
                                                              f"{kind})", events=marks, controller_kind=kind))))
        return jobs

    @abc.abstractmethod
    def run_until(self, t: float) -> None: ...

    @abc.abstractmethod
    def levitate(self) -> None: ...

    @abc.abstractmethod
    def land(self) -> None: ...

    @abc.abstractmethod
    def move(self, distance_m: float, duration_s: float, start_s: float | None = None) -> Move: ...

    @abc.abstractmethod
    def set_pose_control(self, on: bool) -> None: ...

    def loop_stats(self) -> dict[str, float]:
        """CAN levels: the controller loop's period and latency statistics (see procedures.common)."""
        raise BenchError(f"loop statistics: there is no controller process at level {self.config.level!r}")

    @abc.abstractmethod
    def inject(self, fault: str, channel: int = 0, value: int = 0) -> None:
        """Fault insertion in the emulated nodes (``bench.command_plane.FAULT_KINDS``)."""

    def kill(self, process: str) -> float:
        """CAN levels: SIGKILL one bench process; the seconds until the supervisor noticed."""
        raise BenchError(f"kill {process}: there are no bench processes at level {self.config.level!r}")

    @abc.abstractmethod
    def record_complete(self) -> bool:
        """Every period so far is in the record (readable), and so is the injected fault."""

    @abc.abstractmethod
    def safe_end(self) -> str:
        """Bring the bench to a safe state, whatever the procedure left: a levitated tray (LIFTING,
        LEVITATING, TRAVELLING or LANDING) lands under control, the controller running until IDLE within
        :func:`landing_timeout_s`; if it cannot, the coils are de-energised. Every step is an event
        ("tear-down: ..."); returns the outcome in one line. Safe to call again (then nothing to do)."""

    @abc.abstractmethod
    def _note(self, label: str) -> None:
        """An event on the run's timeline from the tear-down (never through the command plane)."""

    @abc.abstractmethod
    def _land_now(self) -> None: ...

    @abc.abstractmethod
    def _advance(self, t: float) -> None: ...

    def _land_under_control(self) -> str:
        """The landing itself (the caller holds the bench). SafeEndError if it did not reach IDLE."""
        state = self.state
        if state not in LEVITATED:
            return f"nothing to land: the tray is on its pads (state {state.name})"
        t0 = self.now
        deadline = t0 + landing_timeout_s(self.config)
        self._note(f"tear-down: the procedure left the tray {state.name}: landing under control")
        if state is not State.LANDING:
            self._land_now()
        while self.now < deadline - 1e-9:
            self._advance(min(deadline, self.now + SAFE_END_STEP_S))
            state = self.state
            if state is State.IDLE:
                outcome = f"landed under control (IDLE after {self.now - t0:.2f} s)"
                self._note(f"tear-down: {outcome}")
                return outcome
            if state is State.FAULT:
                raise SafeEndError(f"the controller dropped the tray during the landing ({self.fault_reason})")
        raise SafeEndError(f"the landing did not reach IDLE within {deadline - t0:.2f} s (state {state.name})")


class MilBenchPlug(BenchPlug):
    """Model-in-the-loop: the cores stepped in-process; bench time runs as fast as the CPU allows."""

    capacity_s: float = 60.0
    on_create: Callable[[MilBenchPlug], None] | None = None

    def __init__(self) -> None:
        super().__init__()
        self.bench = MilBench(self.config, capacity_s=self.capacity_s)
        # Held by every bench operation: a tear-down waits for an aborted phase's step to end.
        self._lock = threading.RLock()
        if type(self).on_create is not None:
            type(self).on_create(self)  # type: ignore[misc]

    @property
    def now(self) -> float:
        return self.bench.now

    @property
    def state(self) -> State:
        return self.bench.controller.state

    @property
    def fault_reason(self) -> str | None:
        return self.bench.controller.supervisor.fault_reason

    @property
    def trace(self) -> Trace:
        return self.bench.trace.view()

    @property
    def events(self) -> list[tuple[float, str]]:
        return list(self.bench.events)

    def run_until(self, t: float) -> None:
        progress = self.progress
        with self._lock:
            if progress is None:
                self.bench.run_until(t)
            else:
                self.bench.run_until(t, lambda now: progress(now, self.bench.controller.state.name))

    def levitate(self) -> None:
        with self._lock:
            self.bench.levitate()

    def land(self) -> None:
        with self._lock:
            self.bench.land()

    def move(self, distance_m: float, duration_s: float, start_s: float | None = None) -> Move:
        with self._lock:
            return self.bench.move(distance_m, duration_s, start_s)

    def set_pose_control(self, on: bool) -> None:
        with self._lock:
            self.bench.set_pose_control(on)

    def mark(self, label: str) -> None:
        with self._lock:
            self.bench.event(label)

    def inject(self, fault: str, channel: int = 0, value: int = 0) -> None:
        from drivers.frames import FaultInjection, FaultKind

        with self._lock:
            self.bench.emulator.on_fault(FaultInjection(FaultKind[fault.upper().replace("-", "_")], channel, value))
            self.bench.event(f"inject {fault} channel {channel} value {value}")

    def record_complete(self) -> bool:
        tr = self.bench.trace
        return bool(tr.length == self.bench.step_index and np.all(np.diff(tr.t[: tr.length]) > 0)
                    and any(label.startswith("inject ") for _, label in self.bench.events))

    def _note(self, label: str) -> None:
        self.bench.event(label)

    def _land_now(self) -> None:
        self.bench.land()

    def _advance(self, t: float) -> None:
        self.bench.run_until(t)

    def safe_end(self) -> str:
        # (An aborted phase's thread gets OpenHTF's termination at its next bytecode: the lock comes soon.)
        if not self._lock.acquire(timeout=SAFE_END_WAIT_S):
            return self._de_energise("the aborted phase still holds the bench")
        try:
            return self._land_under_control()
        except SafeEndError as exc:
            return self._de_energise(str(exc))
        except Exception as exc:   # whatever failed: a defined end (coils off), never an UNSET teardown
            return self._de_energise(f"the tear-down failed: {type(exc).__name__}: {exc}")
        finally:
            self._lock.release()

    def _de_energise(self, why: str) -> str:
        """Coils off (the controller drops to FAULT, the tray falls onto its pads), and why."""
        if self.state in LEVITATED:
            self.bench.controller.supervisor.fault(self.bench.now, f"tear-down: {why}")
        self.bench.event(f"tear-down: could not land under control ({why}): coils de-energised")
        return f"{DE_ENERGISED}: {why}"

    def tearDown(self) -> None:
        """After the runner's tear-down phase this finds the tray on its pads; otherwise it lands it."""
        if self.state in LEVITATED:
            self.safe_end()


class CanBenchPlug(BenchPlug):
    """The CAN levels: the orchestrator's processes (emulator and controller) over the configured bus.

    With telemetry on (the default) every command goes through the bench's Zenoh command plane, exactly
    as ``maglev-bench cmd`` sends it; the measurements read the run's per-period record files."""

    out_dir: Path
    on_create: Callable[[BenchPlug], None] | None = None
    RUN_STEP_S = 1.0

    def __init__(self) -> None:
        super().__init__()
        self.bench = CanBench(self.config, self.out_dir)
        self.client: BenchClient | None = None
        try:
            self.bench.start()
            if self.bench.cfg.telemetry.enabled:
                self.client = BenchClient(self.bench.cfg.telemetry, label="plug")
                self.client.wait_ready()
        except BaseException:
            if self.client is not None:
                self.client.close()
            self.bench.stop()   # nothing it started may outlive a failed start
            raise
        self._trace: Trace | None = None
        self._trace_n = -1
        self._watchdog_landed = False
        self._safe_end: str | None = None     # what safe_end did, once it has (it is not repeated)
        # The bench's one lock (the command server's, when there is a plane): held by every operation on
        # the bench, so a tear-down waits for an aborted phase's command instead of racing it.
        self._lock: threading.RLock = self.bench.commands.lock if self.bench.commands is not None \
            else threading.RLock()
        if type(self).on_create is not None:
            type(self).on_create(self)  # type: ignore[misc]

    def _command(self, verb: str, timeout_s: float = REQUEST_TIMEOUT_S + 5.0, **args: Any) -> None:
        """Through the plane (a refusal or a dead plane becomes a BenchError naming the command)."""
        if self.client is None:
            raise RuntimeError("no command plane")  # pragma: no cover - callers check
        try:
            self.client.command(verb, timeout_s=timeout_s, **args)
        except TelemetryError as exc:
            self.bench.check_alive()      # a dead process is the better explanation
            raise BenchError(f"{verb}: {exc}") from None

    def _direct(self, op: Callable[[], object]) -> None:
        """A bench operation without the plane (telemetry off), under the bench's lock."""
        with self._lock:
            op()

    @property
    def write_errors(self) -> list[str]:
        return list(self.bench.write_errors)

    @property
    def now(self) -> float:
        return self.bench.now

    @property
    def state(self) -> State:
        return State[self.bench.status()["state"]]

    @property
    def fault_reason(self) -> str | None:
        return self.bench.fault_reason()

    @property
    def trace(self) -> Trace:
        if self._trace is None or self._trace_n != self.bench.n:
            self._trace = self.bench.trace()
            self._trace_n = self.bench.n
        return self._trace

    @property
    def events(self) -> list[tuple[float, str]]:
        switching = [(e.t, f"{'L' if e.magnet < 10 else 'R'}#{e.magnet % 10 + 1} {'on' if e.on else 'off'}")
                     for e in switch_events(self.trace) if State(int(self.trace.state[
                         int(np.searchsorted(self.trace.t, e.t))])) in (State.LEVITATING, State.TRAVELLING)]
        return sorted([*self.bench.events, *self.bench.controller_events(), *switching], key=lambda e: e[0])

    def run_until(self, t: float) -> None:
        progress = self.progress
        if not self.bench.controller_alive():
            # (its death was provoked, see kill; any other death raises in the command below)
            with self._lock:
                self.bench.check_alive()
                self.bench.run_plant_without_controller(max(0.0, t - self.bench.now))
                self._watchdog_landed = True
                self._trace = None
            return
        if self.client is None:
            with self._lock:
                self.bench.run_until(t, None if progress is None else (lambda now: progress(now, self.state.name)))
            return
        # One bench second per query, so progress shows and no query waits long (the bench's own
        # lockstep budget applies inside; a stuck bench answers with its error).
        step_timeout = self.RUN_STEP_S / MIN_LOCKSTEP_SPEED + 2 * REQUEST_TIMEOUT_S
        while self.bench.now < t - 1e-9:
            self._command("run-until", timeout_s=step_timeout, t_s=min(t, self.bench.now + self.RUN_STEP_S))
            if progress is not None:
                progress(self.bench.now, self.state.name)

    def levitate(self) -> None:
        self._command("levitate") if self.client is not None else self._direct(self.bench.levitate)

    def land(self) -> None:
        # (wait=false: the procedure runs the landing itself and judges it by its measurements)
        self._command("land", wait=False) if self.client is not None else self._direct(self.bench.land)

    def move(self, distance_m: float, duration_s: float, start_s: float | None = None) -> Move:
        start = self.now if start_s is None else start_s
        if self.client is not None:
            self._command("move", distance_m=distance_m, duration_s=duration_s, start_s=start)
        else:
            self._direct(lambda: self.bench.move(distance_m, duration_s, start_s=start))
        return Move(start, duration_s, float("nan"), float("nan"))

    def set_pose_control(self, on: bool) -> None:
        if self.client is not None:
            self._command("pose", on=on)
        else:
            self._direct(lambda: self.bench.set_pose_control(on))

    def mark(self, label: str) -> None:
        self._command("mark", label=label) if self.client is not None else self._direct(lambda: self.bench.event(label))

    def inject(self, fault: str, channel: int = 0, value: int = 0) -> None:
        from bench.command_plane import FAULT_VALUES, SENSOR_FAULT_KINDS

        args: dict[str, Any] = {"fault": fault}
        if fault in (*SENSOR_FAULT_KINDS, "coil-trip", "coil-stuck", "frame-drop", "frame-delay", "frame-corrupt"):
            args["channel"] = channel
        if fault in FAULT_VALUES:
            args["value"] = value
        if self.client is not None:
            self._command("inject", **args)
        else:
            self._direct(lambda: self.bench.inject_fault(fault, channel, value))

    def kill(self, process: str) -> float:
        return self.bench.kill(process)

    def record_complete(self) -> bool:
        from bench.records import CONTROLLER_ROW, PLANT_ROW, read_rows

        try:
            plant = read_rows(self.bench.out_dir / "plant.bin", PLANT_ROW)
            ctrl = read_rows(self.bench.out_dir / "controller.bin", CONTROLLER_ROW)
        except (OSError, ValueError):
            return False
        rows_ok = (plant.shape[0] >= self.bench.n - 1 and ctrl.shape[0] > 0 and bool(np.all(np.diff(plant["n"]) == 1))
                   and bool(np.all(np.diff(ctrl["n"]) == 1)))
        return rows_ok and any(label.startswith("inject ") or label.startswith("process death")
                               for _, label in self.bench.events)

    def loop_stats(self) -> dict[str, float]:
        rows = self.bench.controller_rows()
        return loop_statistics(rows["period_s"], rows["latency_s"], rows["missing"])

    def _note(self, label: str) -> None:
        self.bench.event(label, kind="teardown")

    def _land_now(self) -> None:
        self.bench.land()

    def _advance(self, t: float) -> None:
        self.bench.run_until(t)
        self._trace = None

    def _step_timeout_s(self) -> float:
        """Wall seconds one plane step of run_until may take (the bench's lockstep budget)."""
        return self.RUN_STEP_S / MIN_LOCKSTEP_SPEED + 2 * REQUEST_TIMEOUT_S

    def safe_end(self) -> str:
        if self._safe_end is None:
            try:
                self._safe_end = self._bring_to_safe_state()
            except Exception as exc:   # whatever failed: a defined end (coils off), said once, never UNSET
                self._safe_end = self._de_energise(f"the tear-down failed: {type(exc).__name__}: {exc}")
        return self._safe_end

    def _bring_to_safe_state(self) -> str:
        # Close the plane first: the aborted phase's thread may still be alive (OpenHTF's termination only
        # lands when its query returns), its command still running in the plane's worker; talking to the
        # bench beside it would race for the controller's replies. Wait for that command, then own the bench.
        if self.bench.commands is not None:
            owned = self.bench.commands.quiesce("tear-down: the bench lands the tray and stops",
                                                self._step_timeout_s())
        else:
            owned = self._lock.acquire(timeout=self._step_timeout_s())
        if not owned:
            return self._de_energise(f"a command of the aborted phase still ran after "
                                     f"{self._step_timeout_s():.0f} s")
        try:
            self.bench.begin_teardown()
            hub = self.bench.hub_lost()
            if hub is not None:
                return self._hub_lost(hub.t_s, hosted_detail=hub.detail if hub.after_hub else None)
            if not self.bench.controller_alive():
                if self._watchdog_landed:
                    outcome = "the controller is gone; the tray landed on the watchdogs already"
                    self._note(f"tear-down: {outcome}")
                else:
                    outcome = "the controller is gone; the tray landed on the coil drivers' watchdogs"
                    self._note("tear-down: the controller is gone; landing on the coil drivers' watchdogs")
                    self.bench.run_plant_without_controller(WATCHDOG_LANDING_S)
                    self._watchdog_landed = True
                    self._trace = None
                return outcome
            return self._land_under_control()
        except (SafeEndError, BenchError) as exc:
            return self._de_energise(str(exc))
        finally:
            self._lock.release()

    def _hub_lost(self, t_hub_s: float, hosted_detail: str | None = None) -> str:
        """The CAN hub died: nothing reaches the nodes any more, so nothing can be landed. The safe state is
        the coil drivers' own: without commands their watchdogs ramp the coils to zero (10 ms, then 400
        A/s), so a levitated tray drops onto its pads. Says which state the tray was left in, from the
        controller's last row. ``hosted_detail``: the hub died with the plant emulator that hosted it
        (``bus.hub_server = hosted``): the emulated rig itself is gone."""
        state = self.state
        if hosted_detail is not None and state not in LEVITATED:
            outcome = (f"nothing to land: the tray is on its pads (state {state.name}); {hosted_detail} at bench "
                       f"time {t_hub_s:.3f} s")
        elif hosted_detail is not None:
            outcome = (f"{DE_ENERGISED}: {hosted_detail} at bench time {t_hub_s:.3f} s with the tray {state.name}; "
                       f"the emulated sensors, coil drivers and tray ended with that process: nothing is left to land")
        elif state in LEVITATED:
            outcome = (f"{DE_ENERGISED}: the CAN hub died at bench time {t_hub_s:.3f} s with the tray {state.name}; "
                       f"no command reaches the coil drivers, whose watchdogs ramp the coils to zero: the tray "
                       f"drops onto its pads from t = {t_hub_s:.3f} s (at lockstep the emulator's time stops "
                       f"with the bus)")
        else:
            outcome = (f"nothing to land: the tray is on its pads (state {state.name}); the CAN hub died at bench "
                       f"time {t_hub_s:.3f} s, the coil drivers' watchdogs hold the coils off")
        self._note(f"tear-down: hub lost: {outcome}")
        self._stop_bench()
        return outcome

    def _stop_bench(self) -> None:
        if self.client is not None:
            with contextlib.suppress(Exception):
                self.client.close()
            self.client = None
        self.bench.stop()
        self._trace = None

    def _de_energise(self, why: str) -> str:
        """The landing cannot complete: say why, then stop the bench (STOP first: the controller sends a
        disabling command, the tray falls onto its pads)."""
        with contextlib.suppress(Exception):
            self._note(f"tear-down: could not land under control ({why}): coils de-energised")
        try:
            self._stop_bench()
        except Exception as exc:    # (the outcome stands; how the stop failed is said beside it)
            why += f"; stopping the bench failed: {type(exc).__name__}: {exc}"
        return f"{DE_ENERGISED}: {why}"

    def tearDown(self) -> None:
        """Land if the tray is still up (the runner's tear-down phase normally did), then stop every process."""
        try:
            self.safe_end()
        except Exception as exc:  # the processes are stopped whatever happened
            with contextlib.suppress(Exception):
                self._note(f"tear-down: {type(exc).__name__}: {exc}")
        finally:
            if self.client is not None:
                self.client.close()
                self.client = None
            self.bench.stop()


class OperatorPlug(base_plugs.BasePlug):
    """The person at the bench: steps the emulator does by itself become requests to them at ``hil``."""

    auto_placeholder = True

    def confirm(self, message: str) -> None:
        raise NotImplementedError


class ConsoleOperator(OperatorPlug):
    """Asks on the console through OpenHTF's user-input plug and waits for Enter."""

    def __init__(self) -> None:
        super().__init__()
        self._prompts = user_input.UserInput()

    def confirm(self, message: str) -> None:
        self._prompts.prompt(message, text_input=False)

    def tearDown(self) -> None:
        self._prompts.tearDown()


class AutoOperator(OperatorPlug):
    """A fake operator (tests, unattended CI): confirms at once and remembers what it was asked."""

    def __init__(self) -> None:
        super().__init__()
        self.asked: list[str] = []

    def confirm(self, message: str) -> None:
        self.asked.append(message)


def make_plug(cfg: BenchConfig, *, capacity_s: float, out_dir: Path, progress: ProgressFn | None = None,
              on_create: Callable[[Any], None] | None = None) -> type[RigPlug]:
    """A concrete plug class for this run's rig, level and configuration (OpenHTF instantiates it): the
    rig's ``plug`` hook (bench.rigs)."""
    from bench.rigs import get_rig

    plug: type[RigPlug] = get_rig(cfg.rig).make_plug(cfg, capacity_s=capacity_s, out_dir=out_dir,
                                                      progress=progress, on_create=on_create)
    return plug


def make_tray_plug(cfg: BenchConfig, *, capacity_s: float, out_dir: Path, progress: ProgressFn | None = None,
                   on_create: Callable[[Any], None] | None = None) -> type[RigPlug]:
    """The tray rig's plug class: in-process at ``mil`` (a trace of ``capacity_s`` of bench time [s]), the
    CAN bench at ``sil`` and ``hil`` (the tray's ``plug`` hook, bench.rigs)."""
    common = {"config": cfg, "progress": staticmethod(progress) if progress else None,
              "on_create": staticmethod(on_create) if on_create else None}
    if cfg.level == "mil":
        return type("MilBenchPlug", (MilBenchPlug,), {**common, "capacity_s": capacity_s})
    if cfg.level in ("sil", "hil"):
        return type("CanBenchPlug", (CanBenchPlug,), {**common, "out_dir": out_dir})
    raise ValueError(f"level {cfg.level!r}: expected 'mil', 'sil' or 'hil'")


def _finalize_journals(out: Path, cfg: BenchConfig, *, remove: bool) -> None:
    """trace.parquet from the journals, which go once it reproduces them (bench.trace_file.finalize_records).
    Whatever fails, the journals stay and the record names it (an OSError to the caller's ``save``)."""
    try:
        finalize_records(out, meta=trace_meta(cfg), remove=remove)
    except (ValueError, TypeError, AssertionError) as exc:      # (pyarrow's ArrowInvalid is a ValueError)
        raise OSError(errno.EIO, f"{type(exc).__name__}: {exc}; the journals stay") from exc
