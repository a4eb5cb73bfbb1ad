"""Benchmark (not a test): what telemetry costs the bench's loops.

Runs the levitation procedure at ``sil`` over the embedded hub (lockstep) in three set-ups, ``repeats``
times each, and prints medians: no telemetry at all; the Zenoh plane with the recorder writing
``telemetry.rrd`` (the default); and that plus a live viewer served on 127.0.0.1 (``--viewer serve``).
Figures per control period: the controller's, the emulator's and the recorder's process CPU (all
threads, from their first period on; ``DIR/<process>_cpu.json``), their start-up CPU, the controller
loop's own stage time (decode + control + encode/send, p50 and p99 from its rows), SYNC-to-command
latency p99, and the whole run's lockstep speed. Run it as ``python -m bench.perf_telemetry``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bench.runner import format_table, run_procedure
from bench.telemetry import free_port
from bench.trace_file import run_rows

SETUPS = {
    "off": ["telemetry.enabled=false"],
    "recorder": ["telemetry.enabled=true", "telemetry.record=true"],
    "recorder+viewer": ["telemetry.enabled=true", "telemetry.record=true", "telemetry.viewer=serve"],
}


def _cpu_per_period_us(run: Path, name: str, key: str = "cpu_running_s") -> float:
    """CPU per period [us]: ``cpu_running_s`` from the first period on, ``cpu_s`` with start-up."""
    path = run / f"{name}_cpu.json"
    if not path.exists():
        return float("nan")
    data = json.loads(path.read_text())
    cpu = data.get(key)
    return float("nan") if cpu is None else 1e6 * float(cpu) / max(1, int(data["periods"]))


def _startup_s(run: Path, name: str) -> float:
    path = run / f"{name}_cpu.json"
    if not path.exists():
        return float("nan")
    data = json.loads(path.read_text())
    return float("nan") if data.get("cpu_running_s") is None else float(data["cpu_s"]) - float(data["cpu_running_s"])


def measure_once(setup: str, hold_s: float, clock: str) -> dict[str, float]:
    """One run of one set-up: its figures."""
    with tempfile.TemporaryDirectory() as tmp:
        extra = SETUPS[setup] + (
            [f"telemetry.viewer_port={free_port()}", f"telemetry.web_viewer_port={free_port()}"]
            if "viewer" in setup else [])
        t0 = time.perf_counter()
        result = run_procedure("levitation", Path(tmp) / "run", progress=False, figures=False, overrides=[
            "level=sil", "bus.interface=remote", f"bus.clock={clock}", f"levitation.hold_s={hold_s}",
            "telemetry.listen_port=0", *extra])
        wall = time.perf_counter() - t0
        rows = run_rows(result.out_dir, "controller")
        stage_us = rows["cpu_s"].sum(axis=1) * 1e6
        values = {
            "controller CPU us/period": _cpu_per_period_us(result.out_dir, "controller"),
            "emulator CPU us/period": _cpu_per_period_us(result.out_dir, "plant"),
            "recorder CPU us/period": _cpu_per_period_us(result.out_dir, "recorder"),
            "controller start-up CPU s": _startup_s(result.out_dir, "controller"),
            "recorder start-up CPU s": _startup_s(result.out_dir, "recorder"),
            "loop stages p50 us": float(np.percentile(stage_us, 50)),
            "loop stages p99 us": float(np.percentile(stage_us, 99)),
            "latency p99 ms": float(np.nanpercentile(rows["latency_s"], 99) * 1e3),
            "speed x": float(rows["t"][-1]) / wall,
        }
        if clock == "realtime":
            values["deadline misses %"] = 100.0 * float(np.mean(rows["missing"] > 0))
    return values


def measure(setups: Sequence[str], repeats: int, hold_s: float, clock: str) -> dict[str, dict[str, float]]:
    """Medians per set-up; the set-ups take turns (round robin), so a neighbour's load hits them alike."""
    figures: dict[str, dict[str, list[float]]] = {s: {} for s in setups}
    for k in range(repeats):
        for setup in setups:
            for name, v in measure_once(setup, hold_s, clock).items():
                figures[setup].setdefault(name, []).append(v)
            print(f"run {k + 1}/{repeats} {setup}", flush=True)
    return {s: {n: statistics.median(v) for n, v in f.items()} for s, f in figures.items()}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.perf_telemetry", description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--hold-s", type=float, default=5.0, help="levitation.hold_s of each run")
    ap.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    ap.add_argument("--setup", action="append", choices=list(SETUPS), help="only these set-ups (repeatable)")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats must be >= 1, got {args.repeats}")
    results = measure(args.setup or list(SETUPS), args.repeats, args.hold_s, args.clock)
    names = list(next(iter(results.values())))
    base = results.get("off")
    rows = []
    for name in names:
        cells = []
        for setup, r in results.items():
            v = r[name]
            ratio = f" ({v / base[name]:.2f}x)" if base is not None and setup != "off" and base[name] > 0 else ""
            cells.append("-" if v != v else f"{v:.3g}{ratio}")
        rows.append((name, *cells))
    print(f"\ntelemetry cost, levitation at sil over the hub, {args.clock}, medians of {args.repeats} "
          f"(ratios against 'off')")
    print(format_table(rows, ("figure", *results)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
