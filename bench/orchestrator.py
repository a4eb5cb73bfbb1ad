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
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import subprocess
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import can

from bench.config import BenchConfig, config_to_dict
from bench.dut import controller_host
from bench.errors import BenchError
from bench.framelog import merge_into_candump
from bench.hosts.controller_process import PERIODIC_FRAMES, ControllerLoop
from bench.hosts.plant_process import EmulatorHost
from bench.params import bus_config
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
    register_process,
)
from bench.rt import apply_policy
from bench.telemetry import ProcessTelemetry, Telemetry, TelemetryError, endpoint, free_port, port_free
from bench.telemetry_schema import event as telemetry_event
from bench.trace import Trace
from controller.statemachine import State
from drivers.codec import FrameError, TrayCodec
from drivers.frames import (
    SYNC_MODULO,
    BenchCommand,
    BenchRequest,
    CoilStatus,
    ControllerStatus,
    DriveCommand,
    FaultInjection,
    FaultKind,
    GapSample,
    Heartbeat,
    LoadCommand,
    NodeId,
    NodeState,
    Side,
    Sync,
)
from drivers.hub import CanHub, ChildSpawner, python_argv
from drivers.nodes import counter_age
from drivers.transport import BusConfig, open_bus

START_TIMEOUT_S = 60.0             # a cold start compiles the numba kernels; a loaded machine is slow
NODE_STATUS_WALL_S = 0.5           # telemetry: node status (heartbeats, measured currents) at 2 Hz
RECORDER_FINISH_S = 15.0
REQUEST_TIMEOUT_S = 10.0
MIN_LOCKSTEP_SPEED = 0.05          # x real time below which run_until is declared stuck
WATCH_PERIOD_S = 0.02              # the supervisor polls every process it started this often
STOP_GRACE_S = 0.1                 # after STOP without a controller process of ours: this long before SIGTERM
# After STOP: the controller's own exit, at most this long, before SIGTERM. Its exit (telemetry drained,
# end of stream, Zenoh closed, the interpreter finalised) took just over 0.1 s now and then, and a
# SIGTERM during finalisation, once Python has restored the default handler, killed it (-15) with its
# end of stream unconfirmed.
STOP_EXIT_WAIT_S = 3.0
READER_WAKE_S = 0.02               # the supervisor's reader checks for the stop this often (when no frame comes)


class BenchStartError(BenchError):
    """A node did not come up."""


class BenchProcessError(BenchError):
    """A process of the bench died."""


class BenchRefused(BenchError):
    """The controller refused a request (e.g. levitate while already levitating); the message says why."""


class DiskFullError(BenchError):
    """The disk of the run directory is (nearly) full: the procedure is aborted while the landing and the
    final records still fit (the message says how much room is left and how much they need)."""


@dataclass(frozen=True)
class Death:
    """A process of the bench that died: which, how, and when the supervisor noticed."""

    name: str
    detail: str
    t_s: float            # bench time when noticed
    wall_s: float         # time.monotonic() when noticed
    expected: bool = False  # provoked on purpose (a crash test)
    after_hub: bool = False   # died after the CAN hub did (its connection was reset): a consequence


def low_water_bytes(cfg: BenchConfig) -> int:
    """The room the rest of a run needs once it is aborted: the landing's rows, frames and recording
    (the ramp, the coil-off ramp and a margin, about 3.5 s) plus the small final files. Below it the
    supervisor aborts the procedure (DiskFullError) so that the tray lands while that still fits."""
    return landing_room_bytes(rate_hz=cfg.control.rate_hz, landing_s=cfg.controller.lift_duration_s + 2.0,
                              plant_rows=cfg.level == "sil",
                              telemetry_record=cfg.telemetry.enabled and cfg.telemetry.record)


