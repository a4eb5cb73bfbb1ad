"""The bench's command plane: requests validated at the edge, served over Zenoh, and a client for them.

Commands are Zenoh queries on ``maglev/<bench-id>/bench/cmd/<verb>`` (``.../<verb>/by/<user>`` from a
client with a user: with authentication on, the bench's access control lets a user query only the key
with its own name, so the key says who sent it) with a JSON object payload (the arguments), an attachment
naming the client (``{"client": "cmd", "pid": ..., "host": ..., "session": ...}``: what it says of
itself), and a JSON reply: ``{"ok": true, "t_s": ..., "state": ..., ...}``, or an error reply
``{"ok": false, "error": "..."}`` naming the bad value and what was expected. Only concrete keys are
commands: a key with wildcards (``bench/c$*/levitate``) is refused, whatever it matches. Every command is
logged with its sender in ``DIR/commands.jsonl``, and the events it causes name it. ``bench/status``,
``bench/schema`` and ``bench/access/by/<user>`` (may this user command?) answer at once (they never wait
for a command in progress). The verbs and their arguments are :data:`COMMANDS` (README "Telemetry" lists
them).

:func:`parse_command` is pure; :class:`CommandServer` executes parsed commands on a
:class:`bench.orchestrator.CanBench` one at a time; :class:`BenchClient` is what ``maglev-bench cmd``,
``maglev-bench watch`` and the procedures' plug use.
"""

from __future__ import annotations

import json
import math
import os
import socket
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from bench.config import TelemetryConfig
from bench.errors import BenchError
from bench.stop_signal import StopFlag
from bench.telemetry import (
    USERNAME,
    CommandRefused,
    NoBench,
    Request,
    Telemetry,
    authenticates,
    endpoint,
    readonly_users,
)
from bench.telemetry_schema import PayloadError, decode_json, encode_json, schema_document

if TYPE_CHECKING:
    from drivers.frames import ControllerStatus


class CommandableBench(Protocol):
    """What the command plane needs from a bench (:class:`bench.orchestrator.CanBench` is one): its time and
    status, and the operations a command carries out. The plane names no orchestrator, so the orchestrator
    can import the plane without a circle."""

    @property
    def now(self) -> float: ...
    def status(self) -> dict[str, Any]: ...
    def event(self, label: str, t: float | None = None, kind: str = "info") -> None: ...
    def levitate(self, *, source: str = "") -> ControllerStatus: ...
    def land(self, *, source: str = "") -> ControllerStatus: ...
    def finish_landing(self, step_s: float = 0.1) -> dict[str, Any]: ...
    def set_pose_control(self, on: bool, *, source: str = "") -> ControllerStatus: ...
    def move(self, distance_m: float, duration_s: float, start_s: float | None = None, *, source: str = "") -> None:
        ...
    def set_load(self, mass_kg: float, x_m: float, y_m: float, *, source: str = "") -> None: ...
    def inject_fault(self, fault: str, channel: int = 0, value: int = 0, *, source: str = "") -> None: ...
    def run_until(self, t_end: float) -> None: ...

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


def _arg_usage(a: Arg) -> str:
    """``distance_m=<-1..1.5 m>``, ``on=<true|false>``, ``[start_s=<0..86400 s>]`` (optional)."""
    if a.choices:
        value = "|".join(a.choices)
    elif a.type is bool:
        value = "true|false"
    elif a.type is str:
        value = f"text, 1-{a.max_len} chars"
    else:
        kind = "integer " if a.type is int else ""
        value = f"{kind}{a.lo:g}..{a.hi:g}" if a.lo is not None and a.hi is not None else kind.strip() or "number"
        value += f" {a.unit}" if a.unit else ""
    text = f"{a.name}=<{value}>"
    return text if a.required else f"[{text}]"


