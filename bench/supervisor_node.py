"""The supervisor: the orchestrator's own node on the CAN bus.

It takes every frame but the per-period ones (the controller logs those, merged into ``DIR/can.log`` at the
end) and logs them to ``DIR/can.log`` (candump format); it watches the nodes' heartbeats (when each was
last seen, its state and fault bits), the controller's status frames and the measured coil currents, and
publishes the node status on the telemetry plane (:data:`NODE_STATUS_WALL_S`). It sends the bench's
requests and waits for the controller's status that acknowledges each (:meth:`SupervisorNode.request`),
and the bench's other frames (drive, load, fault injection).
"""

from __future__ import annotations

import contextlib
import json
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import can

from bench.errors import BenchError, BenchRefused, BenchStartError
from bench.hosts.controller_process import PERIODIC_FRAMES
from bench.processes import START_TIMEOUT_S, WATCH_PERIOD_S
from bench.records import describe_write_error
from bench.telemetry import Telemetry
from drivers.codec import FrameError, TrayCodec
from drivers.frames import (
    BenchCommand,
    BenchRequest,
    CoilStatus,
    ControllerStatus,
    Heartbeat,
    NodeId,
    NodeState,
    Side,
)
from drivers.transport import BusConfig, open_bus

NODE_STATUS_WALL_S = 0.5           # telemetry: node status (heartbeats, measured coil currents) at 2 Hz
REQUEST_TIMEOUT_S = 10.0
READER_WAKE_S = 0.02               # the supervisor's reader checks for the stop this often (when no frame comes)


