"""CAN transports behind one configuration: ``open_bus(BusConfig(...))`` returns a python-can bus.

Registered transports (see ``TRANSPORTS``; ``register_transport`` adds one):

- ``remote``: a client of python-can-remote's server, the embedded CAN hub for several processes where the
  kernel has no CAN (``drivers.hub.CanHub`` starts one on 127.0.0.1). ``channel`` is the hub's URL,
  ``ws://127.0.0.1:PORT/``. The client is python-can-remote's ``RemoteBus`` with four changes (see
  ``RemoteClientBus``): WebSocket framing without per-byte Python loops (``drivers.fast_websocket``),
  TCP_NODELAY asserted on its socket (the stock client gets it only from http.client's connect; with Nagle
  on, a lockstep period stalls ~40 ms per frame burst), ``recv`` that honours ``set_filters``, and a
  ``shutdown`` bounded in time. ``token_file``: the hub's token (``drivers.hub``), read when the bus opens
  and sent as the request path; the bus's ``channel`` (what logs and errors show) stays without it.
- ``virtual``: python-can's in-process virtual bus (every node in one process; the fastest lockstep).
  ``channel`` names the bus (default ``maglev-bench``).
- ``socketcan``: a Linux CAN interface, ``vcan0`` or a real ``can0``. It must exist and be up; the error
  says how to create it. Bitrates of a real interface are set with ``ip link``, not here.
- ``udp_multicast``: python-can's ``UdpMulticastBus`` with a larger receive buffer and without the bus's own
  frames (see ``MulticastBus``). **Only for tests inside a network namespace they created**
  (``ip netns add``): it refuses to open in a namespace that has any interface other than ``lo`` (and CAN
  interfaces), so its traffic can never leave the machine. ``channel`` is an IPv4 multicast group,
  optionally with a port: ``239.74.163.2`` or ``239.74.163.2:43113``. Inside the namespace run
  ``ip link set lo up`` and ``ip route add 224.0.0.0/4 dev lo`` first.

Any other python-can interface (``pcan``, ``kvaser``, ``vector``, ``slcan``, ``socketcand``, ``gs_usb``, ...:
``python_can_interfaces()``) opens through ``can.Bus`` with the channel, ``bitrate``, ``fd``,
``data_bitrate`` and, where given, the bit ``timing`` (``parse_timing``: ``f_clock=..,brp=..,tseg1=..,...``
for CAN 2.0, the ``nom_*``/``data_*`` fields for CAN FD) passed through.

Every failure to open a bus raises ``TransportError`` (a ``ValueError``) naming the transport, the channel
and the cause.
"""

from __future__ import annotations

import contextlib
import functools
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
from can.bus import CanProtocol
from can.typechecking import CanFilter

from drivers.hub_token import TokenFileError, read_token_file

__all__ = [
    "TRANSPORTS",
    "BusConfig",
    "BusError",
    "MulticastBus",
    "TransportError",
    "drain",
    "known_transports",
    "open_bus",
    "parse_timing",
    "python_can_interfaces",
    "register_transport",
    "send_all",
]


class BusError(Exception):
    """Root of the errors raised by the bench's CAN transport layer (``drivers.transport``, ``drivers.hub``)."""


class TransportError(BusError, ValueError):
    """A bus cannot be opened: unknown transport, bad configuration, or the backend failed."""


@dataclass(frozen=True)
class BusConfig:
    """Which transport to open and how. ``fd`` enables CAN FD; the bitrates matter only where the backend
    sets them (they are passed on to a hub's server, ignored by virtual buses)."""

    interface: str = "remote"
    channel: str = ""
    fd: bool = True
    bitrate: int = 1_000_000
    data_bitrate: int = 5_000_000
    receive_own_messages: bool = False
    #: Accept only these 11-bit identifiers (empty: every frame). A hub applies them on its side, so the
    #: frames filtered out never cross the hub's connection to this client.
    accept_ids: tuple[int, ...] = ()
    #: ``remote``: the file holding the hub's token (mode 0600; empty: a hub without one).
    token_file: str = ""
    #: Any other python-can interface: the bit timing (``parse_timing``; empty: the bitrates alone).
    timing: str = ""

    def can_filters(self) -> list[CanFilter] | None:
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in self.accept_ids] or None


Opener = Callable[[BusConfig], can.BusABC]

#: Transport name -> function that opens a bus for a ``BusConfig``.
TRANSPORTS: dict[str, Opener] = {}


def register_transport(name: str) -> Callable[[Opener], Opener]:
    """Decorator: register ``opener`` under ``name`` (replacing an earlier one of that name)."""

    def deco(opener: Opener) -> Opener:
        TRANSPORTS[name] = opener
        return opener

    return deco


