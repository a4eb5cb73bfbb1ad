"""The bench as an OpenHTF plug: what a procedure may ask of any bench, and its model-in-the-loop form.

Phases are written against :class:`BenchPlug` (an automatic placeholder); a run substitutes the concrete
plug for its level (``mil`` in-process, ``sil`` over CAN through the orchestrator) with ``with_plugs``.
Tear-down always de-energises the coils.
"""

from __future__ import annotations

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
from bench.telemetry import TelemetryError
from bench.trace import Trace
from controller.statemachine import LEVITATED, State
from procedures.analysis import loop_statistics, switch_events

ProgressFn = Callable[[float, str], None]
WATCHDOG_LANDING_S = 1.0   # 10 ms watchdog + a ramp from 8 A at 400 A/s + the fall and bounce, with margin


class BenchPlug(base_plugs.BasePlug):
    """Interface of a bench for procedures. Times are bench time [s]."""

    auto_placeholder = True
    config: BenchConfig
    progress: ProgressFn | None = None

    @property
    def now(self) -> float:
        raise NotImplementedError

    @property
    def state(self) -> State:
        raise NotImplementedError

    @property
    def fault_reason(self) -> str | None:
        raise NotImplementedError

    @property
    def trace(self) -> Trace:
        """The run so far (filled rows)."""
        raise NotImplementedError

    @property
    def events(self) -> list[tuple[float, str]]:
        raise NotImplementedError

    def run_until(self, t: float) -> None:
        raise NotImplementedError

    def levitate(self) -> None:
        raise NotImplementedError

    def land(self) -> None:
        raise NotImplementedError

    def move(self, distance_m: float, duration_s: float, start_s: float | None = None) -> Move:
        raise NotImplementedError

    def set_pose_control(self, on: bool) -> None:
        raise NotImplementedError

    def mark(self, label: str) -> None:
        """Put a labelled event on the run's timeline (phase boundaries and the like)."""
        raise NotImplementedError

    def loop_stats(self) -> dict[str, float]:
        """CAN levels: the controller loop's period and latency statistics (see procedures.common)."""
        raise NotImplementedError

    def inject(self, fault: str, channel: int = 0, value: int = 0) -> None:
        """Fault insertion in the emulated nodes (``bench.command_plane.FAULT_KINDS``)."""
        raise NotImplementedError

    def kill(self, process: str) -> float:
        """CAN levels: SIGKILL one bench process; the seconds until the supervisor noticed."""
        raise BenchError(f"kill {process}: there are no bench processes at level {self.config.level!r}")

    def record_complete(self) -> bool:
        """Every period so far is in the record (readable), and so is the injected fault."""
        raise NotImplementedError


class MilBenchPlug(BenchPlug):
    """Model-in-the-loop: the cores stepped in-process; bench time runs as fast as the CPU allows."""

    capacity_s: float = 60.0
    on_create: Callable[[MilBenchPlug], None] | None = None

    def __init__(self) -> None:
        super().__init__()
        self.bench = MilBench(self.config, capacity_s=self.capacity_s)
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
        if progress is None:
            self.bench.run_until(t)
        else:
            self.bench.run_until(t, lambda now: progress(now, self.bench.controller.state.name))

    def levitate(self) -> None:
        self.bench.levitate()

    def land(self) -> None:
        self.bench.land()

    def move(self, distance_m: float, duration_s: float, start_s: float | None = None) -> Move:
        return self.bench.move(distance_m, duration_s, start_s)

    def set_pose_control(self, on: bool) -> None:
        self.bench.set_pose_control(on)

    def mark(self, label: str) -> None:
        self.bench.event(label)

    def inject(self, fault: str, channel: int = 0, value: int = 0) -> None:
        from drivers.frames import FaultInjection, FaultKind

        self.bench.emulator.on_fault(FaultInjection(FaultKind[fault.upper().replace("-", "_")], channel, value))
        self.bench.event(f"inject {fault} channel {channel} value {value}")

    def record_complete(self) -> bool:
        tr = self.bench.trace
        return bool(tr.length == self.bench.step_index and np.all(np.diff(tr.t[: tr.length]) > 0)
                    and any(label.startswith("inject ") for _, label in self.bench.events))

    def tearDown(self) -> None:
        """Coils off if a phase left the tray up (an aborted procedure): the controller drops to FAULT."""
        if self.state in LEVITATED:
            self.bench.controller.supervisor.fault(self.bench.now, "procedure ended with the tray levitated")
            self.bench.event("tear-down: coils de-energised")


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
                self.client = BenchClient(self.bench.cfg.telemetry)
                self.client.wait_ready()
        except BaseException:
            if self.client is not None:
                self.client.close()
            self.bench.stop()   # nothing it started may outlive a failed start
            raise
        self._trace: Trace | None = None
        self._trace_n = -1
        self._watchdog_landed = False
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
            self.bench.check_alive()
            self.bench.run_plant_without_controller(max(0.0, t - self.bench.now))
            self._watchdog_landed = True
            self._trace = None
            return
        if self.client is None:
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
        self._command("levitate") if self.client is not None else self.bench.levitate()

    def land(self) -> None:
        self._command("land") if self.client is not None else self.bench.land()

    def move(self, distance_m: float, duration_s: float, start_s: float | None = None) -> Move:
        start = self.now if start_s is None else start_s
        if self.client is not None:
            self._command("move", distance_m=distance_m, duration_s=duration_s, start_s=start)
        else:
            self.bench.move(distance_m, duration_s, start_s=start)
        return Move(start, duration_s, float("nan"), float("nan"))

    def set_pose_control(self, on: bool) -> None:
        self._command("pose", on=on) if self.client is not None else self.bench.set_pose_control(on)

    def mark(self, label: str) -> None:
        self._command("mark", label=label) if self.client is not None else self.bench.event(label)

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
            self.bench.inject_fault(fault, channel, value)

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

    def tearDown(self) -> None:
        """Land if a phase left the tray up and the bench still answers, then stop every process."""
        try:
            if not self.bench.controller_alive() and self._watchdog_landed:
                self.bench.event("tear-down: the controller is gone; the tray landed on the watchdogs already")
            elif not self.bench.controller_alive():
                self.bench.event("tear-down: the controller is gone; landing on the coil drivers' watchdogs")
                self.bench.run_plant_without_controller(WATCHDOG_LANDING_S)
            elif self.state in (State.LEVITATING, State.TRAVELLING):
                self.bench.land()
                self.bench.run_until(self.bench.now + self.config.controller.lift_duration_s + 1.0)
        except BenchError as exc:
            self.bench.event(f"tear-down: could not land ({exc})")
        finally:
            if self.client is not None:
                self.client.close()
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
              on_create: Callable[[Any], None] | None = None) -> type[BenchPlug]:
    """A concrete plug class for this run's rig, level and configuration (OpenHTF instantiates it)."""
    if cfg.rig == "ems":
        from procedures.ems_plug import make_ems_plug

        return make_ems_plug(cfg, out_dir=out_dir, progress=progress, on_create=on_create)
    common = {"config": cfg, "progress": staticmethod(progress) if progress else None,
              "on_create": staticmethod(on_create) if on_create else None}
    if cfg.level == "mil":
        return type("MilBenchPlug", (MilBenchPlug,), {**common, "capacity_s": capacity_s})
    if cfg.level in ("sil", "hil"):
        return type("CanBenchPlug", (CanBenchPlug,), {**common, "out_dir": out_dir})
    raise ValueError(f"level {cfg.level!r}: expected 'mil', 'sil' or 'hil'")
