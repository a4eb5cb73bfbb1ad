"""The bench's command plane: requests validated at the edge, served over Zenoh, and a client for them.

Commands are Zenoh queries on ``maglev/<bench-id>/bench/cmd/<verb>`` with a JSON object payload (the
arguments) and a JSON reply: ``{"ok": true, "t_s": ..., "state": ..., ...}``, or an error reply
``{"ok": false, "error": "..."}`` naming the bad value and what was expected. ``bench/status`` and
``bench/schema`` answer at once (they never wait for a command in progress). The verbs and their
arguments are :data:`COMMANDS` (README "Telemetry" lists them).

:func:`parse_command` is pure; :class:`CommandServer` executes parsed commands on a
:class:`bench.orchestrator.CanBench` one at a time; :class:`BenchClient` is what ``maglev-bench cmd``,
``maglev-bench watch`` and the procedures' plug use.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from bench.config import TelemetryConfig
from bench.telemetry import CommandRefused, Telemetry, endpoint
from bench.telemetry_schema import PayloadError, decode_json, encode_json, schema_document

if TYPE_CHECKING:
    from bench.orchestrator import CanBench

FAULT_KINDS = ("sensor-lost", "sensor-stuck", "sensor-noisy", "sensor-bias", "coil-trip", "coil-stuck", "encoder-lost",
               "frame-drop", "frame-delay", "frame-corrupt", "bus-silent", "clear")
SENSOR_FAULT_KINDS = ("sensor-lost", "sensor-stuck", "sensor-noisy", "sensor-bias")
FRAME_FAULT_KINDS = ("frame-drop", "frame-delay", "frame-corrupt")
# fault -> (lowest, highest value, unit); kinds not listed take no value
FAULT_VALUES: Mapping[str, tuple[int, int, str]] = {
    "sensor-noisy": (1, 5000, "um rms"), "sensor-bias": (-5000, 5000, "um"), "frame-drop": (1, 10000, "frames"),
    "frame-delay": (1, 100, "periods"), "frame-corrupt": (1, 10000, "frames"), "bus-silent": (1, 30000, "ms")}
MAX_RUN_S = 86_400.0


class CommandError(ValueError):
    """A malformed or out-of-range command (the message names the value and what was expected)."""


@dataclass(frozen=True)
class Arg:
    """One argument of a command: its type, range (inclusive) or choices, unit, and whether it is needed."""

    name: str
    type: type
    lo: float | None = None
    hi: float | None = None
    unit: str = ""
    required: bool = True
    choices: tuple[str, ...] = ()
    max_len: int = 0
    doc: str = ""

    def expected(self) -> str:
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.type is bool:
            return "true or false"
        if self.type is str:
            return f"a string of 1-{self.max_len} printable characters"
        kind = "an integer" if self.type is int else "a number"
        if self.lo is not None and self.hi is not None:
            kind += f" in [{self.lo:g}, {self.hi:g}]"
        return f"{kind} {self.unit}".strip()

    def check(self, verb: str, value: Any) -> Any:
        bad = CommandError(f"{verb}: {self.name} = {value!r}: expected {self.expected()}")
        if self.choices:
            if not isinstance(value, str) or value not in self.choices:
                raise bad
            return value
        if self.type is bool:
            if not isinstance(value, bool):
                raise bad
            return value
        if self.type is str:
            if not isinstance(value, str) or not 0 < len(value) <= self.max_len or not value.isprintable():
                raise bad
            return value
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise bad
        if self.type is int and (isinstance(value, float) and not value.is_integer()):
            raise bad
        num = int(value) if self.type is int else float(value)
        if not math.isfinite(num) or (self.lo is not None and num < self.lo) or (self.hi is not None and num > self.hi):
            raise bad
        return num


@dataclass(frozen=True)
class CommandSpec:
    verb: str
    doc: str
    args: tuple[Arg, ...] = ()


COMMANDS: Mapping[str, CommandSpec] = {c.verb: c for c in (
    CommandSpec("levitate", "lift from the pads to the nominal gap"),
    CommandSpec("land", "ramp down to the pads; replies once the tray is down (an error if it was dropped)", (
        Arg("wait", bool, required=False, doc="false: reply as soon as the landing has begun"),)),
    CommandSpec("move", "minimum-jerk move of the tray centre", (
        Arg("distance_m", float, -1.0, 1.5, "m"), Arg("duration_s", float, 0.1, 600.0, "s"),
        Arg("start_s", float, 0.0, MAX_RUN_S, "s", required=False, doc="bench time to start (default: now)"))),
    CommandSpec("pose", "integral pose control on or off", (Arg("on", bool),)),
    CommandSpec("load", "place a point load on the tray (mass 0 removes it; emulator only)", (
        Arg("mass_kg", float, 0.0, 30.0, "kg"), Arg("x_m", float, -0.5, 0.5, "m"), Arg("y_m", float, -0.5, 0.5, "m"))),
    CommandSpec("inject", "inject a fault in the emulated nodes (emulator only)", (
        Arg("fault", str, choices=FAULT_KINDS),
        Arg("channel", int, 0, 19, required=False,
            doc="sensor-*: gap sensor 0-19; coil-trip/coil-stuck: coil-driver side 0 (left) or 1 (right); "
                "frame-*: 0 GAP_LEFT, 1 GAP_RIGHT, 2 POSITION, 3 all sample frames"),
        Arg("value", int, -5000, 30000, required=False,
            doc="sensor-noisy: rms um 1-5000; sensor-bias: um -5000..5000; frame-drop/frame-corrupt: frames "
                "1-10000; frame-delay: periods 1-100; bus-silent: ms 1-30000"))),
    CommandSpec("run-until", "lockstep: advance bench time to t_s (real time: wait for it)", (
        Arg("t_s", float, 0.0, MAX_RUN_S, "s"),)),
    CommandSpec("mark", "put a labelled event on the run's timeline", (Arg("label", str, max_len=120),)),
    CommandSpec("shutdown", "land and stop a bench started by `maglev-bench up`"),
)}


@dataclass(frozen=True)
class Command:
    verb: str
    args: Mapping[str, Any] = field(default_factory=dict)


def parse_command(verb: str, payload: bytes | Mapping[str, Any]) -> Command:
    """A validated command, or CommandError naming what is wrong (unknown verb or argument, missing
    argument, bad type or range, malformed JSON)."""
    spec = COMMANDS.get(verb)
    if spec is None:
        raise CommandError(f"unknown command {verb!r}: expected one of {', '.join(COMMANDS)}")
    if isinstance(payload, bytes | bytearray):
        try:
            raw: Mapping[str, Any] = decode_json(bytes(payload)) if payload.strip() else {}
        except PayloadError as exc:
            raise CommandError(f"{verb}: arguments must be a JSON object ({exc})") from None
    else:
        raw = payload
    known = {a.name: a for a in spec.args}
    unknown = sorted(set(raw) - set(known))
    if unknown:
        raise CommandError(f"{verb}: unknown argument {', '.join(map(repr, unknown))}: expected "
                           f"{', '.join(known) or 'no arguments'}")
    args: dict[str, Any] = {}
    for a in spec.args:
        if a.name not in raw:
            if a.required:
                raise CommandError(f"{verb}: missing argument {a.name!r} ({a.expected()})")
            continue
        args[a.name] = a.check(verb, raw[a.name])
    if verb == "inject":
        _check_inject(args)
    return Command(verb, args)


def _check_inject(args: Mapping[str, Any]) -> None:
    fault = args["fault"]
    needs_channel = (*SENSOR_FAULT_KINDS, "coil-trip", "coil-stuck", *FRAME_FAULT_KINDS)
    if fault in needs_channel and "channel" not in args:
        raise CommandError(f"inject: fault {fault!r} needs a channel")
    if fault not in needs_channel and "channel" in args:
        raise CommandError(f"inject: fault {fault!r} takes no channel")
    if fault in ("coil-trip", "coil-stuck") and args["channel"] not in (0, 1):
        raise CommandError(f"inject: channel = {args['channel']}: expected 0 (left) or 1 (right) for a coil driver")
    if fault in FRAME_FAULT_KINDS and args["channel"] not in (0, 1, 2, 3):
        raise CommandError(f"inject: channel = {args['channel']}: expected 0 (GAP_LEFT), 1 (GAP_RIGHT), 2 (POSITION) "
                           f"or 3 (all sample frames) for {fault}")
    limits = FAULT_VALUES.get(fault)
    if limits is None:
        if "value" in args:
            raise CommandError(f"inject: fault {fault!r} takes no value")
        return
    lo, hi, unit = limits
    if "value" not in args:
        raise CommandError(f"inject: fault {fault!r} needs a value (an integer in [{lo}, {hi}] {unit})")
    if not lo <= args["value"] <= hi:
        raise CommandError(f"inject: value = {args['value']}: expected an integer in [{lo}, {hi}] {unit} for {fault}")


class CommandServer:
    """Serves a running CanBench's commands on its Zenoh session. Every bench operation runs under one
    lock, so commands and any pacing thread never interleave on the bench; :meth:`quiesce` closes the
    plane to commands and takes the bench (a tear-down that must land the tray)."""

    def __init__(self, bench: CanBench, telemetry: Telemetry) -> None:
        self.bench = bench
        self.lock = threading.RLock()
        self.handled = 0
        self.refused = 0
        self._shutdown: threading.Event | None = None
        self._closed: str | None = None
        telemetry.serve("bench/cmd/*", self._on_command, blocking=True)
        telemetry.serve("bench/status", lambda *_: (True, encode_json(self.status())), blocking=False)
        telemetry.serve("bench/schema", lambda *_: (True, encode_json(schema_document())), blocking=False)

    def allow_shutdown(self, stop: threading.Event) -> None:
        """``shutdown`` sets ``stop`` (only ``maglev-bench up`` offers it; a procedure run refuses it)."""
        self._shutdown = stop

    def status(self) -> dict[str, Any]:
        return {"ok": True, **self.bench.status()}

    def quiesce(self, reason: str, timeout_s: float) -> bool:
        """Refuse every command from now on (the reply names ``reason``) and wait up to ``timeout_s`` for
        the one in progress, if any, to finish. True: the caller now holds :attr:`lock` (release it when
        done) and nothing else drives the bench; False: a command is still running after the timeout."""
        self._closed = reason
        return self.lock.acquire(timeout=timeout_s)

    def _check_open(self, cmd: Command) -> None:
        if self._closed is not None and cmd.verb != "shutdown":
            raise CommandError(f"{cmd.verb}: refused, the bench takes no more commands ({self._closed})")

    def _on_command(self, node_topic: str, payload: bytes) -> tuple[bool, bytes]:
        verb = node_topic.rsplit("/", 1)[-1]
        try:
            cmd = parse_command(verb, payload)
            self._check_open(cmd)              # (a tear-down may hold the lock: refuse at once, not after it)
            with self.lock:
                self._check_open(cmd)
                extra = self.execute(cmd)
        except Exception as exc:  # every failure is a reply naming it; the bench goes on
            from bench.orchestrator import BenchError

            self.refused += 1
            if not isinstance(exc, CommandError | BenchError):
                exc = RuntimeError(f"{type(exc).__name__}: {exc}")
            return False, encode_json({"ok": False, "error": str(exc), "command": verb})
        self.handled += 1
        return True, encode_json({**self.status(), **extra, "command": verb})

    def execute(self, cmd: Command) -> dict[str, Any]:
        b, a = self.bench, cmd.args
        if cmd.verb == "levitate":
            b.levitate()
        elif cmd.verb == "land":
            b.land()
            if a.get("wait", True):
                return b.finish_landing()
        elif cmd.verb == "move":
            b.move(a["distance_m"], a["duration_s"], a.get("start_s"))
        elif cmd.verb == "pose":
            b.set_pose_control(a["on"])
        elif cmd.verb == "load":
            b.set_load(a["mass_kg"], a["x_m"], a["y_m"])
        elif cmd.verb == "inject":
            b.inject_fault(a["fault"], a.get("channel", 0), a.get("value", 0))
        elif cmd.verb == "run-until":
            b.run_until(a["t_s"])
        elif cmd.verb == "mark":
            b.event(a["label"], kind="phase")
        elif cmd.verb == "shutdown":
            if self._shutdown is None:
                raise CommandError("shutdown: this bench runs a procedure, which ends by itself; only a bench "
                                   "started with `maglev-bench up` can be shut down from the plane")
            self._shutdown.set()
            return {"shutdown": True}
        return {}


class BenchClient:
    """Commands to a bench over its plane (a Zenoh client session to the bench endpoint)."""

    def __init__(self, tcfg: TelemetryConfig, bench_endpoint: str | None = None) -> None:
        self.telemetry = Telemetry(tcfg, "client", bench_endpoint or endpoint(tcfg.listen_host, tcfg.listen_port),
                                   "client")

    def __enter__(self) -> BenchClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.telemetry.close()

    def command(self, verb: str, timeout_s: float = 30.0, **args: Any) -> dict[str, Any]:
        """Send a command; its reply, or CommandRefused (the bench's error text) / NoBench."""
        cmd = parse_command(verb, args)      # refuse bad input here already, with the same message
        reply = self.telemetry.query(f"bench/cmd/{cmd.verb}", encode_json(dict(cmd.args)), timeout_s)
        return decode_json(reply)

    def status(self, timeout_s: float = 5.0) -> dict[str, Any]:
        return decode_json(self.telemetry.query("bench/status", b"", timeout_s))

    def schema(self, timeout_s: float = 5.0) -> dict[str, Any]:
        return decode_json(self.telemetry.query("bench/schema", b"", timeout_s))

    def wait_ready(self, timeout_s: float = 20.0) -> dict[str, Any]:
        """The bench's status once it answers (it may still be starting)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return self.status(timeout_s=1.0)
            except CommandRefused:
                raise
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)


def run_until_in_steps(client: BenchClient, t_s: float, step_s: float, timeout_per_step_s: float,
                       progress: Callable[[float, str], None] | None = None) -> dict[str, Any]:
    """``run-until`` in steps of ``step_s`` bench seconds, so progress shows and no query waits long."""
    status = client.status()
    now = float(status["t_s"])
    while now < t_s - 1e-9:
        target = min(t_s, now + step_s)
        status = client.command("run-until", timeout_s=timeout_per_step_s, t_s=target)
        now = float(status["t_s"])
        if progress is not None:
            progress(now, str(status.get("state", "")))
    return status
