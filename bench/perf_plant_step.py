"""Benchmark (not a test): the plant emulator's cost per control period, and the MIL loop's.

``python -m bench.perf_plant_step [--seconds S] [--rounds N] [--mil]``

A MIL run (level ``mil``, controller kind ``pose``) lifts the tray at 0.2 s, switches pose control on at
2.5 s and hovers; its commands (the trace's ``current_cmd``, exact: they are quantised floats) are then
replayed into a fresh emulator, which reproduces the run's truth bit for bit (checked), so the replay is a
levitated hover with realistic commands, open loop. Timed per period over the hover (from 3 s): ``on_sync``
(sample every sensor) plus ``advance_period`` (apply the due command, integrate one period), with the
garbage collector off as in the bench's processes. Printed: median and p90 [us per period] of each round
and the median over the rounds (the machine is shared: several rounds, medians).

``--mil`` also times whole MIL periods (:meth:`bench.mil.MilBench.step`) over the same hover, with the
controller node's own time (``ControllerNode.step``) measured beside it: what remains is the emulator
plus the loop's glue (trace row, change notes).
"""

from __future__ import annotations

import argparse
import gc
import statistics
import time

import numpy as np

from bench.config import load_config
from bench.mil import MilBench
from bench.params import emulator_params
from drivers.frames import CoilCommand
from plantsim.emulator import TrayEmulator

LIFT_S = 0.2
POSE_ON_S = 2.5
HOVER_FROM_S = 3.0


def _mil_run(seconds: float, timed: bool) -> tuple[MilBench, list[int], list[int]]:
    """A MIL hover to HOVER_FROM_S + seconds; with ``timed`` the hover's MIL periods [ns] and the
    controller node's share of each."""
    cfg = load_config(overrides=["level=mil", "controller.kind=pose"])
    bench = MilBench(cfg, capacity_s=HOVER_FROM_S + seconds + 1)
    bench.run_until(LIFT_S)
    bench.levitate()
    bench.run_until(POSE_ON_S)
    bench.set_pose_control(True)
    bench.run_until(HOVER_FROM_S)
    total: list[int] = []
    ctrl: list[int] = []
    if not timed:
        bench.run_until(HOVER_FROM_S + seconds)
        return bench, total, ctrl
    node_step = bench.node.step
    spent = [0]

    def timed_node_step(*args: object) -> CoilCommand:
        t0 = time.perf_counter_ns()
        out = node_step(*args)  # type: ignore[arg-type]
        spent[0] = time.perf_counter_ns() - t0
        return out

    bench.node.step = timed_node_step  # type: ignore[method-assign, assignment]
    n_end = round((HOVER_FROM_S + seconds) / bench.dt)
    clock = time.perf_counter_ns
    gc.disable()
    try:
        while bench.step_index < n_end:
            t0 = clock()
            bench.step()
            total.append(clock() - t0)
            ctrl.append(spent[0])
    finally:
        gc.enable()
    return bench, total, ctrl


def _replay(bench: MilBench) -> list[int]:
    """Replay the run's commands into a fresh emulator; the hover's periods [ns] (on_sync + advance_period)."""
    tr = bench.trace
    n_total = tr.length
    commands = [CoilCommand(n, tuple(float(x) for x in tr.current_cmd[n]), enable=bool(tr.current_cmd[n].max() > 0))
                for n in range(n_total)]
    emu = TrayEmulator(emulator_params(bench.cfg))
    n_hover = round(HOVER_FROM_S / bench.dt)
    clock = time.perf_counter_ns
    out: list[int] = []
    z = np.empty(n_total)
    gc.disable()
    try:
        for n in range(n_total):
            t0 = clock()
            emu.on_sync(n)
            t1 = clock()
            emu.queue_command(commands[n])
            t2 = clock()
            truth = emu.advance_period()
            t3 = clock()
            z[n] = truth.pose[0]
            if n >= n_hover:
                out.append((t1 - t0) + (t3 - t2))
    finally:
        gc.enable()
    if not np.array_equal(z, tr.z[:n_total]):
        raise SystemExit("the replay does not reproduce the MIL run's truth: the benchmark is void")
    return out


def _stats(ns: list[int]) -> tuple[float, float]:
    us = np.asarray(ns, dtype=float) * 1e-3
    return float(np.median(us)), float(np.percentile(us, 90))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.perf_plant_step", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="hover timed per round [bench s] (default 3)")
    ap.add_argument("--rounds", type=int, default=5, help="rounds (default 5)")
    ap.add_argument("--mil", action="store_true", help="also time whole MIL periods")
    args = ap.parse_args(argv)
    bench, _, _ = _mil_run(args.seconds, timed=False)
    emu_p50: list[float] = []
    mil_p50: list[float] = []
    rest_p50: list[float] = []
    for r in range(args.rounds):
        p50, p90 = _stats(_replay(bench))
        emu_p50.append(p50)
        line = f"round {r + 1}: emulator period (on_sync + advance_period) median {p50:.1f} us, p90 {p90:.1f} us"
        if args.mil:
            _, total, ctrl = _mil_run(args.seconds, timed=True)
            m50, m90 = _stats(total)
            rest = [a - b for a, b in zip(total, ctrl, strict=True)]
            c50, _ = _stats(ctrl)
            s50, _ = _stats(rest)
            mil_p50.append(m50)
            rest_p50.append(s50)
            line += (f"; MIL period median {m50:.1f} us (p90 {m90:.1f}), controller node {c50:.1f} us, "
                     f"emulator + loop glue {s50:.1f} us")
        print(line, flush=True)
    summary = f"median of {args.rounds} rounds: emulator period {statistics.median(emu_p50):.1f} us"
    if args.mil:
        summary += (f", MIL period {statistics.median(mil_p50):.1f} us, of which emulator + loop glue "
                    f"{statistics.median(rest_p50):.1f} us")
    print(summary)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
