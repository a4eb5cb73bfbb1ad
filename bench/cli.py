"""``maglev-bench``: list procedures, run one, compare runs, keep a bench up and command or watch it, measure
its speed.

Exit status: 0 PASS, 1 FAIL (or a procedure error), 2 bad usage or configuration.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from bench.config import ConfigError, TelemetryConfig, describe_keys

EXIT_PASS, EXIT_FAIL, EXIT_USAGE = 0, 1, 2
UP_PORT = 7457          # `maglev-bench up` listens here unless telemetry.listen_port says otherwise


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="maglev-bench", description="Maglev hardware-in-the-loop test bench.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    ls = sub.add_parser("list", help="procedures and their parameters")
    ls.add_argument("--all-keys", action="store_true", help="also list every configuration key")
    run = sub.add_parser("run", help="run a procedure and write its record")
    run.add_argument("procedure", help="procedure name (see `maglev-bench list`)")
    run.add_argument("--out", required=True, type=Path, help="run directory (a fresh one is made, never overwritten)")
    run.add_argument("--config", help="TOML file with configuration values")
    run.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                     help="override one configuration value (repeatable), e.g. --set controller.kind=pd")
    run.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    run.add_argument("--quiet", action="store_true", help="no progress display")
    run.add_argument("--viewer", nargs="+", metavar=("MODE", "URL"),
                     help="live Rerun viewer: spawn (native) | serve (gRPC + web viewer on 127.0.0.1) | connect URL")
    upp = sub.add_parser("up", help="start a bench and keep it running for interactive work (cmd, watch)")
    upp.add_argument("--out", type=Path, default=Path("runs/up"), help="run directory (default runs/up, never "
                                                                        "overwritten)")
    upp.add_argument("--config", help="TOML file with configuration values")
    upp.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                     help="override one configuration value (repeatable)")
    upp.add_argument("--pace", choices=["realtime", "manual"], default="realtime",
                     help="realtime: bench time follows the wall clock; manual: only `cmd run-until` advances it")
    upp.add_argument("--viewer", nargs="+", metavar=("MODE", "URL"), help="as for run")
    for name, text in (("cmd", "send a command to a running bench"), ("watch", "show a running bench's values")):
        p = sub.add_parser(name, help=text)
        if name == "cmd":
            from bench.command_plane import COMMANDS

            p.add_argument("verb", help="status | schema | " + " | ".join(COMMANDS))
            p.add_argument("args", nargs="*", metavar="KEY=VALUE", help="arguments, e.g. distance_m=0.5 duration_s=6")
            p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for the reply")
        else:
            p.add_argument("--duration", type=float, help="stop after this many seconds (default: Ctrl-C)")
        p.add_argument("--endpoint", help="the bench's Zenoh endpoint (default tcp/127.0.0.1:7457, see "
                                          "DIR/telemetry.json)")
        p.add_argument("--bench-id", default=None, help="the bench id (default bench1)")
    cp = sub.add_parser("compare", help="overlay runs of one procedure and tabulate their measurement differences")
    cp.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR",
                    help="run directories (the first is the reference)")
    cp.add_argument("--out", type=Path, default=Path("runs/compare"),
                    help="where to write compare.html and the figures (default runs/compare, never overwritten)")
    cp.add_argument("--no-figures", action="store_true", help="only the table")
    rp = sub.add_parser("replay", help="feed a recorded run's sensor frames to a fresh controller, compare commands")
    rp.add_argument("log", type=Path, help="DIR/can.log of a sil run (its config.json must be beside it)")
    bl = sub.add_parser("busload", help="bus load of the CAN layout at a rate and bitrate")
    bl.add_argument("--rate-hz", type=float, default=1000.0)
    bl.add_argument("--bitrate", type=float, default=1e6)
    bl.add_argument("--data-bitrate", type=float, default=5e6)
    perf = sub.add_parser("perf", help="benchmark: model-in-the-loop speed per procedure")
    perf.add_argument("--repeats", type=int, default=3, help="runs per procedure (median reported)")
    perf.add_argument("--procedure", action="append", help="only these procedures (repeatable)")
    perf.add_argument("--profile", action="store_true", help="also print where the time goes (cProfile)")
    perf.add_argument("--transports", action="store_true",
                      help="also the bare transports' periods/s (python -m drivers.transport_bench --quick)")
    perf.add_argument("--level", action="append", choices=["mil", "sil-virtual", "sil-hub"],
                      help="only these levels (repeatable; default all)")
    perf.add_argument("--realtime", action="store_true",
                      help="also (or, without --level, only) the real-time hover over the hub at 1 and 2 kHz, "
                           "with and without the recorder")
    perf.add_argument("--hold-s", type=float, default=60.0, help="--realtime: hover time (default 60 s)")
    perf.add_argument("--set", dest="extra", action="append", default=[], metavar="KEY=VALUE",
                      help="--realtime: extra configuration overrides for those runs")
    return ap


def cmd_list(all_keys: bool) -> int:
    from procedures import PROCEDURES

    keys = {k: (kind, default, doc) for k, kind, default, doc in describe_keys()}
    for proc in PROCEDURES.values():
        print(f"{proc.name}\n  {proc.summary}")
        for key in proc.keys:
            kind, default, doc = keys[key]
            value = proc.defaults.get(key, default)
            print(f"    {key} = {value!r}  ({kind}) {doc}")
        for key, value in proc.defaults.items():
            if key not in proc.keys:
                print(f"    {key} = {value!r}  (procedure default)")
        print()
    if all_keys:
        print("configuration keys (TOML tables or --set KEY=VALUE):")
        for key, (kind, default, doc) in keys.items():
            print(f"  {key} = {default!r}  ({kind}) {doc}")
    else:
        print("`maglev-bench list --all-keys` shows every configuration key.")
    return EXIT_PASS


def viewer_overrides(viewer: Sequence[str] | None) -> list[str]:
    """``--viewer MODE [URL]`` as telemetry overrides (ConfigError on a bad mode or a missing URL)."""
    if not viewer:
        return []
    mode, rest = viewer[0], list(viewer[1:])
    modes = ("none", "spawn", "serve", "connect")
    if mode not in modes:
        raise ConfigError(f"--viewer {mode!r}: expected one of {', '.join(modes)}")
    if mode == "connect" and len(rest) != 1:
        raise ConfigError("--viewer connect needs the viewer's URL, e.g. --viewer connect "
                          "rerun+http://127.0.0.1:9876/proxy")
    if mode != "connect" and rest:
        raise ConfigError(f"--viewer {mode} takes no URL, got {' '.join(rest)!r}")
    return [f"telemetry.viewer={mode}", *(f"telemetry.viewer_url={u}" for u in rest)]


def cmd_run(args: argparse.Namespace) -> int:
    from bench.runner import run_procedure
    from procedures import UnknownProcedureError
    from procedures.common import ProcedureError

    logging.getLogger("openhtf").setLevel(logging.WARNING)
    try:
        overrides = [*args.overrides, *viewer_overrides(args.viewer)]
        result = run_procedure(args.procedure, args.out, config_path=args.config, overrides=overrides,
                               progress=not args.quiet, figures=not args.no_figures)
    except (ConfigError, ProcedureError, UnknownProcedureError) as exc:
        print(f"maglev-bench: {exc}", file=sys.stderr)
        return EXIT_USAGE
    paint = Paint.for_stream(sys.stdout)
    if result.record is not None:
        print_measurements(args.procedure, result.record, paint)
    if result.record is not None and result.outcome not in ("PASS", "FAIL"):
        for detail in result.record.outcome_details:
            print(f"{result.outcome}: {detail.code}: {detail.description}", file=sys.stderr)
    wall = command_wall_s()
    print(f"\n{args.procedure}: {paint.outcome(result.outcome)}  (record in {result.out_dir}, report "
          f"{result.out_dir / 'report.html'}; {wall:.1f} s wall: procedure {result.wall_s:.1f} s, figures and "
          f"report {result.figures_s:.1f} s)")
    return EXIT_PASS if result.passed else EXIT_FAIL


def print_measurements(procedure: str, record: Any, paint: Paint) -> None:
    """Every measurement, or the procedure's own summary table and the measurements that did not pass."""
    from bench.runner import format_table, measurement_rows, record_values
    from procedures import get_procedure

    rows = measurement_rows(record)
    header = ("phase", "measurement", "value", "limits", "outcome")
    summary = get_procedure(procedure).summary_table
    values = summary(record_values(record)) if summary is not None else None
    if values is None:
        print(paint.table(format_table(rows, header), len(header) - 1))
        return
    head, body = values
    print(format_table(body, head))
    bad = [r for r in rows if r[4] != "PASS"]
    print(f"\n{len(rows)} measurements, {len(bad)} not passing (every one: DIR/report.html, DIR/record.json)")
    if bad:
        print(paint.table(format_table(bad, header), len(header) - 1))


