"""``maglev-bench``: list procedures, run one, compare runs, keep a bench up and command or watch it, measure
its speed.

Exit status: 0 PASS, 1 FAIL (or a procedure error), 2 bad usage or configuration. ``cmd`` and ``watch``:
0 done, 1 the bench refused the command (or ``watch`` received nothing), 2 bad usage or no bench at that
endpoint, 3 the endpoint refused the session (authentication: no, wrong or unknown credentials).
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import math
import os
import re
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from bench.config import ConfigError, TelemetryConfig
from bench.numba_cache import use_user_cache

EXIT_PASS, EXIT_FAIL, EXIT_USAGE = 0, 1, 2
UP_PORT = 7457          # `maglev-bench up` listens here unless telemetry.listen_port says otherwise



PERF_LEVELS = ("mil", "sil-virtual", "sil-hub", "sil-hub-process")
"""``perf --level`` (bench.perf.LEVELS by name; named here so that ``--help`` imports nothing of the bench)."""

def positive_number(text: str) -> float:
    """An argparse type: a finite number > 0 (its message names the value and what was expected)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a finite number > 0") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a finite number > 0")
    return value


def positive_int(text: str) -> int:
    """An argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer >= 1") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer >= 1")
    return value


def render_workers(text: str) -> int | None:
    """An argparse type: ``auto`` (None) or an integer from 0 to 8 (processes that draw a mil run's figures)."""
    if text == "auto":
        return None
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected 'auto' or an integer from 0 to 8") from None
    if not 0 <= value <= 8:
        raise argparse.ArgumentTypeError(f"{text!r}: expected 'auto' or an integer from 0 to 8")
    return value


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose help may name things known only to a module that is imported when the help is
    shown (``help_of``: returns (the epilog, {argument dest: its help})): ``cmd``'s lists the command plane's
    verbs, and importing the plane (Zenoh) to build the parser would slow every command down."""

    def __init__(self, *args: Any, help_of: Callable[[], tuple[str, dict[str, str]]] | None = None,
                 **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._help_of = help_of

    def format_help(self) -> str:
        if self._help_of is not None:
            self.epilog, helps = self._help_of()
            for action in self._actions:
                action.help = helps.get(action.dest, action.help)
        return super().format_help()


def _cmd_help() -> tuple[str, dict[str, str]]:
    from bench.command_plane import COMMANDS, usage_text

    return usage_text(), {"verb": "status | schema | " + " | ".join(COMMANDS) + " (arguments below)"}


def _parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="maglev-bench", description="Maglev hardware-in-the-loop test bench.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)
    ls = sub.add_parser("list", help="procedures and their parameters")
    ls.add_argument("--all-keys", action="store_true", help="also list every configuration key")
    cf = sub.add_parser("config", help="write a commented example TOML of every configuration key")
    cf.add_argument("--dump", action="store_true", help="print every key with its type, range, default and meaning")
    cf.add_argument("procedure", nargs="?", help="with this procedure's own defaults applied")
    cf.add_argument("-o", "--output", type=Path, help="write to this new file instead of stdout")
    run = sub.add_parser("run", help="run a procedure and write its record")
    run.add_argument("procedure", help="procedure name (see `maglev-bench list`)")
    # (a str, not a Path: Path("") is ".", and an empty --out must be refused, not run into the current directory)
    run.add_argument("--out", required=True, help="run directory (a fresh one is made, never overwritten)")
    run.add_argument("--config", help="TOML file with configuration values")
    run.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                     help="override one configuration value (repeatable), e.g. --set controller.kind=pd")
    run.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    run.add_argument("--render-workers", type=render_workers, default=None, metavar="N",
                     help="at mil: processes started with the run that draw its figures and write its "
                          "recording at the end (default auto: 2 when a core is idle, else 0: this process)")
    run.add_argument("--quiet", action="store_true", help="no progress display")
    run.add_argument("--viewer", nargs="+", metavar=("MODE", "URL"),
                     help="live Rerun viewer: spawn (native) | serve (gRPC + web viewer on 127.0.0.1) | connect URL")
    run.add_argument("--viewer-linger", type=float, metavar="S",
                     help="--viewer serve: keep serving S seconds after the run (default: until Ctrl-C; 0: no)")
    upp = sub.add_parser("up", help="start a bench and keep it running for interactive work (cmd, watch)")
    upp.add_argument("--out", default="runs/up", help="run directory (default runs/up, never overwritten)")
    upp.add_argument("--config", help="TOML file with configuration values")
    upp.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                     help="override one configuration value (repeatable)")
    upp.add_argument("--pace", choices=["realtime", "manual"], default="realtime",
                     help="realtime: bench time follows the wall clock; manual: only `cmd run-until` advances it")
    upp.add_argument("--viewer", nargs="+", metavar=("MODE", "URL"), help="as for run")
    upp.add_argument("--viewer-linger", type=float, metavar="S", help="as for run")
    ex = sub.add_parser("export", help="a run's trace (every control period) as CSV or Parquet, units in names, "
                                       "or as a full-rate Rerun recording")
    ex.add_argument("dir", type=Path, help="run directory (holding trace.parquet)")
    ex.add_argument("--format", required=True, choices=["csv", "parquet", "rrd"], help="csv | parquet | rrd")
    ex.add_argument("-o", "--output", type=Path, help="file to write (default DIR/trace.csv, "
                                                     "DIR/trace-export.parquet or DIR/telemetry-full.rrd)")
    vw = sub.add_parser("view", help="serve a recorded run's telemetry.rrd on 127.0.0.1 (web viewer and gRPC)")
    vw.add_argument("dir", type=Path, help="run directory (or an .rrd file)")
    vw.add_argument("--port", type=int, default=None, help="gRPC port (default telemetry.viewer_port, 9876)")
    vw.add_argument("--web-port", type=int, default=None,
                    help="web viewer port (default telemetry.web_viewer_port, 9090)")
    vw.add_argument("--duration", type=float, help="stop after this many seconds (default: Ctrl-C)")
    for name, text in (("cmd", "send a command to a running bench"), ("watch", "show a running bench's values")):
        if name == "cmd":
            p = sub.add_parser(name, help=text, description=text, help_of=_cmd_help,
                               formatter_class=argparse.RawDescriptionHelpFormatter)
            p.add_argument("verb", help="the verb (arguments below)")
            p.add_argument("args", nargs="*", metavar="KEY=VALUE", help="arguments, e.g. distance_m=0.5 duration_s=6")
            p.add_argument("--timeout", type=positive_number, default=60.0, help="seconds to wait for the reply")
        else:
            p = sub.add_parser(name, help=text)
            p.add_argument("--plain", action="store_true",
                           help="a line a second (for logs) instead of the live panel (also when not a terminal)")
            p.add_argument("--duration", type=positive_number, help="stop after this many seconds (default: Ctrl-C)")
        p.add_argument("--endpoint", help="the bench's Zenoh endpoint (default tcp/127.0.0.1:7457, see "
                                          "DIR/telemetry.json), or a router's (tcp/... or tls/...)")
        p.add_argument("--bench-id", default=None, help="the bench id (default bench1)")
        p.add_argument("--user", help="Zenoh user of an authenticating bench (telemetry.auth_user)")
        p.add_argument("--password-file", help="file holding that user's password, mode 0600 "
                                               "(telemetry.auth_password_file)")
        p.add_argument("--config", help="TOML file with telemetry values (e.g. [telemetry] auth_user, "
                                        "auth_password_file, tls_root_ca_file)")
        p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                       help="override one configuration value (repeatable), e.g. telemetry.tls_root_ca_file=ca.pem")
    camp = sub.add_parser("campaign", help="many runs of a procedure on Dask, judged against the spec's [expect]")
    camp.add_argument("spec", help="campaign spec (TOML; see docs/campaigns.md)")
    camp.add_argument("--out", required=True, type=Path,
                      help="campaign directory (the same one again resumes the same spec; another spec is refused)")
    camp.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                      help="a fixed override for every run (repeatable), as [set]")
    camp.add_argument("--workers", type=positive_int, help="embedded cluster: worker processes (default: one per core)")
    camp.add_argument("--scheduler", metavar="ADDRESS",
                      help="an existing Dask scheduler, e.g. tcp://10.0.0.5:8786 (default: an embedded cluster)")
    camp.add_argument("--keep", choices=["disagreeing", "all", "none"],
                      help="which runs keep their full artefacts (default: the spec's, else disagreeing)")
    camp.add_argument("--quiet", action="store_true", help="no progress display")
    cp = sub.add_parser("compare", help="overlay runs of one procedure and tabulate their measurement differences")
    cp.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR",
                    help="run directories (the first is the reference)")
    cp.add_argument("--out", default="runs/compare",
                    help="where to write compare.html and the figures (default runs/compare, never overwritten)")
    cp.add_argument("--no-figures", action="store_true", help="only the table")
    rp = sub.add_parser("replay", help="feed a recorded run's sensor frames to a fresh controller, compare commands")
    rp.add_argument("log", type=Path, help="DIR/can.blf (or DIR/can.log, candump) of a sil run (its config.json "
                                          "must be beside it)")
    rc = sub.add_parser("recover", help="the final record of a run whose orchestrator was killed")
    rc.add_argument("dir", type=Path, help="the run directory (its record.json says INCOMPLETE)")
    bl = sub.add_parser("busload", help="bus load of the CAN layout at a rate and bitrate")
    bl.add_argument("--rate-hz", type=positive_number, default=1000.0)
    bl.add_argument("--bitrate", type=positive_number, default=1e6)
    bl.add_argument("--data-bitrate", type=positive_number, default=5e6)
    perf = sub.add_parser("perf", help="benchmark: model-in-the-loop speed per procedure, and the whole command")
    perf.add_argument("--repeats", type=positive_int, default=3, help="runs per procedure (median reported)")
    perf.add_argument("--procedure", action="append", help="only these procedures (repeatable)")
    perf.add_argument("--profile", action="store_true", help="also print where the time goes (cProfile)")
    perf.add_argument("--transports", action="store_true",
                      help="also the bare transports' periods/s (python -m bench.perf_transport --quick)")
    perf.add_argument("--level", action="append", choices=PERF_LEVELS,
                      help="only these levels (repeatable; default all)")
    perf.add_argument("--realtime", action="store_true",
                      help="also (or, without --level, only) the real-time hover over the hub at 1 and 2 kHz, "
                           "with and without the recorder")
    perf.add_argument("--hold-s", type=positive_number, default=60.0, help="--realtime: hover time (default 60 s)")
    perf.add_argument("--set", dest="extra", action="append", default=[], metavar="KEY=VALUE",
                      help="--realtime: extra configuration overrides for those runs")
    perf.add_argument("--json", type=Path, metavar="FILE", help="also write every figure to FILE (JSON)")
    return ap


def cmd_list(all_keys: bool) -> int:
    import shutil
    import textwrap

    from bench.config_doc import describe_text, key_lines, leaf_of, toml_value
    from procedures import known_procedures

    width = min(shutil.get_terminal_size((100, 24)).columns, 120)
    procedures, problems = known_procedures()
    for proc in procedures.values():
        origin = proc.source
        print(proc.name if not origin["plugin"] else f"{proc.name}   (from {origin['distribution']} "
              f"{origin['version']}: {origin['entry_point']})")
        print("\n".join(textwrap.wrap(proc.summary, width, initial_indent="  ", subsequent_indent="  ")))
        for key in proc.keys:
            leaf = leaf_of(key)
            print("\n".join(key_lines(leaf, proc.defaults.get(key, leaf.default), width, indent="    ")))
        for key, value in proc.defaults.items():
            if key not in proc.keys:
                print(f"    {key} = {toml_value(value)}   (procedure default)")
        print()
    from bench.rigs import known_rigs

    rigs, rig_problems = known_rigs()
    print("rigs (the rig key; a procedure selects its own):")
    for rig in rigs.values():
        origin = rig.source
        print(f"  {rig.name}" + ("" if not origin["plugin"] else f"   (from {origin['distribution']} "
                                 f"{origin['version']}: {origin['entry_point']})"))
        print("\n".join(textwrap.wrap(f"{rig.summary}; levels {', '.join(rig.levels)}"
                                      + (f"; {rig.dbc}" if rig.dbc else ""), width,
                                      initial_indent="    ", subsequent_indent="    ")))
    print()
    for problem in [*problems, *rig_problems]:
        print(f"maglev-bench: {problem}", file=sys.stderr)
    if all_keys:
        print("configuration keys (TOML tables, or --set TABLE.KEY=VALUE), with their defaults:\n")
        print(describe_text(width))
        print("`maglev-bench config --dump [PROCEDURE]` writes them as a commented TOML file.")
    else:
        print("`maglev-bench list --all-keys` shows every configuration key.")
    return EXIT_PASS


def cmd_config(args: argparse.Namespace) -> int:
    from bench.config_doc import dump_toml
    from procedures import UnknownProcedureError, get_procedure

    if not args.dump:
        print("maglev-bench config: nothing to do: expected --dump [PROCEDURE]", file=sys.stderr)
        return EXIT_USAGE
    try:
        base = dict(get_procedure(args.procedure).defaults) if args.procedure else None
    except UnknownProcedureError as exc:
        print(f"maglev-bench config: {exc}", file=sys.stderr)
        return EXIT_USAGE
    text = dump_toml(base, title=args.procedure or "")
    if args.output is None:
        sys.stdout.write(text)
        return EXIT_PASS
    if args.output.exists():
        print(f"maglev-bench config: {args.output} exists: expected a new file (nothing written)", file=sys.stderr)
        return EXIT_USAGE
    try:
        args.output.write_text(text)
    except OSError as exc:
        print(f"maglev-bench config: cannot write {args.output}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_USAGE
    print(f"wrote {args.output}")
    return EXIT_PASS


def viewer_overrides(viewer: Sequence[str] | None, linger_s: float | None = None) -> list[str]:
    """``--viewer MODE [URL]`` and ``--viewer-linger S`` as telemetry overrides (ConfigError on a bad mode
    or a missing URL; the linger's range is checked with the configuration)."""
    linger = [] if linger_s is None else [f"telemetry.viewer_linger_s={linger_s!r}"]
    if not viewer:
        return linger
    mode, rest = viewer[0], list(viewer[1:])
    modes = ("none", "spawn", "serve", "connect")
    if mode not in modes:
        raise ConfigError(f"--viewer {mode!r}: expected one of {', '.join(modes)}")
    if mode == "connect" and len(rest) != 1:
        raise ConfigError("--viewer connect needs the viewer's URL, e.g. --viewer connect "
                          "rerun+http://127.0.0.1:9876/proxy")
    if mode != "connect" and rest:
        raise ConfigError(f"--viewer {mode} takes no URL, got {' '.join(rest)!r}")
    return [f"telemetry.viewer={mode}", *(f"telemetry.viewer_url={u}" for u in rest), *linger]


def cmd_run(args: argparse.Namespace) -> int:
    from bench.errors import ViewerError
    from bench.liveview import hosted_viewer, linger
    from bench.records import NoRoomError, RunDirError
    from bench.render_pool import auto_render_workers
    from bench.runner import resolve_config, run_procedure
    from procedures import UnknownProcedureError, get_procedure
    from procedures.common import ProcedureError

    logging.getLogger("openhtf").setLevel(logging.WARNING)
    try:
        overrides = [*args.overrides, *viewer_overrides(args.viewer, args.viewer_linger)]
        cfg = resolve_config(get_procedure(args.procedure), args.config, overrides)
        with hosted_viewer(cfg, overrides) as viewer:
            result = run_procedure(args.procedure, args.out, config_path=args.config, overrides=overrides,
                                   progress=not args.quiet, figures=not args.no_figures,
                                   render_workers=auto_render_workers() if args.render_workers is None
                                   else args.render_workers)
            code = _print_result(args, result)
            linger(viewer, cfg, result.out_dir)
    except (ConfigError, ProcedureError, UnknownProcedureError, RunDirError, ViewerError) as exc:
        print(f"maglev-bench: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except NoRoomError as exc:
        print(f"maglev-bench: {exc.strerror}", file=sys.stderr)
        return EXIT_USAGE
    return code


def _print_result(args: argparse.Namespace, result: Any) -> int:
    """The measurements, errors and the final line of a run; the exit code."""
    paint = Paint.for_stream(sys.stdout)
    if result.record is not None:
        print_measurements(args.procedure, result.record, paint)
    if result.record is not None and result.outcome not in ("PASS", "FAIL"):
        for detail in result.record.outcome_details:
            print(f"{result.outcome}: {detail.code}: {detail.description}", file=sys.stderr)
    for error in result.write_errors:
        print(f"maglev-bench: {error}", file=sys.stderr)
    wall = command_wall_s()
    where = (f"record in {result.out_dir}, report {result.out_dir / 'report.html'}" if result.record_written
             else f"record.json NOT written: the provisional one in {result.out_dir} remains")
    print(f"\n{args.procedure}: {paint.outcome(result.outcome)}  ({where}; {wall:.1f} s wall: procedure "
          f"{result.wall_s:.1f} s, figures and report {result.figures_s:.1f} s)", flush=True)
    return EXIT_PASS if result.passed and not result.write_errors else EXIT_FAIL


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
    """Wall time of this command so far [s]: since its process started (Linux: from /proc, so the interpreter's
    start-up and the imports count), unless the process is older than its Python by more than
    :data:`EXEC_SLACK_S`: a process that exec'd Python after other work (``bash -c "pip install ... &&
    maglev-bench run ..."`` runs its last command in the shell's own process), whose age would count that
    work; then (and where /proc is missing) since this module was imported (its own imports, about 0.1 s,
    not counted)."""
    since_top = time.monotonic() - _IMPORTED
    try:
        fields = Path(f"/proc/{os.getpid()}/stat").read_text().rsplit(")", 1)[1].split()
        start_ticks = int(fields[19])                 # field 22 of stat: start time since boot [ticks]
        uptime_s = float(Path("/proc/uptime").read_text().split()[0])
        age = uptime_s - start_ticks / os.sysconf("SC_CLK_TCK")
        if 0 <= age < since_top + EXEC_SLACK_S:
            return max(age, since_top)
    except (OSError, ValueError, IndexError):
        pass
    return since_top


EXEC_SLACK_S = 2.0
"""The interpreter's start-up and this module's import take well under this (about 0.1 s)."""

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
    if res.mismatches:
        print(f"replay: DIFFERENT (first mismatch at period {res.first_mismatch})")
        return EXIT_FAIL
    if res.partial:
        # Not a pass: the periods the log lacks were never compared.
        print(f"replay: PARTIAL ({res.describe_partial()}; the {res.compared} commands it holds match)")
        return EXIT_FAIL
    if res.identical:
        print("replay: IDENTICAL (the controller reproduces every recorded command)")
        return EXIT_PASS
    print("replay: DIFFERENT (no command to compare)")
    return EXIT_FAIL


def cmd_recover(run_dir: Path) -> int:
    from bench.recover import RecoverError, recover

    try:
        res = recover(run_dir)
    except RecoverError as exc:
        print(f"maglev-bench recover: {exc}", file=sys.stderr)
        return EXIT_USAGE
    for error in res.write_errors:
        print(f"maglev-bench recover: {error}", file=sys.stderr)
    print(f"{res.out_dir}: {res.outcome}: {res.description}\nwritten: {', '.join(res.written) or 'nothing'}")
    return EXIT_FAIL     # a killed run is not a pass


def cmd_up(args: argparse.Namespace) -> int:
    from bench.config import load_config
    from bench.errors import ViewerError
    from bench.interactive import up
    from bench.liveview import hosted_viewer, linger
    from bench.orchestrator import BenchError
    from bench.records import RunDirError

    try:
        overrides = [*args.overrides, *viewer_overrides(args.viewer, args.viewer_linger)]
        cfg = load_config(args.config, overrides)
        with hosted_viewer(cfg, overrides) as viewer:
            run_cfg = load_config(args.config, overrides)
            if run_cfg.telemetry.listen_port == 0:     # an interactive bench sits at its documented endpoint
                run_cfg = replace(run_cfg, telemetry=replace(run_cfg.telemetry, listen_port=UP_PORT))
            code = up(run_cfg, args.out, pace=args.pace)
            linger(viewer, cfg, None)
            return code
    except (ConfigError, BenchError, RunDirError, ViewerError) as exc:
        print(f"maglev-bench up: {exc}", file=sys.stderr)
        return EXIT_USAGE


def cmd_view(args: argparse.Namespace) -> int:
    from bench.config import load_config
    from bench.liveview import view

    tc = load_config().telemetry
    for flag, port in (("--port", args.port), ("--web-port", args.web_port)):
        if port is not None and not 1 <= port <= 65535:
            print(f"maglev-bench view: {flag} {port}: expected a TCP port in [1, 65535]", file=sys.stderr)
            return EXIT_USAGE
    if args.duration is not None and not args.duration > 0:
        print(f"maglev-bench view: --duration must be > 0, got {args.duration}", file=sys.stderr)
        return EXIT_USAGE
    return view(args.dir, args.port or tc.viewer_port, args.web_port or tc.web_viewer_port, args.duration)


def _plane(args: argparse.Namespace) -> tuple[TelemetryConfig, str] | None:
    from bench.config import load_config
    from bench.telemetry import endpoint

    overrides = list(args.overrides)
    for option, key in ((args.bench_id, "bench_id"), (args.user, "auth_user"), (args.password_file,
                                                                                 "auth_password_file")):
        if option is not None:
            overrides.append(f"telemetry.{key}={json.dumps(option)}")
    try:
        tcfg: TelemetryConfig = load_config(args.config, overrides=overrides).telemetry
    except ConfigError as exc:
        print(f"maglev-bench {args.command}: {exc}", file=sys.stderr)
        return None
    ep = args.endpoint or endpoint(tcfg.listen_host, tcfg.listen_port or UP_PORT)
    if re.fullmatch(r"(tcp|tls)/[^/\s]+:[0-9]{1,5}", ep) is None:
        print(f"maglev-bench {args.command}: --endpoint {ep!r}: expected a Zenoh endpoint tcp/HOST:PORT or "
              f"tls/HOST:PORT such as tcp/127.0.0.1:7457", file=sys.stderr)
        return None
    if ep.startswith("tls/") and not tcfg.tls_root_ca_file:
        print(f"maglev-bench {args.command}: --endpoint {ep!r}: a tls/ endpoint needs the CA that signed its "
              f"certificate: --set telemetry.tls_root_ca_file=FILE", file=sys.stderr)
        return None
    return tcfg, ep


def main(argv: Sequence[str] | None = None) -> int:
    """The ``maglev-bench`` command. A reader that goes away (``maglev-bench list | head``) ends it
    quietly, as for any Unix filter, instead of with a BrokenPipeError traceback.

    Called as the program (``argv`` None: the console script, ``python -m bench.cli``), the process ends
    right after: the objects it holds are frozen out of the garbage collector first, which spares the
    interpreter's collections at exit a walk over every one of them (1.0-1.4 s after a run, measured)."""
    try:
        return _main(argv)
    except BrokenPipeError:
        # (Python flushes stdout again at exit: point it at /dev/null so that flush cannot fail too)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1
    finally:
        if argv is None:
            gc.freeze()


def _main(argv: Sequence[str] | None = None) -> int:
    use_user_cache()               # (before anything imports numba: the kernels' cache in the user's cache dir)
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
            if args.verb in ("status", "schema") and args.args:
                print(f"maglev-bench cmd: {args.verb} takes no arguments, got {' '.join(args.args)!r}",
                      file=sys.stderr)
                return EXIT_USAGE
            return interactive.cmd(tcfg, ep, args.verb, args.args, args.timeout)
        return interactive.watch(tcfg, ep, duration_s=args.duration, plain=True if args.plain else None)
    if args.command == "list":
        return cmd_list(args.all_keys)
    if args.command == "export":
        from bench.export import ExportError, export

        try:
            print(f"wrote {export(args.dir, args.format, args.output)}")
        except ExportError as exc:
            print(f"maglev-bench export: {exc}", file=sys.stderr)
            return EXIT_USAGE
        return EXIT_PASS
    if args.command == "config":
        return cmd_config(args)
    if args.command == "view":
        return cmd_view(args)
    if args.command == "run":
        return cmd_run(args)
    if args.command == "campaign":
        from bench.campaign import main as campaign_main

        return campaign_main(args.spec, args.out, cli_set=args.overrides, workers=args.workers,
                             scheduler=args.scheduler, keep=args.keep, progress=not args.quiet)
    if args.command == "replay":
        return cmd_replay(args.log)
    if args.command == "recover":
        return cmd_recover(args.dir)
    if args.command == "compare":
        return cmd_compare(args)
    if args.command == "busload":
        from drivers.busload import main as busload_main

        return busload_main(["--rate-hz", str(args.rate_hz), "--bitrate", str(args.bitrate),
                             "--data-bitrate", str(args.data_bitrate)])
    if args.command == "perf":
        from bench.config import load_config
        from bench.perf import main as perf_main
        from procedures import UnknownProcedureError, get_procedure

        try:      # (checked before any benchmark starts: a bad name or override is a usage error)
            for name in args.procedure or ():
                get_procedure(name)
            load_config(overrides=args.extra)
        except (ConfigError, UnknownProcedureError) as exc:
            print(f"maglev-bench perf: {exc}", file=sys.stderr)
            return EXIT_USAGE
        return perf_main(repeats=args.repeats, only=args.procedure, profile=args.profile, transports=args.transports,
                         levels=args.level or (() if args.realtime else tuple(PERF_LEVELS)),
                         realtime=args.realtime, hold_s=args.hold_s, extra=args.extra, json_path=args.json)
    return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
