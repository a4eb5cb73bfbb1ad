"""The orchestrator of the CAN levels: starts the bench's processes, supervises them, stops them cleanly.

``sil``: an embedded CAN hub (for ``bus.interface = "remote"`` without a channel), the plant-emulator
process and the controller process; ``virtual`` runs both loops as threads of this process instead.
``hil``: only the controller; the nodes are real hardware on the bus.
``dut.kind = "external"`` (``sil``): no controller process; the controller under test is a node on the bus
and the bench is the time master (:mod:`bench.dut`, ``docs/dut.md``).
The orchestrator is itself a node (the supervisor): it sends bench requests, watches heartbeats and the
controller's status, and logs every frame of the bus to ``DIR/can.log`` (candump format).
Any death of a process it started raises :class:`BenchProcessError` naming the process and its exit code.
Start-up: every process is started at once and imports while the hub and the telemetry plane come up
(``--wait-go``, :mod:`bench.startup`); the recorder goes on once ``DIR/config.json`` is written, the nodes
once the recorder listens, and the bench is up at the last node's first heartbeat.

With ``telemetry.enabled`` the bench is also the hub of its Zenoh plane (``bench.telemetry``): it listens
on the bench endpoint, has the recorder process (``DIR/telemetry.rrd``) listen before the others go, serves the
command plane (``bench.command_plane``), and publishes node status (heartbeats, measured coil currents)
and its own events. ``DIR/telemetry.json`` says where the plane is.

The parts it composes: :class:`bench.processes.ProcessSet` (every process and thread of the run and the
watch that notices their deaths), :class:`bench.recording.Recording` (the recorder's lifecycle and
``DIR/recording.json``), :class:`bench.supervisor_node.SupervisorNode` (the supervisor on the bus: requests
and their acknowledgements, heartbeats, the controller's status, ``DIR/can.log``) and the controller host
of :mod:`bench.dut`; :class:`CanBench` itself is the facade the procedures' plug, the command plane and
the tests drive: the start and stop, the bench's state and its operations.
"""

from __future__ import annotations

import contextlib
import signal
import subprocess
import time
import uuid
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from types import TracebackType
from typing import Any

from bench.config import BenchConfig, config_to_dict
from bench.dut import MIN_LOCKSTEP_SPEED as MIN_LOCKSTEP_SPEED
from bench.dut import controller_host
from bench.errors import BenchError as BenchError
from bench.errors import BenchProcessError as BenchProcessError
from bench.errors import BenchRefused as BenchRefused
from bench.errors import BenchStartError as BenchStartError
from bench.errors import DiskFullError as DiskFullError
from bench.framelog import BLF_NAME, CANDUMP_NAME, finish_bus_log
from bench.hosts.controller_process import ControllerLoop
from bench.hosts.plant_process import EmulatorHost
from bench.params import bus_config, hub_server
from bench.processes import START_TIMEOUT_S as START_TIMEOUT_S
from bench.processes import WATCH_PERIOD_S as WATCH_PERIOD_S
from bench.processes import Death as Death
from bench.processes import ProcessSet
from bench.recording import Recording
from bench.records import (
    CONTROLLER_ROW,
    PLANT_ROW,
    atomic_write_json,
    describe_write_error,
    free_bytes,
    landing_room_bytes,
    merge_trace,
    read_events,
    read_last_row,
    read_rows,
)
from bench.rt import apply_policy
from bench.supervisor_node import REQUEST_TIMEOUT_S as REQUEST_TIMEOUT_S
from bench.supervisor_node import SupervisorNode
from bench.telemetry import (
    ProcessTelemetry,
    Telemetry,
    TelemetryError,
    endpoint,
    open_bench_plane,
)
from bench.telemetry_schema import event as telemetry_event
from bench.trace import Trace
from controller.statemachine import State
from drivers.codec import TrayCodec
from drivers.frames import (
    SYNC_MODULO,
    BenchCommand,
    BenchRequest,
    ControllerStatus,
    DriveCommand,
    FaultInjection,
    FaultKind,
    LoadCommand,
    NodeId,
)
from drivers.hosted_hub import HostedHub
from drivers.hub import python_argv
from drivers.nodes import counter_age
from drivers.transport import BusConfig, open_bus

