"""Benchmark (not a test): lockstep speed of each procedure, as simulated s per wall s.

Each procedure runs whole (OpenHTF included, figures excluded) ``repeats`` times at each level (MIL,
SIL over the in-process virtual bus, SIL over the embedded hub); the median and the spread are printed,
with the controller process's CPU per period by stage for the CAN levels. At MIL the whole command a user
runs is measured beside it (``maglev-bench run NAME --set level=mil --quiet``, with its figures and with
``--no-figures``, in a fresh process: start-up, imports, numba's cache, the run, the records, the figures,
the report and the exit), as wall seconds and simulated s per wall s. ``--profile`` adds where the MIL loop
spends its time, by component; ``--json FILE`` writes every figure printed.
"""

from __future__ import annotations

import cProfile
import math
import os
import pstats
import statistics
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.config import load_config
from bench.mil import MilBench
from bench.rt import steal_seconds
from bench.runner import format_table, run_procedure
from bench.trace_file import load_trace, run_rows
from procedures import PROCEDURES, get_procedure

COMPONENTS = {
    "emulator: sample the sensors (on_sync)": ("plantsim/emulator.py", "on_sync"),
    "emulator: apply command, integrate (advance)": ("plantsim/emulator.py", "advance"),
    "  integrate (one period kernel, 2 RK4 substeps)": ("plantsim/emulator.py", "_integrate"),
    "controller node (frames <-> core, quantisation)": ("controller/node.py", "step"),
    "  controller step (sense_period, act_period kernels and Python)": ("controller/tray_controller.py",
                                                                       "_step_kernels"),
    "    pose integrators": ("controller/pose.py", "step"),
    "    supervisor": ("controller/statemachine.py", "advance"),
    "trace row": ("bench/mil.py", "_record"),
    "MIL loop (all, incl. trace)": ("bench/mil.py", "step"),
}


LEVELS = {
    "mil": ["level=mil"],
    "sil-virtual": ["level=sil", "bus.interface=virtual", "bus.clock=lockstep"],
    "sil-hub": ["level=sil", "bus.interface=remote", "bus.clock=lockstep"],   # (the default: the hub hosted)
    "sil-hub-process": ["level=sil", "bus.interface=remote", "bus.clock=lockstep", "bus.hub_server=fast"],
}
"""The levels measured, as their configuration overrides: ``sil-hub`` is the bench's default (the plant emulator
hosts the hub, ``bus.hub_server = auto``), ``sil-hub-process`` the hub in a process of its own."""


@dataclass
class Measured:
    bench_s: float
    speeds: list[float]
    cpu_speeds: list[float]     # mil: simulated s per CPU s of this process (all its threads)
    cpu_ms: tuple[float, float, float] | None = None   # medians per period: decode, control, encode+send
    latency_ms: tuple[float, float] | None = None       # p50, p99 (SYNC to command)


def measure(name: str, repeats: int, level: str = "mil") -> Measured:
    speeds: list[float] = []
    cpu_speeds: list[float] = []
    bench_s = 0.0
    cpu = latency = None
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            t0, c0 = time.perf_counter(), time.process_time()
            result = run_procedure(name, Path(tmp) / "run", overrides=LEVELS[level], progress=False, figures=False)
            wall, cpu_s = time.perf_counter() - t0, time.process_time() - c0
            if level != "mil":
                rows = run_rows(result.out_dir, "controller")
                cpu = tuple(float(np.median(rows["cpu_s"][:, k])) * 1e3 for k in range(3))
                lat = rows["latency_s"][np.isfinite(rows["latency_s"])] * 1e3
                latency = (float(np.percentile(lat, 50)), float(np.percentile(lat, 99)))
        assert result.trace is not None
        bench_s = float(result.trace.t[-1])
        speeds.append(bench_s / wall)
        if level == "mil":
            cpu_speeds.append(bench_s / cpu_s)
    return Measured(bench_s, speeds, cpu_speeds, cpu, latency)  # type: ignore[arg-type]


@dataclass
class CommandMeasured:
    """The whole ``maglev-bench run`` command, ``repeats`` times with its figures and without [wall s]."""

    bench_s: float
    with_figures_s: list[float]
    no_figures_s: list[float]
    with_figures_cpu_s: list[float]
    no_figures_cpu_s: list[float]

    @property
    def figures_share_s(self) -> float:
        """What the figures add to the command: the difference of the medians [s]."""
        return statistics.median(self.with_figures_s) - statistics.median(self.no_figures_s)


