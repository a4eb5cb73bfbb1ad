"""The CAN hub hosted inside a node's process, as a bus: :class:`HostedHubBus`.

The plant emulator is the one process every period's frames pass through (it samples at SYNC, it takes the
coil command). Hosting the hub there, as a bus-interface card sits in a HIL simulator, takes the hub's own
process out of each period's chain: a frame from the controller goes straight to the emulator's process,
which reads it, answers, and writes its answer straight to the controller's connection (two process
wake-ups per exchange instead of four). The other clients (the supervisor, the controller's requests and
status, an external DUT) are served by the same loop, whenever the hosting node waits for a frame.

The hub is :class:`drivers.fast_hub.FastHub` (its protocol, its token check, its filters, its fan-out);
this module adds the hosting node as one more endpoint: what the node sends goes to every connection
whose filters accept it, what any connection sends is also queued for the node. The node's ``recv`` runs
the hub's loop until a frame for it arrives (or its timeout); its ``send`` fans out at once. While the
node computes, the others' frames wait in the sockets (a few hundred microseconds in a lockstep period).

The listening socket is made by whoever starts the node (:func:`listen`) and handed to it open
(``--hub-fd``), so the address is known, and clients can connect, before the node has even imported
anything: their connections wait in the kernel's backlog until the node's loop answers them.
"""

from __future__ import annotations

import collections
import contextlib
import secrets
import shutil
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import can

from drivers.fast_hub import BINARY, BINARY_MESSAGE_TYPE, FastHub, _frame
from drivers.hub import HOST, HubEndpoint, HubError, hub_answers, write_token_dir

# python-can-remote's binary message: type, then timestamp (double), id (uint32), dlc (uint8), flags (uint8)
_BINARY = struct.Struct(">BdIBB")
IS_EXTENDED_ID, IS_REMOTE_FRAME, IS_ERROR_FRAME, IS_FD, IS_BRS, IS_ESI = 0x1, 0x2, 0x4, 0x8, 0x10, 0x20


def listen(host: str = HOST) -> socket.socket:
    """A listening TCP socket on a free port of ``host`` (inheritable: pass its fd to the hosting node)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, 0))
    sock.listen(16)
    sock.set_inheritable(True)
    return sock


def encode_message(msg: can.Message, timestamp: float) -> bytes:
    """python-can-remote's binary message for ``msg`` (what its client sends and receives)."""
    flags = ((IS_EXTENDED_ID if msg.is_extended_id else 0) | (IS_REMOTE_FRAME if msg.is_remote_frame else 0)
             | (IS_ERROR_FRAME if msg.is_error_frame else 0) | (IS_FD if msg.is_fd else 0)
             | (IS_BRS if msg.bitrate_switch else 0) | (IS_ESI if msg.error_state_indicator else 0))
    return _BINARY.pack(BINARY_MESSAGE_TYPE, timestamp, msg.arbitration_id, msg.dlc, flags) + bytes(msg.data)


def decode_message(data: bytes | bytearray, channel: str) -> can.Message:
    """The :class:`can.Message` of a binary message (as python-can-remote's client builds it)."""
    _, timestamp, arb_id, dlc, flags = _BINARY.unpack_from(data, 0)
    return can.Message(timestamp=timestamp, arbitration_id=arb_id, is_extended_id=bool(flags & IS_EXTENDED_ID),
                       is_remote_frame=bool(flags & IS_REMOTE_FRAME), is_error_frame=bool(flags & IS_ERROR_FRAME),
                       is_fd=bool(flags & IS_FD), bitrate_switch=bool(flags & IS_BRS),
                       error_state_indicator=bool(flags & IS_ESI), dlc=dlc, data=bytes(data[_BINARY.size:]),
                       channel=channel, is_rx=True)


def _log_stderr(text: str) -> None:
    print(f"{time.strftime('%Y-%m-%d %H:%M:%S')} hub: {text}", file=sys.stderr, flush=True)


class _Hub(FastHub):
    """FastHub on a socket it is given, with the hosting node as one more endpoint; its lines go to stderr
    (the node's log)."""

    log = staticmethod(_log_stderr)

    def __init__(self, listener: socket.socket, channel: str, token: str) -> None:
        host, port = listener.getsockname()[:2]
        super().__init__(host, port, channel, token, listener=listener)
        self.inbox: collections.deque[can.Message] = collections.deque()

    def _message(self, client: Any, data: bytearray) -> None:
        super()._message(client, data)        # (stamps it with the hub's time, fans it out to the others)
        if len(data) >= 15 and data[0] == BINARY_MESSAGE_TYPE:
            self.inbox.append(decode_message(data, self.channel))

    def publish(self, msgs: Sequence[can.Message]) -> None:
        """The hosting node's frames, to every connection that takes them, written now."""
        now = time.time()
        for msg in msgs:
            frame = _frame(BINARY, encode_message(msg, now))
            arb_id, extended = msg.arbitration_id, msg.is_extended_id
            for other in self.clients:
                if other.bus and other.accepts(arb_id, extended):
                    self._write(other, frame)
        self._flush_all()

    def close(self) -> None:
        for client in list(self.clients):
            self._drop(client, "hub closed")
        with contextlib.suppress(KeyError, ValueError):
            self.sel.unregister(self.listener)
        self.listener.close()
        self.sel.close()