STOP_GRACE_S = 0.1                 # after STOP without a controller process of ours: this long before SIGTERM
# After STOP: the controller's own exit, at most this long, before SIGTERM. Its exit (telemetry drained,
# end of stream, Zenoh closed, the interpreter finalised) took just over 0.1 s now and then, and a
# SIGTERM during finalisation, once Python has restored the default handler, killed it (-15) with its
# end of stream unconfirmed.
STOP_EXIT_WAIT_S = 3.0


def low_water_bytes(cfg: BenchConfig) -> int:
    """The room the rest of a run needs once it is aborted: the landing's rows, frames and recording
    (the ramp, the coil-off ramp and a margin, about 3.5 s) plus the small final files. Below it the
    supervisor aborts the procedure (DiskFullError) so that the tray lands while that still fits."""
    return landing_room_bytes(rate_hz=cfg.control.rate_hz, landing_s=cfg.controller.lift_duration_s + 2.0,
                              plant_rows=cfg.level == "sil",
                              telemetry_record=cfg.telemetry.enabled and cfg.telemetry.record,
                              record_rate_hz=cfg.telemetry.record_rate_hz)


class CanBench:
    """A running CAN bench (context manager). Times are bench time [s].

    The facade over its parts: :attr:`procs` (the processes and their deaths), :attr:`recording` (the
    telemetry recording), :attr:`node` (the supervisor on the bus) and :attr:`host` (who controls the
    tray, :mod:`bench.dut`)."""

    def __init__(self, cfg: BenchConfig, out_dir: Path) -> None:
        if cfg.level not in ("sil", "hil"):
            raise BenchError(f"CanBench runs levels 'sil' and 'hil', not {cfg.level!r}")
        self.cfg = cfg
        self.out_dir = out_dir
        self.period_s = 1.0 / cfg.control.rate_hz
        self.codec = TrayCodec()
        self.n = 0
        self.events: list[tuple[float, str]] = []
        self.telemetry: Telemetry | None = None
        self.commands: Any = None           # bench.command_plane.CommandServer while telemetry is on
        self.disk_full: str | None = None        # the free-space watch tripped (see low_water_bytes)
        self.write_errors: list[str] = []        # records the supervisor could not write (a full disk)
        self._tearing_down = False
        self._low_water = low_water_bytes(cfg)
        self.load = (cfg.load.mass_kg, cfg.load.x_m, cfg.load.y_m)   # what the load actuator last placed
        self.procs = ProcessSet(out_dir, lambda: self.now, self.event)
        self.recording = Recording(out_dir, self.procs, self.write_errors)
        self.node = SupervisorNode(self.codec, out_dir, lambda: self.now, lambda: self.telemetry, self.check_alive,
                                   self.write_errors)
        self.host = controller_host(cfg.dut.kind, self)    # who controls the tray (bench.dut)

    # --- the parts' state, as the callers (the plug, the tests) name it --------------------------------
    @property
    def deaths(self) -> dict[str, Death]:
        """Every death noticed, by process name (the first of each)."""
        return self.procs.deaths

    @property
    def recorder_lost(self) -> str | None:
        """The recorder died: the rows files remain the record (why the recording ends early)."""
        return self.recording.lost

    # --- lifecycle -------------------------------------------------------------------------------------
    def __enter__(self) -> CanBench:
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
        bus_cfg = self.cfg.bus
        channel = bus_cfg.channel
        config_path = self.out_dir / "config.json"
        # The processes first, all at once: their imports (numpy, numba's cached kernels, cantools, Zenoh,
        # Rerun) overlap each other and the hub's start; each waits for its go to read the configuration
        # (the recorder's once config.json is written, the nodes' once the recorder listens). The nodes
        # before the recorder: their imports are the longer ones.
        embedded_hub = bus_cfg.interface == "remote" and not channel
        server = hub_server(self.cfg)
        # (hosted: the plant emulator's process is the hub, started with its listening socket: the hub's
        # address is known now, its clients' connections wait in the socket's backlog until it serves)
        hosted = HostedHub("plant-emulator") if embedded_hub and server == "hosted" else None
        if bus_cfg.interface != "virtual":
            py = python_argv("-m")
            if self.cfg.level == "sil":
                self.procs.children.append(self.procs.spawn(
                    "plant-emulator", [*py, "bench.hosts.plant_process", "--config", str(config_path), "--out",
                                       str(self.out_dir)], self.out_dir / "plant.log", hosted_hub=hosted))
            self.host.spawn()
        if self.cfg.telemetry.enabled and self.cfg.telemetry.record:
            self.recording.spawn(config_path)
        token_file = bus_cfg.hub_token_file
        if hosted is not None:
            channel, token_file = hosted.url, hosted.token_file
        elif embedded_hub:
            hub = self.procs.start_hub(self.out_dir / "hub.log", server)
            channel, token_file = hub.url, hub.token_file   # (the token itself is in no config)
            policy = apply_policy(self.cfg, "hub", pid=hub.pid)
            if policy is not None:
                self.event(f"real-time scheduling: {policy.note}")
        elif bus_cfg.interface == "virtual":
            channel = channel or f"maglev-{uuid.uuid4().hex[:12]}"
        self.cfg = replace(self.cfg, bus=replace(bus_cfg, channel=channel, hub_token_file=token_file))
        if self.cfg.telemetry.enabled:
            self._start_telemetry(config_path)
        atomic_write_json(config_path, config_to_dict(self.cfg))
        if self.procs.recorder is not None:
            assert self.telemetry is not None
            self.recording.wait_up(self.telemetry)
        if hosted is not None:       # (its imports done: the supervisor's connection is answered at once)
            self.procs.wait_hosted_hub(START_TIMEOUT_S, self.procs.check)
        # The supervisor takes every frame but the per-period ones (the controller logs those, merged into
        # can.log at the end): the hub then copies nothing per period to this process.
        self.node.open(self._bus_config())
        expected = set(self.host.expected_at_start)
        if bus_cfg.interface == "virtual":
            self._start_threads()
        else:
            self.procs.go()      # (after the recorder listens: their first events and rows are recorded)
        expected |= {NodeId.GAP_LEFT, NodeId.GAP_RIGHT, NodeId.COIL_LEFT, NodeId.COIL_RIGHT, NodeId.TRAVEL_DRIVE}
        self.procs.start_watch(self._watch_disk)
        # (hil: these are the real nodes; the bench waits for each one's heartbeat before it runs)
        self.node.wait_heartbeats(expected, lambda: self.procs.tails(300))
        self.host.wait_up()
        if self.telemetry is not None:
            try:
                self.telemetry.wait_alive(set(self._publishers()), START_TIMEOUT_S)
            except TelemetryError as exc:
                raise BenchStartError(str(exc)) from None
            from bench.command_plane import CommandServer

            self.commands = CommandServer(self, self.telemetry, self.out_dir / "commands.jsonl")
        self.event("bench up: " + ", ".join(n.name for n in sorted(expected)))

    def _publishers(self) -> list[str]:
        """The bench processes that publish rows (and send an end of stream when they stop)."""
        return list(self.host.publishers)

    def _start_telemetry(self, config_path: Path) -> None:
        tc = self.cfg.telemetry
        tc, self.telemetry = open_bench_plane(tc)
        self.cfg = replace(self.cfg, telemetry=tc)
        port = tc.listen_port
        viewer = None
        if tc.record and tc.viewer in ("spawn", "serve"):
            viewer = f"rerun+http://127.0.0.1:{tc.viewer_port}/proxy"
        elif tc.record and tc.viewer == "connect":
            viewer = tc.viewer_url
        web = (f"http://127.0.0.1:{tc.web_viewer_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{tc.viewer_port}"
               f"%2Fproxy") if tc.record and tc.viewer == "serve" else None
        atomic_write_json(self.out_dir / "telemetry.json", {
            "endpoint": endpoint(tc.listen_host, port), "bench_id": tc.bench_id,
            "keys": f"maglev/{tc.bench_id}/<node>/<topic>", "recording": "telemetry.rrd" if tc.record else None,
            "viewer": viewer, "web_viewer": web})

    def _bus_config(self) -> BusConfig:
        return bus_config(self.cfg)

    def _start_threads(self) -> None:
        """``bus.interface = "virtual"``: both loops as threads of this process."""
        plant_bus, ctrl_bus = open_bus(self._bus_config()), open_bus(self._bus_config())
        self.procs.local_buses += [plant_bus, ctrl_bus]
        plant_tel = ctrl_tel = None
        if self.cfg.telemetry.enabled:
            tc = self.cfg.telemetry
            ep = endpoint(tc.listen_host, tc.listen_port)
            plant_tel = ProcessTelemetry(Telemetry(tc, "process", ep, "plant"), "plant")
            ctrl_tel = ProcessTelemetry(Telemetry(tc, "process", ep, "controller"), "controller")
        host = EmulatorHost(self.cfg, plant_bus, TrayCodec(), self.out_dir, self.cfg.bus.clock, plant_tel)
        loop = ControllerLoop(self.cfg, ctrl_bus, TrayCodec(), self.out_dir, ctrl_tel)
        stop = self.procs.stop_threads
        self.procs.start_thread("plant-emulator", lambda: host.run(stop))
        self.procs.start_thread("controller", lambda: loop.run(stop))

    # --- supervision ---------------------------------------------------------------------------------
    def _watch_disk(self) -> None:
        """The free-space watch: below :meth:`low_water_bytes` the procedure is aborted (once)."""
        if self.disk_full is not None:
            return
        free = free_bytes(self.out_dir)
        if free is not None and free < self._low_water:
            self.disk_full = (f"the disk of {self.out_dir} is nearly full: {free / 1e6:.1f} MB free at bench time "
                              f"{self.now:.3f} s, below the {self._low_water / 1e6:.1f} MB a landing and the final "
                              f"records need; the procedure is aborted and the tray lands")
            self.event(f"disk full: {self.disk_full}", kind="fault")

    def hub_lost(self) -> Death | None:
        """The CAN hub's death, if it died (nothing can then reach the nodes)."""
        return self.procs.hub_lost()

    def begin_teardown(self) -> None:
        """The tear-down owns the bench from now on: a full disk no longer aborts what it does."""
        self._tearing_down = True

    def kill(self, name: str, sig: int = signal.SIGKILL, timeout_s: float = 5.0) -> float:
        """Kill one process this bench started (by its PID; ``plant-emulator``, ``controller``,
        ``recorder`` or ``hub``), on purpose; returns the seconds until the supervisor noticed."""
        return self.procs.kill(name, sig, timeout_s)

    def check_alive(self) -> None:
        """BenchProcessError for a death (or a failed loop thread), DiskFullError for a full disk (before
        the tear-down)."""
        self.procs.check()
        if self.disk_full is not None and not self._tearing_down:
            raise DiskFullError(self.disk_full)
        self.procs.check_threads()

    def stop(self) -> None:
        """Coils de-energised first (STOP to the controller, which sends a disabling command), then the
        processes, the hub and the supervisor's bus. Safe to call twice; the hub is stopped even if a step
        before it fails."""
        try:
            try:
                self._stop_processes()
            finally:
                self.procs.reap_recorder()
        finally:
            self.procs.close_hub()

    def _stop_processes(self) -> None:
        procs = self.procs
        procs.stop_watch()      # before STOP: the processes are about to end on purpose, not die
        if self.node.bus is not None and procs.children + procs.threads:
            with contextlib.suppress(Exception):  # best effort: a dead bus must not stop the shutdown
                self.node.send(BenchRequest(BenchCommand.STOP, 0, self.node.next_request_id()))
            # STOP ends the controller's loop, which sends its disabling command and exits; SIGTERM (below)
            # does the same to one that takes longer than this.
            controller = [c for c in procs.children if c.name == "controller" and c.went]
            if controller:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    controller[0].proc.wait(STOP_EXIT_WAIT_S)
            else:
                time.sleep(STOP_GRACE_S)
        self.host.stop()
        procs.stop()
        self.recording.finish(self.telemetry, self._publishers(), self.disk_full)
        if self.telemetry is not None:
            self.telemetry.close()
            self.telemetry = None
        self.node.stop_reader()
        procs.close_local_buses()
        self.node.close_bus()
        if self.disk_full is not None or self.write_errors:
            self._count_lost_rows()
        if self.node.close_log():
            target = self.out_dir / (BLF_NAME if self.cfg.bus.log == "blf" else CANDUMP_NAME)
            try:
                finish_bus_log(self.out_dir, self.cfg.bus.log)
            except OSError as exc:   # both files stay as they were: the frames are all in them
                self.write_errors.append(describe_write_error(target, exc)
                                         + "; the frames stay in can.log and frames.bin")

    def _count_lost_rows(self) -> None:
        """After a full disk: the periods each process ran but could not write (its loop went on)."""
        files = [("controller.bin", CONTROLLER_ROW)] + ([("plant.bin", PLANT_ROW)] if self.cfg.level == "sil" else [])
        for name, dtype in files:
            rows = read_rows(self.out_dir / name, dtype)
            missing = self.n - int(rows.shape[0])
            if missing > 2:
                self.write_errors.append(f"{name} holds {rows.shape[0]} of the {self.n} periods the bench ran: the "
                                         f"disk refused the others (the loop went on)")

    # --- the supervisor node ---------------------------------------------------------------------------
    def request(self, command: BenchCommand, argument: int = 0, *, timeout_s: float = REQUEST_TIMEOUT_S,
                until: Callable[[ControllerStatus], bool] | None = None) -> ControllerStatus:
        """Send a bench request and wait for the controller's status that acknowledges it."""
        return self.node.request(command, argument, timeout_s=timeout_s, until=until)

    def event(self, label: str, t: float | None = None, kind: str = "info") -> None:
        t_s = round(self.now if t is None else t, 6)
        self.events.append((t_s, label))
        if self.telemetry is not None:
            with contextlib.suppress(Exception):
                self.telemetry.put_json("bench/events", telemetry_event(t_s, "bench", kind, label))

    # --- the bench's state, as the record says ---------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """Bench time, the controller's state and fault (from its record), the level and clock."""
        row = read_last_row(self.out_dir / "controller.bin", CONTROLLER_ROW)
        state = State(int(row["state"])) if row is not None else State.IDLE
        st = self.node.last_status
        if st is not None and (row is None or counter_age(st.counter, int(row["n"]) % SYNC_MODULO) > 1):
            # The rows lag the controller's own status frame: a full disk refused them (the loop goes on,
            # the state still comes over the bus).
            with contextlib.suppress(ValueError):
                state = State(st.state)
        return {"t_s": round(self.now, 6), "state": state.name, "fault_reason": self.fault_reason(),
                "level": self.cfg.level, "clock": self.cfg.bus.clock, "bench_id": self.cfg.telemetry.bench_id}

    def controller_events(self) -> list[tuple[float, str]]:
        """The controller's events so far (``DIR/controller_events.jsonl``; a torn last line is skipped)."""
        return read_events(self.out_dir / "controller_events.jsonl")

    def fault_reason(self) -> str | None:
        """The controller's latched fault (a drop, ``state FAULT``, or a controlled fault landing, ``state
        LANDING: <reason>``), else the first process death."""
        for _, label in self.controller_events():
            if label.startswith("state FAULT") or label.startswith("state LANDING: "):
                return label.partition(": ")[2] or "fault"
        lost = self.host.fault()
        if lost is not None:
            return lost
        death = self.procs.first_death() or next(iter(d for d in self.deaths.values() if d.name != "recorder"), None)
        return death.detail if death is not None else None

    # --- bench operations (the plug calls these) -------------------------------------------------------
    @property
    def now(self) -> float:
        return self.n * self.period_s

    def run_until(self, t_end: float, progress: Callable[[float], None] | None = None) -> None:
        self.host.run_until(t_end, progress)

    # ``source``: who asked (``cmd, user alice``), named in the event as ``levitate (from cmd, user alice)``;
    # empty for the bench's own operations (a tear-down, a procedure without the plane).
    @staticmethod
    def _by(label: str, source: str) -> str:
        return f"{label} (from {source})" if source else label

    def levitate(self, *, source: str = "") -> ControllerStatus:
        """LEVITATE, unless the stability check before energising refuses it for the load now on the tray
        (BenchRefused naming why; the controller checks the configured load itself). Returns the
        controller's acknowledgement: its state once the request took effect."""
        if not self.cfg.control.allow_unstable and self.load != (self.cfg.load.mass_kg, self.cfg.load.x_m,
                                                                 self.cfg.load.y_m):
            from bench.params import lift_refusal

            refusal = lift_refusal(self.cfg, load=self.load)
            if refusal is not None:
                self.event(self._by(f"request LEVITATE refused: {refusal}", source), kind="command")
                raise BenchRefused(f"request LEVITATE refused: {refusal} (with the {self.load[0]:g} kg load at "
                                   f"({self.load[1]:+.3f}, {self.load[2]:+.3f}) m)")
        status = self.request(BenchCommand.LEVITATE)
        self.event(self._by("levitate", source), kind="command")
        return status

    def land(self, *, source: str = "") -> ControllerStatus:
        status = self.request(BenchCommand.LAND)
        self.event(self._by("land", source), kind="command")
        return status

    def finish_landing(self, step_s: float = 0.1) -> dict[str, Any]:
        """After :meth:`land`: run bench time through the landing until the controller is IDLE (landed)
        and say so; BenchError if it dropped the tray (FAULT) on the way, naming why, or did not land
        within the ramp, the coil-off ramp and a second."""
        from controller.statemachine import SupervisorParams

        t0 = self.now
        deadline = t0 + self.cfg.controller.lift_duration_s + SupervisorParams.coil_off_ramp_s + 1.0
        while True:
            state = self.status()["state"]
            if state == "IDLE":
                return {"landed": True, "landing_s": round(self.now - t0, 6)}
            if state == "FAULT":
                raise BenchError(f"land: the landing began at {t0:.3f} s but the controller dropped the tray "
                                 f"before {self.now:.3f} s ({self.fault_reason()})")
            if self.now >= deadline - 1e-9:
                raise BenchError(f"land: the tray was not down (IDLE) {self.now - t0:.2f} s after the landing "
                                 f"began (state {state})")
            self.run_until(min(deadline, self.now + step_s))

    def set_pose_control(self, on: bool, *, source: str = "") -> ControllerStatus:
        status = self.request(BenchCommand.POSE_ON if on else BenchCommand.POSE_OFF)
        self.event(self._by(f"pose control {'on' if on else 'off'}", source), kind="command")
        return status

    def move(self, distance_m: float, duration_s: float, start_s: float | None = None, *, source: str = "") -> None:
        start = self.now if start_s is None else start_s
        self.node.send(DriveCommand(distance_m, duration_s, round(start / self.period_s) % SYNC_MODULO))
        self.event(self._by(f"move {distance_m:+.3f} m", source), kind="command")

    def set_load(self, mass_kg: float, x_m: float, y_m: float, *, source: str = "") -> None:
        if self.cfg.level != "sil":
            raise BenchError("the load actuator exists only on the emulator (level 'sil')")
        self.node.send(LoadCommand(mass_kg, x_m, y_m))
        self.load = (mass_kg, x_m, y_m)
        self.event(self._by(f"load {mass_kg:.2f} kg at ({x_m:+.3f}, {y_m:+.3f}) m", source), kind="command")

    def inject_fault(self, fault: str, channel: int = 0, value: int = 0, *, source: str = "") -> None:
        """Fault insertion in the emulated nodes (``bench.command_plane.FAULT_KINDS``)."""
        if self.cfg.level != "sil":
            raise BenchError("fault injection exists only on the emulator (level 'sil')")
        self.node.send(FaultInjection(FaultKind[fault.upper().replace("-", "_")], channel, value))
        label = f"inject {fault}" + (f" on channel {channel}" if fault not in ("encoder-lost", "clear", "bus-silent")
                                     else "") + (f" value {value}" if value else "")
        self.event(self._by(label, source), kind="fault")

    def controller_alive(self) -> bool:
        return self.host.alive()

    def run_plant_without_controller(self, duration_s: float) -> None:
        """After the controller died (or an external one stopped answering): the plant runs on, its
        coil drivers' watchdogs land the tray (see the host's ``run_without``)."""
        self.host.run_without(duration_s)

    def trace(self, wait_s: float = 2.0) -> Trace:
        """The run so far: the periods both processes have recorded (waits briefly for the emulator's
        last rows, which it flushes when the bus goes idle)."""
        deadline = time.monotonic() + wait_s
        ctrl_gone = not self.controller_alive()
        while True:
            plant = read_rows(self.out_dir / "plant.bin", PLANT_ROW)
            ctrl = read_rows(self.out_dir / "controller.bin", CONTROLLER_ROW)
            plant_done = self.cfg.level == "hil" or plant.shape[0] >= self.n
            complete = plant_done and (ctrl_gone or ctrl.shape[0] >= self.n)
            if complete or time.monotonic() > deadline:
                # (after the controller died the plant's rows go on: the watchdog landing is in the trace)
                return merge_trace(plant, ctrl, keep_plant_tail=ctrl_gone)
            time.sleep(0.005)

    def controller_rows(self) -> Any:
        return read_rows(self.out_dir / "controller.bin", CONTROLLER_ROW)