def run_command(name: str, out: Path, *, figures: bool, sets: Sequence[str] = ()) -> tuple[float, float, float]:
    """``maglev-bench run NAME --set level=mil --quiet --out OUT [--no-figures]`` (and ``--set`` each of
    ``sets``) in a fresh process: (its wall time [s], its CPU time (user and system) [s], the bench time of
    its trace [s]). RuntimeError when it did not finish (exit 2 or worse)."""
    import resource
    import subprocess
    import sys

    argv = [sys.executable, "-m", "bench.cli", "run", name, "--set", "level=mil", "--quiet", "--out", str(out),
            *(a for kv in sets for a in ("--set", kv))]
    r0, t0 = resource.getrusage(resource.RUSAGE_CHILDREN), time.perf_counter()
    done = subprocess.run([*argv, *(() if figures else ("--no-figures",))], capture_output=True, text=True,
                          check=False)
    wall, r1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    if done.returncode not in (0, 1):
        raise RuntimeError(f"{' '.join(argv)}: exit {done.returncode}: {done.stderr[-2000:]}")
    return wall, cpu, float(np.nanmax(load_trace(out).t))


def measure_command(name: str, repeats: int) -> CommandMeasured:
    """The whole command with and without figures, taking turns, ``repeats`` times each."""
    c = CommandMeasured(0.0, [], [], [], [])
    for _ in range(repeats):
        for figures, walls, cpus in ((True, c.with_figures_s, c.with_figures_cpu_s),
                                     (False, c.no_figures_s, c.no_figures_cpu_s)):
            with tempfile.TemporaryDirectory() as tmp:
                wall, cpu, c.bench_s = run_command(name, Path(tmp) / "run", figures=figures)
            walls.append(wall)
            cpus.append(cpu)
    return c


REALTIME_RATES_HZ = (1000.0, 2000.0)
HELD_BAND_M = 0.5e-3


@dataclass
class RealtimeRun:
    period_ms: tuple[float, float, float, float]     # p50, p99, p99.9, max over the hover
    latency_ms: tuple[float, float, float, float]
    miss_frac: float                                 # periods with a sample missing at its deadline
    cpu_us: tuple[float, float, float]               # controller: decode, estimate+control, encode+send
    held: bool
    outcome: str
    process_cpu: dict[str, float]                    # CPU per period [us] of each process (whole run)
    steal_s: float = math.nan                        # CPU time the hypervisor took from this VM during the run
    overruns: int = 0                                # the plant emulator not scheduled for > rt.overrun_periods
    paused_s: float = 0.0                            # ... and the plant time dropped for them (rt.emulator_overrun)
    loss: str = ""                                   # where levitation was lost and what preceded it


def _percentiles(v: np.ndarray) -> tuple[float, float, float, float]:
    v = v[np.isfinite(v)] * 1e3
    if not v.size:
        return (math.nan, math.nan, math.nan, math.nan)
    p50, p99, p999, pmax = (float(np.percentile(v, q)) for q in (50.0, 99.0, 99.9, 100.0))
    return (p50, p99, p999, pmax)


