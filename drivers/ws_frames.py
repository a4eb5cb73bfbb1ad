"""WebSocket frames (RFC 6455) as bytes: unmasking and parsing, shared by the hub server and the hub client.

Pure functions without python-can or python-can-remote, so the hub server (``drivers.fast_hub``) imports
none of them (its start is on the bench's start-up path); ``drivers.fast_websocket`` builds the client on them.
"""

from __future__ import annotations

import struct


def xor_mask(data: bytes | bytearray, mask: bytes) -> bytearray:
    """``data`` XOR the 4-byte ``mask`` repeated (WebSocket masking; its own inverse)."""
    n = len(data)
    if n == 0:
        return bytearray()
    key = (mask * (n // 4 + 1))[:n]
    return bytearray((int.from_bytes(data, "little") ^ int.from_bytes(key, "little")).to_bytes(n, "little"))


def parse_frame(buf: bytearray) -> tuple[int, bytearray] | None:
    """One complete WebSocket frame off the front of ``buf`` as (opcode, unmasked payload), or None if not
    all of it is here yet (``buf`` is left as it was)."""
    n = len(buf)
    if n < 2:
        return None
    b1, b2 = buf[0], buf[1]
    length, pos = b2 & 0x7F, 2
    if length == 126:
        if n < 4:
            return None
        (length,), pos = struct.unpack_from(">H", buf, 2), 4
    elif length == 127:
        if n < 10:
            return None
        (length,), pos = struct.unpack_from(">Q", buf, 2), 10
    mask = None
    if b2 & 0x80:
        if n < pos + 4:
            return None
        mask, pos = bytes(buf[pos:pos + 4]), pos + 4
    end = pos + length
    if n < end:
        return None
    data = buf[pos:end]
    del buf[:end]
    return b1 & 0xF, (xor_mask(data, mask) if mask is not None else data)
