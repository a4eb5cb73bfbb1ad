"""A stop flag set by a signal handler never deadlocks, wherever the signal lands.

The bench's processes stop on SIGTERM; a SIGKILLed orchestrator's children get it from the kernel (the
parent-death signal) and may get more (the orchestrator's own stop, a user's ``kill``). A handler that
calls ``threading.Event.set`` waits for the event's lock, which its own thread may hold: inside the first
handler's ``set`` or inside the main thread's ``wait``. A plant emulator hung that way, for ever, after the
orchestrator was killed (CI, tests/bench/test_recover.py).

Here a child process traces its own flag and sends itself a SIGTERM at every bytecode of the flag's
``set`` and ``wait`` (the handler then runs nested at each point where Python checks for signals), up to
a bound, while its main thread waits on the flag. It must end, for :class:`bench.stop_signal.StopSignal`;
the same harness with ``threading.Event`` hangs, which shows the harness can fail.
"""

from __future__ import annotations

import io
import subprocess
import sys

import pytest

from bench.stop_signal import StopSignal, note_from_handler

CHILD = r"""
import os, signal, sys, threading
from bench.stop_signal import StopSignal, stop_on

kind, budget = sys.argv[1], int(sys.argv[2])
stop = threading.Event() if kind == "event" else StopSignal()
stop_on(stop)
flag_code = {type(stop).set.__code__, type(stop).wait.__code__}
sent = 0

def local(frame, event, arg):
    global sent
    if event == "opcode" and sent < budget:
        sent += 1
        os.kill(os.getpid(), signal.SIGTERM)
    return local

def tracer(frame, event, arg):
    if frame.f_code in flag_code:
        frame.f_trace_opcodes = True
        return local
    return None

print("ready", flush=True)
sys.settrace(tracer)
waits = 0
while not stop.wait(0.001):       # (the first signal arrives inside this wait)
    waits += 1
stop.set()                        # the main thread's own set, signalled inside too
sys.settrace(None)
print("stopped", sent, flush=True)
"""


def _run(kind: str, budget: int, timeout_s: float = 20.0) -> subprocess.CompletedProcess[str] | None:
    try:
        return subprocess.run([sys.executable, "-c", CHILD, kind, str(budget)], capture_output=True, text=True,
                              timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return None


@pytest.mark.parametrize("budget", [1, 2, 5, 40, 400])
def test_a_signal_inside_the_flags_own_set_or_wait_never_deadlocks(budget: int) -> None:
    done = _run("stop-signal", budget)
    assert done is not None, f"the process hung with {budget} nested SIGTERMs"
    assert done.returncode == 0 and done.stdout.split()[:2] == ["ready", "stopped"], done.stderr


def test_the_harness_catches_a_flag_that_takes_a_lock() -> None:
    """threading.Event, signalled inside its own critical section, deadlocks: the harness can fail."""
    assert _run("event", 400, timeout_s=4.0) is None


def test_wait_wakes_every_waiter_and_times_out_when_unset() -> None:
    import threading

    stop = StopSignal()
    assert not stop.wait(0.01) and not stop.is_set()
    woke: list[bool] = []
    waiters = [threading.Thread(target=lambda: woke.append(stop.wait(10.0))) for _ in range(4)]
    for t in waiters:
        t.start()
    stop.set()
    stop.set()
    for t in waiters:
        t.join(5.0)
    assert woke == [True] * 4 and stop.wait(0) and stop.wait(None)
    stop.close()
    assert stop.wait(0.01)


def test_a_note_from_a_handler_never_raises() -> None:
    buffer = io.StringIO()
    note_from_handler(buffer, "x\n")                 # no file descriptor: written to the stream
    assert buffer.getvalue() == "x\n"
    closed = io.StringIO()
    closed.close()
    note_from_handler(closed, "dropped\n")           # a closed stream: dropped, not raised