class HostedHubBus(can.BusABC):
    """A python-can bus that *is* the hub: the hosting node's endpoint (see the module's docstring)."""

    def __init__(self, listener: socket.socket, token: str, channel: str = "hosted-hub", fd: bool = True,
                 **kwargs: Any) -> None:
        self._hub = _Hub(listener, channel, token)
        self.channel_info = f"CAN hub hosted in this process, channel {channel}"
        super().__init__(channel=channel, **kwargs)
        self._can_protocol = can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20

    @property
    def connections(self) -> int:
        """The clients on the bus (their bus request answered)."""
        return sum(1 for c in self._hub.clients if c.bus)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        inbox = self._hub.inbox
        if inbox:
            return inbox.popleft(), False
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            self._hub.serve_once(left if left is not None else 1.0)
            if inbox:
                return inbox.popleft(), False
            if deadline is not None and time.monotonic() >= deadline:
                return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._hub.publish((msg,))

    def send_batch(self, msgs: Sequence[can.Message]) -> None:
        """Several frames at once (each connection gets them in one write)."""
        self._hub.publish(msgs)

    def serve(self, timeout: float) -> None:
        """Serve the other clients for up to ``timeout`` [s] without taking frames (they stay queued)."""
        self._hub.serve_once(timeout)

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        self._hub.close()
        super().shutdown()


class HostedHub(HubEndpoint):
    """The starting side of a hub a node's process hosts: the listening socket (made here, handed open to
    the node with :meth:`node_args` and :attr:`pass_fds`), the token file, and, once :meth:`attach` ed,
    the hosting process (whose life is the hub's). What :class:`bench.processes.ProcessSet` asks of a hub
    (``pid``, ``alive()``, ``refusals()``, ``death_detail``, the context manager's exit) it answers as
    :class:`drivers.hub.CanHub` does."""

    def __init__(self, host_name: str = "plant-emulator") -> None:
        self.host_name = host_name
        self._listener: socket.socket | None = listen()
        self._port: int = self._listener.getsockname()[1]
        self._token = secrets.token_urlsafe(32)
        self._token_dir: Path | None = write_token_dir(self._token)
        self._proc: subprocess.Popen[bytes] | None = None
        self._log_path: Path | None = None

    @property
    def port(self) -> int:
        """The hub's TCP port on 127.0.0.1."""
        return self._port

    @property
    def pass_fds(self) -> tuple[int, ...]:
        """The listening socket's descriptor, for the hosting process's ``Popen(pass_fds=...)``."""
        return (self._listener.fileno(),) if self._listener is not None else ()

    def node_args(self) -> list[str]:
        """The hosting node's arguments (``--hub-fd FD --hub-token-file FILE``, bench.node_main)."""
        if self._listener is None:
            raise HubError("the hosted hub's socket is already handed over")
        return ["--hub-fd", str(self._listener.fileno()), "--hub-token-file", self.token_file]

    def attach(self, proc: subprocess.Popen[bytes], log_path: Path) -> None:
        """The hosting process is started (with the socket): the hub lives as long as it does. This process
        closes its copy of the socket (a dead host then refuses connections instead of leaving them waiting)."""
        self._proc, self._log_path = proc, log_path
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    @property
    def pid(self) -> int:
        if self._proc is None:
            raise HubError("the hosted hub has no hosting process yet")
        return self._proc.pid

    @property
    def death_detail(self) -> str:
        return f"the CAN hub died with the {self.host_name} process that hosts it"

    def wait_up(self, timeout_s: float, check: Callable[[], None] = lambda: None) -> None:
        """Until the host's loop answers on the hub's port (its imports done); ``check`` raises for a
        death meanwhile. HubError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while not hub_answers(self.port, self._token, timeout_s=0.5):
            check()
            if not self.alive():
                raise HubError(f"the {self.host_name} process hosting the CAN hub exited before it answered; its "
                               f"log ends: {self.log_tail(600)}")
            if time.monotonic() > deadline:
                raise HubError(f"the {self.host_name} process hosting the CAN hub did not answer on {HOST}:"
                               f"{self.port} within {timeout_s:.0f} s; its log ends: {self.log_tail(600)}")
            time.sleep(0.02)

    def close(self) -> None:
        """The socket (if never handed over) and the token directory; the host's process is its starter's to
        stop. Idempotent."""
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        if self._token_dir is not None:
            shutil.rmtree(self._token_dir, ignore_errors=True)
            self._token_dir = None

    def __enter__(self) -> HostedHub:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