class Paint:
    """Outcomes in colour on a terminal (FAIL red, PASS green); plain when the stream is not a terminal,
    or ``NO_COLOR`` is set (https://no-color.org), or ``TERM=dumb``."""

    RED, GREEN, YELLOW, RESET = "\033[31;1m", "\033[32m", "\033[33m", "\033[0m"

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled

    @classmethod
    def for_stream(cls, stream: object) -> Paint:
        isatty = getattr(stream, "isatty", None)
        tty = bool(isatty()) if callable(isatty) else False
        return cls(tty and not os.environ.get("NO_COLOR") and os.environ.get("TERM") != "dumb")

    def outcome(self, text: str) -> str:
        if not self.enabled:
            return text
        word = text.strip()
        colour = self.GREEN if word == "PASS" else self.RED if word in ("FAIL", "ERROR") else self.YELLOW
        return text.replace(word, f"{colour}{word}{self.RESET}", 1) if word else text

    def table(self, text: str, column: int) -> str:
        """``text`` (a :func:`bench.runner.format_table`) with its outcome column coloured."""
        if not self.enabled:
            return text
        lines = text.split("\n")
        if len(lines) < 2:
            return text
        starts = [i for i, ch in enumerate(lines[1]) if ch == "-" and (i == 0 or lines[1][i - 1] == " ")]
        at = starts[column] if column < len(starts) else None
        if at is None:
            return text
        return "\n".join([*lines[:2], *(ln[:at] + self.outcome(ln[at:]) for ln in lines[2:])])


