"""The plant-emulator process: the physics and the emulated nodes on a CAN bus.

It hosts the gap-sensor, coil-driver, travel-drive and load-actuator nodes and speaks only the wire
protocol (``drivers/tray.dbc``). Lockstep: one period of physics per SYNC, the command computed from
sample n applied over [t_(n+d), t_(n+d+1)]. Real-time: physics follows the wall clock and each command is
applied when it arrives.

Run as ``python -m bench.hosts.plant_process --config RUN/config.json --out RUN`` (the orchestrator does).
"""

from __future__ import annotations

import contextlib
import gc
import math
import sys
import time
from pathlib import Path

import can
import numpy as np

from bench.config import BenchConfig
from bench.node_main import node_main
from bench.params import emulator_params
from bench.records import PLANT_ROW, RowWriter, atomic_write_json, write_counts, write_cpu_report
from bench.stop_signal import StopFlag
from bench.telemetry import ProcessTelemetry
from drivers.codec import FrameError, FrameValueError, TrayCodec
from drivers.frames import (
    SYNC_MODULO,
    CoilCommand,
    CoilStatus,
    DriveCommand,
    FaultInjection,
    Heartbeat,
    LoadCommand,
    NodeId,
    NodeState,
    Sync,
)
from drivers.nodes import counter_age
from drivers.transport import send_all
from plantsim.clock import Overrun, PlantClock
from plantsim.emulator import TrayEmulator, Truth
from plantsim.tray import N_MAGNETS

HEARTBEAT_WALL_S = 0.1
STATUS_PERIOD_S = 0.1
REALTIME_TICK_PERIODS = 1.0   # real time, no frame: the physics catches up at least once a control period
OVERRUN_EVENTS = 20           # overruns named one by one in the events (all are counted)


