"""The controller process: the CAN time master around the pure controller core.

Each control period it sends SYNC, waits for that period's samples (two gap frames and the position) up
to a deadline, marks late or missing ones, runs the core, and sends the coil command. Bench requests
(levitate, land, pose on/off, run-until) arrive as BENCH_CMD frames and take effect between periods;
moves are seen on the bus as DRIVE_CMD frames. It counts deadline misses and measures the loop period
and the sensor-to-command latency (from SYNC, the sampling instant, to the command on the bus).

Lockstep: SYNC goes out as soon as the previous period's command is computed, in the same write as that
command, only while the run-until target is ahead (the period's bookkeeping then overlaps the emulator's
sampling); the deadline is ``bus.step_timeout_s`` (a missing frame there means a dead node, not a slow
one).
Real-time: SYNC is paced on absolute wall-clock deadlines; samples must arrive within 80 % of a period,
else the freshest earlier sample of that node (at most two periods old) stands in and the miss is counted.

Run as ``python -m bench.hosts.controller_process --config RUN/config.json --out RUN`` (the orchestrator does).
"""

from __future__ import annotations

import contextlib
import gc
import json
import sys
import time
from collections import deque
from pathlib import Path

import can

from bench.config import BenchConfig
from bench.framelog import FrameLog
from bench.node_main import node_main
from bench.params import controller_params, plant_params
from bench.records import CONTROLLER_ROW, RowWriter, write_counts, write_cpu_report
from bench.stop_signal import StopFlag
from bench.telemetry import ProcessTelemetry
from controller.node import ControllerNode
from controller.statemachine import State, TransitionError
from controller.tray_controller import ControllerError, TrayController
from drivers.codec import FrameError, TrayCodec
from drivers.frames import (
    SYNC_MODULO,
    BenchCommand,
    BenchRequest,
    CoilCommand,
    ControllerStatus,
    DriveCommand,
    GapSample,
    Heartbeat,
    NodeId,
    NodeState,
    PositionSample,
    Side,
    Sync,
)
from drivers.nodes import counter_age
from drivers.transport import send_all

HEARTBEAT_WALL_S = 0.1
REALTIME_SAMPLE_WINDOW = 0.8
MAX_SAMPLE_AGE = 2
#: The frames of every control period, logged by the controller (DIR/frames.bin), not by the supervisor.
PERIODIC_FRAMES = ("SYNC", "GAP_LEFT", "GAP_RIGHT", "POSITION", "COIL_CMD")