def usage_text(width: int = 100) -> str:
    """Every verb of :data:`COMMANDS` with its arguments, ranges and units (and ``status``/``schema``),
    from the validators themselves: what ``maglev-bench cmd --help`` prints."""
    import textwrap

    lines = ["verbs and their arguments (KEY=VALUE; [optional]):"]
    entries: list[tuple[str, str, tuple[str, ...]]] = [
        ("status", "the bench's time, state and fault (answers at once, even during a run-until)", ()),
        ("schema", "the telemetry plane's keys and payload layouts (JSON)", ())]
    for spec in COMMANDS.values():
        # (inject's value: the ranges its check applies per fault kind, FAULT_VALUES)
        notes = tuple(f"{a.name}: {a.doc}" for a in spec.args if a.doc and (spec.verb, a.name) != ("inject", "value"))
        if spec.verb == "inject":
            notes = (*notes, "value, by fault: " + "; ".join(f"{k} {lo}..{hi} {unit}"
                                                            for k, (lo, hi, unit) in FAULT_VALUES.items())
                     + "; the others take none")
        entries.append((" ".join([spec.verb, *(_arg_usage(a) for a in spec.args)]), spec.doc, notes))
    for head, doc, notes in entries:
        lines += textwrap.wrap(head, width=width, initial_indent="  ", subsequent_indent="      ",
                               break_on_hyphens=False)
        for text in (doc, *notes):
            lines += textwrap.wrap(text, width=width, initial_indent="      ", subsequent_indent="        ")
    return "\n".join(lines)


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


MAX_ATTACHMENT = 512
_CHUNK_WILDCARDS = ("*", "$")


@dataclass(frozen=True)
class Sender:
    """Who sent a command: ``user`` from the key (``by/<user>``; checked by Zenoh's access control when
    ``verified``), the rest as the client said of itself in the query's attachment (unverified)."""

    user: str = ""
    verified: bool = False
    client: str = ""
    pid: int | None = None
    host: str = ""
    session: str = ""

    def short(self) -> str:
        """For an event label: ``cmd, user alice``; without a user, the session it said it was
        (``plug, session 1a2b3c4d``, the first 8 hex digits; the full id is in ``commands.jsonl``);
        ``unidentified client`` when it said nothing."""
        who = self.client or "unidentified client"
        if self.user:
            who += f", user {self.user}" + ("" if self.verified else " (unauthenticated)")
        elif self.session:
            who += f", session {self.session[:8]}"
        return who

    def describe(self) -> str:
        parts = [self.short()]
        if self.pid is not None:
            parts.append(f"pid {self.pid}" + (f" on {self.host}" if self.host else ""))
        if self.session:
            parts.append(f"session {self.session}")
        return ", ".join(parts)

    def as_dict(self) -> dict[str, Any]:
        return {"user": self.user or None, "verified": self.verified, "client": self.client or None,
                "pid": self.pid, "host": self.host or None, "session": self.session or None}


def parse_sender(attachment: bytes, user: str, verified: bool) -> Sender:
    """The sender of a query from its key's user and its attachment (which anyone can write: only short,
    printable, well-typed fields are kept, the rest is dropped)."""
    fields: dict[str, Any] = {}
    if 0 < len(attachment) <= MAX_ATTACHMENT:
        try:
            raw = json.loads(attachment.decode("utf-8"))
        except (UnicodeDecodeError, ValueError):
            raw = None
        if isinstance(raw, dict):
            for name, limit in (("client", 32), ("host", 64), ("session", 32)):
                value = raw.get(name)
                if isinstance(value, str) and 0 < len(value) <= limit and value.isprintable():
                    fields[name] = value
            pid = raw.get("pid")
            if isinstance(pid, int) and not isinstance(pid, bool) and 0 < pid < 2**31:
                fields["pid"] = pid
    return Sender(user=user, verified=verified and bool(user), **fields)


def command_key(node_topic: str) -> tuple[str, str]:
    """``(verb, user)`` of a command's key ``bench/cmd/<verb>`` or ``bench/cmd/<verb>/by/<user>``; a key
    with wildcards, or of another shape, is a CommandError (a queryable on ``bench/cmd/**`` answers every
    query that intersects it, e.g. ``bench/c$*/levitate`` or ``**``: only concrete keys are commands)."""
    parts = node_topic.split("/")
    if any(w in chunk for chunk in parts for w in _CHUNK_WILDCARDS):
        raise CommandError(f"{node_topic!r}: a command goes to one concrete key, bench/cmd/<verb>[/by/<user>], "
                           f"not a key expression with wildcards")
    if len(parts) == 3 and parts[:2] == ["bench", "cmd"]:
        return parts[2], ""
    if len(parts) == 5 and parts[:2] == ["bench", "cmd"] and parts[3] == "by" and USERNAME.fullmatch(parts[4]):
        return parts[2], parts[4]
    raise CommandError(f"{node_topic!r}: expected bench/cmd/<verb> or bench/cmd/<verb>/by/<user>")


