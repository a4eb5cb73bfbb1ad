"""The EMS rig over CAN (level ``sil``, lockstep or real time as ``bus.clock`` says): the emulator host, the
controller loop, and the session that starts them, runs one scenario and collects the trace.

* :class:`EmsPlantHost` hosts the sensor and driver nodes around :class:`~plantsim.ems_emulator.EmsEmulator`
  and speaks only ``drivers/ems.dbc``: a SYNC makes it sample and send EMS_SAMPLE; the voltage command
  computed from sample n acts over [t_(n+d), t_(n+d+1)], as in the model-in-the-loop bench.
* :class:`EmsControllerLoop` is the CAN time master around the pure controller core: per period it sends
  SYNC, waits for that period's sample (``bus.step_timeout_s``), steps the core, sends EMS_VOLTAGE_CMD. It
  runs while the supervisor's RUN_UNTIL target is ahead and reports the periods done in its status frame.
* :class:`EmsCanSession` (context manager) runs both as separate processes over the embedded hub
  (``bus.interface = "remote"``, one hub per session unless a hub URL is passed in) or as threads over
  the in-process ``virtual`` bus, logs every frame to ``DIR/can.log`` and merges the per-period rows the two
  wrote (``DIR/ems_plant.bin``, ``DIR/ems_controller.bin``: :data:`bench.ems_records.EMS_PLANT_ROW`,
  ``EMS_CONTROLLER_ROW``) into an :class:`~bench.ems_records.EmsTrace`. The rows stay until the run's end,
  when the run's ``trace.parquet`` takes them (:func:`bench.ems_records.finalize_ems_records`).

With ``telemetry.enabled`` the session is the hub of its own Zenoh plane (``bench.telemetry``), as the tray's
orchestrator is: both nodes publish their rows as the EMS batch topics (``plant/magnet``,
``controller/magnet``, ``controller/loop``; ``bench.telemetry_schema.EMS_BATCH_TOPICS``) with an end of
stream, and with ``telemetry.record`` the recorder process (:class:`bench.recording.Recording`, the EMS
rig's layout ``bench.recorder.EMS_LAYOUT``) writes ``DIR/telemetry.rrd`` and ``DIR/recording.json``.

Process entry: ``python -m bench.ems_can {plant,controller} --spec DIR/session.json --out DIR``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import queue
import sys
import threading
import time
import uuid
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path
from types import TracebackType
from typing import Any

import can
import numpy as np

from bench.config import BenchConfig, config_to_dict, load_config
from bench.ems_bench import ems_controller_params, ems_emulator_params
from bench.ems_records import EMS_CONTROLLER_ROW, EMS_PLANT_ROW, JOURNALS, EmsTrace, merge_ems_rows
from bench.errors import BenchError, BenchProcessError, BenchStartError
from bench.framelog import BLF_NAME, CANDUMP_NAME, finish_bus_log
from bench.params import bus_config, hub_server
from bench.processes import ProcessSet
from bench.recording import Recording
from bench.records import RowWriter, atomic_write_json, describe_write_error, read_rows
from bench.rt import apply_policy
from bench.startup import add_hosted_hub, add_wait_go, go_or_quit, hosted_hub_of
from bench.stop_signal import StopFlag, StopSignal, stop_on
from bench.telemetry import (
    ProcessTelemetry,
    Telemetry,
    TelemetryError,
    endpoint,
    open_bench_plane,
)
from bench.telemetry_schema import ems_controller_batches, ems_plant_batches
from bench.telemetry_schema import event as telemetry_event
from controller.ems import DesignKind, EmsController
from controller.ems_node import EmsControllerNode
from drivers.codec import FrameError
from drivers.ems_codec import (
    EmsBenchCommand,
    EmsBenchRequest,
    EmsCodec,
    EmsNode,
    EmsSample,
    EmsStatus,
    VoltageCommand,
)
from drivers.frames import SYNC_MODULO, NodeState, Sync
from drivers.hosted_hub import HostedHub
from drivers.hub import CanHub, python_argv
from drivers.nodes import counter_age
from drivers.transport import BusConfig, open_bus
from plantsim.clock import PlantClock
from plantsim.ems import EmsScenario
from plantsim.ems_emulator import EmsEmulator, EmsTruth

STATUS_WALL_S = 0.1
START_TIMEOUT_S = 60.0             # a cold start compiles numba kernels; a loaded machine is slow
MIN_SPEED = 0.02          # x real time below which a run is declared stuck
REALTIME_SAMPLE_WINDOW = 0.8      # real time: the part of a period the controller waits for its sample
REALTIME_TICK_PERIODS = 1.0       # real time, no frame: the emulator's physics catches up once a period
OVERRUN_EVENTS = 20               # emulator overruns named one by one in its log (all are counted)

PUBLISHERS = {"plant": "ems-plant", "controller": "ems-controller"}   # telemetry node -> its process


class EmsPlantHost:
    """Receives SYNC and voltage commands, drives the emulator, sends samples and node status."""

    def __init__(self, cfg: BenchConfig, scenario: EmsScenario, bus: can.BusABC, codec: EmsCodec,
                 out_dir: Path | None, telemetry: ProcessTelemetry | None = None) -> None:
        self.cfg = cfg
        self.bus = bus
        self.codec = codec
        self.emulator = EmsEmulator(ems_emulator_params(cfg, scenario))
        self.out_dir = out_dir
        self.telemetry = telemetry        # (publishes every flushed block of rows; closed when the host stops)
        self.rows = RowWriter(out_dir / JOURNALS[0], EMS_PLANT_ROW, tap=telemetry.rows if telemetry else None
                              ) if out_dir is not None else None
        self._awaiting = False
        self._last_status = -1e9
        self.frame_errors = 0
        self.clock = cfg.bus.clock
        self.period_s = 1.0 / cfg.control.rate_hz
        # (real time: the physics follows this clock, plantsim/clock.py; the SYNC index unwrapped)
        self.plant_clock = PlantClock(self.period_s, cfg.rt.overrun_periods * self.period_s, cfg.rt.emulator_overrun)
        self._sync_n = -1

    def handle(self, msg: can.Message) -> None:
        try:
            value = self.codec.decode(msg)
        except FrameError:
            self.frame_errors += 1
            return
        emu = self.emulator
        if self.clock == "realtime":
            self._handle_realtime(value)
        elif isinstance(value, Sync):
            if self._awaiting:            # the previous period's command never came: run without it
                self._record(emu.advance_period())
                self._awaiting = False
            self.bus.send(self.codec.encode(emu.on_sync(value.counter)))
            if self.cfg.control.delay_samples >= 1:
                self._record(emu.advance_period())   # its command was sent before this SYNC, or never
            else:
                self._awaiting = True
        elif isinstance(value, VoltageCommand):
            emu.queue_command(value)
            if self._awaiting and emu.command_ready():
                self._record(emu.advance_period())
                self._awaiting = False

    def _handle_realtime(self, value: object) -> None:
        """Real time: a SYNC brings the physics up to now, samples and answers (then the row: the truth at
        the sample); a command acts from its arrival. The plant clock starts at the first SYNC."""
        emu = self.emulator
        if isinstance(value, Sync):
            if not self.plant_clock.started:
                self.plant_clock.start(time.monotonic(), emu.t)
            self._advance_realtime()
            truth = emu.truth()
            self.bus.send(self.codec.encode(emu.on_sync_realtime(value.counter)))
            self._sync_n += 1 if self._sync_n < 0 else counter_age(value.counter, self._sync_n % SYNC_MODULO)
            self._record(truth, self._sync_n)
        elif isinstance(value, VoltageCommand):
            if self.plant_clock.started:
                self._advance_realtime()
            emu.apply_now(value)

    def _advance_realtime(self) -> None:
        t, overrun = self.plant_clock.plant_time(time.monotonic())
        if overrun is not None and self.plant_clock.overruns <= OVERRUN_EVENTS:
            print(f"ems plant emulator: overrun, not scheduled for {overrun.gap_s * 1e3:.1f} ms before plant "
                  f"t={overrun.t_s:.3f} s" + (" (later ones are counted only)"
                                               if self.plant_clock.overruns == OVERRUN_EVENTS else ""), flush=True)
        self.emulator.advance_to(t)

    def _record(self, truth: EmsTruth, n: int | None = None) -> None:
        if self.rows is None:
            return
        self.rows.put((self.emulator.n - 1 if n is None else n, truth.t, truth.gap_m, truth.vel_m_s, truth.flux_wb,
                       truth.current_a, truth.force_n, truth.voltage_v, truth.mass_kg, truth.rail_m))
        # (EMS_PLANT_ROW's fields in order)

    def status(self, now_wall: float) -> None:
        if now_wall - self._last_status < STATUS_WALL_S:
            return
        self._last_status = now_wall
        seq, n = int(now_wall * 10), self.emulator.n
        self.bus.send(self.codec.encode(EmsStatus(EmsNode.SENSOR, NodeState.OPERATIONAL, 0, seq, n)))
        self.bus.send(self.codec.encode(EmsStatus(EmsNode.DRIVER, NodeState.OPERATIONAL,
                                                  int(self.emulator.fault_bits), seq, n)))

    def run(self, stop: StopFlag) -> None:
        try:
            while not stop.is_set():
                realtime_running = self.clock == "realtime" and self.plant_clock.started
                msg = self.bus.recv(timeout=REALTIME_TICK_PERIODS * self.period_s if realtime_running else 0.02)
                if msg is not None:
                    self.handle(msg)
                else:
                    if realtime_running:      # (no frame: the physics goes on, as a real magnet's would)
                        self._advance_realtime()
                    if self.rows is not None:
                        self.rows.flush()
                self.status(time.monotonic())
        finally:
            if self.clock == "realtime" and self.out_dir is not None:
                with contextlib.suppress(OSError):
                    atomic_write_json(self.out_dir / "plant_overruns.json", self.plant_clock.report(), indent=None)
            if self.rows is not None:
                self.rows.close()
            if self.telemetry is not None:
                self.telemetry.close()      # (its end of stream, after the last rows)


class EmsControllerLoop:
    """SYNC master and control loop; ``run`` serves until STOP or the stop event."""

    def __init__(self, cfg: BenchConfig, design: DesignKind, bus: can.BusABC, codec: EmsCodec,
                 out_dir: Path | None, telemetry: ProcessTelemetry | None = None) -> None:
        self.cfg = cfg
        self.bus = bus
        self.codec = codec
        self.period_s = 1.0 / cfg.control.rate_hz
        self.node = EmsControllerNode(EmsController(ems_controller_params(cfg, design)))
        self.telemetry = telemetry        # (publishes every flushed block of rows; closed when the loop stops)
        self.rows = RowWriter(out_dir / JOURNALS[1], EMS_CONTROLLER_ROW,
                              tap=telemetry.rows if telemetry else None) if out_dir is not None else None
        self._last_sync_wall = float("nan")
        self.n = 0
        self.target_n = 0
        self.deadline_misses = 0
        self.frame_errors = 0
        self._stop_requested = False
        self._last_status = -1e9

    def _take(self, value: object) -> EmsSample | None:
        if isinstance(value, EmsBenchRequest):
            if value.command is EmsBenchCommand.RUN_UNTIL:
                self.target_n = value.argument
            elif value.command is EmsBenchCommand.STOP:
                self._stop_requested = True
        elif isinstance(value, EmsSample):
            return value
        return None

    def period(self, sync_wall: float | None = None) -> None:
        """One period: SYNC (at ``sync_wall``, the period's deadline in real time; now in lockstep), the
        period's sample (lockstep: waited for up to ``bus.step_timeout_s``; real time: until
        ``REALTIME_SAMPLE_WINDOW`` of the period, then the period runs without it), the command."""
        counter = self.n % SYNC_MODULO
        if sync_wall is None:
            sync_wall = time.monotonic()
            deadline = sync_wall + self.cfg.bus.step_timeout_s
        else:
            deadline = sync_wall + REALTIME_SAMPLE_WINDOW * self.period_s
        self.bus.send(self.codec.encode(Sync(counter=counter, period_us=round(self.period_s * 1e6))))
        sample: EmsSample | None = None
        while sample is None:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.deadline_misses += 1
                break
            msg = self.bus.recv(timeout=remaining)
            if msg is None:
                continue
            try:
                got = self._take(self.codec.decode(msg))
            except FrameError:
                self.frame_errors += 1
                continue
            if got is not None and got.counter == counter:
                sample = got
        cmd = self.node.step(counter, sample)
        self.bus.send(self.codec.encode(cmd))
        self._record(cmd, time.monotonic() - sync_wall, sync_wall - self._last_sync_wall)
        self._last_sync_wall = sync_wall
        self.n += 1

    def _record(self, cmd: VoltageCommand, latency_s: float, period_s: float) -> None:
        if self.rows is None:
            return
        out, s = self.node.last_output, self.node.last_sample
        assert out is not None
        self.rows.put((self.n, self.n * self.period_s, s.gap_m if s is not None else np.nan,
                       s.current_a if s is not None else np.nan, cmd.voltage_v, out.u, out.y3_m_s2, out.y2_m_s,
                       out.integral_m_s, 0.0 if s is not None else 1.0, latency_s, period_s))
        # (EMS_CONTROLLER_ROW's fields in order)

    def send_status(self) -> None:
        self.bus.send(self.codec.encode(EmsStatus(EmsNode.CONTROLLER, NodeState.OPERATIONAL, 0,
                                                  int(time.monotonic() * 10), self.n)))

    def run(self, stop: StopFlag) -> None:
        """Serve until STOP or ``stop``: lockstep, a period as soon as the last one is done while the
        RUN_UNTIL target is ahead; real time, SYNC on absolute deadlines from the first RUN_UNTIL (a
        period overrun by a whole one is skipped and counted, not caught up in a burst)."""
        realtime = self.cfg.bus.clock == "realtime"
        next_wall: float | None = None
        try:
            while not stop.is_set() and not self._stop_requested:
                now = time.monotonic()
                if now - self._last_status >= STATUS_WALL_S:
                    self._last_status = now
                    self.send_status()
                timeout = 0.05
                if self.n < self.target_n and realtime:
                    next_wall = now if next_wall is None else next_wall
                    if now >= next_wall:
                        self.period(next_wall)
                        next_wall += self.period_s
                        if time.monotonic() > next_wall:      # overran a whole period: skip, do not burst
                            self.deadline_misses += 1
                            next_wall = time.monotonic() + self.period_s
                        if self.n == self.target_n:
                            if self.rows is not None:
                                self.rows.flush()
                            self.send_status()
                    timeout = max(0.0, next_wall - time.monotonic())
                elif self.n < self.target_n:
                    self.period()
                    if self.n == self.target_n:
                        if self.rows is not None:
                            self.rows.flush()
                        self.send_status()
                    timeout = 0.0
                msg = self.bus.recv(timeout=timeout)
                while msg is not None:
                    with contextlib.suppress(FrameError):
                        self._take(self.codec.decode(msg))
                    msg = self.bus.recv(timeout=0)
        finally:
            with contextlib.suppress(Exception):   # output off on the way out
                self.bus.send(self.codec.encode(VoltageCommand(self.n % SYNC_MODULO, 0.0, enable=False)))
            if self.rows is not None:
                self.rows.close()
            if self.telemetry is not None:
                self.telemetry.close()      # (its end of stream, after the last rows)


class EmsCanSession:
    """One scenario with one design on the CAN bench. Use as a context manager, then ``run()``."""

    def __init__(self, cfg: BenchConfig, design: DesignKind, scenario: EmsScenario, out_dir: Path,
                 hub: CanHub | None = None, label: str = "") -> None:
        if cfg.bus.interface not in ("remote", "virtual"):
            raise BenchError(f"the EMS rig's CAN bench runs over 'remote' (hub) or 'virtual', not "
                             f"{cfg.bus.interface!r}")
        self.cfg, self.design, self.scenario, self.out_dir = cfg, design, scenario, out_dir
        self.label = label or f"{design}/{out_dir.name}"     # (the run's case: design/tag, in session.json)
        self.codec = EmsCodec()
        self.period_s = 1.0 / cfg.control.rate_hz
        self._shared_hub = hub            # (a hub of the caller's, shared by its sessions; not stopped here)
        self._stop_threads = threading.Event()
        self._local_buses: list[can.BusABC] = []
        self._bus: can.BusABC | None = None
        self._logger: can.Listener | None = None
        self._reader: threading.Thread | None = None
        self._reader_stop = threading.Event()
        self._seen: set[EmsNode] = set()
        self._periods: queue.Queue[int] = queue.Queue()
        self._done = 0                    # periods the controller reported done
        self.latency_s: np.ndarray = np.zeros(0)
        self.controller_rows: np.ndarray = np.zeros(0, dtype=EMS_CONTROLLER_ROW)   # (after run)
        self.telemetry: Telemetry | None = None      # the session's plane (telemetry.enabled)
        self.write_errors: list[str] = []
        self.events: list[tuple[float, str]] = []    # the session's own (process deaths), bench time [s]
        self.procs = ProcessSet(out_dir, lambda: self._done * self.period_s, self._event)
        self.recording = Recording(out_dir, self.procs, self.write_errors, processes=PUBLISHERS,
                                   rows=((JOURNALS[0], EMS_PLANT_ROW), (JOURNALS[1], EMS_CONTROLLER_ROW)))

    def __enter__(self) -> EmsCanSession:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    def start(self) -> None:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        tc = self.cfg.telemetry
        config_path = self.out_dir / "config.json"
        if tc.enabled and tc.record:
            self.recording.spawn(config_path)    # (it imports Rerun while the rest comes up)
        channel, token_file = self.cfg.bus.channel, self.cfg.bus.hub_token_file
        hosted: HostedHub | None = None
        if self.cfg.bus.interface == "remote" and not channel:
            hub = self._shared_hub
            if hub is None and hub_server(self.cfg) == "hosted":
                hosted = HostedHub("ems-plant")     # (the emulator hosts it, as the tray's does)
                channel, token_file = hosted.url, hosted.token_file
            else:
                if hub is None:
                    hub = self.procs.start_hub(self.out_dir / "hub.log", hub_server(self.cfg))
                channel, token_file = hub.url, hub.token_file
        elif self.cfg.bus.interface == "virtual":
            channel = channel or f"maglev-ems-{uuid.uuid4().hex[:12]}"
        self.cfg = replace(self.cfg, bus=replace(self.cfg.bus, channel=channel, hub_token_file=token_file))
        if tc.enabled:
            self._start_telemetry()
        spec = self.out_dir / "session.json"
        atomic_write_json(spec, {"config": config_to_dict(self.cfg), "design": self.design, "label": self.label,
                                 "scenario": asdict(self.scenario)})
        atomic_write_json(config_path, config_to_dict(self.cfg))    # (what the recorder reads)
        if self.cfg.bus.interface != "virtual":
            py = python_argv("-m", "bench.ems_can")
            for role in ("plant", "controller"):
                self.procs.children.append(self.procs.spawn(
                    f"ems-{role}", [*py, role, "--spec", str(spec), "--out", str(self.out_dir)],
                    self.out_dir / f"ems_{role}.log", hosted_hub=hosted if role == "plant" else None))
        if hosted is not None:
            self.procs.wait_hosted_hub(START_TIMEOUT_S, self.check_alive)
        self._bus = open_bus(self._bus_config())
        self._logger = can.Logger(str(self.out_dir / CANDUMP_NAME))
        self._reader = threading.Thread(target=self._read, name="ems-supervisor", daemon=True)
        self._reader.start()
        if self.procs.recorder is not None:
            assert self.telemetry is not None
            self.recording.wait_up(self.telemetry)   # (before the first period: every row is recorded)
        if self.cfg.bus.interface == "virtual":
            self._start_threads()
        else:
            self.procs.go()
        self.procs.start_watch(lambda: None)
        deadline = time.monotonic() + START_TIMEOUT_S
        while not {EmsNode.CONTROLLER, EmsNode.SENSOR, EmsNode.DRIVER} <= self._seen:
            self.check_alive()
            if time.monotonic() > deadline:
                raise BenchStartError(f"no status within {START_TIMEOUT_S} s from the EMS nodes "
                                      f"(seen: {sorted(n.name for n in self._seen)})")
            time.sleep(0.01)
        if self.telemetry is not None:
            try:
                self.telemetry.wait_alive(set(PUBLISHERS), START_TIMEOUT_S)
            except TelemetryError as exc:
                raise BenchStartError(str(exc)) from None
            with contextlib.suppress(Exception):
                self.telemetry.put_json("bench/events", telemetry_event(
                    0.0, "bench", "info", f"EMS session {self.out_dir.name}: design {self.design}"))

    def _start_telemetry(self) -> None:
        """The session's plane: it listens on a free port (or the configured one), the nodes are its clients;
        ``DIR/telemetry.json`` says where."""
        tc = self.cfg.telemetry
        tc, self.telemetry = open_bench_plane(tc)
        self.cfg = replace(self.cfg, telemetry=tc)
        port = tc.listen_port
        atomic_write_json(self.out_dir / "telemetry.json", {
            "endpoint": endpoint(tc.listen_host, port), "bench_id": tc.bench_id,
            "keys": f"maglev/{tc.bench_id}/<node>/<topic>", "recording": "telemetry.rrd" if tc.record else None})

    def _bus_config(self) -> BusConfig:
        return bus_config(self.cfg)

    def _start_threads(self) -> None:
        """``bus.interface = "virtual"``: the plant and the controller as threads of this process (their
        failures kept by the process set, raised by :meth:`check_alive`)."""
        plant_bus, ctrl_bus = open_bus(self._bus_config()), open_bus(self._bus_config())
        self._local_buses += [plant_bus, ctrl_bus]
        host = EmsPlantHost(self.cfg, self.scenario, plant_bus, EmsCodec(), self.out_dir,
                            process_telemetry(self.cfg, "plant"))
        loop = EmsControllerLoop(self.cfg, self.design, ctrl_bus, EmsCodec(), self.out_dir,
                                 process_telemetry(self.cfg, "controller"))
        self.procs.start_thread("ems-plant", lambda: host.run(self._stop_threads))
        self.procs.start_thread("ems-controller", lambda: loop.run(self._stop_threads))

    def check_alive(self) -> None:
        """BenchProcessError for the first death of a node's process or the hub (the watch's, every 20 ms;
        not the recorder's: its death loses only the recording, recording.json says so) or a failed thread."""
        self.procs.check()
        if self.procs.thread_errors:
            exc = self.procs.thread_errors[0]
            raise BenchProcessError(f"an EMS bench thread failed: {type(exc).__name__}: {exc}") from exc

    def _event(self, label: str, t: float | None = None, kind: str = "info") -> None:
        """A session event (the process set's deaths): kept, and on the plane when telemetry is on."""
        t_s = round(self._done * self.period_s if t is None else t, 6)
        self.events.append((t_s, label))
        if self.telemetry is not None:
            with contextlib.suppress(Exception):
                self.telemetry.put_json("bench/events", telemetry_event(t_s, "bench", kind, label))

    def _read(self) -> None:
        assert self._bus is not None and self._logger is not None
        while not self._reader_stop.is_set():
            try:
                msg = self._bus.recv(timeout=0.05)
            except Exception:
                return
            if msg is None:
                continue
            msg.channel = None      # (the log's one channel: a virtual bus's name is no BLF channel number)
            self._logger.on_message_received(msg)
            if msg.arbitration_id < 0x700:
                continue
            try:
                value = self.codec.decode(msg)
            except FrameError:
                continue
            if isinstance(value, EmsStatus):
                self._seen.add(value.node)
                if value.node is EmsNode.CONTROLLER:
                    self._done = max(self._done, value.periods)
                    self._periods.put(value.periods)

    def run(self) -> EmsTrace:
        """Run the whole scenario in lockstep and return the merged trace."""
        assert self._bus is not None
        n_end = round(self.scenario.duration_s / self.period_s)
        self._bus.send(self.codec.encode(EmsBenchRequest(EmsBenchCommand.RUN_UNTIL, n_end)))
        t0 = time.monotonic()
        budget = 5.0 + self.scenario.duration_s / MIN_SPEED
        done = 0
        while done < n_end:
            self.check_alive()
            if time.monotonic() - t0 > budget:
                raise BenchError(f"EMS run stuck at period {done} of {n_end} after {budget:.0f} s")
            with contextlib.suppress(queue.Empty):
                done = max(done, self._periods.get(timeout=0.05))
        self._shutdown_nodes()
        self._finish_telemetry()
        plant = read_rows(self.out_dir / JOURNALS[0], EMS_PLANT_ROW)
        ctrl = read_rows(self.out_dir / JOURNALS[1], EMS_CONTROLLER_ROW)
        self.controller_rows = np.array(ctrl)
        self.latency_s = np.array(ctrl["latency_s"])
        return merge_ems_rows(plant, ctrl)[0]

    def _shutdown_nodes(self) -> None:
        """STOP to the controller (output off), then the plant; their rows are complete once they exit."""
        self.procs.stop_watch()     # (from here on the processes end on purpose)
        if self._bus is not None and (self.procs.children or self.procs.threads):
            with contextlib.suppress(Exception):
                self._bus.send(self.codec.encode(EmsBenchRequest(EmsBenchCommand.STOP)))
            time.sleep(0.05)
        self._stop_threads.set()
        for th in self.procs.threads:
            th.join(3.0)
        self.procs.threads.clear()
        self.procs.stop()          # (the controller first, then the plant: reverse order of start)

    def _finish_telemetry(self) -> None:
        """After the nodes stopped: the recorder takes their ends of stream and closes the .rrd
        (``DIR/recording.json`` says what it holds), then the plane closes. Safe to call twice."""
        try:
            if self.procs.recorder is not None:
                self.recording.finish(self.telemetry, list(PUBLISHERS), None)
        finally:
            self.procs.reap_recorder()
            if self.telemetry is not None:
                self.telemetry.close()
                self.telemetry = None
            self.procs.close_hub()       # (no hub of its own: the spawner the recorder was started with)

    def stop(self) -> None:
        self._shutdown_nodes()
        self._finish_telemetry()
        self._reader_stop.set()
        if self._reader is not None:
            self._reader.join(2.0)
            self._reader = None
        for b in self._local_buses:
            b.shutdown()
        self._local_buses.clear()
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None
        if self._logger is not None:
            self._logger.stop()
            self._logger = None
            target = self.out_dir / (BLF_NAME if self.cfg.bus.log == "blf" else CANDUMP_NAME)
            try:
                finish_bus_log(self.out_dir, self.cfg.bus.log)     # (bus.log: blf, candump or none)
            except OSError as exc:    # the frames stay in can.log
                self.write_errors.append(describe_write_error(target, exc) + "; the frames stay in can.log")
        self.procs.close_hub()