class ControllerLoop:
    """SYNC master and control loop; ``run`` serves until a STOP request or the stop event."""

    def __init__(self, cfg: BenchConfig, bus: can.BusABC, codec: TrayCodec, out_dir: Path | None,
                 telemetry: ProcessTelemetry | None = None) -> None:
        self.cfg = cfg
        self.bus = bus
        self.codec = codec
        self.clock = cfg.bus.clock
        self.period_s = 1.0 / cfg.control.rate_hz
        self.node = ControllerNode(TrayController(controller_params(cfg, plant_params(cfg))))
        self.telemetry = telemetry
        self.out_dir = out_dir
        self.rows = RowWriter(out_dir / "controller.bin", CONTROLLER_ROW,
                              tap=telemetry.rows if telemetry else None) if out_dir is not None else None
        self._last_active: tuple[bool, ...] | None = None
        self._cpu_at_first_period: float | None = None
        self._events = (out_dir / "controller_events.jsonl").open("a", buffering=1) if out_dir is not None else None
        self.event_write_errors = 0
        self.event_write_error: str | None = None
        # The per-period frames it sends and receives go to DIR/frames.bin (the supervisor does not get them
        # from the bus; it merges them into DIR/can.log at the end, see bench/framelog.py).
        self.frames = FrameLog(out_dir / "frames.bin") if out_dir is not None else None
        self._periodic_ids = frozenset(codec.frame_ids[name] for name in PERIODIC_FRAMES)
        self._last_state = State.IDLE
        self.gap_nom_m = plant_params(cfg).gap_nom_m
        self.n = 0                       # absolute index of the next period
        self.target_n = 0                # lockstep: run while n < target_n
        self.deadline_misses = 0
        self.frame_errors = 0
        self.stale_frames = 0
        self._latest: dict[str, GapSample | PositionSample] = {}
        self._requests: deque[BenchRequest] = deque()
        self._drives: deque[DriveCommand] = deque()
        self._last_request_id = 0
        self._last_beat = 0.0
        self._last_sync_wall: float | None = None
        self._sync_sent_wall: float | None = None   # lockstep: period n's SYNC went out with n-1's command
        self._stop_requested = False
        self.request_errors: list[str] = []
        self._masked = 0

    @property
    def now(self) -> float:
        return self.n * self.period_s

    def _send(self, msg: can.Message) -> None:
        """Send a per-period frame (SYNC, command) and log it."""
        msg.timestamp = time.time()
        self.bus.send(msg)
        if self.frames is not None:
            self.frames.add(msg, rx=False)

    def _send_both(self, cmd: can.Message, sync: can.Message) -> None:
        """A period's command and the next period's SYNC in one write (lockstep; see ``period``)."""
        cmd.timestamp = sync.timestamp = time.time()
        send_all(self.bus, (cmd, sync))
        if self.frames is not None:
            self.frames.add(cmd, rx=False)
            self.frames.add(sync, rx=False)

    def _sync(self, counter: int) -> can.Message:
        return self.codec.encode(Sync(counter=counter, period_us=round(self.period_s * 1e6)))

    def _recv(self, timeout: float) -> can.Message | None:
        msg = self.bus.recv(timeout=timeout)
        if msg is not None and self.frames is not None and msg.arbitration_id in self._periodic_ids:
            self.frames.add(msg, rx=True)
        return msg

    # --- between periods -------------------------------------------------------------------------------
    def _dispatch(self, value: object, counter: int, samples: dict[str, object]) -> None:
        if isinstance(value, GapSample | PositionSample):
            key = "pos" if isinstance(value, PositionSample) else ("left" if value.side is Side.LEFT else "right")
            self._latest[key] = value
            if value.counter != counter:
                self.stale_frames += 1
                return
            samples[key] = value
        elif isinstance(value, BenchRequest):
            self._requests.append(value)
        elif isinstance(value, DriveCommand):
            self._drives.append(value)

    def _apply_requests(self) -> None:
        ctrl = self.node.controller
        while self._drives:
            drive = self._drives.popleft()
            start_n = self.n + counter_age(drive.start_counter, self.n % SYNC_MODULO)
            try:
                ctrl.travel(self.now, until_s=start_n * self.period_s + drive.duration_s)
            except TransitionError as exc:
                self.request_errors.append(str(exc))
        while self._requests:
            req = self._requests.popleft()
            self._last_request_id = req.request_id
            try:
                self._apply(req)
            except (TransitionError, ControllerError) as exc:
                self.request_errors.append(f"{req.command.name}: {exc}")
                self.log_event(f"request {req.command.name} refused: {exc}", "request")
            self._send_status()

    def _apply(self, req: BenchRequest) -> None:
        if self.node.apply(req.command, self.now):
            return
        if req.command is BenchCommand.RUN_UNTIL:
            self.target_n = req.argument
        elif req.command is BenchCommand.STOP:
            self._stop_requested = True

    def _send_status(self) -> None:
        ctrl = self.node.controller
        fault = 1 if ctrl.supervisor.fault_reason else 0
        self.bus.send(self.codec.encode(ControllerStatus(
            state=int(ctrl.state), fault_code=fault, counter=self.n % SYNC_MODULO,
            request_id=self._last_request_id, deadline_misses=min(self.deadline_misses, 0xFFFF))))

    def _heartbeat(self, now_wall: float) -> None:
        if now_wall - self._last_beat >= HEARTBEAT_WALL_S:
            self._last_beat = now_wall
            state = NodeState.FAULT if self.node.controller.supervisor.fault_reason else NodeState.OPERATIONAL
            self.bus.send(self.codec.encode(Heartbeat(NodeId.CONTROLLER, state, 0, int(now_wall * 10) & 0xFF)))

    # --- one period --------------------------------------------------------------------------------------
    def period(self, sync_wall: float) -> None:
        """One control period; the CPU it spends is split into decode, control (estimator and control
        law), and encode+send, and recorded with the period's latency.

        Lockstep: while the run-until target is ahead, the command goes out together with the next
        period's SYNC, in one write, before this period's bookkeeping (record, events, requests): the
        emulator, which applies the command only from a later period (``control.delay_samples``) or just
        before it answers that SYNC, then samples while this process records, and the hub and the emulator
        wake once per period for the two frames (the emulator reads them in order, command first)."""
        clock = time.perf_counter
        if self._cpu_at_first_period is None:
            self._cpu_at_first_period = time.process_time()
        counter = self.n % SYNC_MODULO
        c0 = clock()
        if self._sync_sent_wall is not None:
            sync_wall, self._sync_sent_wall = self._sync_sent_wall, None
        else:
            self._send(self._sync(counter))
        send_s = clock() - c0
        if self.clock == "lockstep":
            deadline = time.monotonic() + self.cfg.bus.step_timeout_s
        else:
            deadline = sync_wall + REALTIME_SAMPLE_WINDOW * self.period_s
        samples: dict[str, object] = {}
        decode_s = 0.0
        while len(samples) < 3:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            msg = self._recv(remaining)
            if msg is None:
                continue
            c0 = clock()
            try:
                value = self.codec.decode(msg)
            except FrameError as exc:
                self._frame_error(exc)
                continue
            finally:
                decode_s += clock() - c0
            self._dispatch(value, counter, samples)
        missing = 3 - len(samples)
        if missing:
            self.deadline_misses += 1
            # Late frames (real time, or a delay fault in lockstep): use the freshest earlier sample of
            # that node if it is at most MAX_SAMPLE_AGE periods old (a longer delay, recorded), rather than none.
            for key, value in self._latest.items():
                if key not in samples and 0 < counter_age(counter, value.counter) <= MAX_SAMPLE_AGE:
                    samples[key] = value
        c0 = clock()
        cmd = self.node.step(counter, self.now, samples.get("left"), samples.get("right"),  # type: ignore[arg-type]
                             samples.get("pos"))  # type: ignore[arg-type]
        c1 = clock()
        if self.clock == "lockstep" and self.n + 1 < self.target_n and not self._stop_requested:
            self._send_both(self.codec.encode(cmd), self._sync((self.n + 1) % SYNC_MODULO))
            self._sync_sent_wall = time.monotonic()
        else:
            self._send(self.codec.encode(cmd))
        c2 = clock()
        sent = time.monotonic()
        period = sync_wall - self._last_sync_wall if self._last_sync_wall is not None else float("nan")
        self._last_sync_wall = sync_wall
        self._record(cmd.currents_a, missing, sent - sync_wall, period, (decode_s, c1 - c0, send_s + c2 - c1))
        self._note_state()
        self.n += 1

    def _frame_error(self, exc: FrameError) -> None:
        """An undecodable frame (unknown id, wrong length, value out of range): counted and ignored; the
        first few are named in the events."""
        self.frame_errors += 1
        if self.frame_errors <= 3:
            self.log_event(f"frame ignored: {exc}", "info")

    def _flush(self) -> None:
        if self.rows is not None:
            self.rows.flush()
        if self.frames is not None:
            self.frames.flush()

    def _note_state(self) -> None:
        ctrl = self.node.controller
        state = ctrl.state
        if state != self._last_state:
            self._last_state = state
            reason = ctrl.supervisor.fault_reason if state in (State.FAULT, State.LANDING) else None
            self.log_event(f"state {state.name}" + (f": {reason}" if reason else ""),
                           "fault" if state is State.FAULT or reason else "state")
        if len(ctrl.masked) != self._masked:
            self._masked = len(ctrl.masked)
            self.log_event(f"gap sensors masked as implausible: {sorted(ctrl.masked)}", "fault")

    def log_event(self, label: str, kind: str = "info") -> None:
        if self._events is not None:
            try:
                self._events.write(json.dumps({"t_s": round(self.now, 6), "event": label}) + "\n")
            except OSError as exc:      # a full disk: the event still goes to the plane, the loop goes on
                self.event_write_errors += 1
                if self.event_write_error is None:
                    self.event_write_error = f"controller_events.jsonl: {exc.strerror or exc} (errno {exc.errno})"
        if self.telemetry is not None:
            self.telemetry.event(self.now, kind, label)

    def _note_switching(self, active: tuple[bool, ...]) -> None:
        """Telemetry: an event per magnet that enters or leaves the active set (actuator switching)."""
        last = self._last_active
        self._last_active = active
        if last is None or last == active or self.telemetry is None:
            return
        for k, (was, now) in enumerate(zip(last, active, strict=True)):
            if was != now:
                self.telemetry.event(self.now, "switch", f"{'L' if k < 10 else 'R'}#{k % 10 + 1} "
                                                         f"{'on' if now else 'off'}")

    def _record(self, command_a: tuple[float, ...], missing: int, latency_s: float, period_s: float,
                cpu_s: tuple[float, float, float]) -> None:
        if self.rows is None:
            return
        out = self.node.last_output
        assert out is not None
        v = out.virtual
        self.rows.put((self.n, self.now, int(out.state), out.estimate[0::2], self.gap_nom_m - out.gap_ref_m,
                       out.active, command_a, self.node.last_gaps, (v.force_n, v.pitch_force_n, v.roll_split),
                       missing, latency_s, period_s, cpu_s))     # (CONTROLLER_ROW's fields in order)
        if self.telemetry is not None:
            self._note_switching(tuple(out.active.tolist()))

    # --- the loop --------------------------------------------------------------------------------------
    def poll(self, timeout: float) -> None:
        """Take frames that arrive between periods (requests, moves)."""
        msg = self._recv(timeout)
        while msg is not None:
            try:
                self._dispatch(self.codec.decode(msg), -1, {})
            except FrameError as exc:
                self._frame_error(exc)
            msg = self._recv(0)
        self._apply_requests()

    def run(self, stop: StopFlag) -> None:
        next_wall = time.monotonic()
        spin_s = self.cfg.rt.spin_s
        # (A bench process runs this with automatic garbage collection off, see bench/node_main.py; the
        # loop collects the young generation itself while idle.)
        try:
            while not stop.is_set() and not self._stop_requested:
                self._heartbeat(time.monotonic())
                if self.clock == "lockstep":
                    if self.n < self.target_n:
                        self.period(time.monotonic())
                        if self._sync_sent_wall is None:
                            self.poll(0)
                        else:
                            # (the next period's samples are on their way: its wait takes every frame in
                            # order; requests that came with them are applied here, between periods)
                            self._apply_requests()
                        if self.n == self.target_n:
                            self._flush()
                            self._send_status()
                    else:
                        gc.collect(0)
                        self.poll(0.05)
                    continue
                # Real-time: pacing starts with the first RUN_UNTIL and never pauses (the plant does not);
                # SYNC on absolute deadlines, a short busy-wait tail (rt.spin_s, 0.2 ms) before each.
                if self.target_n == 0:
                    gc.collect(0)
                    self.poll(0.05)
                    next_wall = time.monotonic()
                    continue
                now = time.monotonic()
                if now < next_wall:
                    if next_wall - now > spin_s + 0.1e-3:
                        self.poll(min(0.05, next_wall - now - spin_s))
                    continue
                self.period(next_wall)
                next_wall += self.period_s
                if time.monotonic() > next_wall:      # overran a whole period: skip, do not burst
                    self.deadline_misses += 1
                    next_wall = time.monotonic() + self.period_s
                if self.n == self.target_n or self.n % max(1, round(0.1 / self.period_s)) == 0:
                    self._flush()
                    self._send_status()
                self.poll(0)
        finally:
            # Coils de-energised first: a disabling command for the next period, then the record.
            with contextlib.suppress(Exception):
                self._send(self.codec.encode(CoilCommand(self.n % SYNC_MODULO, (0.0,) * 20, enable=False)))
            if self.node.controller.state is not State.IDLE:
                self.log_event("controller stopped with the tray levitated: coils de-energised")
            if self.rows is not None:
                self.rows.close()
            if self.frames is not None:
                self.frames.close()
            if self._events is not None:
                with contextlib.suppress(OSError):
                    self._events.close()
            if self.telemetry is not None:
                self.telemetry.close()
            write_cpu_report(self.out_dir, "controller", self.n, self._cpu_at_first_period)
            lost = {**(self.rows.report() if self.rows is not None else {}),
                    **(self.frames.report() if self.frames is not None else {}),
                    **({"events_lost": self.event_write_errors, "events_error": self.event_write_error}
                       if self.event_write_error is not None else {})}
            write_counts(self.out_dir, "controller", {
                "frame_errors": self.frame_errors, "stale_frames": self.stale_frames,
                "held_frames": self.node.held_frames, "deadline_misses": self.deadline_misses, **lost})


def main(argv: list[str] | None = None) -> int:
    return node_main(argv, prog="python -m bench.hosts.controller_process", record="controller.bin",
                     telemetry_kind="controller", build=ControllerLoop)

if __name__ == "__main__":
    sys.exit(main())