class CommandServer:
    """Serves a running bench's commands (a :class:`CommandableBench`) on its Zenoh session. Every bench
    operation runs under one lock, so commands and any pacing thread never interleave on the bench;
    :meth:`quiesce` closes the plane to commands and takes the bench (a tear-down that must land the tray)."""

    def __init__(self, bench: CommandableBench, telemetry: Telemetry, log_path: Path | None = None) -> None:
        self.bench = bench
        self.lock = threading.RLock()
        self.handled = 0
        self.refused = 0
        self._shutdown: StopFlag | None = None
        self._closed: str | None = None
        tcfg = telemetry.cfg
        self.verified = authenticates(tcfg)     # the key's user is checked by the endpoint's access control
        self.readonly = set(readonly_users(tcfg))
        self.log_path = log_path
        self._log_lock = threading.Lock()
        telemetry.serve_requests("bench/cmd/**", self._on_command, blocking=True)
        telemetry.serve("bench/status", lambda *_: (True, encode_json(self.status())), blocking=False)
        telemetry.serve("bench/schema", lambda *_: (True, encode_json(schema_document())), blocking=False)
        telemetry.serve("bench/access/**", self._on_access, blocking=False)

    def allow_shutdown(self, stop: StopFlag) -> None:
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

    def _on_access(self, node_topic: str, _payload: bytes) -> tuple[bool, bytes]:
        """``bench/access/by/<user>``: whether that user may command (a read-only user is told at once; the
        endpoint's access control drops its command queries without an answer)."""
        parts = node_topic.split("/")
        if len(parts) != 4 or parts[2] != "by" or USERNAME.fullmatch(parts[3]) is None:
            return False, encode_json({"ok": False, "error": f"{node_topic!r}: expected bench/access/by/<user>"})
        user = parts[3]
        return True, encode_json({"ok": True, "user": user, "may_command": user not in self.readonly,
                                  "authenticated": self.verified})

    def _on_command(self, request: Request) -> tuple[bool, bytes]:
        verb = request.node_topic.rsplit("/", 1)[-1]
        sender = parse_sender(request.attachment, "", False)
        try:
            verb, user = command_key(request.node_topic)
            sender = parse_sender(request.attachment, user, self.verified)
            if user in self.readonly:
                raise CommandError(f"{verb}: user {user!r} may only watch this bench (telemetry.acl_readonly_users)")
            cmd = parse_command(verb, request.payload)
            self._check_open(cmd)              # (a tear-down may hold the lock: refuse at once, not after it)
            with self.lock:
                self._check_open(cmd)
                before = self.bench.status()["state"]
                extra = self.execute(cmd, sender)
        except Exception as exc:  # every failure is a reply naming it; the bench goes on
            self.refused += 1
            if not isinstance(exc, CommandError | BenchError):
                exc = RuntimeError(f"{type(exc).__name__}: {exc}")
            self._log(verb, request.payload, sender, str(exc))
            return False, encode_json({"ok": False, "error": str(exc), "command": verb})
        self.handled += 1
        self._log(verb, request.payload, sender, None)
        return True, encode_json({**self.status(), "state_before": before, **extra, "command": verb})

    def _log(self, verb: str, payload: bytes, sender: Sender, error: str | None) -> None:
        """One line per command in ``DIR/commands.jsonl``: when, what, from whom, and the outcome."""
        if self.log_path is None:
            return
        line = {"wall_time": round(time.time(), 3), "t_s": round(self.bench.now, 6), "command": verb[:64],
                "args": payload[:512].decode("utf-8", "replace"), "from": sender.as_dict(), "sender": sender.describe(),
                "ok": error is None, **({"error": error} if error is not None else {})}
        with self._log_lock, self.log_path.open("a") as f:
            f.write(json.dumps(line) + "\n")

    def execute(self, cmd: Command, sender: Sender | None = None) -> dict[str, Any]:
        """Carry out a parsed command; what the reply adds to the bench's status. The events it causes name
        ``sender`` (``(from cmd, user alice)``). A controller request (levitate, land, pose) replies with the
        state the controller acknowledged it in (LIFTING after a levitate): the state in ``controller.bin``
        lags by up to 50 periods."""
        from controller.statemachine import State

        b, a = self.bench, cmd.args
        by = sender.short() if sender is not None else ""
        if cmd.verb == "land":
            ack = b.land(source=by)
            if a.get("wait", True):
                return {"state": State(int(ack.state)).name, **b.finish_landing()}
            return {"state": State(int(ack.state)).name}
        if cmd.verb in ("levitate", "pose"):
            ack = b.levitate(source=by) if cmd.verb == "levitate" else b.set_pose_control(a["on"], source=by)
            return {"state": State(int(ack.state)).name}
        if cmd.verb == "move":
            b.move(a["distance_m"], a["duration_s"], a.get("start_s"), source=by)
        elif cmd.verb == "load":
            b.set_load(a["mass_kg"], a["x_m"], a["y_m"], source=by)
        elif cmd.verb == "inject":
            b.inject_fault(a["fault"], a.get("channel", 0), a.get("value", 0), source=by)
        elif cmd.verb == "run-until":
            b.run_until(a["t_s"])
        elif cmd.verb == "mark":
            b.event(a["label"] + (f" (from {by})" if by else ""), kind="phase")
        elif cmd.verb == "shutdown":
            if self._shutdown is None:
                raise CommandError("shutdown: this bench runs a procedure, which ends by itself; only a bench "
                                   "started with `maglev-bench up` can be shut down from the plane")
            b.event("shutdown" + (f" (from {by})" if by else ""), kind="command")
            self._shutdown.set()
            return {"shutdown": True}
        return {}