def known_transports() -> list[str]:
    return sorted(TRANSPORTS)


def python_can_interfaces() -> list[str]:
    """The interfaces python-can knows (``can.interfaces.VALID_INTERFACES``): the bench opens those it has
    no transport of its own for through ``can.Bus``."""
    from can.interfaces import VALID_INTERFACES

    return sorted(VALID_INTERFACES)


TIMING_FIELDS = (("f_clock", "brp", "tseg1", "tseg2", "sjw"),
                 ("f_clock", "nom_brp", "nom_tseg1", "nom_tseg2", "nom_sjw", "data_brp", "data_tseg1", "data_tseg2",
                  "data_sjw"))
"""The fields of a bit timing: CAN 2.0 (``can.BitTiming``), CAN FD (``can.BitTimingFd``)."""


def parse_timing(text: str) -> can.BitTiming | can.BitTimingFd:
    """``"f_clock=8000000,brp=1,tseg1=5,tseg2=2,sjw=1"`` (CAN 2.0) or the CAN FD fields (``TIMING_FIELDS``),
    integers, as python-can's timing object; ValueError naming what is wrong."""
    fields: dict[str, int] = {}
    for part in (p.strip() for p in text.split(",") if p.strip()):
        key, eq, value = part.partition("=")
        try:
            fields[key.strip()] = int(value)
        except ValueError:
            raise ValueError(f"{part!r}: expected name=integer") from None
        if not eq:
            raise ValueError(f"{part!r}: expected name=integer")
    for names, kind in zip(TIMING_FIELDS, (can.BitTiming, can.BitTimingFd), strict=True):
        if set(fields) == set(names):
            try:
                return kind(**fields)
            except ValueError as exc:
                raise ValueError(f"not a valid {kind.__name__}: {exc}") from None
    raise ValueError(f"fields {', '.join(sorted(fields)) or '(none)'}: expected exactly {', '.join(TIMING_FIELDS[0])} "
                     f"(CAN 2.0) or {', '.join(TIMING_FIELDS[1])} (CAN FD)")


def _open_python_can(cfg: BusConfig) -> can.BusABC:
    """Any python-can interface the bench has no transport of its own for, through ``can.Bus``."""
    kwargs: dict[str, Any] = {"bitrate": cfg.bitrate, "fd": cfg.fd, "data_bitrate": cfg.data_bitrate,
                              "receive_own_messages": cfg.receive_own_messages}
    if cfg.timing:
        kwargs["timing"] = parse_timing(cfg.timing)
    return can.Bus(interface=cfg.interface, channel=cfg.channel or None, **kwargs)


def open_bus(cfg: BusConfig) -> can.BusABC:
    """Open the bus ``cfg`` describes. Raises ``TransportError`` on any failure."""
    opener = TRANSPORTS.get(cfg.interface)
    if opener is None and cfg.interface in python_can_interfaces():
        opener = _open_python_can
    if opener is None:
        raise TransportError(
            f"unknown CAN transport {cfg.interface!r}; known transports: {', '.join(known_transports())}, or a "
            f"python-can interface: {', '.join(i for i in python_can_interfaces() if i not in TRANSPORTS)}"
        )
    try:
        bus = opener(cfg)
        if cfg.accept_ids:
            bus.set_filters(cfg.can_filters())
        return bus
    except Exception as exc:
        raise TransportError(
            f"cannot open CAN transport {cfg.interface!r} on channel {cfg.channel!r}: {type(exc).__name__}: {exc}"
        ) from exc


def send_all(bus: can.BusABC, msgs: Sequence[can.Message]) -> None:
    """Send ``msgs`` in order, in one write where the transport can (the hub client's ``send_batch``)."""
    batch = getattr(bus, "send_batch", None)
    if batch is not None:
        batch(msgs)
        return
    for msg in msgs:
        bus.send(msg)


def drain(bus: can.BusABC, timeout: float = 0.0, max_frames: int = 1_000_000) -> int:
    """Read and discard frames until none arrives for ``timeout`` seconds (0: only what is already
    queued) or ``max_frames`` were read. Returns how many were discarded."""
    n = 0
    while n < max_frames and bus.recv(timeout) is not None:
        n += 1
    return n


def _protocol(fd: bool) -> CanProtocol:
    return CanProtocol.CAN_FD if fd else CanProtocol.CAN_20


# --------------------------------------------------------------------------------------------- virtual