def process_telemetry(cfg: BenchConfig, kind: str) -> ProcessTelemetry | None:
    """A node's publisher of its rows (``kind``: ``plant`` or ``controller``) on the session's plane, with
    ``telemetry.enabled`` (else None)."""
    if not cfg.telemetry.enabled:
        return None
    tc = cfg.telemetry
    session = Telemetry(tc, "process", endpoint(tc.listen_host, tc.listen_port), kind)
    if kind == "plant":
        return ProcessTelemetry(session, "plant", ems_plant_batches)
    return ProcessTelemetry(session, "controller", ems_controller_batches)


def simulate_sil(cfg: BenchConfig, design: DesignKind, scenario: EmsScenario, out_dir: Path,
                 hub: CanHub | None = None) -> EmsTrace:
    with EmsCanSession(cfg, design, scenario, out_dir, hub) as session:
        return session.run()


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.ems_can")
    ap.add_argument("role", choices=["plant", "controller"])
    ap.add_argument("--spec", required=True, type=Path, help="session.json written by the session")
    ap.add_argument("--out", type=Path, help="run directory for the rows")
    add_wait_go(ap)
    add_hosted_hub(ap)
    args = ap.parse_args(argv)
    prog = f"python -m bench.ems_can {args.role}"
    hosted = hosted_hub_of(ap, args, prog)
    if not go_or_quit(args, hosted):
        return 1
    spec: dict[str, Any] = json.loads(args.spec.read_text())
    cfg = load_config(base=spec["config"])
    stop = StopSignal()
    stop_on(stop)
    try:
        telemetry = process_telemetry(cfg, args.role)
    except TelemetryError as exc:
        raise SystemExit(f"{prog}: {exc}") from None
    bus = hosted if hosted is not None else open_bus(bus_config(cfg))
    try:
        policy = apply_policy(cfg, "controller" if args.role == "controller" else "plant")
        if policy is not None:
            print(f"{prog}: real-time scheduling: {policy.note}", flush=True)
        if args.role == "plant":
            EmsPlantHost(cfg, EmsScenario(**spec["scenario"]), bus, EmsCodec(), args.out, telemetry).run(stop)
        else:
            EmsControllerLoop(cfg, spec["design"], bus, EmsCodec(), args.out, telemetry).run(stop)
    except KeyboardInterrupt:
        pass
    finally:
        bus.shutdown()
        if telemetry is not None:
            telemetry.close()       # (idempotent: normally the host or the loop closed it)
    return 0


if __name__ == "__main__":
    sys.exit(main())
