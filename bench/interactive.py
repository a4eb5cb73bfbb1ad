"""Interactive use of a bench: ``maglev-bench up`` keeps one running, ``cmd`` commands it, ``watch`` shows it.

``up`` starts the CAN bench (level ``sil`` or ``hil``) with its telemetry plane and recorder, prints the
endpoint, and keeps bench time going: ``--pace realtime`` (default) advances lockstep in small steps no
faster than the wall clock, so the tray behaves as on a real bench while commands arrive; ``--pace manual``
advances only on ``cmd run-until``. Ctrl-C, SIGTERM or ``cmd shutdown`` land the tray and stop everything.
"""

from __future__ import annotations

import contextlib
import json
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from bench.command_plane import BenchClient, CommandError, parse_command
from bench.config import BenchConfig, TelemetryConfig
from bench.records import atomic_write_json, claim_run_dir
from bench.stop_signal import StopFlag, StopSignal, stop_on
from bench.telemetry import AuthRefused, CommandRefused, NoBench, Telemetry, TelemetryError, endpoint

if TYPE_CHECKING:
    from bench.orchestrator import CanBench

PACE_STEP_S = 0.05
#: Exit codes of ``up``, ``cmd`` and ``watch``: done, the bench refused, bad input, the bench went away (``watch``
#: after a ``shutdown``), authentication refused.
EXIT_OK, EXIT_REFUSED, EXIT_USAGE, EXIT_GONE, EXIT_AUTH = 0, 1, 2, 3, 4
GONE_CHECK_S = 1.0


def up(cfg: BenchConfig, out_dir: Path | str, *, pace: str = "realtime", stream: TextIO | None = None,
       ready: threading.Event | None = None, stop: StopFlag | None = None) -> int:
    """Run a bench until stopped (see the module docstring). ``ready``/``stop`` let a test drive it."""
    # (imported here: the bench's modules take seconds to import, which `cmd` and `watch` do not need)
    from bench.orchestrator import BenchError, CanBench

    out = stream if stream is not None else sys.stdout
    if cfg.level not in ("sil", "hil"):
        raise BenchError(f"up runs the CAN levels 'sil' or 'hil', not {cfg.level!r} (set level=sil)")
    if not cfg.telemetry.enabled:
        raise BenchError("up needs the telemetry plane for its commands: set telemetry.enabled=true")
    if pace not in ("realtime", "manual"):
        raise BenchError(f"pace {pace!r}: expected 'realtime' or 'manual'")
    if stop is None:
        own_stop = StopSignal()          # SIGTERM lands the tray and stops the bench, as Ctrl-C does
        stop_on(own_stop)
        stop = own_stop
    run_dir = claim_run_dir(out_dir, {"command": "up"})
    bench = CanBench(cfg, run_dir)
    main_thread = threading.current_thread() is threading.main_thread()
    previous_sigint: Any = None
    try:
        with bench:
            assert bench.commands is not None and bench.telemetry is not None
            server = bench.commands
            server.allow_shutdown(stop)
            tc = bench.cfg.telemetry
            print(f"bench {tc.bench_id!r} up ({cfg.level}, {cfg.bus.clock}, pace {pace}); controller "
                  f"{cfg.controller.kind!r}{_kind_hint(cfg.controller.kind)}; record in {run_dir}\n"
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
            atomic_write_json(run_dir / "events.json", [{"t_s": t, "event": e} for t, e in events], reserve=True)
    print(f"bench {cfg.telemetry.bench_id!r} stopped; record in {run_dir}", file=out, flush=True)
    return EXIT_OK


def _kind_hint(kind: str) -> str:
    """What the controller kind means for the operator's commands."""
    if kind == "pose":
        return " (pose control: `cmd pose on=true|false`)"
    return " (no pose control: `cmd pose` is refused; `up --set controller.kind=pose` for it)"


def _land_if_up(bench: CanBench) -> None:
    from bench.orchestrator import BenchError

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


def watch(tcfg: TelemetryConfig, bench_endpoint: str, *, duration_s: float | None = None,
          stream: TextIO | None = None, plain: bool | None = None) -> int:
    """Show live values until Ctrl-C (or for ``duration_s``), until the bench goes away: a live panel on a
    terminal, or (``plain``, and whenever the output is not a terminal) a line per second and each event
    as it comes. Exit status: 0 (stopped by Ctrl-C or the duration), 1 (nothing received), 3 (the bench
    went away: its liveliness token is gone)."""
    from bench.watch_view import Watcher

    out = stream if stream is not None else sys.stdout
    plain = plain if plain is not None else not out.isatty()
    watcher = Watcher()
    try:
        session = Telemetry(tcfg, "client", bench_endpoint, "watch")
    except TelemetryError as exc:
        print(f"maglev-bench watch: {exc}", file=sys.stderr)
        return EXIT_AUTH if isinstance(exc, AuthRefused) else EXIT_USAGE
    end = None if duration_s is None else time.monotonic() + duration_s
    gone = False
    title = f"bench {tcfg.bench_id!r} at {bench_endpoint}"
    try:
        session.subscribe("**", lambda s: watcher.on_sample(s.node_topic, s.payload))
        gone = (_watch_plain if plain else _watch_panel)(watcher, session, out, end, title)
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    if gone:
        print(f"bench gone: {tcfg.bench_id!r} at {bench_endpoint} stopped (its liveliness token went away)",
              file=out, flush=True)
        return EXIT_GONE
    if watcher.messages == 0:
        print(f"maglev-bench watch: nothing received from bench {tcfg.bench_id!r} at {bench_endpoint}",
              file=sys.stderr)
        return EXIT_REFUSED
    return EXIT_OK


class _Gone:
    """Whether the bench went away: its ``alive/bench`` token, asked once a second once something came."""

    def __init__(self, session: Telemetry, watcher: Any) -> None:
        self.session, self.watcher = session, watcher
        self._next = 0.0

    def __call__(self) -> bool:
        now = time.monotonic()
        if self.watcher.messages == 0 or now < self._next:
            return False
        self._next = now + GONE_CHECK_S
        try:
            return "bench" not in self.session.alive("bench", timeout_s=GONE_CHECK_S)
        except Exception:
            return True


def _watch_plain(watcher: Any, session: Telemetry, out: TextIO, end: float | None, title: str) -> bool:
    from bench.watch_view import line

    gone = _Gone(session, watcher)
    last_line = 0.0
    print(f"watching {title} (Ctrl-C stops)", file=out, flush=True)
    while end is None or time.monotonic() < end:
        time.sleep(0.2)
        for e in watcher.take_events():
            out.write(e + "\n")
        now = time.monotonic()
        if now - last_line >= 1.0:
            last_line = now
            out.write(line(watcher) + "\n")
        out.flush()
        if gone():
            return True
    return False


def _watch_panel(watcher: Any, session: Telemetry, out: TextIO, end: float | None, title: str) -> bool:
    from rich.console import Console
    from rich.live import Live

    from bench.watch_view import panel

    gone = _Gone(session, watcher)
    console = Console(file=out)
    with Live(panel(watcher, title), console=console, refresh_per_second=4, transient=False) as live:
        while end is None or time.monotonic() < end:
            time.sleep(0.25)
            watcher.take_events()          # (the panel shows the last ones)
            age = "" if watcher.last_message_s is None else \
                f"last message {time.monotonic() - watcher.last_message_s:.1f} s ago; Ctrl-C stops"
            live.update(panel(watcher, title, age))
            if gone():
                live.update(panel(watcher, title + " - GONE", "bench gone"))
                return True
    return False
