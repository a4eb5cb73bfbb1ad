"""Who controls the tray on a CAN bench: the bench's own controller process, or an external device under test.

``dut.kind`` names the host in :data:`CONTROLLER_HOSTS`; the orchestrator (:class:`bench.orchestrator.CanBench`)
asks its host to start the controller, to run the bench to a time, whether the controller still answers,
and to run the plant on without it.

``bench``: the bench's controller process is the CAN time master (SYNC) and runs ``RUN_UNTIL`` requests.

``external`` (``docs/dut.md``): any node on the bus that speaks ``drivers/tray.dbc``. The bench starts the
emulator, the supervisor, telemetry and the recorder but no controller, and **the bench is the time master
in both clocks**: it sends SYNC, the emulated sensor nodes answer with their samples, and the DUT answers
the samples of each period with that period's COIL_CMD. In lockstep the bench sends the next SYNC once the
DUT's COIL_CMD of this period is on the bus (at most ``dut.answer_timeout_s`` later); in real time it
sends SYNC on absolute wall-clock deadlines, whatever the DUT does (a physical rig does not wait either).
The bench writes ``DIR/controller.bin`` from what it sees on the bus (the DUT's commands and reported state,
the gaps it was sent), so the procedures and the record work unchanged. A DUT without a heartbeat for
``dut.lost_after_s`` (or, in real time, without a COIL_CMD that long) has stopped answering: the event says
so, the rows say ``FAULT`` from then on, and the plant runs on without it: the coil drivers' command
watchdogs (10 ms, then a 400 A/s ramp) de-energise the coils and the tray lands on its pads.
"""

from __future__ import annotations

import contextlib
import gc
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import replace
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Protocol

import can
import numpy as np

from bench.framelog import FrameLog
from bench.params import bus_config
from bench.records import CONTROLLER_ROW, RowWriter
from controller.statemachine import State
from drivers.codec import FrameError, TrayCodec
from drivers.frames import (
    SYNC_MODULO,
    BenchCommand,
    CoilCommand,
    ControllerStatus,
    GapSample,
    NodeId,
    PositionSample,
    Side,
    Sync,
)
from drivers.hub import python_argv
from drivers.nodes import counter_age
from drivers.transport import open_bus

if TYPE_CHECKING:
    from bench.config import BenchConfig
    from bench.processes import ProcessSet
    from bench.supervisor_node import SupervisorNode

ROW_FLUSH_PERIODS = 100        # real time: the rows reach controller.bin at least this often
LOCKSTEP_LOST_PERIODS = 3      # lockstep: this many periods in a row without a COIL_CMD = stopped answering
OPEN_PERIODS = 20              # real time: a COIL_CMD up to this many periods late is still its period's
MIN_LOCKSTEP_SPEED = 0.05      # x real time below which run_until is declared stuck


class HostedBench(Protocol):
    """What a controller host needs of the bench it runs on (:class:`bench.orchestrator.CanBench` is one):
    its configuration (as started: the bus channel, the telemetry port), run directory, period [s], codec
    and period index, its processes (:class:`bench.processes.ProcessSet`), its supervisor node on the bus
    (:class:`bench.supervisor_node.SupervisorNode`), its events and its liveness check. No orchestrator is
    named here, so the orchestrator can import the hosts without a circle."""

    cfg: BenchConfig
    out_dir: Path
    period_s: float
    codec: TrayCodec
    n: int
    procs: ProcessSet
    node: SupervisorNode

    @property
    def now(self) -> float: ...
    def event(self, label: str, t: float | None = None, kind: str = "info") -> None: ...
    def check_alive(self) -> None: ...


class ControllerHost(Protocol):
    """What the orchestrator asks of whoever controls the tray."""

    #: the bench processes that publish rows on the telemetry plane (and send an end of stream)
    publishers: tuple[str, ...]
    #: heartbeats the bench's start waits for with the emulated nodes'
    expected_at_start: frozenset[NodeId]

    def spawn(self) -> None: ...
    def wait_up(self) -> None: ...
    def run_until(self, t_end: float, progress: Callable[[float], None] | None) -> None: ...
    def alive(self) -> bool: ...
    def run_without(self, duration_s: float) -> None: ...
    def fault(self) -> str | None: ...
    def stop(self) -> None: ...