@register_transport("virtual")
def _open_virtual(cfg: BusConfig) -> can.BusABC:
    from can.interfaces.virtual import VirtualBus

    return VirtualBus(
        channel=cfg.channel or "maglev-bench",
        receive_own_messages=cfg.receive_own_messages,
        protocol=_protocol(cfg.fd),
    )


# ---------------------------------------------------------------------------------------------- remote


@functools.cache
def _remote_bus_class() -> type[can.BusABC]:
    """Build ``RemoteClientBus`` on first use, so this module imports without python-can-remote."""
    from can_remote import RemoteBus
    from can_remote.protocol import (
        BINARY_MESSAGE_TYPE,
        BINARY_MSG_STRUCT,
        IS_BRS,
        IS_ESI,
        IS_EXTENDED_ID,
        IS_FD,
        RemoteError,
    )
    from can_remote.websocket import BINARY, WebsocketClosed

    from drivers.fast_websocket import FastWebSocket

    def _binary_message(msg: can.Message) -> bytes:
        """python-can-remote's binary message (what its ``send_msg`` builds), as bytes."""
        flags = ((IS_EXTENDED_ID if msg.is_extended_id else 0) | (IS_FD if msg.is_fd else 0)
                 | (IS_BRS if msg.bitrate_switch else 0) | (IS_ESI if msg.error_state_indicator else 0))
        return bytes((BINARY_MESSAGE_TYPE,)) + BINARY_MSG_STRUCT.pack(msg.timestamp, msg.arbitration_id, msg.dlc,
                                                                     flags) + bytes(msg.data)

    class RemoteClientBus(RemoteBus):
        """python-can-remote's client with TCP_NODELAY asserted, filters and a bounded shutdown.

        A closed or reset hub connection raises ``can.CanOperationError`` from ``recv``/``send``.
        """

        def __init__(self, channel: str, fd: bool = True, **config: Any) -> None:
            super().__init__(channel, fd=fd, **config)
            # The same frames on the wire with the per-byte Python loops taken out (drivers.fast_websocket).
            FastWebSocket.adopt(self.remote_protocol._ws)
            # http.client's connect() already sets TCP_NODELAY; assert it, since with Nagle on (and delayed
            # ACKs) a burst of small frames stalls ~40 ms (measured: 11 lockstep periods/s instead of ~3,000).
            self.socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._can_protocol = _protocol(fd)

        # RemoteBus overrides recv() itself, which skips BusABC's filtering; restore it.
        recv = can.BusABC.recv

        def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
            try:
                event = self.remote_protocol.recv(timeout)
            except WebsocketClosed as exc:
                raise can.CanOperationError(f"CAN hub connection {self.channel} closed: {exc}") from exc
            except OSError as exc:
                raise can.CanOperationError(f"CAN hub connection {self.channel} failed: {exc}") from exc
            if isinstance(event, can.Message):
                return event, False
            return None, False

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            if self.remote_protocol._ws.closed:
                raise can.CanOperationError(f"CAN hub connection {self.channel} is closed")
            try:
                self.remote_protocol.send_msg(msg)
            except OSError as exc:
                raise can.CanOperationError(f"CAN hub connection {self.channel} failed: {exc}") from exc

        def send_batch(self, msgs: Sequence[can.Message]) -> None:
            """Several frames in one write (the hub reads them in one go and forwards them together)."""
            ws = self.remote_protocol._ws
            if ws.closed:
                raise can.CanOperationError(f"CAN hub connection {self.channel} is closed")
            try:
                ws.send_raw(b"".join(ws.encode_frame(BINARY, _binary_message(m)) for m in msgs))
            except OSError as exc:
                raise can.CanOperationError(f"CAN hub connection {self.channel} failed: {exc}") from exc

        def shutdown(self) -> None:
            # The stock shutdown waits for the server's close reply forever (a hung hub hangs the client);
            # wait at most 1 s, then close the socket anyway.
            if self._is_shutdown:
                return
            try:
                self.remote_protocol.close()
                deadline = time.monotonic() + 1.0
                while (left := deadline - time.monotonic()) > 0:
                    try:
                        self.remote_protocol.recv(left)
                    except RemoteError:
                        continue
                    except (WebsocketClosed, OSError):
                        break
            except OSError:
                pass
            finally:
                with contextlib.suppress(OSError):
                    self.socket.close()
                can.BusABC.shutdown(self)

    return RemoteClientBus


