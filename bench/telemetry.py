"""The one module that knows Zenoh: sessions, publishers, subscribers, queryables and liveliness.

Topology (README "Telemetry"): the bench (orchestrator) is a Zenoh peer listening on the bench endpoint
``tcp/<telemetry.listen_host>:<telemetry.listen_port>`` (127.0.0.1:7457 by default), its only listener;
every process of the bench (controller, emulator, recorder) and every tool (``maglev-bench cmd|watch``, the
procedures' plug, an independent subscriber) is a Zenoh client of that endpoint, which routes between its
clients. So the one listener is the one place that authenticates and checks access (:func:`access_control`).
Multicast scouting and gossip are always off. A router (``telemetry.connect``, :mod:`bench.router`) joins a
lab network.

Payload layouts and keys are in :mod:`bench.telemetry_schema` (pure); this module only moves bytes.
Every session is closed explicitly (``close``/context manager): an open callback subscriber would keep
the interpreter from exiting.
"""

from __future__ import annotations

import contextlib
import json
import queue
import re
import socket
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import zenoh

from bench.config import TelemetryConfig
from bench.telemetry_schema import (
    controller_batches,
    encode_batch,
    encode_json,
    event,
    key,
    plant_batches,
    split_key,
)

Role = Literal["bench", "process", "client", "router"]
QUERY_TIMEOUT_S = 10.0
SUBSCRIBER_WAIT_S = 5.0     # a recorded run: a topic's first batch waits this long for the recorder at most


class TelemetryError(RuntimeError):
    """The telemetry plane could not do what was asked (the message says what and why)."""


class CommandRefused(TelemetryError):
    """The bench answered a command with an error (bad arguments, or not possible now)."""


class NoBench(TelemetryError):
    """Nobody answered: no bench at that endpoint and id, or it did not reply in time."""


class AuthRefused(TelemetryError):
    """The endpoint is there but refused this session: no credentials, wrong ones, or (tls) the certificate."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (for ``telemetry.listen_port = 0``)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def endpoint(host: str, port: int) -> str:
    return f"tcp/[{host}]:{port}" if ":" in host else f"tcp/{host}:{port}"


def port_free(host: str, port: int) -> bool:
    """Whether nobody listens on host:port (SO_REUSEADDR: connections in TIME_WAIT do not count)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


#: Zenoh 1.x access-control message kinds (``access_control/rules/*/messages``).
ACL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
                "declare_liveliness_subscriber", "liveliness_query")
USERNAME = re.compile(r"[A-Za-z0-9_.-]{1,64}")      # (no key-expression wildcards: a user names a key chunk)
LOOPBACK_HOSTS = ("127.0.0.1", "::1", "localhost")


def read_secret(path: str, key: str) -> str:
    """The first line of a secret file (a password, a token); refused when other users may read it."""
    from drivers.hub_token import PrivateFileError, read_private_file

    try:
        return read_private_file(path).strip()
    except PrivateFileError as exc:
        raise TelemetryError(f"{key} = {path!r}: {exc}") from None


def dictionary_users(path: str) -> list[str]:
    """The user names of a Zenoh user/password dictionary (``user:password`` per line; blank lines and
    ``#`` comments skipped). A malformed line is named by its number, never by its content."""
    text = read_secret(path, "telemetry.auth_dictionary_file")
    users = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        user, sep, password = line.partition(":")
        if not sep or not password or USERNAME.fullmatch(user) is None:
            raise TelemetryError(f"telemetry.auth_dictionary_file = {path!r}, line {n}: expected user:password "
                                 f"with a user name of 1-64 letters, digits, '_', '.' or '-'")
        users.append(user)
    return users