def command_wall_s() -> float:
    """Wall time since this process started [s] (Linux: from /proc, so the interpreter's start-up and the
    imports count; elsewhere since this module was imported)."""
    try:
        fields = Path(f"/proc/{os.getpid()}/stat").read_text().rsplit(")", 1)[1].split()
        start_ticks = int(fields[19])                 # field 22 of stat: start time since boot [ticks]
        uptime_s = float(Path("/proc/uptime").read_text().split()[0])
        age = uptime_s - start_ticks / os.sysconf("SC_CLK_TCK")
        if 0 <= age < 1e7:
            return age
    except (OSError, ValueError, IndexError):
        pass
    return time.monotonic() - _IMPORTED


_IMPORTED = time.monotonic()


def cmd_compare(args: argparse.Namespace) -> int:
    from bench.compare import CompareError, compare
    from bench.runner import format_table

    try:
        result = compare(args.runs, args.out, figures=not args.no_figures)
    except CompareError as exc:
        print(f"maglev-bench compare: {exc}", file=sys.stderr)
        return EXIT_USAGE
    for i, r in enumerate(result.runs):
        print(f"[{i + 1}] {r.label}: {r.path} ({Paint.for_stream(sys.stdout).outcome(r.outcome)})")
    print()
    print(format_table(result.rows, result.header))
    print(f"\ncompare: {result.out_dir / 'compare.html'}" + "".join(f", {p.name}" for p in result.files
                                                                  if p.suffix == ".png"))
    return EXIT_PASS


