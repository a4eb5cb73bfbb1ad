"""A stop flag that a signal handler may set: no lock anywhere on the way.

A ``threading.Event`` is the wrong flag for a signal handler. ``Event.set`` takes the event's own lock,
and Python runs a handler in the main thread between two bytecodes, wherever that thread is: inside the
first handler's ``set`` (a second SIGTERM: the parent-death signal and the orchestrator's own stop, or a
user's ``kill`` twice), or inside the main thread's own ``wait``/``set`` of the same event. The handler
then waits for a lock its own thread holds, for ever. A plant emulator did exactly that after a
SIGKILLed orchestrator (two SIGTERMs, one nested in the other) and outlived it.

:class:`StopSignal` sets a plain attribute and writes one byte to a pipe (``os.write``, no Python lock);
:meth:`StopSignal.wait` waits on the pipe with ``select``, from any thread. :func:`stop_on` installs the
handler.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import threading
from collections.abc import Iterable
from typing import Any, Protocol


class StopFlag(Protocol):
    """What a serving loop needs of its stop flag (a :class:`StopSignal` or a ``threading.Event``)."""

    def is_set(self) -> bool: ...

    def set(self) -> None: ...

    def wait(self, timeout: float | None = None) -> bool: ...


class StopSignal:
    """A one-way flag: :meth:`set` is safe in a signal handler, nested in itself or in :meth:`wait`."""

    def __init__(self) -> None:
        self._flag = False
        self._read_fd, self._write_fd = os.pipe()      # (not inherited by children: PEP 446)
        os.set_blocking(self._write_fd, False)

    def is_set(self) -> bool:
        return self._flag

    def set(self) -> None:
        if self._flag:
            return
        self._flag = True
        with contextlib.suppress(OSError):             # (a full pipe already wakes every waiter)
            os.write(self._write_fd, b"\0")

    def wait(self, timeout: float | None = None) -> bool:
        """True once set; False after ``timeout`` seconds (``None``: no limit) without. The byte is never
        read back, so every waiter, in any thread, wakes."""
        if self._flag:
            return True
        with contextlib.suppress(OSError, ValueError):  # (closed: the flag says what is left to say)
            select.select([self._read_fd], [], [], timeout)
        return self._flag

    def close(self) -> None:
        for fd in (self._read_fd, self._write_fd):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._read_fd = self._write_fd = -1

    def __del__(self) -> None:
        self.close()


def stop_on(stop: StopFlag, signals: Iterable[int] = (signal.SIGTERM,)) -> bool:
    """Make each of ``signals`` set ``stop``. Only the main thread can install a handler: elsewhere this
    does nothing and returns False. ``stop`` must be lock-free in ``set`` (a :class:`StopSignal`)."""
    if threading.current_thread() is not threading.main_thread():
        return False

    def handler(signum: int, frame: Any) -> None:
        stop.set()

    for sig in signals:
        signal.signal(sig, handler)
    return True


def note_from_handler(stream: Any, text: str) -> None:
    """Write ``text`` from a signal handler. ``print`` there can raise (``RuntimeError: reentrant call``)
    into whatever the main thread was doing when it was itself writing to the same stream; this writes
    the bytes straight to the stream's file descriptor (flushing nothing) when it has one, and otherwise
    drops the note rather than raise."""
    try:
        fd = stream.fileno()
    except (AttributeError, OSError, ValueError):
        fd = None
    if fd is not None:
        with contextlib.suppress(OSError):
            os.write(fd, text.encode(errors="replace"))
        return
    with contextlib.suppress(RuntimeError, ValueError, OSError):
        stream.write(text)
