"""Benchmark: how long a run's figures take (``python -m bench.perf_figures [--procedure NAME] [--repeats N]``).

Runs the procedure once at ``mil`` (figures off), then renders its figures ``repeats`` times and prints,
per figure and in total, the median wall time and CPU time of building (layout, decimation, event labels)
and of saving (drawing and PNG encoding). CPU time is the figure to compare on a shared machine (the wall
time moves with the load; both are printed with the load average).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.perf_figures", description=__doc__.split("\n")[0])
    ap.add_argument("--procedure", default="eccentric-load")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        print(f"--repeats must be >= 1, got {args.repeats}", file=sys.stderr)
        return 2
    from bench.figures import SAVE_OPTIONS, build_figures
    from bench.runner import run_procedure

    with tempfile.TemporaryDirectory() as tmp:
        result = run_procedure(args.procedure, Path(tmp) / "run", overrides=["level=mil", *args.overrides],
                               progress=False, figures=False)
        if result.trace is None:
            print(f"{args.procedure}: no tray trace to draw", file=sys.stderr)
            return 2
        kind = result.record.metadata["bench_config"]["controller"]["kind"] if result.record else None
        events = [e for e in result.events if not e[1].startswith(("L#", "R#"))]
        per: dict[str, list[tuple[float, float, float, float]]] = {}
        for _ in range(args.repeats):
            it = build_figures(result.trace, title=args.procedure, events=events, controller_kind=kind)
            while True:
                w0, c0 = time.perf_counter(), time.process_time()
                try:
                    name, fig = next(it)
                except StopIteration:
                    break
                w1, c1 = time.perf_counter(), time.process_time()
                fig.savefig(Path(tmp) / f"{name}.png", **SAVE_OPTIONS)
                w2, c2 = time.perf_counter(), time.process_time()
                fig.clear()
                per.setdefault(name, []).append((w1 - w0, c1 - c0, w2 - w1, c2 - c1))
    print(f"{args.procedure}: {result.trace.length} rows, {len(per)} figures, median of {args.repeats} "
          f"(load average {os.getloadavg()[0]:.1f})")
    print(f"{'figure':<16} {'build wall':>10} {'build CPU':>10} {'save wall':>10} {'save CPU':>10}  [s]")
    totals = [0.0, 0.0, 0.0, 0.0]
    for name, rows in per.items():
        med = [statistics.median(r[i] for r in rows) for i in range(4)]
        totals = [a + b for a, b in zip(totals, med, strict=True)]
        print(f"{name:<16} {med[0]:10.3f} {med[1]:10.3f} {med[2]:10.3f} {med[3]:10.3f}")
    print(f"{'total':<16} {totals[0]:10.3f} {totals[1]:10.3f} {totals[2]:10.3f} {totals[3]:10.3f}")
    print(f"all figures: {totals[0] + totals[2]:.2f} s wall, {totals[1] + totals[3]:.2f} s CPU")
    return 0


if __name__ == "__main__":
    sys.exit(main())