class BenchControllerHost:
    """``dut.kind = "bench"``: the bench's controller process (the SYNC master; see
    bench/hosts/controller_process.py)."""

    expected_at_start = frozenset({NodeId.CONTROLLER})

    def __init__(self, bench: HostedBench) -> None:
        self.bench = bench
        self.publishers: tuple[str, ...] = ("plant", "controller") if bench.cfg.level == "sil" else ("controller",)

    def spawn(self) -> None:
        """The bench's controller process (it waits for its go, see ProcessSet.spawn)."""
        bench = self.bench
        config_path = bench.out_dir / "config.json"
        bench.procs.children.append(bench.procs.spawn(
            "controller", [*python_argv("-m", "bench.hosts.controller_process"), "--config", str(config_path),
                           "--out", str(bench.out_dir)], bench.out_dir / "controller.log"))

    def wait_up(self) -> None:
        return None

    def run_until(self, t_end: float, progress: Callable[[float], None] | None) -> None:
        """The bench's controller process runs to ``t_end`` (RUN_UNTIL requests, half a second each)."""
        from bench.supervisor_node import REQUEST_TIMEOUT_S

        bench = self.bench
        target = round(t_end / bench.period_s)
        if target <= bench.n:
            return
        chunk = max(1, round(0.5 / bench.period_s))
        while bench.n < target:
            step_to = min(target, bench.n + chunk)
            budget = (step_to - bench.n) * bench.period_s / MIN_LOCKSTEP_SPEED + REQUEST_TIMEOUT_S
            if bench.cfg.bus.clock == "realtime":
                budget = (step_to - bench.n) * bench.period_s * 2 + REQUEST_TIMEOUT_S
            start_n = bench.n
            status = bench.node.request(BenchCommand.RUN_UNTIL, step_to, timeout_s=budget,
                                        until=lambda s: counter_age(s.counter, step_to % SYNC_MODULO) >= 0)  # noqa: B023
            bench.n = max(step_to, start_n + counter_age(status.counter, start_n % SYNC_MODULO))
            if progress is not None:
                progress(bench.now)

    def alive(self) -> bool:
        return self.bench.procs.alive("controller")

    def run_without(self, duration_s: float) -> None:
        """After the controller died: keep the plant's time going so the coil drivers' watchdogs ramp the
        currents to zero and the tray lands on its pads, as on a real bench. In lockstep the supervisor
        becomes the time master (SYNC, one period at a time, each answered by the emulator); in real time
        the emulator follows the wall clock by itself."""
        from bench.errors import BenchError

        bench = self.bench
        if bench.cfg.bus.clock == "realtime":
            time.sleep(duration_s)
            return
        # The supervisor's bus does not take the per-period frames: a connection of its own that does.
        bus = open_bus(bus_config(bench.cfg))
        node = bench.node
        assert node.logger is not None
        try:
            for _ in range(round(duration_s / bench.period_s)):
                for child in bench.procs.children:
                    if child.name == "plant-emulator":
                        child.check()
                counter = bench.n % SYNC_MODULO
                msg = bench.codec.encode(Sync(counter=counter, period_us=round(bench.period_s * 1e6)))
                msg.timestamp = time.time()
                bus.send(msg)
                node.log_frame(msg)
                deadline = time.monotonic() + bench.cfg.bus.step_timeout_s
                while True:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        raise BenchError(f"the emulator did not answer SYNC {counter} without the controller")
                    got = bus.recv(timeout=remaining)
                    if got is None or got.arbitration_id not in node.periodic_ids:
                        continue        # (the supervisor's own bus logs the rest)
                    node.log_frame(got)
                    with contextlib.suppress(FrameError):
                        value = bench.codec.decode(got)
                        if isinstance(value, GapSample) and value.counter == counter:
                            break
                bench.n += 1
        finally:
            bus.shutdown()
        bench.event(f"controller gone: the supervisor ran the plant for {duration_s:.1f} s (coil watchdogs)")

    def fault(self) -> str | None:
        return None

    def stop(self) -> None:
        return None