@register_transport("remote")
def _open_remote(cfg: BusConfig) -> can.BusABC:
    if not cfg.channel.startswith(("ws://", "wss://")):
        raise TransportError(
            f"remote needs the hub's URL as channel, like 'ws://127.0.0.1:PORT/' (drivers.hub.CanHub().url), "
            f"got {cfg.channel!r}"
        )
    cls = _remote_bus_class()
    url = cfg.channel
    if cfg.token_file:
        url = url.rstrip("/") + "/" + _read_token(cfg.token_file)
    # This config is sent to the hub, which opens its own bus with it (its --interface/--channel win).
    try:
        bus = cls(
            url,
            fd=cfg.fd,
        bitrate=cfg.bitrate,
        data_bitrate=cfg.data_bitrate,
            receive_own_messages=cfg.receive_own_messages,
            **({"can_filters": cfg.can_filters()} if cfg.accept_ids else {}),
        )
    except AssertionError:   # python-can-remote asserts the 101 Switching Protocols of the handshake
        token = f"the token in {cfg.token_file} is not its" if cfg.token_file else "no token (BusConfig.token_file)"
        raise TransportError(f"the CAN hub at {cfg.channel} refused the connection: {token}; the hub's log names "
                             f"the refusal") from None
    bus.channel = cfg.channel  # type: ignore[attr-defined]  # (RemoteBus.channel: without the token)
    # python-can-remote names the bus "<hub's bus> on <url>": str(bus), as logs and errors show it, would
    # carry the token
    bus.channel_info = str(bus.channel_info).replace(url, cfg.channel)
    return bus


def _read_token(path: str) -> str:
    try:
        return read_token_file(path)
    except TokenFileError as exc:
        raise TransportError(f"the CAN hub's token file {path!r}: {exc}") from None


# ------------------------------------------------------------------------------------------- socketcan

ARPHRD_CAN = 280
CANFD_MTU = 72
_SYS_NET = Path("/sys/class/net")

_VCAN_HOWTO = (
    "create a virtual one with: ip link add dev vcan0 type vcan && ip link set up vcan0 "
    "(needs the vcan kernel module: modprobe vcan); a real adapter: "
    "ip link set can0 type can bitrate 1000000 dbitrate 5000000 fd on && ip link set up can0"
)


def _check_socketcan_interface(channel: str, fd: bool, sys_net: Path = _SYS_NET) -> None:
    if not hasattr(socket, "AF_CAN"):
        raise TransportError("socketcan needs Linux (this Python has no AF_CAN)")
    if not channel:
        raise TransportError(f"socketcan needs a channel such as 'vcan0' or 'can0'; {_VCAN_HOWTO}")
    dev = sys_net / channel
    if not dev.exists():
        raise TransportError(f"there is no network interface {channel!r} here; {_VCAN_HOWTO}")
    try:
        dev_type = int((dev / "type").read_text())
        flags = int((dev / "flags").read_text(), 16)
        mtu = int((dev / "mtu").read_text())
    except (OSError, ValueError):
        return  # cannot tell: let python-can try
    if dev_type != ARPHRD_CAN:
        raise TransportError(f"{channel!r} is not a CAN interface (link type {dev_type}); {_VCAN_HOWTO}")
    if not flags & 0x1:  # IFF_UP
        raise TransportError(f"CAN interface {channel!r} is down: ip link set up {channel}")
    if fd and mtu < CANFD_MTU:
        raise TransportError(
            f"CAN interface {channel!r} carries only classic CAN (mtu {mtu}) but fd=True: "
            f"ip link set {channel} mtu {CANFD_MTU} (vcan) or ip link set {channel} type can ... fd on"
        )


@register_transport("socketcan")
def _open_socketcan(cfg: BusConfig) -> can.BusABC:
    _check_socketcan_interface(cfg.channel, cfg.fd)
    from can.interfaces.socketcan import SocketcanBus

    return SocketcanBus(channel=cfg.channel, fd=cfg.fd, receive_own_messages=cfg.receive_own_messages)


# --------------------------------------------------------------------------------------- udp_multicast

DEFAULT_MULTICAST_GROUP = "239.74.163.2"
DEFAULT_MULTICAST_PORT = 43113
#: Receive buffer asked for; the kernel caps SO_RCVBUF at net.core.rmem_max, root may go past it.
MULTICAST_RCVBUF = 16 * 1024 * 1024
_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)


def _parse_multicast_channel(channel: str) -> tuple[str, int]:
    if not channel:
        return DEFAULT_MULTICAST_GROUP, DEFAULT_MULTICAST_PORT
    group, sep, port = channel.rpartition(":")
    if sep and group.count(":") == 0:  # IPv4 "group:port"
        return group, int(port)
    return channel, DEFAULT_MULTICAST_PORT


