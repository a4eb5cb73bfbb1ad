"""``maglev-bench``: list procedures, run one, measure the bench's speed.

Exit status: 0 PASS, 1 FAIL (or a procedure error), 2 bad usage or configuration.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from bench.config import ConfigError, describe_keys

EXIT_PASS, EXIT_FAIL, EXIT_USAGE = 0, 1, 2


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


def cmd_run(args: argparse.Namespace) -> int:
    from bench.runner import format_table, measurement_rows, run_procedure
    from procedures import UnknownProcedureError
    from procedures.common import ProcedureError

    logging.getLogger("openhtf").setLevel(logging.WARNING)
    try:
        result = run_procedure(args.procedure, args.out, config_path=args.config, overrides=args.overrides,
                               progress=not args.quiet, figures=not args.no_figures)
    except (ConfigError, ProcedureError, UnknownProcedureError) as exc:
        print(f"maglev-bench: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if result.record is not None:
        rows = measurement_rows(result.record)
        print(format_table(rows, ("phase", "measurement", "value", "limits", "outcome")))
    if result.record is not None and result.outcome not in ("PASS", "FAIL"):
        for detail in result.record.outcome_details:
            print(f"{result.outcome}: {detail.code}: {detail.description}", file=sys.stderr)
    print(f"\n{args.procedure}: {result.outcome}  (record in {result.out_dir}, {result.wall_s:.1f} s wall)")
    return EXIT_PASS if result.passed else EXIT_FAIL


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


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "list":
        return cmd_list(args.all_keys)
    if args.command == "run":
        return cmd_run(args)
    if args.command == "replay":
        return cmd_replay(args.log)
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
                         levels=args.level or ("mil", "sil-virtual", "sil-hub"))
    return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
