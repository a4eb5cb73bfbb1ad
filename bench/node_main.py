"""The ``main`` of a bench process (controller, plant emulator): config in, bus open, serve, bus closed."""

from __future__ import annotations

import argparse
import gc
import json
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol

import can

from bench.config import BenchConfig, load_config
from drivers.codec import TrayCodec
from drivers.transport import BusConfig, open_bus


class Servable(Protocol):
    def run(self, stop: threading.Event) -> None: ...


def node_main(argv: Sequence[str] | None, *, prog: str, record: str,
              build: Callable[[BenchConfig, can.BusABC, TrayCodec, Path | None], Servable]) -> int:
    """Parse ``--config RUN/config.json --out RUN``, open the configured bus, serve until stopped
    (SIGTERM from the orchestrator ends the process; a STOP request ends the controller's loop)."""
    ap = argparse.ArgumentParser(prog=prog)
    ap.add_argument("--config", required=True, type=Path, help="run configuration (JSON written by the bench)")
    ap.add_argument("--out", type=Path, help=f"run directory for {record}")
    args = ap.parse_args(argv)
    cfg = load_config(base=json.loads(args.config.read_text()))
    bus = open_bus(BusConfig(interface=cfg.bus.interface, channel=cfg.bus.channel))
    try:
        node = build(cfg, bus, TrayCodec(), args.out)
        # No collector pauses in the loop: what start-up built is frozen out of the collector's view and
        # automatic collection is off (the loops allocate no reference cycles per period; they collect
        # the young generation themselves while idle).
        gc.collect()
        gc.freeze()
        gc.disable()
        node.run(threading.Event())
    except KeyboardInterrupt:
        pass
    finally:
        bus.shutdown()
    return 0