class BenchClient:
    """Commands to a bench over its plane (a Zenoh client session to the bench endpoint). ``label`` names
    this client in the bench's log (``cmd``, ``plug``, ...); with ``telemetry.auth_user`` its commands go to
    the keys of that user."""

    def __init__(self, tcfg: TelemetryConfig, bench_endpoint: str | None = None, *, label: str = "client") -> None:
        self.user = tcfg.auth_user
        self.telemetry = Telemetry(tcfg, "client", bench_endpoint or endpoint(tcfg.listen_host, tcfg.listen_port),
                                   "client")
        self.attachment = json.dumps({"client": label[:32], "pid": os.getpid(), "host": socket.gethostname()[:64],
                                      "session": self.telemetry.session_id[:32]}).encode()
        self._may_command: bool | None = None

    def __enter__(self) -> BenchClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.telemetry.close()

    def command(self, verb: str, timeout_s: float = 30.0, **args: Any) -> dict[str, Any]:
        """Send a command; its reply, or CommandRefused (the bench's error text, or this user may only
        watch) / NoBench."""
        cmd = parse_command(verb, args)      # refuse bad input here already, with the same message
        if self.user and not self.may_command():
            raise CommandRefused(f"{cmd.verb}: user {self.user!r} may only watch this bench "
                                 f"(telemetry.acl_readonly_users at the bench)")
        key = f"bench/cmd/{cmd.verb}" + (f"/by/{self.user}" if self.user else "")
        reply = self.telemetry.query(key, encode_json(dict(cmd.args)), timeout_s, attachment=self.attachment)
        return decode_json(reply)

    def may_command(self, timeout_s: float = 5.0) -> bool:
        """Whether this client's user may command (asked once; a bench that does not answer is assumed to
        allow it, and its access control decides)."""
        if self._may_command is None:
            try:
                reply = decode_json(self.telemetry.query(f"bench/access/by/{self.user}", b"", timeout_s))
                self._may_command = bool(reply.get("may_command", True))
            except (NoBench, CommandRefused):
                self._may_command = True
        return self._may_command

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