class DutLost(RuntimeError):
    """The external controller stopped answering (the message names it, says since when and what is missing)."""


class ExternalController:
    """``dut.kind = "external"``: the bench is the time master; the DUT is a node on the bus (docs/dut.md)."""

    publishers: tuple[str, ...] = ("plant",)
    expected_at_start: frozenset[NodeId] = frozenset()

    def __init__(self, bench: HostedBench) -> None:
        self.bench = bench
        self.dut = bench.cfg.dut
        self.period_s = bench.period_s
        self.n = 0                               # the next period's index
        self.state = State.IDLE                  # as the DUT last reported it (CONTROLLER_STATUS)
        self.lost: str | None = None
        self.answered = 0
        self.missed = 0
        self.late = 0
        self._unanswered = 0                     # lockstep: periods in a row without the DUT's COIL_CMD
        self._bus: can.BusABC | None = None
        self._rows: RowWriter | None = None
        self._frames: FrameLog | None = None
        self._last_sync_wall: float | None = None
        self._last_cmd_wall: float | None = None
        self._thread: threading.Thread | None = None
        self._thread_stop = threading.Event()
        self._thread_error: BaseException | None = None
        self._gc_was_enabled = True

    @property
    def label(self) -> str:
        return f"external controller {self.dut.name!r}"

    # --- start ---------------------------------------------------------------------------------------
    def spawn(self) -> None:
        return None           # (nothing to start: the DUT is on the bus by itself)

    def wait_up(self) -> None:
        """After the emulated nodes are up: the DUT's heartbeat within ``dut.heartbeat_timeout_s``."""
        from bench.errors import BenchStartError
        from bench.processes import WATCH_PERIOD_S

        bench = self.bench
        deadline = time.monotonic() + self.dut.heartbeat_timeout_s
        while NodeId.CONTROLLER not in bench.node.seen:
            bench.check_alive()
            if time.monotonic() > deadline:
                raise BenchStartError(
                    f"no heartbeat from the {self.label} within dut.heartbeat_timeout_s = "
                    f"{self.dut.heartbeat_timeout_s:g} s: expected HEARTBEAT_CONTROLLER (id 0x701, 10 Hz) on "
                    f"bus {bench.cfg.bus.interface} {bench.cfg.bus.channel or '(no channel)'}; is the controller "
                    f"running and connected to it? (the contract: docs/dut.md)")
            bench.node.beat.wait(WATCH_PERIOD_S)
        beat = bench.node.beats.get(NodeId.CONTROLLER)
        codec = bench.codec
        periodic = frozenset(codec.frame_ids[name] for name in ("SYNC", "GAP_LEFT", "GAP_RIGHT", "POSITION",
                                                                   "COIL_CMD"))
        self._bus = open_bus(replace(bus_config(bench.cfg), accept_ids=tuple(sorted(
            periodic | {codec.frame_ids["CONTROLLER_STATUS"]}))))
        self._rows = RowWriter(bench.out_dir / "controller.bin", CONTROLLER_ROW)
        self._frames = FrameLog(bench.out_dir / "frames.bin")
        bench.event(f"controller under test: {self.label}, heartbeat state "
                    f"{beat[0].name if beat is not None else '?'}; the bench is the time master (SYNC)")

    # --- liveness ------------------------------------------------------------------------------------
    def alive(self) -> bool:
        return self.lost is None

    def fault(self) -> str | None:
        return self.lost

    def _heartbeat_age_s(self, now: float) -> float:
        seen = self.bench.node.seen.get(NodeId.CONTROLLER)
        return math.inf if seen is None else now - seen

    def _declare_lost(self, why: str) -> None:
        if self.lost is not None:
            return
        self.lost = (f"{self.label} stopped answering at bench time {self.n * self.period_s:.3f} s: {why}; "
                     f"the coil drivers' command watchdogs de-energise the coils and the tray lands on its pads")
        self.bench.event(self.lost, t=self.n * self.period_s, kind="fault")

    # --- one period --------------------------------------------------------------------------------
    def _send_sync(self) -> float:
        assert self._bus is not None
        msg = self.bench.codec.encode(Sync(counter=self.n % SYNC_MODULO, period_us=round(self.period_s * 1e6)))
        msg.timestamp = time.time()
        self._bus.send(msg)
        if self._frames is not None:
            self._frames.add(msg, rx=False)
        return time.monotonic()

    def _take(self, msg: can.Message, period: Callable[[int], dict[str, Any] | None]) -> None:
        """A frame from the bus into the open period of its SYNC counter (``period(counter)``, None: none)."""
        if self._frames is not None and msg.arbitration_id != self.bench.codec.frame_ids["CONTROLLER_STATUS"]:
            self._frames.add(msg, rx=True)
        try:
            value = self.bench.codec.decode(msg)
        except FrameError:
            return
        if isinstance(value, ControllerStatus):
            with contextlib.suppress(ValueError):
                self.state = State(value.state)
            return
        if isinstance(value, CoilCommand):
            self._last_cmd_wall = time.monotonic()     # (alive, even if late)
        if not isinstance(value, GapSample | PositionSample | CoilCommand):
            return
        got = period(value.counter)
        if got is None:
            return
        if isinstance(value, GapSample):
            got["left" if value.side is Side.LEFT else "right"] = value
        elif isinstance(value, PositionSample):
            got["pos"] = value
        else:
            got.setdefault("cmd", (value, self._last_cmd_wall))

    def _record(self, n: int, got: dict[str, Any], sync_wall: float, deadline_s: float = math.inf) -> None:
        """Period ``n``'s row of controller.bin: what the bus said of the DUT in it. A COIL_CMD later than
        ``deadline_s`` after SYNC (real time: one period) is a missed deadline; its latency is recorded."""
        cmd = got.get("cmd")
        late = cmd is not None and cmd[1] - sync_wall > deadline_s
        if cmd is None or late:
            self.missed += 1
            self.late += late
        else:
            self.answered += 1
        rows = self._rows
        if rows is None:
            return
        r = rows.row()
        r["n"] = n
        r["t"] = n * self.period_s
        r["state"] = int(State.FAULT if self.lost is not None else self.state)
        r["estimate"] = math.nan
        r["z_ref"] = math.nan
        r["virtual"] = math.nan
        r["cpu_s"] = math.nan
        gaps = [g if g is not None else math.nan
                for side in ("left", "right")
                for g in (got[side].gaps_m if side in got else (None,) * 10)]
        r["gap_meas"] = gaps
        r["active"] = np.isfinite(gaps)
        if cmd is None:
            r["current_cmd"] = math.nan
            r["missing"] = 1
            r["latency_s"] = math.nan
        else:
            value, arrived = cmd
            r["current_cmd"] = value.currents_a if value.enable else (0.0,) * 20
            r["missing"] = int(late)
            r["latency_s"] = arrived - sync_wall
        last = self._last_sync_wall
        r["period_s"] = sync_wall - last if last is not None else math.nan
        self._last_sync_wall = sync_wall

    def _lockstep_period(self) -> None:
        """SYNC; the emulator's samples; the DUT's COIL_CMD of this period (unless it is lost)."""
        assert self._bus is not None
        counter = self.n % SYNC_MODULO
        sync_wall = self._send_sync()
        got: dict[str, Any] = {}
        waiting_for_dut = self.lost is None
        timeout = self.dut.answer_timeout_s if waiting_for_dut else self.bench.cfg.bus.step_timeout_s
        deadline = sync_wall + timeout
        while True:
            done = "cmd" in got if waiting_for_dut else {"left", "right"} <= got.keys()
            remaining = deadline - time.monotonic()
            if done or remaining <= 0:
                break
            msg = self._bus.recv(timeout=remaining)
            if msg is not None:
                self._take(msg, lambda c: got if c == counter else None)
        if waiting_for_dut and "cmd" not in got:
            self._unanswered += 1
            age = self._heartbeat_age_s(time.monotonic())
            if age > self.dut.lost_after_s:
                self._declare_lost(f"no COIL_CMD for SYNC {counter} within dut.answer_timeout_s = "
                                   f"{self.dut.answer_timeout_s:g} s and no heartbeat for {age:.2f} s "
                                   f"(dut.lost_after_s = {self.dut.lost_after_s:g} s)")
            elif self._unanswered >= LOCKSTEP_LOST_PERIODS:
                self._declare_lost(f"no COIL_CMD for {self._unanswered} periods in a row (SYNC {counter}), each "
                                   f"waited dut.answer_timeout_s = {self.dut.answer_timeout_s:g} s; its heartbeat "
                                   f"still comes")
        elif waiting_for_dut:
            self._unanswered = 0
        elif not waiting_for_dut and not {"left", "right"} <= got.keys():
            from bench.errors import BenchError

            raise BenchError(f"the emulator did not answer SYNC {counter} within bus.step_timeout_s = "
                             f"{self.bench.cfg.bus.step_timeout_s:g} s")
        self._record(self.n, got, sync_wall)
        self.n += 1

    # --- bench operations --------------------------------------------------------------------------
    def run_until(self, t_end: float, progress: Callable[[float], None] | None) -> None:
        target = round(t_end / self.period_s)
        runner = self._run_realtime if self.bench.cfg.bus.clock == "realtime" else self._run_lockstep
        runner(target, progress)
        self.bench.n = max(self.bench.n, self.n if self.bench.cfg.bus.clock == "lockstep" else target)
        self._flush()

    def _run_lockstep(self, target: int, progress: Callable[[float], None] | None) -> None:
        chunk = max(1, round(0.5 / self.period_s))
        while self.n < target:
            self.bench.check_alive()
            for _ in range(min(chunk, target - self.n)):
                self._lockstep_period()
            self.bench.n = self.n
            if progress is not None:
                progress(self.n * self.period_s)

    def _run_realtime(self, target: int, progress: Callable[[float], None] | None) -> None:
        from bench.errors import BenchError
        from bench.supervisor_node import REQUEST_TIMEOUT_S

        if self._thread is None:
            self._thread = threading.Thread(target=self._pace, name="dut-time-master", daemon=True)
            self._thread.start()
        budget = (target - self.n) * self.period_s * 2 + REQUEST_TIMEOUT_S
        deadline = time.monotonic() + budget
        while self.n < target:
            self.bench.check_alive()
            if self._thread_error is not None:
                raise BenchError(f"the bench's time master failed: {type(self._thread_error).__name__}: "
                                 f"{self._thread_error}") from self._thread_error
            if time.monotonic() > deadline:
                raise BenchError(f"real time: period {target} not reached within {budget:.1f} s")
            time.sleep(0.01)
            if progress is not None:
                progress(self.n * self.period_s)

    def _pace(self) -> None:
        """Real time: SYNC on absolute wall-clock deadlines; each period's row when the next SYNC is due."""
        assert self._bus is not None
        # (the collector's pauses in this process would be the loop's: off while pacing, see stop)
        self._gc_was_enabled = gc.isenabled()
        gc.disable()
        try:
            # The controller's scheduling (rt.*: SCHED_FIFO, its CPU) for this thread, as the bench's own
            # controller process has it: the time master is the loop here.
            from bench.rt import apply_policy

            policy = apply_policy(self.bench.cfg, "controller")
            if policy is not None:
                self.bench.event(f"real-time scheduling: the time master thread: {policy.note}")
            next_wall = time.monotonic()
            if self._last_cmd_wall is None:
                self._last_cmd_wall = next_wall     # (a DUT that never answers is lost after lost_after_s)
            spin_s = self.bench.cfg.rt.spin_s
            # The periods still open (a late COIL_CMD is still its period's, up to OPEN_PERIODS later):
            # counter -> (n, SYNC wall time, what came); each closes (its row) in order, once answered or old.
            open_periods: dict[int, tuple[int, float, dict[str, Any]]] = {}

            def period(counter: int) -> dict[str, Any] | None:
                entry = open_periods.get(counter)
                return entry[2] if entry is not None else None

            while not self._thread_stop.is_set():
                now = time.monotonic()
                if now < next_wall:
                    wait = next_wall - now - spin_s
                    msg = self._bus.recv(timeout=wait) if wait > 0 else self._bus.recv(timeout=0)
                    if msg is not None:
                        self._take(msg, period)
                    continue
                self._close_realtime_periods(open_periods, now)
                open_periods[self.n % SYNC_MODULO] = (self.n, self._send_sync(), {})
                self.n += 1
                next_wall += self.period_s
                if time.monotonic() > next_wall:        # overran a whole period: skip, do not burst
                    next_wall = time.monotonic() + self.period_s
                if self.n % ROW_FLUSH_PERIODS == 0:
                    self._flush()
        except BaseException as exc:  # reported to the bench by run_until, never silent
            self._thread_error = exc

    def _close_realtime_periods(self, open_periods: dict[int, tuple[int, float, dict[str, Any]]], now: float) -> None:
        """The rows of the oldest open periods that are answered or too old; the DUT's liveness."""
        while open_periods:
            counter = min(open_periods, key=lambda c: open_periods[c][0])
            n, sync_wall, got = open_periods[counter]
            if "cmd" not in got and n > self.n - OPEN_PERIODS:
                break
            del open_periods[counter]
            self._record(n, got, sync_wall, deadline_s=self.period_s)
        if self.lost is None:
            since_cmd = now - (self._last_cmd_wall if self._last_cmd_wall is not None else now)
            age = self._heartbeat_age_s(now)
            if since_cmd > self.dut.lost_after_s or age > self.dut.lost_after_s:
                self._declare_lost(f"no COIL_CMD for {since_cmd:.2f} s, no heartbeat for {age:.2f} s "
                                   f"(dut.lost_after_s = {self.dut.lost_after_s:g} s)")

    def run_without(self, duration_s: float) -> None:
        """The DUT is gone: the plant runs on (the bench keeps sending SYNC), its watchdogs land the tray."""
        self.run_until(self.n * self.period_s + duration_s, None)

    def _flush(self) -> None:
        if self._rows is not None:
            self._rows.flush()
        if self._frames is not None:
            self._frames.flush()

    def stop(self) -> None:
        """End of the run (the bench's STOP went out): the pacing ends, the record closes (once)."""
        if self._thread_stop.is_set():
            return
        self._thread_stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
            if self._gc_was_enabled:
                gc.enable()
        if self._rows is not None:
            self._rows.close()
            self._rows = None
        if self._frames is not None:
            self._frames.close()
            self._frames = None
        if self._bus is not None:
            with contextlib.suppress(Exception):
                self._bus.shutdown()
            self._bus = None
        self.bench.event(f"{self.label}: {self.answered} periods answered in time, {self.missed} without "
                         f"their COIL_CMD ({self.late} COIL_CMD came after their period)"
                         + (f"; {self.lost}" if self.lost else ""))


#: ``dut.kind`` -> who controls the tray (see the module's docstring).
CONTROLLER_HOSTS: Mapping[str, Callable[[HostedBench], ControllerHost]] = MappingProxyType({
    "bench": BenchControllerHost,
    "external": ExternalController,
})


def controller_host(kind: str, bench: HostedBench) -> ControllerHost:
    make = CONTROLLER_HOSTS.get(kind)
    if make is None:
        raise ValueError(f"dut.kind = {kind!r}: expected one of {', '.join(CONTROLLER_HOSTS)}")
    return make(bench)