class SupervisorNode:
    """The supervisor's connection to the bus, its reader thread and its frame log.

    ``clock`` gives the bench time [s]; ``telemetry`` the bench's plane while it is open (else None);
    ``check_alive`` raises if the bench can no longer answer (a death, a full disk), and is called while a
    request waits; ``write_errors`` is the bench's list of records the disk refused (appended to)."""

    def __init__(self, codec: TrayCodec, out_dir: Path, clock: Callable[[], float],
                 telemetry: Callable[[], Telemetry | None], check_alive: Callable[[], None],
                 write_errors: list[str]) -> None:
        self.codec = codec
        self.out_dir = out_dir
        self._clock = clock
        self._telemetry = telemetry
        self._check_alive = check_alive
        self.write_errors = write_errors
        self.bus: can.BusABC | None = None
        self.logger: can.Listener | None = None
        # can.log is written from the reader thread, the senders' threads (requests, the command plane's worker)
        # and the plant-without-controller loop: a text file object is not thread-safe (two threads writing
        # at once once put raw memory into the file, in the middle of a line), so every write holds this lock
        self._log_lock = threading.Lock()
        self._reader: threading.Thread | None = None
        self._reader_stop = threading.Event()
        self._status: queue.Queue[ControllerStatus] = queue.Queue()
        self.seen: dict[int, float] = {}          # node -> time.monotonic() of its last heartbeat
        self.beat = threading.Event()             # set by the reader at every heartbeat
        self.beats: dict[NodeId, tuple[NodeState, int, float]] = {}   # node -> (state, fault bits, when seen)
        self.last_status: ControllerStatus | None = None    # the controller's latest status frame
        self._coil_current: list[float] = [float("nan")] * 20
        self._last_node_status = 0.0
        self._request_id = 0
        self._events_offset = 0
        self._canlog_failed = False
        self.periodic_ids = frozenset(codec.frame_ids[name] for name in PERIODIC_FRAMES)
        self._supervised_ids = tuple(sorted(set(codec.frame_ids.values()) - self.periodic_ids))

    # --- the connection ------------------------------------------------------------------------------
    def open(self, bus_cfg: BusConfig) -> None:
        """Connect (every frame but the per-period ones: the hub then copies nothing per period to this
        process), open ``DIR/can.log`` and start the reader."""
        self.bus = open_bus(replace(bus_cfg, accept_ids=self._supervised_ids))
        self.logger = can.Logger(str(self.out_dir / "can.log"))
        self._reader = threading.Thread(target=self._read, name="bench-supervisor", daemon=True)
        self._reader.start()

    def stop_reader(self) -> None:
        self._reader_stop.set()
        if self._reader is not None:
            self._reader.join(2.0)
            self._reader = None

    def close_bus(self) -> None:
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None

    def close_log(self) -> bool:
        """Close ``DIR/can.log``; True if it was open (the per-period frames are then to be merged in)."""
        with self._log_lock:
            if self.logger is None:
                return False
            with contextlib.suppress(OSError):
                self.logger.stop()
            self.logger = None
            return True

    # --- receiving -----------------------------------------------------------------------------------
    def _read(self) -> None:
        assert self.bus is not None and self.logger is not None
        bus = self.bus
        while not self._reader_stop.is_set():
            try:
                msg = bus.recv(timeout=READER_WAKE_S)
            except Exception:
                return
            if msg is None:
                continue
            self.log_frame(msg)
            try:
                value = self.codec.decode(msg)
            except FrameError:
                continue
            if isinstance(value, Heartbeat):
                now = time.monotonic()
                self.seen[value.node] = now
                self.beat.set()
                self.beats[value.node] = (value.state, value.fault_bits, now)
                if self._telemetry() is not None and now - self._last_node_status >= NODE_STATUS_WALL_S:
                    self._last_node_status = now
                    self._publish_node_status(now)
            elif isinstance(value, ControllerStatus):
                self.last_status = value
                self._status.put(value)
            elif isinstance(value, CoilStatus):
                first = 0 if value.side is Side.LEFT else 10
                self._coil_current[first:first + len(value.currents_a)] = value.currents_a

    def _publish_node_status(self, now: float) -> None:
        telemetry = self._telemetry()
        assert telemetry is not None
        nodes = {node.name: {"state": state.name, "fault": fault, "age_s": round(now - seen, 3)}
                 for node, (state, fault, seen) in self.beats.items()}
        with contextlib.suppress(Exception):   # the plane failing never stops the supervisor
            telemetry.put_json("nodes/status", {"t_s": self._clock(), "nodes": nodes,
                                                "coil_current_a": list(self._coil_current)})

    def log_frame(self, msg: can.Message) -> None:
        """Into can.log; a full disk stops the supervisor's log (said once), never the supervisor."""
        try:
            with self._log_lock:
                logger = self.logger
                if logger is None or self._canlog_failed:
                    return
                logger.on_message_received(msg)
        except OSError as exc:
            self._canlog_failed = True
            self.write_errors.append(describe_write_error(self.out_dir / "can.log", exc)
                                     + f" from bench time {self._clock():.3f} s on (the supervisor's frames "
                                       f"after it are not logged)")

    def wait_heartbeats(self, expected: set[NodeId], logs: Callable[[], str]) -> None:
        """Until every ``expected`` node's heartbeat came (BenchStartError after START_TIMEOUT_S, with
        ``logs()``, the processes' last output)."""
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            self._check_alive()
            self.beat.clear()
            if expected <= set(self.seen):
                return
            self.beat.wait(WATCH_PERIOD_S)     # woken by the next heartbeat (or to check the processes)
        missing = sorted(n.name for n in expected - set(self.seen))
        text = logs()
        raise BenchStartError(f"no heartbeat within {START_TIMEOUT_S:.0f} s from {', '.join(missing)}"
                              + (f" ({text})" if text else ""))

    # --- sending -------------------------------------------------------------------------------------
    def send(self, value: Any) -> None:
        assert self.bus is not None
        msg = self.codec.encode(value)
        msg.timestamp = time.time()
        self.bus.send(msg)
        self.log_frame(msg)

    def next_request_id(self) -> int:
        self._request_id = (self._request_id + 1) % 256
        return self._request_id

    def request(self, command: BenchCommand, argument: int = 0, *, timeout_s: float = REQUEST_TIMEOUT_S,
                until: Callable[[ControllerStatus], bool] | None = None) -> ControllerStatus:
        """Send a bench request and wait for the controller's status that acknowledges it (BenchRefused if
        the controller logged a refusal of it)."""
        rid = self.next_request_id()
        self.send(BenchRequest(command, argument, rid))
        deadline = time.monotonic() + timeout_s
        while True:
            self._check_alive()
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