def measure_realtime_once(rate_hz: float, telemetry: bool, hold_s: float, extra: Sequence[str] = ()) -> RealtimeRun:
    """One realtime levitation over the hub; statistics over the hover (lift ramp done to end of hold)."""
    import json

    from bench.config import load_config as _load
    from controller.statemachine import State

    overrides = ["level=sil", "bus.interface=remote", "bus.clock=realtime", f"control.rate_hz={rate_hz:g}",
                 f"levitation.hold_s={hold_s:g}", f"telemetry.enabled={'true' if telemetry else 'false'}", *extra]
    cfg = _load(overrides=overrides, base=dict(get_procedure("levitation").defaults))
    t_hover = cfg.levitation.lift_s + cfg.controller.lift_duration_s
    t_end = t_hover + cfg.levitation.hold_s
    steal0 = steal_seconds()
    with tempfile.TemporaryDirectory() as tmp:
        result = run_procedure("levitation", Path(tmp) / "run", overrides=overrides, progress=False, figures=False)
        steal = steal_seconds() - steal0
        rows = run_rows(result.out_dir, "controller")
        plant_rows = run_rows(result.out_dir, "plant")
        cpu_files = {name: json.loads(p.read_text()) for name in ("controller", "plant")
                     if (p := result.out_dir / f"{name}_cpu.json").exists()}
        overrun_file = result.out_dir / "plant_overruns.json"
        overruns = json.loads(overrun_file.read_text()) if overrun_file.exists() else {}
    hover = (rows["t"] >= t_hover) & (rows["t"] < t_end)
    h = rows[hover]
    tr = result.trace
    held, loss = False, ""
    if tr is not None and tr.length:
        w = tr.between(t_hover, t_end)
        z = tr.z[w]
        up = np.isin(tr.state[w], (int(State.LIFTING), int(State.LEVITATING)))  # (the ramp ends a few ms late)
        ok = (np.abs(z - tr.z_ref[w]) < HELD_BAND_M) & up
        held = bool(z.size and np.all(ok))
        if z.size and not held:
            gave_up = rows[np.isin(rows["state"], (int(State.FAULT), int(State.LANDING)))
                           & (rows["t"] >= cfg.levitation.lift_s)]
            loss = loss_context(float(tr.t[w][int(np.argmin(ok))]), plant_rows, rows, 1.0 / rate_hz,
                                n_fault=int(gave_up["n"][0]) if gave_up.shape[0] else None)
    process_cpu = {name: 1e6 * c["cpu_s"] / max(1, c["periods"]) for name, c in cpu_files.items()}
    fault = next((m.measured_value.value for ph in (result.record.phases if result.record else [])
                  for m in ph.measurements.values() if m.name == "fault" and m.measured_value.is_value_set), None)
    return RealtimeRun(
        period_ms=_percentiles(h["period_s"]), latency_ms=_percentiles(h["latency_s"]),
        miss_frac=float(np.count_nonzero(h["missing"])) / max(1, h.shape[0]),
        cpu_us=(_median_us(h["cpu_s"][:, 0]), _median_us(h["cpu_s"][:, 1]), _median_us(h["cpu_s"][:, 2])),
        held=held, process_cpu=process_cpu, steal_s=steal, loss=loss,
        overruns=int(overruns.get("overruns", 0)), paused_s=float(overruns.get("paused_s", 0.0)),
        outcome=(result.outcome + (f" (fault: {fault})" if fault not in (None, "none") else
                                   f" ({', '.join(failed_measurements(result.record))})" if result.outcome == "FAIL"
                                   else ""))
        if result.outcome != "ERROR" or result.record is None else
        "ERROR (" + " ".join("; ".join(d.description for d in result.record.outcome_details).split())[-160:] + ")")


LOSS_LOOKBACK_S = 0.2


def failed_measurements(record: Any) -> list[str]:
    """The names of the measurements an OpenHTF record failed, in phase order (what a FAIL with the tray
    held failed on: a loop-timing limit, say)."""
    if record is None:
        return []
    return [m.name for ph in record.phases for m in ph.measurements.values()
            if getattr(getattr(m, "outcome", None), "name", None) == "FAIL"]


def loss_context(t_loss: float, plant_rows: np.ndarray, ctrl_rows: np.ndarray, period_s: float,
                 n_fault: int | None = None) -> str:
    """What preceded the loss of levitation: the tray left the band at plant time t_loss [s], or the
    controller faulted or began a fault landing at period ``n_fault`` if that came first (a tray lost on
    the lift ramp is out of the band from the first hover sample). Named: the longest gap between two of
    the controller's periods (wall clock) in the LOSS_LOOKBACK_S before. A gap of tens of ms (the tray's
    open-loop time constant is about 11 ms) means the controller did not run: a scheduling stall, not
    the control law."""
    if not plant_rows.shape[0] or not ctrl_rows.shape[0]:
        return f"left the band at {t_loss:.3f} s"
    k = min(int(np.searchsorted(plant_rows["t"], t_loss)), plant_rows.shape[0] - 1)
    n_loss = int(plant_rows["n"][k])
    what = f"left the band at {t_loss:.3f} s"
    if n_fault is not None and n_fault < n_loss:
        n_loss = n_fault
        what = f"the controller gave up at period {n_fault} ({n_fault * period_s:.3f} s of its time)"
    before = ctrl_rows[(ctrl_rows["n"] <= n_loss) & (ctrl_rows["n"] > n_loss - round(LOSS_LOOKBACK_S / period_s))]
    periods = before["period_s"][np.isfinite(before["period_s"])]
    if not periods.size:
        return f"{what} (no controller periods recorded before it)"
    return (f"{what}; longest controller period in the {LOSS_LOOKBACK_S * 1e3:.0f} ms before: "
            f"{periods.max() * 1e3:.1f} ms")


def _median_us(v: np.ndarray) -> float:
    return float(np.median(v)) * 1e6 if v.size else math.nan


