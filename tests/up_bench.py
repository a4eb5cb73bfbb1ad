"""``maglev-bench up`` in a thread of the test (``bench.interactive.up``): started, waited for until its plane
answers, stopped and joined when the context ends; what it printed and any exception it raised are kept."""

from __future__ import annotations

import io
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from bench import interactive
from bench.config import BenchConfig


@dataclass
class UpBench:
    """The running ``up``: its thread, its banner and log lines, the exceptions it raised."""

    thread: threading.Thread
    stop: threading.Event
    banner: io.StringIO = field(default_factory=io.StringIO)
    errors: list[BaseException] = field(default_factory=list)


@contextmanager
def up_in_thread(cfg: BenchConfig, out_dir: Path, *, pace: str = "realtime", ready_s: float = 60.0,
                 join_s: float = 60.0) -> Iterator[UpBench]:
    """``up`` with ``cfg`` into ``out_dir``, ready (its plane answers within ``ready_s``) while the context
    lasts; at its end the bench is told to stop and joined for at most ``join_s``."""
    ready, stop = threading.Event(), threading.Event()
    bench = UpBench(thread=threading.Thread(name="up"), stop=stop)

    def serve() -> None:
        try:
            interactive.up(cfg, out_dir, pace=pace, stream=bench.banner, ready=ready, stop=stop)
        except BaseException as exc:
            bench.errors.append(exc)

    bench.thread = threading.Thread(target=serve, name="up")
    bench.thread.start()
    try:
        assert ready.wait(ready_s), bench.errors
        yield bench
    finally:
        stop.set()
        bench.thread.join(join_s)