def access_control(tcfg: TelemetryConfig, users: Sequence[str], *, tls_upstream: bool) -> dict[str, Any]:
    """The ``access_control`` block of an authenticating listener (the bench endpoint, or a router of the
    plane): everything not allowed here is denied (``default_permission: deny``; a Zenoh deny rule only
    matches keys it includes, so a wildcard query such as ``bench/c$*/levitate`` would pass a deny-list).

    - the bench's own user (``telemetry.auth_user``: its processes, the procedures' plug) may do anything
      under ``maglev/<bench-id>/``;
    - every other user of the dictionary may subscribe, query liveliness, ``bench/status`` and
      ``bench/schema``, receive what the bench sends, and ask ``bench/access/by/<itself>``;
    - a user not in ``telemetry.acl_readonly_users`` may also command, but only on its own key
      ``bench/cmd/<verb>/by/<itself>``: the key names the sender, and Zenoh checks the name is the
      authenticated one;
    - ``tls_upstream``: the router the bench connects to (``telemetry.connect = "tls/..."``, its certificate
      checked against ``telemetry.tls_root_ca_file``; the bench's own listener speaks only tcp) relays its
      users' commands and subscriptions (it runs this same block for them: ``python -m bench.router``).

    Nobody but the bench publishes, declares queryables or liveliness tokens, or queries the recorder."""
    root = f"maglev/{tcfg.bench_id}"
    readonly = set(readonly_users(tcfg))
    others = [u for u in users if u != tcfg.auth_user]
    ingress, egress = ["ingress"], ["egress"]
    rules: list[dict[str, Any]] = [
        {"id": "bench", "permission": "allow", "flows": [*ingress, *egress], "messages": list(ACL_MESSAGES),
         "key_exprs": [f"{root}/**"]},
        {"id": "watch", "permission": "allow", "flows": ingress,
         "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
         "key_exprs": [f"{root}/**"]},
        {"id": "read", "permission": "allow", "flows": ingress, "messages": ["query"],
         "key_exprs": [f"{root}/bench/status", f"{root}/bench/schema"]},
        {"id": "receive", "permission": "allow", "flows": egress, "messages": list(ACL_MESSAGES),
         "key_exprs": [f"{root}/**"]},
    ]
    subjects: list[dict[str, Any]] = [{"id": "bench", "usernames": [tcfg.auth_user]}]
    policies: list[dict[str, Any]] = [{"rules": ["bench"], "subjects": ["bench"]}]
    if others:
        subjects.append({"id": "users", "usernames": others})
        policies.append({"rules": ["watch", "read", "receive"], "subjects": ["users"]})
    for i, user in enumerate(others):
        own = [f"{root}/bench/access/by/{user}"]
        if user not in readonly:
            own.append(f"{root}/bench/cmd/*/by/{user}")
        rules.append({"id": f"own-{i}", "permission": "allow", "flows": ingress, "messages": ["query"],
                      "key_exprs": own})
        subjects.append({"id": f"user-{i}", "usernames": [user]})
        policies.append({"rules": [f"own-{i}"], "subjects": [f"user-{i}"]})
    if tls_upstream:
        rules.append({"id": "relay", "permission": "allow", "flows": ingress, "messages": ["query"],
                      "key_exprs": [f"{root}/bench/cmd/*/by/*", f"{root}/bench/access/by/*"]})
        subjects.append({"id": "router", "link_protocols": ["tls"]})
        policies.append({"rules": ["watch", "read", "receive", "relay"], "subjects": ["router"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def readonly_users(tcfg: TelemetryConfig) -> list[str]:
    return [u.strip() for u in tcfg.acl_readonly_users.split(",") if u.strip()]


def authenticates(tcfg: TelemetryConfig) -> bool:
    """Whether the bench's endpoint (and a router run from this configuration) refuses unknown users."""
    return bool(tcfg.auth_dictionary_file)


def _auth(conf: zenoh.Config, tcfg: TelemetryConfig, role: Role) -> None:
    """Zenoh 1.x user/password authentication (``transport/auth/usrpwd``: ``user``, ``password``,
    ``dictionary_file``) and access control, from the telemetry config. The password is read from its file
    (only its owner may read it), never from the config itself. A listener (the bench, a router) that
    authenticates gets :func:`access_control`; the others only present their user."""
    listener = role in ("bench", "router")
    if listener and tcfg.auth_user and not tcfg.auth_dictionary_file:
        raise TelemetryError(f"telemetry.auth_user = {tcfg.auth_user!r} without telemetry.auth_dictionary_file: a "
                             f"bench (or router) that authenticates must also check the users that connect to it "
                             f"(Zenoh then refuses every connection); set telemetry.auth_dictionary_file")
    if listener and tcfg.auth_dictionary_file and not tcfg.auth_user:
        raise TelemetryError("telemetry.auth_dictionary_file without telemetry.auth_user: the bench's own processes "
                             "need a user of the dictionary (telemetry.auth_user, telemetry.auth_password_file)")
    if tcfg.auth_user:
        if not tcfg.auth_password_file:
            raise TelemetryError(f"telemetry.auth_user = {tcfg.auth_user!r} needs telemetry.auth_password_file")
        password = read_secret(tcfg.auth_password_file, "telemetry.auth_password_file")
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(tcfg.auth_user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    if not listener or not tcfg.auth_dictionary_file:
        return
    users = dictionary_users(tcfg.auth_dictionary_file)
    if tcfg.auth_user not in users:
        raise TelemetryError(f"telemetry.auth_user = {tcfg.auth_user!r} is not in telemetry.auth_dictionary_file = "
                             f"{tcfg.auth_dictionary_file!r}: the bench's own processes could not connect")
    unknown = sorted(set(readonly_users(tcfg)) - set(users))
    if unknown:
        raise TelemetryError(f"telemetry.acl_readonly_users = {tcfg.acl_readonly_users!r}: {', '.join(unknown)} "
                             f"not in telemetry.auth_dictionary_file")
    conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(tcfg.auth_dictionary_file))
    tls_upstream = role == "bench" and tcfg.connect.startswith("tls/")
    conf.insert_json5("access_control", json.dumps(access_control(tcfg, users, tls_upstream=tls_upstream)))


def _tls(conf: zenoh.Config, tcfg: TelemetryConfig, role: Role, listen: str) -> None:
    """TLS (``transport/link/tls``): the CA that signed the certificate of whatever this session connects
    to over ``tls/`` (a router), and, for a router listening on ``tls/``, its own certificate and key."""
    if tcfg.tls_root_ca_file:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(tcfg.tls_root_ca_file))
    if role == "router" and listen.startswith("tls/"):
        if not (tcfg.tls_cert_file and tcfg.tls_key_file):
            raise TelemetryError(f"a router listening on {listen} needs telemetry.tls_cert_file and "
                                 f"telemetry.tls_key_file (its certificate, signed by the CA the bench and the "
                                 f"tools trust, and its private key)")
        read_secret(tcfg.tls_key_file, "telemetry.tls_key_file")      # (only its owner may read the key)
        conf.insert_json5("transport/link/tls/listen_certificate", json.dumps(tcfg.tls_cert_file))
        conf.insert_json5("transport/link/tls/listen_private_key", json.dumps(tcfg.tls_key_file))


def zenoh_config(tcfg: TelemetryConfig, role: Role, bench_endpoint: str) -> zenoh.Config:
    """The session config for one role; never multicast scouting or gossip, never a listener but the
    bench endpoint (or a router's), never a non-loopback listener unless ``telemetry.listen_host`` says so.

    - ``bench``: a peer listening on ``bench_endpoint`` and connecting to ``telemetry.connect`` (a router);
    - ``process`` (the controller, the emulator, the recorder) and ``client`` (tools, the plug): clients of
      ``bench_endpoint`` that listen nowhere (the bench's peer routes between its clients);
    - ``router``: a Zenoh router listening on ``bench_endpoint`` (``python -m bench.router``).
    """
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("adminspace/enabled", "false")
    _auth(conf, tcfg, role)
    _tls(conf, tcfg, role, bench_endpoint)
    if role in ("client", "process"):
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([bench_endpoint]))
        return conf
    conf.insert_json5("mode", json.dumps("router" if role == "router" else "peer"))
    conf.insert_json5("listen/endpoints", json.dumps([bench_endpoint]))
    conf.insert_json5("connect/endpoints", json.dumps([tcfg.connect] if role == "bench" and tcfg.connect else []))
    return conf


def open_bench_plane(tcfg: TelemetryConfig) -> tuple[TelemetryConfig, Telemetry]:
    """The bench's own plane: its port (``listen_port``, or a free one for 0) checked free, the bench's
    session listening there; (the configuration with the port chosen, the session). BenchStartError naming
    the port in use, or what Zenoh refused."""
    from dataclasses import replace

    from bench.errors import BenchStartError

    port = tcfg.listen_port or free_port(tcfg.listen_host)
    if not port_free(tcfg.listen_host, port):
        raise BenchStartError(f"telemetry.listen_port = {port}: {tcfg.listen_host}:{port} is in use (another "
                              f"bench?); choose another port, or 0 for any free one")
    tcfg = replace(tcfg, listen_port=port)
    try:
        return tcfg, Telemetry(tcfg, "bench", endpoint(tcfg.listen_host, port), "bench")
    except TelemetryError as exc:
        raise BenchStartError(str(exc)) from None


def reachable(ep: str, timeout_s: float = 1.0) -> bool:
    """Whether something accepts TCP connections at a ``tcp/`` or ``tls/`` endpoint."""
    proto, _, address = ep.partition("/")
    host, _, port = address.rpartition(":")
    if proto not in ("tcp", "tls") or not port.isdigit():
        return False
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            return True
    except OSError:
        return False


def _refused(tcfg: TelemetryConfig, ep: str) -> TelemetryError:
    """Why a client could not open its session: nobody there, or an endpoint that refused it."""
    if not reachable(ep):
        return NoBench(f"no bench listening at {ep} (is `maglev-bench up` running? a run's endpoint is in its "
                       f"DIR/telemetry.json)")
    tls = " or its TLS certificate was not accepted (telemetry.tls_root_ca_file)," if ep.startswith("tls/") else ""
    if tcfg.auth_user:
        return AuthRefused(f"authentication refused by {ep} for user {tcfg.auth_user!r}:{tls} the password does not "
                           f"match or the user is not in the bench's telemetry.auth_dictionary_file (a bench "
                           f"without authentication refuses every user: then connect without --user)")
    return AuthRefused(f"authentication refused by {ep}:{tls} the bench requires a user and a password "
                       f"(--user NAME --password-file FILE, or telemetry.auth_user and telemetry.auth_password_file)")


@dataclass(frozen=True)
class Request:
    """A query as a queryable got it: ``node_topic`` under the bench id (as the querier wrote it: it may hold
    wildcards), its payload and its attachment (empty when none)."""

    node_topic: str
    payload: bytes
    attachment: bytes = b""


@dataclass(frozen=True)
class Sample:
    """A received message: ``node_topic`` is ``<node>/<topic>`` under the bench id."""

    node_topic: str
    payload: bytes
    received_wall_s: float


class Telemetry:
    """One Zenoh session of one bench process (context manager), with its liveliness token."""

    def __init__(self, tcfg: TelemetryConfig, role: Role, bench_endpoint: str, name: str, *,
                 announce: bool = True) -> None:
        self.cfg = tcfg
        self.bench_id = tcfg.bench_id
        self.name = name
        self.endpoint = bench_endpoint
        try:
            self.session = zenoh.open(zenoh_config(tcfg, role, bench_endpoint))
        except zenoh.ZError as exc:
            if role in ("client", "process"):
                raise _refused(tcfg, bench_endpoint) from None
            raise TelemetryError(f"cannot open the Zenoh session ({role}, endpoint {bench_endpoint}): {exc}") \
                from None
        self._declared: list[Any] = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._lock = threading.Lock()
        self._closed = False
        self._role = role
        if announce:
            self.announce()

    def announce(self) -> None:
        """Declare this process's liveliness token ``alive/<name>`` (clients have none)."""
        if self._role != "client":
            self._declared.append(self.session.liveliness().declare_token(key(self.bench_id, f"alive/{self.name}")))

    def __enter__(self) -> Telemetry:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare everything, then close the session (safe to call twice)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            for entity in reversed([*self._declared, *self._publishers.values()]):
                with contextlib.suppress(Exception):
                    entity.undeclare()
            self._declared.clear()
            self._publishers.clear()
        with contextlib.suppress(Exception):
            self.session.close()

    @property
    def closed(self) -> bool:
        return self._closed

    # --- publishing --------------------------------------------------------------------------------------
    def put(self, node_topic: str, payload: bytes, *, reliable_block: bool = True,
            await_subscriber_s: float = 0.0) -> None:
        """Publish one message; high-rate batches block rather than drop when the network is congested
        (they are sent from a publisher thread, never from a control loop). ``await_subscriber_s``: on a
        topic's first message, wait up to this long for a matching subscriber (the recorder), so the first
        batches are not published into the void while the peers are still meshing."""
        with self._lock:
            if self._closed:
                return
            pub = self._publishers.get(node_topic)
            fresh = pub is None
            if pub is None:
                pub = self.session.declare_publisher(
                    key(self.bench_id, node_topic),
                    congestion_control=zenoh.CongestionControl.BLOCK if reliable_block
                    else zenoh.CongestionControl.DROP)
                self._publishers[node_topic] = pub
        if fresh and await_subscriber_s > 0:
            deadline = time.monotonic() + await_subscriber_s
            while not _matching(pub) and time.monotonic() < deadline:
                time.sleep(0.002)
        pub.put(payload)

    def put_json(self, node_topic: str, obj: Mapping[str, Any]) -> None:
        self.put(node_topic, encode_json(obj))

    # --- receiving ---------------------------------------------------------------------------------------
    def subscribe(self, pattern: str, on_sample: Callable[[Sample], None]) -> None:
        """Call ``on_sample`` for every message on ``maglev/<bench-id>/<pattern>`` (a Zenoh thread calls it:
        keep it short, hand work to a queue)."""
        def callback(sample: zenoh.Sample) -> None:
            try:
                _, node_topic = split_key(str(sample.key_expr))
            except ValueError:
                return
            on_sample(Sample(node_topic, sample.payload.to_bytes(), time.monotonic()))

        self._declared.append(self.session.declare_subscriber(key(self.bench_id, pattern), callback))

    def alive(self, pattern: str = "*", timeout_s: float = 1.0) -> list[str]:
        """Names of the bench processes whose liveliness tokens match ``alive/<pattern>``."""
        names = []
        for reply in self.session.liveliness().get(key(self.bench_id, f"alive/{pattern}"), timeout=timeout_s):
            if reply.ok is not None:
                names.append(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        return sorted(names)

    def wait_alive(self, names: set[str], timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            seen = set(self.alive(timeout_s=0.5))
            if names <= seen:
                return
            if time.monotonic() > deadline:
                raise TelemetryError(f"no liveliness token within {timeout_s:.0f} s from "
                                     f"{', '.join(sorted(names - seen))} (bench {self.bench_id!r})")
            time.sleep(0.005)       # (a liveliness query answers in microseconds)

    # --- queries -----------------------------------------------------------------------------------------
    def serve(self, pattern: str, handle: Callable[[str, bytes], tuple[bool, bytes]], *,
              blocking: bool) -> None:
        """Answer queries on ``maglev/<bench-id>/<pattern>``: ``handle(node_topic, payload) -> (ok, reply)``.

        ``blocking=False``: answered in Zenoh's callback thread (quick handlers only). ``blocking=True``:
        queued and answered one at a time by a thread of this session (commands that take time)."""
        self.serve_requests(pattern, lambda r: handle(r.node_topic, r.payload), blocking=blocking)

    def serve_requests(self, pattern: str, handle: Callable[[Request], tuple[bool, bytes]], *,
                       blocking: bool) -> None:
        """:meth:`serve` with the whole request: its key (``node_topic`` may hold wildcards: a queryable
        on a pattern answers every query that intersects it), payload and attachment."""
        def answer(query: zenoh.Query) -> None:
            try:
                _, node_topic = split_key(str(query.key_expr))
                payload = query.payload.to_bytes() if query.payload is not None else b""
                attachment = query.attachment.to_bytes() if query.attachment is not None else b""
                ok, reply = handle(Request(node_topic, payload, attachment))
            except Exception as exc:  # a handler bug becomes an error reply, never a dead queryable
                ok, reply = False, encode_json({"ok": False, "error": f"{type(exc).__name__}: {exc}"})
            with contextlib.suppress(Exception):
                if ok:
                    query.reply(query.key_expr, reply)
                else:
                    query.reply_err(reply)
            with contextlib.suppress(Exception):
                query.drop()

        if not blocking:
            self._declared.append(self.session.declare_queryable(key(self.bench_id, pattern), answer))
            return
        pending: queue.SimpleQueue[zenoh.Query | None] = queue.SimpleQueue()
        self._declared.append(self.session.declare_queryable(key(self.bench_id, pattern), pending.put))

        def worker() -> None:
            while not self._closed:
                try:
                    q = pending.get(timeout=0.1)
                except queue.Empty:
                    continue
                if q is not None:
                    answer(q)

        th = threading.Thread(target=worker, name=f"zenoh-serve-{pattern}", daemon=True)
        th.start()
        self._declared.append(_Joiner(th))

    @property
    def session_id(self) -> str:
        """This session's Zenoh id (hex)."""
        return str(self.session.info.zid())

    def query(self, node_topic: str, payload: bytes = b"", timeout_s: float = QUERY_TIMEOUT_S, *,
              attachment: bytes | None = None) -> bytes:
        """Ask the bench; the reply's payload, CommandRefused on an error reply, NoBench on none."""
        for reply in self.session.get(key(self.bench_id, node_topic), payload=payload, timeout=timeout_s,
                                      attachment=attachment):
            if reply.ok is not None:
                return bytes(reply.ok.payload.to_bytes())
            if reply.err is not None:
                raise CommandRefused(_error_text(reply.err.payload.to_bytes()))
        raise NoBench(f"no answer to {node_topic!r} from bench {self.bench_id!r} at {self.endpoint} "
                      f"within {timeout_s:.1f} s")


def _matching(pub: zenoh.Publisher) -> bool:
    """Whether a subscriber matches (zenoh-python returns a MatchingStatus; its stub says bool)."""
    status: object = pub.matching_status
    return bool(getattr(status, "matching", status))


def _error_text(payload: bytes) -> str:
    try:
        obj = json.loads(payload.decode())
        return str(obj.get("error", obj)) if isinstance(obj, dict) else str(obj)
    except (UnicodeDecodeError, json.JSONDecodeError):
        return payload.decode(errors="replace")


class _Joiner:
    """Lets a session's worker thread be 'undeclared' with the rest (joined after the session stops)."""

    def __init__(self, thread: threading.Thread) -> None:
        self.thread = thread

    def undeclare(self) -> None:
        self.thread.join(1.0)


# --- a process's telemetry: row blocks and events, published by a thread off the control loop ----------

RowKind = Literal["plant", "controller"]
Batcher = Callable[[npt.NDArray[np.void]], dict[str, npt.NDArray[np.float64]]]
_BATCHERS: Mapping[str, Batcher] = {
    "plant": plant_batches, "controller": controller_batches}


class ProcessTelemetry:
    """What a bench process publishes: its per-period rows (as the documented batch topics) and its
    events. The loop only enqueues (a copied block of rows, an event tuple); a thread converts, batches
    every ``telemetry.batch_s`` and publishes. ``close`` drains the queue, sends ``<node>/eos`` with the
    row counts, and closes the session."""

    def __init__(self, telemetry: Telemetry, kind: RowKind, batcher: Batcher | None = None) -> None:
        """``batcher``: rows -> the topics' matrices (default: the tray's for ``kind``; the EMS rig's processes
        name theirs, ``bench.telemetry_schema.ems_plant_batches`` and ``ems_controller_batches``)."""
        self.telemetry = telemetry
        self.kind = kind
        self._batcher = batcher if batcher is not None else _BATCHERS[kind]
        self._queue: queue.SimpleQueue[tuple[str, Any] | None] = queue.SimpleQueue()
        self.rows_published: dict[str, int] = {}
        self.errors: list[str] = []
        self._thread = threading.Thread(target=self._run, name=f"telemetry-{kind}", daemon=True)
        self._thread.start()

    # called from the loop: cheap
    def rows(self, block: npt.NDArray[np.void]) -> None:
        self._queue.put(("rows", block))

    def event(self, t_s: float, kind: str, text: str) -> None:
        self._queue.put(("event", (t_s, kind, text)))

    def _run(self) -> None:
        pending: list[npt.NDArray[np.void]] = []
        last = time.monotonic()
        done = False
        while not done:
            try:
                item = self._queue.get(timeout=self.telemetry.cfg.batch_s)
            except queue.Empty:
                item = ("tick", None)
            if item is None:
                done = True
            elif item[0] == "rows":
                pending.append(item[1])
            elif item[0] == "event":
                t_s, kind, text = item[1]
                self._safe(lambda: self.telemetry.put_json(f"{self.kind}/events",
                                                           event(t_s, self.kind, kind, text)))  # noqa: B023
            now = time.monotonic()
            if pending and (done or now - last >= self.telemetry.cfg.batch_s):
                block = np.concatenate(pending)
                pending.clear()
                last = now
                self._safe(lambda: self._publish(block))  # noqa: B023
        self._safe(lambda: self.telemetry.put_json(f"{self.kind}/eos", {"rows": self.rows_published}))

    def _publish(self, block: npt.NDArray[np.void]) -> None:
        wait = SUBSCRIBER_WAIT_S if self.telemetry.cfg.record else 0.0
        for topic, matrix in self._batcher(block).items():
            self.telemetry.put(topic, encode_batch(matrix), await_subscriber_s=wait)
            self.rows_published[topic] = self.rows_published.get(topic, 0) + matrix.shape[0]

    def _safe(self, fn: Callable[[], None]) -> None:
        try:
            fn()
        except Exception as exc:  # the plane failing must never stop the bench: counted and reported
            if len(self.errors) < 20:
                self.errors.append(f"{type(exc).__name__}: {exc}")

    def close(self, timeout_s: float = 5.0) -> None:
        """Drain, send the end of stream, close the session; what failed on the way (the publisher thread
        counts its errors rather than stop the bench) goes to this process's log."""
        self._queue.put(None)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            self.errors.append(f"the publisher thread did not finish within {timeout_s:g} s (end of stream not sent)")
        self.telemetry.close()
        for error in self.errors:
            print(f"telemetry ({self.kind}): {error}", file=sys.stderr, flush=True)