def cmd_replay(log: Path) -> int:
    from bench.replay import ReplayError, replay

    try:
        res = replay(log)
    except (ReplayError, ConfigError) as exc:
        print(f"maglev-bench: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(f"periods {res.periods}, commands compared {res.compared}, mismatches {res.mismatches}, "
          f"max |difference| {res.max_abs_diff_a:.6g} A, undecodable frames {res.undecodable}")
    for note in res.notes:
        print(f"note: {note}")
    if res.identical:
        print("replay: IDENTICAL (the controller reproduces every recorded command)")
        return EXIT_PASS
    print(f"replay: DIFFERENT (first mismatch at period {res.first_mismatch})")
    return EXIT_FAIL


def cmd_up(args: argparse.Namespace) -> int:
    from bench.config import load_config
    from bench.interactive import up
    from bench.orchestrator import BenchError

    try:
        cfg = load_config(args.config, [*args.overrides, *viewer_overrides(args.viewer)])
        if cfg.telemetry.listen_port == 0:     # an interactive bench sits at its documented endpoint
            cfg = replace(cfg, telemetry=replace(cfg.telemetry, listen_port=UP_PORT))
        return up(cfg, args.out, pace=args.pace)
    except (ConfigError, BenchError) as exc:
        print(f"maglev-bench up: {exc}", file=sys.stderr)
        return EXIT_USAGE


def _plane(args: argparse.Namespace) -> tuple[TelemetryConfig, str] | None:
    from bench.config import load_config
    from bench.telemetry import endpoint

    overrides = [f"telemetry.bench_id={args.bench_id}"] if args.bench_id is not None else []
    try:
        tcfg: TelemetryConfig = load_config(overrides=overrides).telemetry
    except ConfigError as exc:
        print(f"maglev-bench {args.command}: {exc}", file=sys.stderr)
        return None
    ep = args.endpoint or endpoint(tcfg.listen_host, tcfg.listen_port or UP_PORT)
    if not ep.startswith(("tcp/", "udp/", "tls/", "quic/")):
        print(f"maglev-bench {args.command}: --endpoint {ep!r}: expected a Zenoh endpoint such as "
              f"tcp/127.0.0.1:7457", file=sys.stderr)
        return None
    return tcfg, ep


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    # OpenHTF parses sys.argv itself when it is imported (its --config-file/--config-value flags), and
    # argparse's abbreviations would take our --config for one of them and exit: hide our arguments.
    sys.argv = sys.argv[:1]
    if args.command == "up":
        return cmd_up(args)
    if args.command in ("cmd", "watch"):
        from bench import interactive

        plane = _plane(args)
        if plane is None:
            return EXIT_USAGE
        tcfg, ep = plane
        if args.command == "cmd":
            return interactive.cmd(tcfg, ep, args.verb, args.args, args.timeout)
        if args.duration is not None and not args.duration > 0:
            print(f"maglev-bench watch: --duration must be > 0, got {args.duration}", file=sys.stderr)
            return EXIT_USAGE
        return interactive.watch(tcfg, ep, duration_s=args.duration)
    if args.command == "list":
        return cmd_list(args.all_keys)
    if args.command == "run":
        return cmd_run(args)
    if args.command == "replay":
        return cmd_replay(args.log)
    if args.command == "compare":
        return cmd_compare(args)
    if args.command == "busload":
        from drivers.busload import main as busload_main

        return busload_main(["--rate-hz", str(args.rate_hz), "--bitrate", str(args.bitrate),
                             "--data-bitrate", str(args.data_bitrate)])
    if args.command == "perf":
        from bench.perf import main as perf_main

        if args.repeats < 1:
            print(f"maglev-bench: --repeats must be >= 1, got {args.repeats}", file=sys.stderr)
            return EXIT_USAGE
        return perf_main(repeats=args.repeats, only=args.procedure, profile=args.profile, transports=args.transports,
                         levels=args.level or (() if args.realtime else ("mil", "sil-virtual", "sil-hub")),
                         realtime=args.realtime, hold_s=args.hold_s, extra=args.extra)
    return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
