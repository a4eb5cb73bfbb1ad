"""Benchmark (not a test): lockstep speed of each procedure, as simulated s per wall s.

Each procedure runs whole (OpenHTF included, figures excluded) ``repeats`` times at each level (MIL,
SIL over the in-process virtual bus, SIL over the embedded hub); the median and the spread are printed,
with the controller process's CPU per period by stage for the CAN levels. ``--profile`` adds where the
MIL loop spends its time, by component.
"""

from __future__ import annotations

import cProfile
import pstats
import statistics
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.config import load_config
from bench.mil import MilBench
from bench.records import CONTROLLER_ROW, read_rows
from bench.runner import format_table, run_procedure
from procedures import PROCEDURES, get_procedure

COMPONENTS = {
    "emulator: sample the sensors (on_sync)": ("plantsim/emulator.py", "on_sync"),
    "emulator: apply command, integrate (advance_period)": ("plantsim/emulator.py", "advance_period"),
    "  plant (RK4 kernel, 2 substeps/period)": ("plantsim/tray.py", "step_with_forces"),
    "controller node (frames <-> core, quantisation)": ("controller/node.py", "step"),
    "  controller step (all)": ("controller/tray_controller.py", "step"),
    "    estimator predict (kernel)": ("controller/tray_controller.py", "_predict"),
    "    estimator update (kernel)": ("controller/kalman.py", "update"),
    "    PD (kernel)": ("controller/pd.py", "step"),
    "    allocation and bias (kernel)": ("controller/kernels.py", "triangular_bias"),
    "trace row": ("bench/mil.py", "_record"),
    "MIL loop (all, incl. trace)": ("bench/mil.py", "step"),
}


LEVELS = {
    "mil": ["level=mil"],
    "sil-virtual": ["level=sil", "bus.interface=virtual", "bus.clock=lockstep"],
    "sil-hub": ["level=sil", "bus.interface=remote", "bus.clock=lockstep"],
}


@dataclass
class Measured:
    bench_s: float
    speeds: list[float]
    cpu_ms: tuple[float, float, float] | None = None   # medians per period: decode, control, encode+send
    latency_ms: tuple[float, float] | None = None       # p50, p99 (SYNC to command)


def measure(name: str, repeats: int, level: str = "mil") -> Measured:
    speeds: list[float] = []
    bench_s = 0.0
    cpu = latency = None
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            result = run_procedure(name, Path(tmp) / "run", overrides=LEVELS[level], progress=False, figures=False)
            wall = time.perf_counter() - t0
            if level != "mil":
                rows = read_rows(result.out_dir / "controller.bin", CONTROLLER_ROW)
                cpu = tuple(float(np.median(rows["cpu_s"][:, k])) * 1e3 for k in range(3))
                lat = rows["latency_s"][np.isfinite(rows["latency_s"])] * 1e3
                latency = (float(np.percentile(lat, 50)), float(np.percentile(lat, 99)))
        assert result.trace is not None
        bench_s = float(result.trace.t[-1])
        speeds.append(bench_s / wall)
    return Measured(bench_s, speeds, cpu, latency)  # type: ignore[arg-type]


def profile_components(bench_s: float = 12.0) -> list[tuple[str, str, str]]:
    """cProfile of the MIL loop alone (OpenHTF runs phases in a thread cProfile cannot see): the
    eccentric-load configuration lifted at 1 s with pose control on, for bench_s seconds."""
    cfg = load_config(base=dict(get_procedure("eccentric-load").defaults))
    bench = MilBench(cfg, capacity_s=bench_s + 1)
    bench.run_until(1.0)
    bench.levitate()
    prof = cProfile.Profile()
    prof.enable()
    bench.run_until(bench_s)
    prof.disable()
    stats = pstats.Stats(prof).stats  # type: ignore[attr-defined]
    total = sum(v[3] for k, v in stats.items() if k[2] == "step" and k[0].endswith("bench/mil.py"))
    rows = []
    for label, (file_suffix, func) in COMPONENTS.items():
        cum = sum(v[3] for k, v in stats.items() if k[0].endswith(file_suffix) and k[2] == func)
        rows.append((label, f"{cum:.2f}", f"{100 * cum / total:.0f} %" if total else "-"))
    return rows


def main(*, repeats: int = 3, only: Sequence[str] | None = None, profile: bool = False,
         levels: Sequence[str] = tuple(LEVELS), transports: bool = False) -> int:
    names = list(only) if only else list(PROCEDURES)
    rows, cpu_rows = [], []
    for level in levels:
        for name in names:
            m = measure(name, repeats, level)
            med = statistics.median(m.speeds)
            rows.append((level, name, f"{m.bench_s:.1f}", f"{med:.2f}", f"{min(m.speeds):.2f}..{max(m.speeds):.2f}",
                         str(repeats)))
            print(f"measured {level} {name}: median {med:.2f}x real time", flush=True)
            if m.cpu_ms is not None and m.latency_ms is not None:
                cpu_rows.append((level, name, *(f"{x * 1e3:.0f}" for x in m.cpu_ms),
                                 f"{m.latency_ms[0]:.3f}", f"{m.latency_ms[1]:.3f}"))
    print()
    print("lockstep speed (simulated seconds per wall second; whole procedure incl. OpenHTF, no figures)")
    print(format_table(rows, ("level", "procedure", "bench s", "median x", "range x", "runs")))
    if cpu_rows:
        print("\ncontroller process CPU per period (median, us) and SYNC-to-command latency (ms), last run")
        print(format_table(cpu_rows, ("level", "procedure", "decode", "estimate+control", "encode+send",
                                      "latency p50", "latency p99")))
    if profile:
        print("\nwhere the time goes (cProfile cumulative over 11 s of pose-controlled hover; profiling"
              " inflates the absolute figures, the shares are what matter)")
        print(format_table(profile_components(), ("component", "s", "of MIL loop")))
    if transports:
        from drivers.transport_bench import main as transport_main

        print("\nbare transports (SYNC, samples, command per period; no computation)", flush=True)
        transport_main(["--quick"])
    return 0