class _Child:
    """A process this orchestrator started (ended only by its own PID)."""

    def __init__(self, name: str, argv: list[str], log_path: Path, env: dict[str, str] | None = None,
                 *, wait_go: bool = False, spawner: ChildSpawner | None = None) -> None:
        self.name = name
        self.log_path = log_path
        self._log: IO[bytes] = log_path.open("wb")
        # SIGTERM to the child when this process dies, whichever thread started it (a SIGKILLed
        # orchestrator leaves nothing running: see ChildSpawner). wait_go: started before its
        # configuration exists, it imports and then waits for go() on stdin.
        self._own_spawner = spawner is None
        self._spawner = spawner if spawner is not None else ChildSpawner(f"{name}-spawner")
        try:
            self.proc = self._spawner.popen([*argv, "--wait-go"] if wait_go else argv, stdout=self._log,
                                            stderr=subprocess.STDOUT,
                                            stdin=subprocess.PIPE if wait_go else subprocess.DEVNULL, env=env)
        except BaseException:
            self._log.close()
            if self._own_spawner:
                self._spawner.close()
            raise
        self.went = not wait_go

    def go(self) -> None:
        """The configuration is written: go on (a child that already died is reported by check_alive)."""
        stdin = self.proc.stdin
        if stdin is None:
            return
        self.proc.stdin = None
        self.went = True
        with contextlib.suppress(OSError):    # (BrokenPipeError: it died; the supervisor names it)
            stdin.write(b"go\n")
            stdin.close()

    def check(self) -> None:
        code = self.proc.poll()
        if code is not None:
            raise BenchProcessError(f"{self.name} process (pid {self.proc.pid}) exited with code {code}: "
                                    f"{self.tail()}")

    def tail(self, n: int = 600) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n:].strip() or "(no output)"
        except OSError:
            return "(no log)"

    def terminate(self) -> None:
        """SIGTERM (it finishes cleanly); one that never went gets end of input and ends at once."""
        if self.proc.stdin is not None:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
            self.proc.stdin = None
        if self.proc.poll() is None:
            self.proc.terminate()

    def stop(self, timeout_s: float = 3.0) -> int | None:
        """terminate, reap (SIGKILL after ``timeout_s``), close the log; returns the exit code."""
        self.terminate()
        if self.proc.poll() is None:
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        self._log.close()
        if self._own_spawner:
            self._spawner.close()
        return self.proc.returncode