def scheduling_probe(seconds: float = 10.0, period_s: float = 1e-3) -> str:
    """How late this machine wakes a SCHED_FIFO thread that does nothing but sleep to 1 ms deadlines, one
    probe process per CPU at once (:func:`bench.rt.scheduling_probe`): what no bench code can do better than."""
    from bench.rt import scheduling_probe as probe

    lines = [p.describe() for p in probe(seconds, period_s, priority=50)]
    return "scheduling probe (a SCHED_FIFO thread sleeping to 1 ms deadlines, one per CPU)\n" + "\n".join(lines)


def realtime_table(repeats: int, hold_s: float, rates: Sequence[float] = REALTIME_RATES_HZ,
                   extra: Sequence[str] = (), report: dict[str, Any] | None = None) -> str:
    rows = []
    for rate in rates:
        for telemetry in (False, True):
            runs = []
            for _ in range(repeats):
                runs.append(measure_realtime_once(rate, telemetry, hold_s, extra))
                r = runs[-1]
                print(f"measured realtime {rate:g} Hz telemetry {'on' if telemetry else 'off'}: period "
                      f"{'/'.join(f'{x:.3f}' for x in r.period_ms)} ms, latency "
                      f"{'/'.join(f'{x:.3f}' for x in r.latency_ms)} ms, misses {100 * r.miss_frac:.1f} %, ctrl cpu "
                      f"{'/'.join(f'{x:.0f}' for x in r.cpu_us)} us, process cpu {r.process_cpu}, held {r.held}, "
                      f"steal {r.steal_s:.2f} s, emulator overruns {r.overruns} (paused {r.paused_s:.3f} s), "
                      f"{r.outcome}" + (f"; {r.loss}" if r.loss else ""), flush=True)

            def med(values: Sequence[float]) -> float:
                return float(statistics.median(values))

            def meds(vectors: Sequence[Sequence[float]], fmt: str) -> str:
                return "/".join(format(med([v[k] for v in vectors]), fmt) for k in range(len(vectors[0])))

            procs = ("controller", "plant")
            rows.append((
                f"{rate:g}", "on" if telemetry else "off",
                meds([r.period_ms for r in runs], ".3f"), meds([r.latency_ms for r in runs], ".3f"),
                f"{100 * med([r.miss_frac for r in runs]):.2f} %", meds([r.cpu_us for r in runs], ".0f"),
                meds([[r.process_cpu.get(n, float("nan")) for n in procs] for r in runs], ".0f"),
                f"{sum(r.held for r in runs)}/{len(runs)}", f"{med([r.steal_s for r in runs]):.2f}",
                f"{med([r.overruns for r in runs]):.0f} / {med([r.paused_s for r in runs]):.3f}",
                ",".join(r.outcome for r in runs)))
    table = _table(report if report is not None else {}, "realtime", rows, (
        "rate Hz", "recorder", "period p50/p99/p99.9/max ms", "latency p50/p99/p99.9/max ms", "missed",
        "ctrl cpu us dec/ctl/send", "proc cpu us/period ctrl/plant", "held", "steal s",
        "emulator overruns / paused s", "outcomes"))
    return (f"real time over the hub, levitation with a {hold_s:g} s hover, medians of {repeats} runs (statistics "
            f"over the hover)\n{table}")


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


def _table(report: dict[str, Any], key: str, rows: Sequence[Sequence[str]], header: Sequence[str]) -> str:
    """``rows`` as a text table, and into ``report[key]`` as a list of {column: cell}."""
    report[key] = [dict(zip(header, row, strict=True)) for row in rows]
    return format_table([tuple(row) for row in rows], tuple(header))


def main(*, repeats: int = 3, only: Sequence[str] | None = None, profile: bool = False,
         levels: Sequence[str] = tuple(LEVELS), transports: bool = False, realtime: bool = False,
         hold_s: float = 60.0, extra: Sequence[str] = (), json_path: Path | None = None) -> int:
    """Measure and print; with ``json_path`` also write every figure there (JSON: the printed tables by
    name, as lists of {column: cell}, and the raw wall times and speeds of every run)."""
    report: dict[str, Any] = {"repeats": repeats, "load_average_1min_at_start": os.getloadavg()[0]}
    try:
        return _main(report, repeats=repeats, only=only, profile=profile, levels=levels, transports=transports,
                     realtime=realtime, hold_s=hold_s, extra=extra)
    finally:
        if json_path is not None:
            import json

            json_path.write_text(json.dumps(report, indent=1) + "\n")
            print(f"\nwrote {json_path}")