def enlarge_rcvbuf(sock: socket.socket, want: int = MULTICAST_RCVBUF) -> int:
    """Grow ``sock``'s receive buffer towards ``want`` bytes, as far as the kernel allows (SO_RCVBUF up to
    net.core.rmem_max, then SO_RCVBUFFORCE where privileged). Returns the effective size (the kernel
    reports twice the requested size: it counts its bookkeeping)."""
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, want)
    if sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) < want:
        with contextlib.suppress(OSError):  # EPERM without CAP_NET_ADMIN
            sock.setsockopt(socket.SOL_SOCKET, _SO_RCVBUFFORCE, want)
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


def _foreign_interfaces() -> list[str]:
    """Interfaces of this network namespace other than loopback and CAN ones."""
    try:
        lines = Path("/proc/self/net/dev").read_text().splitlines()[2:]
    except OSError:
        return ["<unknown: /proc/self/net/dev unreadable>"]
    names = [line.split(":", 1)[0].strip() for line in lines if ":" in line]
    foreign = []
    for name in names:
        if name == "lo":
            continue
        try:
            if int((_SYS_NET / name / "type").read_text()) == ARPHRD_CAN:
                continue
        except (OSError, ValueError):
            pass
        foreign.append(name)
    return foreign


class MulticastBus(can.BusABC):
    """python-can's UdpMulticastBus for tests inside a network namespace: a receive buffer as large as the
    kernel allows, and the bus's own frames filtered out (the stock bus receives everything it sends,
    since multicast loops back to every socket on the host).

    Frames are sent from a separate socket with its own port; received datagrams whose source is that
    socket's address are this bus's own and are dropped.
    """

    def __init__(self, channel: str = "", fd: bool = True, hop_limit: int = 1, **kwargs: Any) -> None:
        from can.interfaces.udp_multicast import UdpMulticastBus

        foreign = _foreign_interfaces()
        if foreign:
            raise TransportError(
                "udp_multicast is only for tests inside a network namespace they created "
                f"(ip netns add NS; ip netns exec NS ...); this namespace has interfaces {foreign}"
            )
        group, port = _parse_multicast_channel(channel)
        if ":" in group:
            raise TransportError("udp_multicast: use an IPv4 group (IPv6 multicast over lo does not work here)")
        self._inner = UdpMulticastBus(channel=group, port=port, hop_limit=hop_limit, fd=fd)
        self._mc = self._inner._multicast
        self.rcvbuf = enlarge_rcvbuf(self._mc._socket)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, hop_limit)
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            tx.connect((group, port))  # fixes the source port (and address, where routing picks one)
        except OSError:
            tx.close()
            self._inner.shutdown()
            raise
        self._tx = tx
        self._tx_addr = tx.getsockname()[:2]
        self.channel_info = f"UDP multicast {group}:{port} (rcvbuf {self.rcvbuf} B)"
        self._can_protocol = _protocol(fd)
        super().__init__(channel=f"{group}:{port}", **kwargs)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        from can.interfaces.udp_multicast.utils import unpack_message

        result = self._mc.recv(timeout)
        if not result:
            return None, False
        data, sender, timestamp = result
        if sender[1] == self._tx_addr[1] and self._tx_addr[0] in ("0.0.0.0", sender[0]):
            return None, False  # our own frame, looped back (the port is unique to our send socket)
        try:
            msg = unpack_message(data, replace={"timestamp": timestamp}, check=True)
        except Exception as exc:
            raise can.CanOperationError("could not unpack received message") from exc
        if msg.is_fd and self._can_protocol is not CanProtocol.CAN_FD:
            return None, False
        msg.is_rx = True
        return msg, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        from can.interfaces.udp_multicast.utils import pack_message

        if msg.is_fd and self._can_protocol is not CanProtocol.CAN_FD:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        data = pack_message(msg)
        self._tx.settimeout(timeout)
        try:
            sent = self._tx.send(data)
        except TimeoutError:
            raise can.CanTimeoutError() from None
        except OSError as exc:
            raise can.CanOperationError(f"failed to send via socket: {exc}") from exc
        if sent < len(data):
            raise can.CanOperationError("datagram truncated")

    def fileno(self) -> int:
        return self._mc.fileno()

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        with contextlib.suppress(OSError):
            self._tx.close()
        self._inner.shutdown()


@register_transport("udp_multicast")
def _open_udp_multicast(cfg: BusConfig) -> can.BusABC:
    if cfg.receive_own_messages:
        raise TransportError("udp_multicast cannot receive its own messages")
    from can.interfaces.udp_multicast.utils import is_msgpack_installed

    if not is_msgpack_installed(raise_exception=False):
        raise TransportError("udp_multicast needs msgpack: pip install 'python-can[multicast]'")
    return MulticastBus(channel=cfg.channel, fd=cfg.fd)
