"""A single-threaded CAN hub that speaks python-can-remote's protocol: ``python -m drivers.fast_hub``.

    python -m drivers.fast_hub --channel NAME -H 127.0.0.1 -p PORT --token-file FILE

python-can-remote's server (``python -m can_remote``) gives every client two threads around a virtual
bus: a frame from one client is read by that client's thread, put on the virtual bus (one queue per other
client), taken by each other client's sender thread and written to its socket, each step a thread
hand-off under the GIL. On this 2-core machine that costs about 0.15 ms per hop, twice per control period
on the critical path. This hub does the same with one thread and a ``selectors`` loop: it reads whatever
frames have arrived on any connection, stamps each with the hub's receive time (as the virtual bus does),
and writes it straight to every other connection whose filters accept it, forwarding the binary message
without building a ``can.Message``.

What it implements of the protocol (what ``can_remote.RemoteBus`` uses): the HTTP upgrade to WebSocket
(subprotocol ``can.binary+json.v1``), the ``bus_request``/``bus_response`` exchange, binary messages in
both directions, ping/pong and close. The client's bus config is honoured for ``can_filters`` and
``receive_own_messages``; other keys (bitrates, fd) are accepted and ignored, as a virtual bus does. A
plain HTTP request (``HEAD /``) is answered with a ``python-can`` Server header (what ``CanHub`` polls
for). Periodic-send requests are refused with an error event. Frames that arrive together (one
``recv``) leave together: each connection's frames of a round go out in one ``send``. A connection that
stops reading does not stall the others: what it cannot take is kept in its own output buffer.

Clients authenticate with the hub's token (``--token-file``: a file only its owner can read, written by
``drivers.hub.CanHub`` for each run): the request path is ``/<token>`` (``RemoteBus("ws://HOST:PORT/<token>")``,
what ``drivers.transport`` builds from ``BusConfig.token_file``). A request with another path, or from a web
page (an ``Origin`` header: a browser lets any site open a WebSocket to 127.0.0.1), gets ``403 Forbidden``
and is logged (``refused connection from ADDRESS (uid N): reason``) before anything of the bus is seen.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import hashlib
import hmac
import json
import selectors
import socket
import struct
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.hub_token import TokenFileError, read_token_file
from drivers.ws_frames import parse_frame

TEXT, BINARY, CLOSE, PING, PONG = 0x1, 0x2, 0x8, 0x9, 0xA
BINARY_MESSAGE_TYPE = 1
_TIMESTAMP = struct.Struct(">d")           # at offset 1 of a binary message: timestamp, then id, dlc, flags
_ARB_ID = struct.Struct(">I")              # at offset 9
FLAG_EXTENDED = 0x1                        # flags byte at offset 14
SERVER_HEADER = "python-can maglev-fast-hub"   # (what CanHub polls for; no python-can import: a faster start)
_GUID = b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11"


def log(text: str) -> None:
    print(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {text}", flush=True)


@dataclass
class Client:
    sock: socket.socket
    address: str
    rbuf: bytearray = field(default_factory=bytearray)
    wbuf: bytearray = field(default_factory=bytearray)
    upgraded: bool = False         # WebSocket after the HTTP handshake
    bus: bool = False              # bus_request answered: takes part in the fan-out
    receive_own: bool = False
    filters: list[tuple[int, int, bool | None]] | None = None   # (can_id, can_mask, extended), None: all
    closing: bool = False          # drop once its queue is out
    waiting: bool = False          # its socket is full: registered for EVENT_WRITE
    verdicts: dict[tuple[int, bool], bool] = field(default_factory=dict)   # accepts(), per identifier

    def __hash__(self) -> int:
        return id(self)

    def __eq__(self, other: object) -> bool:
        return self is other

    def accepts(self, arb_id: int, extended: bool) -> bool:
        if self.filters is None:
            return True
        verdict = self.verdicts.get((arb_id, extended))
        if verdict is None:      # (the filters are fixed once the bus is up: each identifier is judged once)
            if len(self.verdicts) >= 4096:     # (bounded: a client sending every identifier there is)
                self.verdicts.clear()
            verdict = self.verdicts[(arb_id, extended)] = any(
                (arb_id & mask) == (can_id & mask) and (ext is None or ext == extended)
                for can_id, mask, ext in self.filters)
        return verdict


def _frame(opcode: int, data: bytes | bytearray) -> bytes:
    n = len(data)
    if n <= 125:
        header = bytes((0x80 | opcode, n))
    elif n <= 65535:
        header = struct.pack(">BBH", 0x80 | opcode, 126, n)
    else:
        header = struct.pack(">BBQ", 0x80 | opcode, 127, n)
    return header + bytes(data)


def read_token(path: str) -> str:
    """The hub's token: the first line of ``path``, a file only its owner may read (SystemExit otherwise)."""
    try:
        return read_token_file(path)
    except TokenFileError as exc:
        raise SystemExit(f"--token-file {path}: {exc}") from None


