"""python-can-remote's WebSocket framing with the per-byte Python loops taken out (the hub's hot path).

The stock ``can_remote.websocket.WebSocket`` masks and unmasks each payload byte in a Python loop and
reads every frame with three or four ``recv`` calls (header, length, mask, payload). ``FastWebSocket`` is
the same protocol on the wire (RFC 6455 frames; clients still mask with a fresh random key): XOR of the
whole payload as one integer, one buffered ``recv`` for as many frames as have arrived, one ``sendall``
per frame. Used by the bench's hub client (``drivers.transport``) and by the hub server
(``python -m drivers.can_remote_hub``). Measured per frame: see README "Performance".
"""

from __future__ import annotations

import random
import select
import struct
from typing import Any

from can_remote.websocket import WebSocket, WebsocketClosed

from drivers.ws_frames import parse_frame, xor_mask

__all__ = ["FastWebSocket", "parse_frame", "xor_mask"]

_RECV_CHUNK = 65536


class FastWebSocket(WebSocket):
    """``WebSocket`` with vectorised masking and buffered reads (same frames on the wire)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._rbuf = bytearray()
        super().__init__(*args, **kwargs)

    @classmethod
    def adopt(cls, ws: WebSocket) -> FastWebSocket:
        """Turn an open stock ``WebSocket`` (nothing buffered: the stock one reads exactly) into this class."""
        ws.__class__ = cls
        ws._rbuf = bytearray()
        return ws

    def _parse(self) -> tuple[int, bytearray] | None:
        return parse_frame(self._rbuf)

    def _buffered_frame(self) -> bool:
        buf = self._rbuf
        if len(buf) < 2:
            return False
        length, pos = buf[1] & 0x7F, 2
        if length == 126:
            if len(buf) < 4:
                return False
            (length,), pos = struct.unpack_from(">H", buf, 2), 4
        elif length == 127:
            if len(buf) < 10:
                return False
            (length,), pos = struct.unpack_from(">Q", buf, 2), 10
        return len(buf) >= pos + (4 if buf[1] & 0x80 else 0) + length

    def wait(self, timeout: float | None = None) -> bool:
        if self._buffered_frame():
            return True
        return len(select.select([self.socket], [], [], timeout)[0]) > 0

    def read_frame(self) -> tuple[int, bytearray]:
        while True:
            frame = self._parse()
            if frame is not None:
                return frame
            chunk = self.socket.recv(_RECV_CHUNK)
            if not chunk:
                raise WebsocketClosed(1006, "Socket closed unexpectedly")
            self._rbuf += chunk

    def encode_frame(self, opcode: int, data: bytes | bytearray = b"") -> bytes:
        """One frame as bytes on the wire (masked with a fresh key if this end is a client)."""
        n = len(data)
        m = 0x80 if self.mask else 0
        if n <= 125:
            header = bytes((opcode | 0x80, n | m))
        elif n <= 65535:
            header = struct.pack(">BBH", opcode | 0x80, 126 | m, n)
        else:
            header = struct.pack(">BBQ", opcode | 0x80, 127 | m, n)
        if self.mask:
            mask = random.getrandbits(32).to_bytes(4, "little")
            return header + mask + xor_mask(data, mask)
        return header + bytes(data)

    def send_raw(self, frames: bytes) -> None:
        """Frames built by ``encode_frame``, in one ``sendall``."""
        with self._send_lock:
            if not self.closed:
                self.socket.sendall(frames)

    def send_frame(self, opcode: int, data: bytes | bytearray = b"") -> None:
        self.send_raw(self.encode_frame(opcode, data))