class CanBench:
    """A running CAN bench (context manager). Times are bench time [s]."""

    def __init__(self, cfg: BenchConfig, out_dir: Path) -> None:
        if cfg.level not in ("sil", "hil"):
            raise BenchError(f"CanBench runs levels 'sil' and 'hil', not {cfg.level!r}")
        self.cfg = cfg
        self.out_dir = out_dir
        self.period_s = 1.0 / cfg.control.rate_hz
        self.codec = TrayCodec()
        self.n = 0
        self.events: list[tuple[float, str]] = []
        self._hub: CanHub | None = None
        self._children: list[_Child] = []
        self._threads: list[threading.Thread] = []
        self._thread_errors: list[BaseException] = []
        self._stop_threads = threading.Event()
        self._bus: can.BusABC | None = None
        self._logger: can.Listener | None = None
        self._reader: threading.Thread | None = None
        self._reader_stop = threading.Event()
        self._status: queue.Queue[ControllerStatus] = queue.Queue()
        self._seen: dict[int, float] = {}
        self._beat = threading.Event()       # set by the supervisor's reader at every heartbeat
        self._request_id = 0
        self._local_buses: list[can.BusABC] = []
        self.stop_reason: str | None = None
        self.telemetry: Telemetry | None = None
        self.commands: Any = None           # bench.command_plane.CommandServer while telemetry is on
        self.recording: dict[str, Any] = {}  # the recorder's finish reply (samples per entity, ...)
        self._recorder: _Child | None = None
        self._exit_codes: dict[str, int | None] = {}
        self._beats: dict[NodeId, tuple[NodeState, int, float]] = {}
        self._coil_current: list[float] = [float("nan")] * 20
        self._last_node_status = 0.0
        self._events_offset = 0
        self.deaths: dict[str, Death] = {}       # every death noticed, by process name (the first of each)
        self.recorder_lost: str | None = None    # the recorder died: the rows files remain the record
        self._expect_death: set[str] = set()
        self._watcher: threading.Thread | None = None
        self._watch_stop = threading.Event()
        self._deaths_lock = threading.Lock()
        self._periodic_ids = frozenset(self.codec.frame_ids[name] for name in PERIODIC_FRAMES)
        self._supervised_ids = tuple(sorted(set(self.codec.frame_ids.values()) - self._periodic_ids))
        self._spawner: ChildSpawner | None = None
        self.disk_full: str | None = None        # the free-space watch tripped (see low_water_bytes)
        self.write_errors: list[str] = []        # records the supervisor could not write (a full disk)
        self._tearing_down = False
        self._last_status: ControllerStatus | None = None   # the controller's latest status frame
        self._canlog_failed = False
        self._low_water = low_water_bytes(cfg)
        self.load = (cfg.load.mass_kg, cfg.load.x_m, cfg.load.y_m)   # what the load actuator last placed
        self.host = controller_host(cfg.dut.kind, self)    # who controls the tray (bench.dut)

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

    def _spawn(self, name: str, argv: list[str], log_path: Path, env: dict[str, str] | None = None) -> _Child:
        """A process of the run, started so that it dies with this one, registered in DIR/orchestrator.json."""
        if self._spawner is None:
            self._spawner = ChildSpawner("bench-spawner")
        child = _Child(name, argv, log_path, env, wait_go=True, spawner=self._spawner)
        register_process(self.out_dir, name, child.proc.pid)
        return child

    def start(self) -> None:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        bus_cfg = self.cfg.bus
        channel = bus_cfg.channel
        config_path = self.out_dir / "config.json"
        # The processes first, all at once: their imports (numpy, numba's cached kernels, cantools, Zenoh,
        # Rerun) overlap each other and the hub's start; each waits for its go to read the configuration
        # (the recorder's once config.json is written, the nodes' once the recorder listens). The nodes
        # before the recorder: their imports are the longer ones.
        if bus_cfg.interface != "virtual":
            py = python_argv("-m")
            if self.cfg.level == "sil":
                self._children.append(self._spawn("plant-emulator", [*py, "bench.hosts.plant_process", "--config",
                                                                     str(config_path), "--out", str(self.out_dir)],
                                                  self.out_dir / "plant.log"))
            self.host.spawn()
        if self.cfg.telemetry.enabled and self.cfg.telemetry.record:
            self._spawn_recorder(config_path)
        token_file = bus_cfg.hub_token_file
        if bus_cfg.interface == "remote" and not channel:
            self._hub = CanHub(log_path=self.out_dir / "hub.log", server=self.cfg.bus.hub_server)
            self._hub.__enter__()
            register_process(self.out_dir, "hub", self._hub.pid)
            channel, token_file = self._hub.url, self._hub.token_file   # (the token itself is in no config)
            policy = apply_policy(self.cfg, "hub", pid=self._hub.pid)
            if policy is not None:
                self.event(f"real-time scheduling: {policy.note}")
        elif bus_cfg.interface == "virtual":
            channel = channel or f"maglev-{uuid.uuid4().hex[:12]}"
        self.cfg = replace(self.cfg, bus=replace(bus_cfg, channel=channel, hub_token_file=token_file))
        if self.cfg.telemetry.enabled:
            self._start_telemetry(config_path)
        atomic_write_json(config_path, config_to_dict(self.cfg))
        if self._recorder is not None:
            self._wait_recorder()
        # The supervisor takes every frame but the per-period ones (the controller logs those, merged into
        # can.log at the end): the hub then copies nothing per period to this process.
        self._bus = open_bus(replace(self._bus_config(), accept_ids=self._supervised_ids))
        self._logger = can.Logger(str(self.out_dir / "can.log"))
        self._reader = threading.Thread(target=self._read, name="bench-supervisor", daemon=True)
        self._reader.start()
        expected = set(self.host.expected_at_start)
        if bus_cfg.interface == "virtual":
            self._start_threads()
        else:
            for child in self._children:
                child.go()      # (after the recorder listens: their first events and rows are recorded)
        expected |= {NodeId.GAP_LEFT, NodeId.GAP_RIGHT, NodeId.COIL_LEFT, NodeId.COIL_RIGHT, NodeId.TRAVEL_DRIVE}
        self._watcher = threading.Thread(target=self._watch, name="bench-watch", daemon=True)
        self._watcher.start()
        # (hil: these are the real nodes; the bench waits for each one's heartbeat before it runs)
        self._wait_heartbeats(expected)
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

    def _spawn_controller(self) -> None:
        """The bench's controller process (``dut.kind = "bench"``)."""
        config_path = self.out_dir / "config.json"
        self._children.append(self._spawn("controller", [*python_argv("-m", "bench.hosts.controller_process"),
                                                         "--config", str(config_path), "--out", str(self.out_dir)],
                                          self.out_dir / "controller.log"))

    def _start_telemetry(self, config_path: Path) -> None:
        tc = self.cfg.telemetry
        port = tc.listen_port or free_port(tc.listen_host)
        if not port_free(tc.listen_host, port):
            raise BenchStartError(f"telemetry.listen_port = {port}: {tc.listen_host}:{port} is in use (another "
                                  f"bench?); choose another port, or 0 for any free one")
        self.cfg = replace(self.cfg, telemetry=replace(tc, listen_port=port))
        tc = self.cfg.telemetry
        try:
            self.telemetry = Telemetry(tc, "bench", endpoint(tc.listen_host, port), "bench")
        except TelemetryError as exc:
            raise BenchStartError(str(exc)) from None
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

    def _spawn_recorder(self, config_path: Path) -> None:
        from bench.recorder import analytics_off_env

        self._recorder = self._spawn("recorder", [*python_argv("-m", "bench.recorder"), "--config",
                                                  str(config_path), "--out", str(self.out_dir)],
                                     self.out_dir / "recorder.log", env=analytics_off_env())

    def _wait_recorder(self) -> None:
        """The recorder reads config.json (written now) and comes up: wait until it listens."""
        assert self.telemetry is not None and self._recorder is not None
        self._recorder.go()
        deadline = time.monotonic() + START_TIMEOUT_S
        while "recorder" not in self.telemetry.alive("recorder", timeout_s=0.5):
            self._recorder.check()
            if time.monotonic() > deadline:
                raise BenchStartError(f"the recorder did not come up within {START_TIMEOUT_S:.0f} s: "
                                      f"{self._recorder.tail()}")
            time.sleep(0.005)       # (a liveliness query without the token answers in microseconds)

    def _finish_recording(self) -> None:
        """After the publishers stopped: the recorder takes their ends of stream, closes the .rrd, exits."""
        from bench.command_plane import CommandRefused
        from bench.telemetry import NoBench
        from bench.telemetry_schema import decode_json, encode_json

        if self._recorder is not None and (not self._recorder.went or self.telemetry is None):
            self._recorder.stop()      # the bench never came up: nothing was recorded
            self._recorder = None
            self._write_recording({"ok": False, "error": "the bench did not come up: nothing was recorded"})
            return
        if self._recorder is None or self.telemetry is None:
            if self.recorder_lost is not None:
                self._write_recording(self._lost_recording())
            return
        if self._recorder.proc.poll() is not None:
            self._note_death("recorder", f"recorder process (pid {self._recorder.proc.pid}) exited with code "
                                         f"{self._recorder.proc.poll()}")
            self._write_recording(self._lost_recording())
            return
        # Only a process that ended cleanly sent its end of stream: a killed one is not waited for.
        process_of = {"plant": "plant-emulator", "controller": "controller"}
        # (SIGTERM is the bench's own stop: such a process may well have sent its end of stream first)
        clean = [p for p in self._publishers() if self._exit_codes.get(process_of[p], 0) in (0, -signal.SIGTERM)]
        try:
            reply = self.telemetry.query("recorder/finish", encode_json(
                {"publishers": clean, "wait_s": 5.0}), timeout_s=RECORDER_FINISH_S)
            self.recording = decode_json(reply)
            self.recording["missing_eos"] = [*self.recording.get("missing_eos", []),
                                             *(p for p in self._publishers() if p not in clean)]
        except (NoBench, CommandRefused, ValueError) as exc:
            self.recording = {"ok": False, "error": str(exc)}
        # The .rrd is closed (the reply says so): the recorder exits while the rest of the bench stops
        # (_reap_recorder waits for it at the end).
        self._recorder.terminate()
        if self.disk_full is not None or self.write_errors:
            # The recorder counts what it sent to Rerun; a full disk refused part of it: what the file holds.
            lost = self._lost_recording()
            self.recording = {**self.recording, "ok": False, "samples_sent": self.recording.get("samples"),
                              "samples": lost["samples"], "samples_from": lost["samples_from"],
                              "error": f"the disk filled during the run: {self.disk_full or self.write_errors[0]}"}
        self._write_recording(self.recording)   # what the recording holds, and whose end of stream was missing

    def _lost_recording(self) -> dict[str, Any]:
        """The recorder died: what its file holds, counted by reading it back (a killed recorder leaves no
        footer; Rerun's reader then scans the whole file), and why it ends early."""
        import warnings

        from bench.recorder import read_recording_counts

        path = self.out_dir / "telemetry.rrd"
        out: dict[str, Any] = {"ok": False, "error": self.recorder_lost, "path": str(path)}
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                out["samples"] = read_recording_counts(path)
            out["samples_from"] = "read back from telemetry.rrd as the recorder left it"
        except Exception as exc:     # an unreadable file is itself what the record must say
            out["samples"] = {}
            out["samples_from"] = f"telemetry.rrd unreadable: {type(exc).__name__}: {exc}"
        out["rows"] = {name: int(read_rows(self.out_dir / name, dtype).shape[0])
                       for name, dtype in (("plant.bin", PLANT_ROW), ("controller.bin", CONTROLLER_ROW))}
        return out

    def _write_recording(self, recording: dict[str, Any]) -> None:
        self.recording = recording
        try:
            atomic_write_json(self.out_dir / "recording.json", recording, reserve=True)
        except OSError as exc:
            self.write_errors.append(describe_write_error(self.out_dir / "recording.json", exc))

    def _reap_recorder(self) -> None:
        if self._recorder is not None:
            self._recorder.stop(timeout_s=5.0)
            self._recorder = None

    def _bus_config(self) -> BusConfig:
        return bus_config(self.cfg)

    def _start_threads(self) -> None:
        def spawn(name: str, target: Callable[[], None]) -> None:
            def body() -> None:
                try:
                    target()
                except BaseException as exc:  # reported to the orchestrator, never silent
                    self._thread_errors.append(exc)
            th = threading.Thread(target=body, name=name, daemon=True)
            th.start()
            self._threads.append(th)

        plant_bus, ctrl_bus = open_bus(self._bus_config()), open_bus(self._bus_config())
        self._local_buses += [plant_bus, ctrl_bus]
        plant_tel = ctrl_tel = None
        if self.cfg.telemetry.enabled:
            tc = self.cfg.telemetry
            ep = endpoint(tc.listen_host, tc.listen_port)
            plant_tel = ProcessTelemetry(Telemetry(tc, "process", ep, "plant"), "plant")
            ctrl_tel = ProcessTelemetry(Telemetry(tc, "process", ep, "controller"), "controller")
        host = EmulatorHost(self.cfg, plant_bus, TrayCodec(), self.out_dir, self.cfg.bus.clock, plant_tel)
        loop = ControllerLoop(self.cfg, ctrl_bus, TrayCodec(), self.out_dir, ctrl_tel)
        spawn("plant-emulator", lambda: host.run(self._stop_threads))
        spawn("controller", lambda: loop.run(self._stop_threads))

    def _wait_heartbeats(self, expected: set[NodeId]) -> None:
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            self.check_alive()
            self._beat.clear()
            if expected <= set(self._seen):
                return
            self._beat.wait(WATCH_PERIOD_S)     # woken by the next heartbeat (or to check the processes)
        missing = sorted(n.name for n in expected - set(self._seen))
        logs = "; ".join(f"{c.name} log: {c.tail(300)}" for c in self._children)
        raise BenchStartError(f"no heartbeat within {START_TIMEOUT_S:.0f} s from {', '.join(missing)}"
                              + (f" ({logs})" if logs else ""))

    # --- supervision: every process polled continuously, not only when a request is made --------------
    def _watch(self) -> None:
        """Polls each process this bench started every WATCH_PERIOD_S and records the first death of each
        (the plug's next call then raises, see check_alive); a dead recorder is recorded as a loss of the
        telemetry recording only (the rows files are the record of truth, the run goes on)."""
        while not self._watch_stop.wait(WATCH_PERIOD_S):
            for name, detail in self._poll_deaths():
                self._note_death(name, detail)
            self._watch_disk()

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

    def _poll_deaths(self) -> list[tuple[str, str]]:
        dead = []
        for child in list(self._children):
            code = child.proc.poll()
            if code is not None:
                dead.append((child.name, f"{child.name} process (pid {child.proc.pid}) exited with code {code}"))
        if self._hub is not None and not self._hub.alive():
            dead.append(("hub", "the CAN hub process died"))
        rec = self._recorder
        if rec is not None and rec.proc.poll() is not None:
            dead.append(("recorder", f"recorder process (pid {rec.proc.pid}) exited with code {rec.proc.poll()}"))
        for th in self._threads:
            if not th.is_alive() and not self._stop_threads.is_set():
                dead.append((th.name, f"bench thread {th.name} ended"))
        return dead

    def _note_death(self, name: str, detail: str) -> None:
        with self._deaths_lock:
            if name in self.deaths:
                return
            after_hub = name != "hub" and "hub" in self.deaths
            if after_hub:
                detail += f" after the {self.deaths['hub'].detail.removeprefix('the ')}"
            elif name != "hub" and self._hub is not None and not self._hub.alive():
                # (the hub's own death is polled after the processes': theirs may be noticed first)
                self.deaths["hub"] = Death("hub", "the CAN hub process died", self.now, time.monotonic(),
                                           expected="hub" in self._expect_death)
                self.event("process death: the CAN hub process died" + (" (provoked)" if "hub" in
                                                                           self._expect_death else ""), kind="fault")
                after_hub = True
                detail += " after the CAN hub process died"
            death = Death(name, detail, self.now, time.monotonic(), expected=name in self._expect_death,
                          after_hub=after_hub)
            self.deaths[name] = death
        if name == "recorder":
            self.recorder_lost = f"{detail} at bench time {self.now:.3f} s: telemetry.rrd ends there, the rows " \
                                 f"files (plant.bin, controller.bin) hold the whole run"
            self._recorder = None
        self.event(f"process death: {detail}" + (" (provoked)" if death.expected else ""), kind="fault")

    def first_death(self) -> Death | None:
        """The first unexpected death of a process the procedure needs (the recorder is not one). After a
        death of the hub every process loses its bus: the hub's death is the one named (a provoked hub
        death still aborts, through the deaths it causes, which say so)."""
        deaths = [d for d in self.deaths.values() if not d.expected and d.name != "recorder"]
        if not deaths:
            return None
        causes = [d for d in deaths if not d.after_hub]
        return min(causes or deaths, key=lambda d: d.wall_s)

    def hub_lost(self) -> Death | None:
        """The CAN hub's death, if it died (nothing can then reach the nodes)."""
        if "hub" not in self.deaths and self._hub is not None and not self._hub.alive():
            self._note_death("hub", "the CAN hub process died")
        return self.deaths.get("hub")

    def begin_teardown(self) -> None:
        """The tear-down owns the bench from now on: a full disk no longer aborts what it does."""
        self._tearing_down = True

    def kill(self, name: str, sig: int = signal.SIGKILL, timeout_s: float = 5.0) -> float:
        """Kill one process this bench started (by its PID; ``plant-emulator``, ``controller``,
        ``recorder`` or ``hub``), on purpose; returns the seconds until the supervisor noticed."""
        self._expect_death.add(name)
        if name == "hub":
            if self._hub is None:
                raise BenchError("this bench has no hub process")
            pid = self._hub.pid
        else:
            procs = [c for c in [*self._children, self._recorder] if c is not None and c.name == name]
            if not procs:
                raise BenchError(f"no process {name!r} to kill: expected one of plant-emulator, controller, "
                                 f"recorder, hub")
            pid = procs[0].proc.pid
        t0 = time.monotonic()
        os.kill(pid, sig)
        while name not in self.deaths:
            if time.monotonic() - t0 > timeout_s:
                raise BenchError(f"the supervisor did not notice the death of {name} within {timeout_s:.0f} s")
            time.sleep(0.001)
        return self.deaths[name].wall_s - t0

    def check_alive(self) -> None:
        for name, detail in self._poll_deaths():
            self._note_death(name, detail)
        death = self.first_death()
        if death is not None:
            raise BenchProcessError(death.detail + self._tail_of(death.name))
        if self.disk_full is not None and not self._tearing_down:
            raise DiskFullError(self.disk_full)
        if self._thread_errors:
            exc = self._thread_errors[0]
            raise BenchProcessError(f"a bench thread failed: {type(exc).__name__}: {exc}") from exc

    def _tail_of(self, name: str) -> str:
        for child in self._children:
            if child.name == name:
                return f": {child.tail()}"
        return ""

    def stop(self) -> None:
        """Coils de-energised first (STOP to the controller, which sends a disabling command), then the
        processes, the hub and the supervisor's bus. Safe to call twice; the hub is stopped even if a step
        before it fails."""
        try:
            self._stop_bench()
        finally:
            if self._hub is not None:
                for refused in self._hub.refusals():    # (someone without the token tried the bus)
                    self.event(f"CAN hub {refused}", kind="fault")
                self._hub.__exit__(None, None, None)
                self._hub = None
            if self._spawner is not None:
                self._spawner.close()     # (after every child is reaped)
                self._spawner = None

    def _stop_bench(self) -> None:
        try:
            self._stop_processes()
        finally:
            self._reap_recorder()

    def _stop_processes(self) -> None:
        self._watch_stop.set()      # before STOP: the processes are about to end on purpose, not die
        if self._bus is not None and self._children + self._threads:
            with contextlib.suppress(Exception):  # best effort: a dead bus must not stop the shutdown
                self._send(BenchRequest(BenchCommand.STOP, 0, self._next_request_id()))
            # STOP ends the controller's loop, which sends its disabling command and exits; SIGTERM (below)
            # does the same to one that takes longer than this.
            controller = [c for c in self._children if c.name == "controller" and c.went]
            if controller:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    controller[0].proc.wait(STOP_EXIT_WAIT_S)
            else:
                time.sleep(STOP_GRACE_S)
        self.host.stop()
        self._stop_threads.set()
        if self._watcher is not None:
            self._watcher.join(1.0)
            self._watcher = None
        for th in self._threads:
            th.join(3.0)
        self._threads.clear()
        for child in reversed(self._children):
            self._exit_codes[child.name] = child.stop()
        self._children.clear()
        self._finish_recording()
        if self.telemetry is not None:
            self.telemetry.close()
            self.telemetry = None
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
        if self.disk_full is not None or self.write_errors:
            self._count_lost_rows()
        if self._logger is not None:
            with contextlib.suppress(OSError):
                self._logger.stop()
            self._logger = None
            try:
                merge_into_candump(self.out_dir / "can.log", self.out_dir / "frames.bin")
            except OSError as exc:   # both files stay as they were: the frames are all in them
                self.write_errors.append(describe_write_error(self.out_dir / "can.log", exc)
                                         + "; the per-period frames stay in frames.bin")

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
    def _read(self) -> None:
        assert self._bus is not None and self._logger is not None
        bus = self._bus
        while not self._reader_stop.is_set():
            try:
                msg = bus.recv(timeout=READER_WAKE_S)
            except Exception:
                return
            if msg is None:
                continue
            self._log_frame(msg)
            try:
                value = self.codec.decode(msg)
            except FrameError:
                continue
            if isinstance(value, Heartbeat):
                now = time.monotonic()
                self._seen[value.node] = now
                self._beat.set()
                self._beats[value.node] = (value.state, value.fault_bits, now)
                if self.telemetry is not None and now - self._last_node_status >= NODE_STATUS_WALL_S:
                    self._last_node_status = now
                    self._publish_node_status(now)
            elif isinstance(value, ControllerStatus):
                self._last_status = value
                self._status.put(value)
            elif isinstance(value, CoilStatus):
                first = 0 if value.side is Side.LEFT else 10
                self._coil_current[first:first + len(value.currents_a)] = value.currents_a

    def _publish_node_status(self, now: float) -> None:
        assert self.telemetry is not None
        nodes = {node.name: {"state": state.name, "fault": fault, "age_s": round(now - seen, 3)}
                 for node, (state, fault, seen) in self._beats.items()}
        with contextlib.suppress(Exception):   # the plane failing never stops the supervisor
            self.telemetry.put_json("nodes/status", {"t_s": self.now, "nodes": nodes,
                                                     "coil_current_a": list(self._coil_current)})

    def _log_frame(self, msg: can.Message) -> None:
        """Into can.log; a full disk stops the supervisor's log (said once), never the supervisor."""
        logger = self._logger
        if logger is None or self._canlog_failed:
            return
        try:
            logger.on_message_received(msg)
        except OSError as exc:
            self._canlog_failed = True
            self.write_errors.append(describe_write_error(self.out_dir / "can.log", exc)
                                     + f" from bench time {self.now:.3f} s on (the supervisor's frames after "
                                       f"it are not logged)")

    def _send(self, value: Any) -> None:
        assert self._bus is not None
        msg = self.codec.encode(value)
        msg.timestamp = time.time()
        self._bus.send(msg)
        self._log_frame(msg)

    def _next_request_id(self) -> int:
        self._request_id = (self._request_id + 1) % 256
        return self._request_id

    def request(self, command: BenchCommand, argument: int = 0, *, timeout_s: float = REQUEST_TIMEOUT_S,
                until: Callable[[ControllerStatus], bool] | None = None) -> ControllerStatus:
        """Send a bench request and wait for the controller's status that acknowledges it."""
        rid = self._next_request_id()
        self._send(BenchRequest(command, argument, rid))
        deadline = time.monotonic() + timeout_s
        while True:
            self.check_alive()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise BenchError(f"no answer to {command.name} within {timeout_s:.1f} s")
            try:
                status = self._status.get(timeout=min(0.2, remaining))
            except queue.Empty:
                continue
            if status.request_id == rid and (until is None or until(status)):
                refusal = self._refusal(command) if command is not BenchCommand.RUN_UNTIL else None
                if refusal is not None:
                    raise BenchRefused(refusal)
                return status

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
        st = self._last_status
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
        death = self.first_death() or next(iter(d for d in self.deaths.values() if d.name != "recorder"), None)
        return death.detail if death is not None else None

    def _refusal(self, command: BenchCommand) -> str | None:
        """The controller's refusal of the last request of this kind, if it logged one since last asked."""
        path = self.out_dir / "controller_events.jsonl"
        if not path.exists():
            return None
        with path.open("rb") as f:
            f.seek(self._events_offset)
            new = f.read()
        complete = new[: new.rfind(b"\n") + 1]
        self._events_offset += len(complete)
        for line in complete.decode(errors="replace").splitlines():
            with contextlib.suppress(ValueError, KeyError, TypeError):
                text = str(json.loads(line)["event"])
                if text.startswith(f"request {command.name} refused"):
                    return text
        return None

    # --- bench operations (the plug calls these) -------------------------------------------------------
    @property
    def now(self) -> float:
        return self.n * self.period_s

    def run_until(self, t_end: float, progress: Callable[[float], None] | None = None) -> None:
        self.host.run_until(t_end, progress)

    def _run_until_by_requests(self, t_end: float, progress: Callable[[float], None] | None = None) -> None:
        """The bench's controller process runs to ``t_end`` (RUN_UNTIL requests, half a second each)."""
        target = round(t_end / self.period_s)
        if target <= self.n:
            return
        chunk = max(1, round(0.5 / self.period_s))
        while self.n < target:
            step_to = min(target, self.n + chunk)
            budget = (step_to - self.n) * self.period_s / MIN_LOCKSTEP_SPEED + REQUEST_TIMEOUT_S
            if self.cfg.bus.clock == "realtime":
                budget = (step_to - self.n) * self.period_s * 2 + REQUEST_TIMEOUT_S
            start_n = self.n
            status = self.request(BenchCommand.RUN_UNTIL, step_to, timeout_s=budget,
                                  until=lambda s: counter_age(s.counter, step_to % SYNC_MODULO) >= 0)  # noqa: B023
            self.n = max(step_to, start_n + counter_age(status.counter, start_n % SYNC_MODULO))
            if progress is not None:
                progress(self.now)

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
        self._send(DriveCommand(distance_m, duration_s, round(start / self.period_s) % SYNC_MODULO))
        self.event(self._by(f"move {distance_m:+.3f} m", source), kind="command")

    def set_load(self, mass_kg: float, x_m: float, y_m: float, *, source: str = "") -> None:
        if self.cfg.level != "sil":
            raise BenchError("the load actuator exists only on the emulator (level 'sil')")
        self._send(LoadCommand(mass_kg, x_m, y_m))
        self.load = (mass_kg, x_m, y_m)
        self.event(self._by(f"load {mass_kg:.2f} kg at ({x_m:+.3f}, {y_m:+.3f}) m", source), kind="command")

    def inject_fault(self, fault: str, channel: int = 0, value: int = 0, *, source: str = "") -> None:
        """Fault insertion in the emulated nodes (``bench.command_plane.FAULT_KINDS``)."""
        if self.cfg.level != "sil":
            raise BenchError("fault injection exists only on the emulator (level 'sil')")
        self._send(FaultInjection(FaultKind[fault.upper().replace("-", "_")], channel, value))
        label = f"inject {fault}" + (f" on channel {channel}" if fault not in ("encoder-lost", "clear", "bus-silent")
                                     else "") + (f" value {value}" if value else "")
        self.event(self._by(label, source), kind="fault")

    def controller_alive(self) -> bool:
        return self.host.alive()

    def _controller_process_alive(self) -> bool:
        return all(c.proc.poll() is None for c in self._children if c.name == "controller") and not any(
            th.name == "controller" and not th.is_alive() for th in self._threads)

    def run_plant_without_controller(self, duration_s: float) -> None:
        """After the controller died (or an external one stopped answering): the plant runs on, its
        coil drivers' watchdogs land the tray (see the host's ``run_without``)."""
        self.host.run_without(duration_s)

    def _sync_plant_alone(self, duration_s: float) -> None:
        """After the controller died: keep the plant's time going so the coil drivers' watchdogs ramp the
        currents to zero and the tray lands on its pads, as on a real bench. In lockstep the supervisor
        becomes the time master (SYNC, one period at a time, each answered by the emulator); in real time
        the emulator follows the wall clock by itself."""
        if self.cfg.bus.clock == "realtime":
            time.sleep(duration_s)
            return
        # The supervisor's bus does not take the per-period frames: a connection of its own that does.
        bus = open_bus(self._bus_config())
        assert self._logger is not None
        try:
            for _ in range(round(duration_s / self.period_s)):
                for child in self._children:
                    if child.name == "plant-emulator":
                        child.check()
                counter = self.n % SYNC_MODULO
                msg = self.codec.encode(Sync(counter=counter, period_us=round(self.period_s * 1e6)))
                msg.timestamp = time.time()
                bus.send(msg)
                self._log_frame(msg)
                deadline = time.monotonic() + self.cfg.bus.step_timeout_s
                while True:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        raise BenchError(f"the emulator did not answer SYNC {counter} without the controller")
                    got = bus.recv(timeout=remaining)
                    if got is None or got.arbitration_id not in self._periodic_ids:
                        continue        # (the supervisor's own bus logs the rest)
                    self._log_frame(got)
                    with contextlib.suppress(FrameError):
                        value = self.codec.decode(got)
                        if isinstance(value, GapSample) and value.counter == counter:
                            break
                self.n += 1
        finally:
            bus.shutdown()
        self.event(f"controller gone: the supervisor ran the plant for {duration_s:.1f} s (coil watchdogs)")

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