def _main(report: dict[str, Any], *, repeats: int, only: Sequence[str] | None, profile: bool,
          levels: Sequence[str], transports: bool, realtime: bool, hold_s: float, extra: Sequence[str]) -> int:
    if realtime:
        print(scheduling_probe(), flush=True)
        print(realtime_table(repeats, hold_s, extra=extra, report=report))
        if not levels:
            return 0
    names = list(only) if only else list(PROCEDURES)
    rows, cpu_rows, command_rows = [], [], []
    raw: list[dict[str, Any]] = report.setdefault("runs", [])
    for level in levels:
        for name in names:
            m = measure(name, repeats, level)
            med = statistics.median(m.speeds)
            rows.append((level, name, f"{m.bench_s:.1f}", f"{med:.2f}", f"{min(m.speeds):.2f}..{max(m.speeds):.2f}",
                         f"{statistics.median(m.cpu_speeds):.2f}" if m.cpu_speeds else "-", str(repeats)))
            raw.append({"level": level, "procedure": name, "bench_s": m.bench_s, "speeds_x": m.speeds,
                        "cpu_speeds_x": m.cpu_speeds})
            print(f"measured {level} {name}: median {med:.2f}x real time", flush=True)
            if m.cpu_ms is not None and m.latency_ms is not None:
                cpu_rows.append((level, name, *(f"{x * 1e3:.0f}" for x in m.cpu_ms),
                                 f"{m.latency_ms[0]:.3f}", f"{m.latency_ms[1]:.3f}"))
            if level == "mil":
                c = measure_command(name, repeats)
                w, n = statistics.median(c.with_figures_s), statistics.median(c.no_figures_s)
                command_rows.append((name, f"{c.bench_s:.1f}", f"{med:.2f}", f"{w:.2f}", f"{c.bench_s / w:.2f}",
                                     f"{min(c.with_figures_s):.2f}..{max(c.with_figures_s):.2f}",
                                     f"{statistics.median(c.with_figures_cpu_s):.2f}", f"{n:.2f}",
                                     f"{c.bench_s / n:.2f}", f"{statistics.median(c.no_figures_cpu_s):.2f}",
                                     f"{c.figures_share_s:.2f}", str(repeats)))
                raw.append({"level": "mil", "procedure": name, "command": True, "bench_s": c.bench_s,
                            "with_figures_wall_s": c.with_figures_s, "no_figures_wall_s": c.no_figures_s,
                            "with_figures_cpu_s": c.with_figures_cpu_s, "no_figures_cpu_s": c.no_figures_cpu_s})
                print(f"measured the whole command {name}: median {w:.2f} s with figures ({c.bench_s / w:.2f}x), "
                      f"{n:.2f} s without ({c.bench_s / n:.2f}x)", flush=True)
    print()
    print("lockstep speed (simulated seconds per wall second; whole procedure incl. OpenHTF, no figures; mil also per"
          " CPU second of its one process: close to the wall figure when the run is bound by computation)")
    print(_table(report, "lockstep", rows, ("level", "procedure", "bench s", "median x", "range x",
                                            "median x per CPU s", "runs")))
    if command_rows:
        print("\nthe whole command at mil (`maglev-bench run NAME --set level=mil --quiet [--no-figures]`, a fresh "
              "process: start-up, imports, run, records, figures, report, exit; wall s, medians; CPU s: user and "
              "system, steadier than the wall on a loaded machine), beside the procedure's lockstep speed")
        print(_table(report, "whole_command", command_rows, (
            "procedure", "bench s", "procedure x", "command s", "command x", "range s", "CPU s", "no-figures s",
            "no-figures x", "no-figures CPU s", "figures' share s", "runs")))
    if cpu_rows:
        print("\ncontroller process CPU per period (median, us) and SYNC-to-command latency (ms), last run")
        print(_table(report, "controller_cpu", cpu_rows, ("level", "procedure", "decode", "estimate+control",
                                                          "encode+send", "latency p50", "latency p99")))
    if profile:
        print("\nwhere the time goes (cProfile cumulative over 11 s of pose-controlled hover; profiling"
              " inflates the absolute figures, the shares are what matter)")
        print(_table(report, "mil_profile", profile_components(), ("component", "s", "of MIL loop")))
    if transports:
        from bench.perf_transport import main as transport_main

        print("\nbare transports (SYNC, samples, command per period; no computation)", flush=True)
        transport_main(["--quick"])
    return 0
