"""Interactive use of a bench: ``maglev-bench up`` keeps one running, ``cmd`` commands it, ``watch`` shows it.

``up`` starts the CAN bench (level ``sil`` or ``hil``) with its telemetry plane and recorder, prints the
endpoint, and keeps bench time going: ``--pace realtime`` (default) advances lockstep in small steps no
faster than the wall clock, so the tray behaves as on a real bench while commands arrive; ``--pace manual``
advances only on ``cmd run-until``. Ctrl-C, SIGTERM or ``cmd shutdown`` land the tray and stop everything.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from bench.command_plane import BenchClient, CommandError, parse_command
from bench.config import BenchConfig, TelemetryConfig
from bench.orchestrator import BenchError, CanBench
from bench.records import fresh_run_dir
from bench.telemetry import AuthRefused, CommandRefused, NoBench, Telemetry, TelemetryError, endpoint
from bench.telemetry_schema import BATCH_TOPICS, PayloadError, decode_batch, decode_json

PACE_STEP_S = 0.05
EXIT_OK, EXIT_REFUSED, EXIT_USAGE, EXIT_AUTH = 0, 1, 2, 3


def up(cfg: BenchConfig, out_dir: Path, *, pace: str = "realtime", stream: TextIO | None = None,
       ready: threading.Event | None = None, stop: threading.Event | None = None) -> int:
    """Run a bench until stopped (see the module docstring). ``ready``/``stop`` let a test drive it."""
    out = stream if stream is not None else sys.stdout
    if cfg.level not in ("sil", "hil"):
        raise BenchError(f"up runs the CAN levels 'sil' or 'hil', not {cfg.level!r} (set level=sil)")
    if not cfg.telemetry.enabled:
        raise BenchError("up needs the telemetry plane for its commands: set telemetry.enabled=true")
    if pace not in ("realtime", "manual"):
        raise BenchError(f"pace {pace!r}: expected 'realtime' or 'manual'")
    stop = stop if stop is not None else threading.Event()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    run_dir = fresh_run_dir(out_dir)
    bench = CanBench(cfg, run_dir)
    main_thread = threading.current_thread() is threading.main_thread()
    previous_sigint: Any = None
    try:
        with bench:
            assert bench.commands is not None and bench.telemetry is not None
            server = bench.commands
            server.allow_shutdown(stop)
            tc = bench.cfg.telemetry
            print(f"bench {tc.bench_id!r} up ({cfg.level}, {cfg.bus.clock}, pace {pace}); record in {run_dir}\n"
                  f"  endpoint {endpoint(tc.listen_host, tc.listen_port)}, keys maglev/{tc.bench_id}/<node>/<topic>\n"
                  f"  try: maglev-bench cmd levitate --endpoint {endpoint(tc.listen_host, tc.listen_port)}"
                  f" --bench-id {tc.bench_id}\n  Ctrl-C (or cmd shutdown) lands the tray and stops the bench.",
                  file=out, flush=True)
            if ready is not None:
                ready.set()
            t0_wall, t0_bench = time.monotonic(), bench.now
            try:
                while not stop.is_set():
                    if pace == "manual":
                        stop.wait(0.1)
                        bench.check_alive()
                        continue
                    ahead = (bench.now - t0_bench) - (time.monotonic() - t0_wall)
                    if ahead > 0:
                        stop.wait(min(ahead, 0.1))
                        continue
                    with server.lock:
                        bench.run_until(bench.now + PACE_STEP_S)
                    if (time.monotonic() - t0_wall) - (bench.now - t0_bench) > 1.0:
                        t0_wall, t0_bench = time.monotonic(), bench.now   # slower than real time: no catch-up burst
            except KeyboardInterrupt:
                pass
            finally:
                # Shutting down: a second Ctrl-C must not interrupt the landing (it ends by itself).
                if main_thread:
                    previous_sigint = signal.signal(signal.SIGINT, signal.SIG_IGN)
                print("landing the tray (if it is up) and stopping the bench...", file=out, flush=True)
                with server.lock:
                    _land_if_up(bench)
    finally:
        if previous_sigint is not None:
            signal.signal(signal.SIGINT, previous_sigint)
        events = sorted([*bench.events, *bench.controller_events()], key=lambda e: e[0])
        with contextlib.suppress(OSError):
            (run_dir / "events.json").write_text(json.dumps([{"t_s": t, "event": e} for t, e in events], indent=1))
    print(f"bench {cfg.telemetry.bench_id!r} stopped; record in {run_dir}", file=out, flush=True)
    return EXIT_OK


def _land_if_up(bench: CanBench) -> None:
    try:
        if bench.controller_alive() and bench.status()["state"] in ("LIFTING", "LEVITATING", "TRAVELLING"):
            bench.land()
            bench.run_until(bench.now + bench.cfg.controller.lift_duration_s + 1.0)
    except BenchError as exc:
        bench.event(f"shutdown: could not land ({exc})", kind="fault")


def parse_cli_args(pairs: Sequence[str]) -> dict[str, Any]:
    """``key=value`` words as command arguments (numbers, true/false; anything else a string)."""
    args: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key:
            raise CommandError(f"argument {pair!r}: expected KEY=VALUE, e.g. distance_m=0.5")
        low = text.lower()
        if low in ("true", "on", "yes"):
            args[key] = True
        elif low in ("false", "off", "no"):
            args[key] = False
        else:
            try:
                args[key] = int(text)
            except ValueError:
                try:
                    args[key] = float(text)
                except ValueError:
                    args[key] = text
    return args


def cmd(tcfg: TelemetryConfig, bench_endpoint: str, verb: str, pairs: Sequence[str], timeout_s: float,
        stream: TextIO | None = None) -> int:
    """Send one command (or ``status``/``schema``) and print the bench's JSON reply."""
    out = stream if stream is not None else sys.stdout
    try:
        args = parse_cli_args(pairs)
        if verb not in ("status", "schema"):
            parse_command(verb, args)       # bad input is refused before any connection is tried
        with BenchClient(tcfg, bench_endpoint, label="cmd") as client:
            if verb == "status":
                reply = client.status(timeout_s)
            elif verb == "schema":
                reply = client.schema(timeout_s)
            else:
                reply = client.command(verb, timeout_s=timeout_s, **args)
    except CommandError as exc:
        print(f"maglev-bench cmd: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except CommandRefused as exc:
        print(f"maglev-bench cmd: refused: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    except AuthRefused as exc:
        print(f"maglev-bench cmd: {exc}", file=sys.stderr)
        return EXIT_AUTH
    except (NoBench, TelemetryError) as exc:
        print(f"maglev-bench cmd: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(json.dumps(reply, indent=1), file=out)
    return EXIT_OK


class Watcher:
    """Latest values of a running bench, from its telemetry (what ``watch`` prints)."""

    def __init__(self) -> None:
        self.latest: dict[str, np.ndarray] = {}
        self.events: list[str] = []
        self.messages = 0
        self.bad = 0
        self._lock = threading.Lock()

    def on_sample(self, node_topic: str, payload: bytes) -> None:
        try:
            if node_topic in BATCH_TOPICS:
                m = decode_batch(payload, len(BATCH_TOPICS[node_topic]))
                if m.shape[0]:
                    with self._lock:
                        self.latest[node_topic] = m[-1].copy()
            elif node_topic.endswith("/events"):
                e = decode_json(payload)
                with self._lock:
                    self.events.append(f"{e.get('t_s', math.nan):9.3f} s  {e.get('source', '?'):<10} "
                                       f"[{e.get('kind', '')}] {e.get('text', '')}")
            self.messages += 1
        except PayloadError:
            self.bad += 1

    def line(self) -> str:
        from controller.statemachine import State

        with self._lock:
            pose = self.latest.get("plant/pose")
            est = self.latest.get("controller/estimate")
            cur = self.latest.get("plant/current")
            if cur is None:
                cur = self.latest.get("controller/command")
            gap = self.latest.get("plant/gap")
            if gap is None:
                gap = self.latest.get("sensors/gap")
            state = self.latest.get("controller/state")
            timing = self.latest.get("controller/timing")
        parts = []
        t = next((float(v[0]) for v in (pose, est, state) if v is not None), math.nan)
        parts.append(f"t {t:8.3f} s")
        if state is not None:
            parts.append(f"{State(int(state[1])).name:<10}")
        src = pose[2:5] if pose is not None else (est[1:4] if est is not None else None)
        if src is not None:
            parts.append(f"heave {src[0] * 1e6:+8.1f} um  roll {src[1] * 1e3:+7.3f}  pitch {src[2] * 1e3:+7.3f} mrad")
        if gap is not None and np.isfinite(gap[1:]).any():
            parts.append(f"gap {np.nanmin(gap[1:]) * 1e3:5.3f}-{np.nanmax(gap[1:]) * 1e3:5.3f} mm")
        if cur is not None:
            parts.append(f"I max {np.nanmax(cur[1:]):5.2f} A")
        if timing is not None:
            parts.append(f"latency {timing[2] * 1e3:5.2f} ms")
        return "  ".join(parts) if len(parts) > 1 else "waiting for telemetry..."

    def take_events(self) -> list[str]:
        with self._lock:
            out, self.events = self.events, []
        return out


def watch(tcfg: TelemetryConfig, bench_endpoint: str, *, duration_s: float | None = None,
          stream: TextIO | None = None) -> int:
    """Print live values until Ctrl-C (or for ``duration_s``): a refreshed line on a terminal, a line per
    second otherwise; events as they come."""
    out = stream if stream is not None else sys.stdout
    tty = out.isatty()
    watcher = Watcher()
    try:
        session = Telemetry(tcfg, "client", bench_endpoint, "watch")
    except TelemetryError as exc:
        print(f"maglev-bench watch: {exc}", file=sys.stderr)
        return EXIT_AUTH if isinstance(exc, AuthRefused) else EXIT_USAGE
    end = None if duration_s is None else time.monotonic() + duration_s
    try:
        session.subscribe("**", lambda s: watcher.on_sample(s.node_topic, s.payload))
        last_line = 0.0
        while end is None or time.monotonic() < end:
            time.sleep(0.2)
            for e in watcher.take_events():
                out.write(("\r\x1b[K" if tty else "") + e + "\n")
            now = time.monotonic()
            if tty:
                out.write("\r\x1b[K" + watcher.line())
            elif now - last_line >= 1.0:
                last_line = now
                out.write(watcher.line() + "\n")
            out.flush()
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
        if tty:
            out.write("\n")
    if watcher.messages == 0:
        print(f"maglev-bench watch: nothing received from bench {tcfg.bench_id!r} at {bench_endpoint}",
              file=sys.stderr)
        return EXIT_REFUSED
    return EXIT_OK