class EmulatorHost:
    """Receives frames, drives the emulator, sends samples, heartbeats and coil status."""

    def __init__(self, cfg: BenchConfig, bus: can.BusABC, codec: TrayCodec, out_dir: Path | None,
                 clock: str, telemetry: ProcessTelemetry | None = None) -> None:
        if clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock {clock!r}: expected 'lockstep' or 'realtime'")
        self.cfg = cfg
        self.bus = bus
        self.codec = codec
        self.clock = clock
        self.emulator = TrayEmulator(emulator_params(cfg))
        self.period_s = 1.0 / cfg.control.rate_hz
        self.telemetry = telemetry
        self.out_dir = out_dir
        self.rows = RowWriter(out_dir / "plant.bin", PLANT_ROW, tap=telemetry.rows if telemetry else None) \
            if out_dir is not None else None
        self._sample_gaps = np.full(N_MAGNETS, np.nan)    # the last SYNC's samples, as sent
        self._sample_x = math.nan
        self._cpu_at_first_sync: float | None = None
        self.n = 0                      # absolute period index of the last SYNC
        self._awaiting_command = False
        self._last_beat = 0.0
        self._next_status_s = 0.0
        self.plant_clock = PlantClock(self.period_s, cfg.rt.overrun_periods * self.period_s, cfg.rt.emulator_overrun)
        self.frame_errors = 0
        self.silenced_rx = 0
        self._out_of_range_logged = False
        self.stopped = False
        self._dirty = False

    # --- frame handling --------------------------------------------------------------------------------
    def handle(self, msg: can.Message) -> None:
        try:
            value = self.codec.decode(msg)
        except FrameError as exc:
            self.frame_errors += 1     # counted and ignored; the first few are named in the events
            if self.frame_errors <= 3:
                self._event("info", f"frame ignored: {exc}")
            return
        if not self.emulator.hears() and not isinstance(value, Sync | FaultInjection):
            self.silenced_rx += 1      # bus-silent fault: the nodes hear nothing (SYNC still clocks the physics)
            return
        if isinstance(value, Sync):
            self._on_sync(value)
        elif isinstance(value, CoilCommand):
            self._on_command(value)
        elif isinstance(value, DriveCommand):
            start_n = self._unwrap(value.start_counter)
            self.emulator.on_drive_command(value, start_n * self.period_s)
            self._event("command", f"drive: move {value.distance_m:+.3f} m in {value.duration_s:.2f} s "
                                   f"from {start_n * self.period_s:.3f} s")
        elif isinstance(value, FaultInjection):
            try:
                self.emulator.on_fault(value)
            except ValueError as exc:
                self.frame_errors += 1
                self._event("fault", f"fault injection refused: {exc}")
            else:
                self._event("fault", f"injected {value.kind.name} on channel {value.channel}")
        elif isinstance(value, LoadCommand):
            self.emulator.on_load_command(value)
            self._event("command", f"load actuator: {value.mass_kg:.2f} kg at ({value.x_m:+.3f}, "
                                   f"{value.y_m:+.3f}) m")

    def _event(self, kind: str, text: str) -> None:
        if self.telemetry is not None:
            self.telemetry.event(self.emulator.t, kind, text)

    def _on_sync(self, sync: Sync) -> None:
        if self._cpu_at_first_sync is None:
            self._cpu_at_first_sync = time.process_time()
        emu = self.emulator
        if self.clock == "realtime":
            if not self.plant_clock.started:
                self.plant_clock.start(time.monotonic(), emu.t)
            self._advance_realtime()
        if self._awaiting_command:
            # The previous period's command never came (its sender is gone): the drivers hold their
            # set-points (their watchdogs ramp them down) and the period runs without it.
            self._record(emu.advance_period())
            self._awaiting_command = False
        self.n = self._unwrap(sync.counter)
        left, right, pos = emu.on_sync(sync.counter)
        frames = []
        if emu.faults.active:      # the fault-insertion unit on the nodes' transmit path (FaultKind)
            outgoing = list(emu.transmit(self.n, left, right, pos))
        else:
            outgoing = [(sample, False) for sample in (left, right, pos)]
        for sample, corrupt in outgoing:
            try:
                msg = self.codec.encode(sample)
            except FrameValueError as exc:
                # A reading no frame can carry (the tray against the magnet faces: a negative gap) is not
                # sent; the controller sees the sample missing, as from a sensor out of range.
                self.frame_errors += 1
                self._event("fault", f"sample not sent: {exc}")
                if not self._out_of_range_logged:
                    self._out_of_range_logged = True
                    with contextlib.suppress(OSError):     # (its log on a full disk: the loop goes on)
                        print(f"plant emulator at t={self.emulator.t:.4f} s: sample not sent (and later ones "
                              f"like it): {exc}", flush=True)
                continue
            if corrupt:            # a wrong length: the receiver's decode must refuse it
                msg.data = msg.data[:24] if msg.dlc > 8 else msg.data[:-1]
                msg.dlc = len(msg.data)
            frames.append(msg)
        send_all(self.bus, frames)   # one write
        if self.rows is not None:
            self._sample_gaps[:] = [math.nan if g is None else g for g in left.gaps_m + right.gaps_m]
            self._sample_x = pos.x_m if pos.valid else math.nan
        if self.clock == "realtime":
            self._record(emu.truth())
        elif self.cfg.control.delay_samples >= 1:
            # The due command (from an earlier period) was sent before this SYNC by the same
            # controller, so it is here now, or it is not coming: advance either way.
            self._record(emu.advance_period())
        else:
            self._awaiting_command = True
            self._advance_if_ready()
        if emu.t >= self._next_status_s and emu.hears():
            self._next_status_s = emu.t + STATUS_PERIOD_S
            measured = emu.state.currents
            for coil in emu.coils:
                status: CoilStatus = coil.status(measured[coil.channels])
                self.bus.send(self.codec.encode(status))

    def _on_command(self, cmd: CoilCommand) -> None:
        if self.clock == "lockstep":
            self.emulator.queue_command(cmd)
            self._advance_if_ready()
        else:
            if self.plant_clock.started:
                self._advance_realtime()
            self.emulator.apply_now(cmd)

    def _advance_realtime(self) -> None:
        """Real time: the physics up to the plant time now (an overrun of the emulator itself: see
        plantsim/clock.py and ``rt.emulator_overrun``)."""
        t, overrun = self.plant_clock.plant_time(time.monotonic())
        if overrun is not None:
            self._on_overrun(overrun)
        self.emulator.advance_to(t)

    def _on_overrun(self, overrun: Overrun) -> None:
        n = self.plant_clock.overruns
        if n <= OVERRUN_EVENTS:
            what = (f"plant time paused {overrun.paused_s * 1e3:.1f} ms" if overrun.paused_s
                    else "the physics ran on through it with the held set-points")
            self._event("rt", f"emulator overrun: not scheduled for {overrun.gap_s * 1e3:.1f} ms before plant "
                              f"t={overrun.t_s:.3f} s; {what}" + (" (later overruns are counted only)"
                                                                  if n == OVERRUN_EVENTS else ""))

    def _unwrap(self, counter: int) -> int:
        """Absolute period index of a 16-bit SYNC counter, relative to the last one seen."""
        return self.n + counter_age(counter, self.n % SYNC_MODULO)

    def _advance_if_ready(self) -> None:
        if self._awaiting_command and self.emulator.command_ready():
            self._record(self.emulator.advance_period())
            self._awaiting_command = False

    def _record(self, truth: Truth) -> None:
        if self.rows is None:
            return
        self.rows.put((self.n, truth.t, truth.x_cg, truth.pose, truth.gap, truth.currents, truth.setpoints,
                       truth.forces, self._sample_gaps, self._sample_x))     # (PLANT_ROW's fields in order)

    def heartbeats(self, now_wall: float) -> None:
        if now_wall - self._last_beat < HEARTBEAT_WALL_S or not self.emulator.hears():
            return
        self._last_beat = now_wall
        emu = self.emulator
        states = [(NodeId.GAP_LEFT, emu.gap_nodes[0].state, 0), (NodeId.GAP_RIGHT, emu.gap_nodes[1].state, 0),
                  (NodeId.COIL_LEFT, emu.coils[0].state, int(emu.coils[0].fault)),
                  (NodeId.COIL_RIGHT, emu.coils[1].state, int(emu.coils[1].fault)),
                  (NodeId.TRAVEL_DRIVE, emu.drive.state, 0), (NodeId.LOAD_ACTUATOR, NodeState.OPERATIONAL, 0)]
        seq = int(now_wall * 10) & 0xFF
        for node, state, fault in states:
            self.bus.send(self.codec.encode(Heartbeat(node, state, fault, seq)))

    def run(self, stop: StopFlag) -> None:
        """Serve until ``stop`` is set; flushes the record on the way out. (A bench process runs this with
        automatic garbage collection off, see bench/node_main.py; the young generation is collected when
        idle.)"""
        try:
            while not stop.is_set():
                # Idle (no frame for 2 ms after some): flush, so a reader sees every period so far.
                # Real-time: the physics follows the wall clock even when no frame comes (a dead
                # controller leaves the coil drivers' watchdogs to land the tray).
                # (A SYNC or a command brings the physics up to date itself, at its arrival; waking more
                # often than that only costs CPU in the period the controller needs it most.)
                realtime_running = self.clock == "realtime" and self.plant_clock.started
                msg = self.bus.recv(timeout=REALTIME_TICK_PERIODS * self.period_s if realtime_running
                                    else (0.002 if self._dirty else 0.05))
                if realtime_running and msg is None:
                    self._advance_realtime()
                if msg is not None:
                    self.handle(msg)
                    self._dirty = True
                elif self._dirty and self.rows is not None:
                    self.rows.flush()
                    self._dirty = False
                    gc.collect(0)
                self.heartbeats(time.monotonic())
        finally:
            if self.rows is not None:
                self.rows.close()
            if self.telemetry is not None:
                self.telemetry.close()
            write_cpu_report(self.out_dir, "plant", self.n, self._cpu_at_first_sync)
            write_counts(self.out_dir, "plant", {"frame_errors": self.frame_errors, "silenced_rx": self.silenced_rx,
                                                 **self.emulator.faults.counts(),
                                                 **(self.rows.report() if self.rows is not None else {})})
            if self.clock == "realtime" and self.out_dir is not None:
                with contextlib.suppress(OSError):
                    atomic_write_json(self.out_dir / "plant_overruns.json", self.plant_clock.report(), indent=None)


def main(argv: list[str] | None = None) -> int:
    return node_main(argv, prog="python -m bench.hosts.plant_process", record="plant.bin", telemetry_kind="plant",
                     build=lambda cfg, bus, codec, out, tel: EmulatorHost(cfg, bus, codec, out, cfg.bus.clock, tel))

if __name__ == "__main__":
    sys.exit(main())
