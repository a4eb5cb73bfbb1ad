"""The ``main`` of a bench process (controller, plant emulator): config in, bus open, serve, bus closed."""

from __future__ import annotations

import argparse
import gc
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol

import can

from bench.config import BenchConfig, load_config
from bench.params import bus_config
from bench.rt import apply_policy
from bench.startup import add_hosted_hub, add_wait_go, go_or_quit, hosted_hub_of
from bench.stop_signal import StopFlag, StopSignal, stop_on
from bench.telemetry import ProcessTelemetry, RowKind, Telemetry, TelemetryError, endpoint
from drivers.codec import TrayCodec
from drivers.transport import open_bus


class Servable(Protocol):
    def run(self, stop: StopFlag) -> None: ...


def node_main(argv: Sequence[str] | None, *, prog: str, record: str, telemetry_kind: RowKind,
              build: Callable[[BenchConfig, can.BusABC, TrayCodec, Path | None, ProcessTelemetry | None],
                              Servable]) -> int:
    """Parse ``--config RUN/config.json --out RUN [--wait-go]``, open the configured bus (and, with
    telemetry on, a Zenoh session to the bench endpoint), serve until stopped (SIGTERM from the
    orchestrator ends the process; a STOP request ends the controller's loop). The servable closes its
    telemetry. ``--wait-go``: the process is started before its configuration exists (the heavy imports,
    numba's cached kernels and the DBC parse then overlap the hub's and the recorder's start) and goes on
    at a line on stdin."""
    ap = argparse.ArgumentParser(prog=prog)
    ap.add_argument("--config", required=True, type=Path, help="run configuration (JSON written by the bench)")
    ap.add_argument("--out", type=Path, help=f"run directory for {record}")
    add_wait_go(ap)
    add_hosted_hub(ap)
    args = ap.parse_args(argv)
    codec = TrayCodec()          # (the DBC parse, before the go as well)
    hosted = hosted_hub_of(ap, args, prog)
    # No collector pauses in the loop: what the imports built is frozen out of the collector's view now
    # (while the orchestrator brings the rest of the bench up), what start-up builds below, before the loop.
    gc.collect()
    gc.freeze()
    if not go_or_quit(args, hosted):
        return 1                 # the orchestrator gave up before the bench was up
    cfg = load_config(base=json.loads(args.config.read_text()))
    telemetry = None
    if cfg.telemetry.enabled:
        tc = cfg.telemetry
        try:
            session = Telemetry(tc, "process", endpoint(tc.listen_host, tc.listen_port), telemetry_kind)
        except TelemetryError as exc:
            raise SystemExit(f"{prog}: {exc}") from None
        telemetry = ProcessTelemetry(session, telemetry_kind)
    bus = hosted if hosted is not None else open_bus(bus_config(cfg))
    try:
        stop = StopSignal()
        stop_on(stop)          # SIGTERM, the orchestrator's stop (or the parent-death signal): finish cleanly
        node = build(cfg, bus, codec, args.out, telemetry)
        policy = apply_policy(cfg, "controller" if telemetry_kind == "controller" else "plant")
        if policy is not None:
            print(f"{prog}: real-time scheduling: {policy.note}", flush=True)
            log_event = getattr(node, "log_event", None)
            if log_event is not None:
                log_event(f"real-time scheduling: {policy.note}")
        # Automatic collection is off (the loops allocate no reference cycles per period; they collect
        # the young generation themselves while idle); this collection sees only what was built since the
        # first freeze.
        gc.collect()
        gc.freeze()
        gc.disable()
        node.run(stop)
    except KeyboardInterrupt:
        pass
    finally:
        bus.shutdown()
        if telemetry is not None:
            telemetry.close()   # idempotent: normally the servable closed it
    return 0