def peer_uid(address: tuple[str, int]) -> int | None:
    """The uid of the process on the other end of a loopback TCP connection (from /proc/net/tcp: the
    client's own socket, whose local address is ``address``), or None where that is not known."""
    host, port = address[0], address[1]
    try:
        packed = socket.inet_aton(host)
        lines = Path("/proc/net/tcp").read_text().splitlines()[1:]
    except OSError:
        return None
    local = f"{int.from_bytes(packed, 'little'):08X}:{port:04X}"
    for line in lines:
        f = line.split()
        if len(f) > 7 and f[1] == local:
            return int(f[7])
    return None


def refusal(path: str, headers: dict[str, str], token: str) -> str | None:
    """Why a request may not use the hub (None: it may): no or a wrong token, or a browser's request."""
    if "origin" in headers:
        return f"a web page's request (Origin: {headers['origin'][:80]})"
    if not hmac.compare_digest(path.encode("latin-1"), f"/{token}".encode()):
        return "no token" if path in ("", "/") else "wrong token"
    return None


class FastHub:
    log = staticmethod(log)
    """Where the hub's lines go (a timestamped line on stdout: the hub process's log)."""

    def __init__(self, host: str, port: int, channel: str, token: str, listener: socket.socket | None = None) -> None:
        """Listen on ``host:port``, or serve the listening socket ``listener`` given (then host and port are
        only named in the log)."""
        self.channel = channel
        self.token = token
        self.sel = selectors.DefaultSelector()
        if listener is None:
            listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            listener.bind((host, port))
            listener.listen(16)
        self.listener = listener
        self.listener.setblocking(False)
        self.sel.register(self.listener, selectors.EVENT_READ, None)
        self.clients: list[Client] = []
        """In fan-out order: the connections that filter (a node, waiting for its own frames) before those
        that take every frame (a monitor: the bench's log), so a monitor never delays a loop's frame."""
        self._dirty: set[Client] = set()
        self.log(f"fast hub listening on {host}:{port}, channel {channel!r}")

    # --- connections ---------------------------------------------------------------------------------
    def _accept(self) -> None:
        sock, addr = self.listener.accept()
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        client = Client(sock, f"{addr[0]}:{addr[1]}")
        self.clients.append(client)
        self.sel.register(sock, selectors.EVENT_READ, client)

    def _drop(self, client: Client, why: str) -> None:
        if client in self.clients:
            self.clients.remove(client)
            with contextlib.suppress(KeyError, ValueError):
                self.sel.unregister(client.sock)
            with contextlib.suppress(OSError):
                client.sock.close()
            if client.upgraded:
                self.log(f"closing connection to {client.address}: {why}")

    def _write(self, client: Client, data: bytes) -> None:
        """Queue ``data`` for ``client``; the queues go out after each round of events (``_flush_all``), so
        frames that arrived together leave together, in one ``send`` per connection."""
        client.wbuf += data
        self._dirty.add(client)

    def _flush(self, client: Client) -> None:
        if client not in self.clients or not client.wbuf:
            return
        try:
            sent = client.sock.send(client.wbuf)
        except BlockingIOError:
            sent = 0
        except OSError as exc:
            self._drop(client, f"send failed: {exc}")
            return
        del client.wbuf[:sent]
        if client.wbuf:
            if not client.waiting:
                client.waiting = True
                self.sel.modify(client.sock, selectors.EVENT_READ | selectors.EVENT_WRITE, client)
            return
        if client.waiting:
            client.waiting = False
            self.sel.modify(client.sock, selectors.EVENT_READ, client)
        if client.closing:
            self._drop(client, "closed")

    def _flush_all(self) -> None:
        dirty, self._dirty = self._dirty, set()
        for client in (dirty if len(dirty) == 1 else [c for c in self.clients if c in dirty]):  # (fan-out order)
            self._flush(client)

    # --- HTTP ------------------------------------------------------------------------------------------
    def _http(self, client: Client) -> None:
        end = client.rbuf.find(b"\r\n\r\n")
        if end < 0:
            if len(client.rbuf) > 65536:
                self._drop(client, "request too large")
            return
        head = bytes(client.rbuf[:end]).decode("latin-1").split("\r\n")
        del client.rbuf[:end + 4]
        headers = {}
        for line in head[1:]:
            name, _, value = line.partition(":")
            headers[name.strip().lower()] = value.strip()
        request = head[0].split()
        why = refusal(request[1] if len(request) == 3 else "", headers, self.token)
        if why is not None:
            try:
                uid = peer_uid(client.sock.getpeername())
            except OSError:
                uid = None
            self.log(f"refused connection from {client.address}" + (f" (uid {uid})" if uid is not None else "")
                     + f": {why}")
            self._write(client, f"HTTP/1.1 403 Forbidden\r\nServer: {SERVER_HEADER}\r\nContent-Length: 0\r\n"
                                f"Connection: close\r\n\r\n".encode())
            client.closing = True
            return
        if headers.get("upgrade", "").lower() != "websocket":
            self._write(client, (f"HTTP/1.1 200 OK\r\nServer: {SERVER_HEADER}\r\nContent-Length: 0\r\n"
                                 f"Connection: close\r\n\r\n").encode())
            client.closing = True
            return
        protocols = [p.strip() for p in headers.get("sec-websocket-protocol", "").split(",")]
        key = headers.get("sec-websocket-key", "").encode("ascii")
        if "can.binary+json.v1" not in protocols or not key:
            self._write(client, f"HTTP/1.1 400 Bad Request\r\nServer: {SERVER_HEADER}\r\n"
                                f"Content-Length: 0\r\n\r\n".encode())
            client.closing = True
            return
        accept = base64.b64encode(hashlib.sha1(key + _GUID).digest()).decode()
        self._write(client, (f"HTTP/1.1 101 Switching Protocols\r\nServer: {SERVER_HEADER}\r\n"
                             f"Upgrade: WebSocket\r\nConnection: Upgrade\r\nSec-WebSocket-Accept: {accept}\r\n"
                             f"Sec-WebSocket-Protocol: can.binary+json.v1\r\n\r\n").encode())
        client.upgraded = True
        self.log(f"got connection from {client.address}")

    # --- WebSocket -------------------------------------------------------------------------------------
    def _event(self, client: Client, event_type: str, payload: Any) -> None:
        self._write(client, _frame(TEXT, json.dumps({"type": event_type, "payload": payload}).encode()))

    def _text(self, client: Client, data: bytearray) -> None:
        try:
            event = json.loads(data.decode("utf-8"))
            kind = event["type"]
        except (ValueError, KeyError, TypeError):
            self._event(client, "error", "malformed event")
            return
        if kind == "bus_request":
            config = dict(event.get("payload", {}).get("config", {}))
            client.receive_own = bool(config.get("receive_own_messages", False))
            filters = config.get("can_filters")
            client.verdicts.clear()
            if filters:
                client.filters = [(int(f["can_id"]), int(f["can_mask"]),
                                   None if f.get("extended") is None else bool(f["extended"])) for f in filters]
                self.clients.remove(client)     # (a node: before the monitors in the fan-out, see clients)
                self.clients.insert(sum(1 for c in self.clients if c.filters is not None), client)
            client.bus = True
            self.log(f"config received from {client.address}: {config!r}")
            self._event(client, "bus_response", {"channel_info": f"Virtual bus channel {self.channel} (fast hub)"})
        else:
            self._event(client, "error", f"the fast hub does not serve {kind!r} events")

    def _message(self, client: Client, data: bytearray) -> None:
        if len(data) < 15 or data[0] != BINARY_MESSAGE_TYPE:
            return
        _TIMESTAMP.pack_into(data, 1, time.time())
        (arb_id,) = _ARB_ID.unpack_from(data, 9)
        extended = bool(data[14] & FLAG_EXTENDED)
        frame = _frame(BINARY, data)
        for other in self.clients:
            if other.bus and (other is not client or other.receive_own) and other.accepts(arb_id, extended):
                self._write(other, frame)

    def _read(self, client: Client) -> None:
        try:
            chunk = client.sock.recv(65536)
        except BlockingIOError:
            return
        except OSError as exc:
            self._drop(client, f"receive failed: {exc}")
            return
        if not chunk:
            self._drop(client, "connection closed")
            return
        client.rbuf += chunk
        if not client.upgraded:
            self._http(client)
            if not client.upgraded:
                return
        while client in self.clients and not client.closing:
            frame = parse_frame(client.rbuf)
            if frame is None:
                return
            opcode, data = frame
            if opcode == BINARY:
                self._message(client, data)
            elif opcode == TEXT:
                self._text(client, data)
            elif opcode == PING:
                self._write(client, _frame(PONG, data))
            elif opcode == CLOSE:
                self._write(client, _frame(CLOSE, data[:2]))
                client.closing = True
                return

    def serve_once(self, timeout: float | None = None) -> None:
        """One round: wait for any connection to be ready (at most ``timeout`` [s]; None: until one is),
        serve each that is, then send every connection what the round queued for it."""
        for key, events in self.sel.select(timeout):
            client = key.data
            if client is None:
                with contextlib.suppress(BlockingIOError, InterruptedError, ConnectionAbortedError):
                    self._accept()
                continue
            try:
                if events & selectors.EVENT_WRITE and client in self.clients:
                    self._flush(client)
                if events & selectors.EVENT_READ and client in self.clients:
                    self._read(client)
            except Exception:   # one connection's bad input never stops the hub: that one is dropped
                self.log(f"error on {client.address}:\n{traceback.format_exc()}")
                self._drop(client, "error")
        self._flush_all()

    def serve_forever(self) -> None:
        while True:
            self.serve_once()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m drivers.fast_hub", description=__doc__.splitlines()[0])
    ap.add_argument("-c", "--channel", default="fast-hub", help="name of the bus (shown to clients)")
    ap.add_argument("-i", "--interface", default="virtual", choices=["virtual"], help="always a virtual bus")
    ap.add_argument("-H", "--host", default="127.0.0.1")
    ap.add_argument("-p", "--port", type=int, required=True)
    ap.add_argument("--token-file", required=True, help="file holding the clients' token (mode 0600)")
    args = ap.parse_args(argv)
    hub = FastHub(args.host, args.port, args.channel, read_token(args.token_file))
    with contextlib.suppress(KeyboardInterrupt):
        hub.serve_forever()
    return 0


if __name__ == "__main__":
    sys.exit(main())
