"""Soak: the eccentric-load set-up (10 kg at (+0.25, +0.25) m, pose control on) with seeded random faults.

Each run lifts the loaded tray and then injects one random fault after another while it hovers: a fault
is held for a random 0.1-0.5 s, then cleared; if the tray came down (a drop or a controlled fault
landing) it is lifted again. Every event is judged on the truth of the emulator:

* unsafe: a gap below ``MIN_SAFE_GAP_MM`` (magnet contact), a true coil current above the driver limit,
  or a record that lost periods (the trace / the rows files not covering every period);
* outcome: ``held`` (still levitating), ``landed`` (controlled landing, the reason latched) or
  ``dropped`` (FAULT: coils off).

``mil`` runs the same device models and fault-insertion unit as the emulator, in one process (bulk);
``sil`` runs the CAN bench over the hub and ends each run by SIGKILLing one process (controller, plant or
recorder), checking that the supervisor noticed it and that the rows files stay readable.

    python -m procedures.soak --level mil --runs 30 --seed 1        # the bulk figures of the README
    python -m procedures.soak --level sil --runs 3 --seed 1
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bench.config import BenchConfig, load_config
from bench.trace import Trace
from controller.statemachine import State
from procedures.common import MIN_SAFE_GAP_MM

MIL_KINDS = ("sensor-lost", "sensor-stuck", "sensor-noisy", "sensor-bias", "coil-trip", "coil-stuck",
             "encoder-lost", "frame-drop", "frame-delay", "frame-corrupt", "bus-silent")
SIL_KINDS = ("sensor-lost", "sensor-noisy", "sensor-bias", "coil-trip", "encoder-lost", "frame-drop",
             "frame-corrupt")   # (frame-delay and bus-silent cost step_timeout_s of wall time per period there)
KILLS = ("controller", "plant-emulator", "recorder")
UNDER_TRAY = (0, 1, 2, 3, 10, 11, 12, 13)
LIFT_S = 1.5 + 0.5
LAND_WAIT_S = 2.0


@dataclass
class SoakResult:
    runs: int = 0
    events: Counter[str] = field(default_factory=Counter)
    outcomes: Counter[str] = field(default_factory=Counter)
    unsafe: list[str] = field(default_factory=list)
    kills: Counter[str] = field(default_factory=Counter)
    detection_s: list[float] = field(default_factory=list)
    min_gap_mm: float = float("inf")
    peak_current_a: float = 0.0
    wall_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {"runs": self.runs, "fault_events": sum(self.events.values()), "events_by_kind": dict(self.events),
                "outcomes": dict(self.outcomes), "unsafe_outcomes": len(self.unsafe), "unsafe": self.unsafe,
                "process_kills": dict(self.kills),
                "detection_s_max": max(self.detection_s) if self.detection_s else None,
                "min_gap_mm": round(self.min_gap_mm, 3), "peak_current_a": round(self.peak_current_a, 3),
                "wall_s": round(self.wall_s, 1)}


def random_fault(rng: np.random.Generator, kinds: Sequence[str]) -> tuple[str, int, int]:
    """(fault, channel, value) drawn from the kinds, with arguments in their ranges."""
    kind = str(rng.choice(kinds))
    channel, value = 0, 0
    if kind.startswith("sensor-"):
        channel = int(rng.choice(UNDER_TRAY))
    elif kind.startswith("coil-"):
        channel = int(rng.integers(0, 2))
    elif kind.startswith("frame-"):
        channel = int(rng.integers(0, 4))
    if kind == "sensor-noisy":
        value = int(rng.integers(20, 1000))
    elif kind == "sensor-bias":
        value = int(rng.choice([-1, 1]) * rng.integers(50, 2000))
    elif kind in ("frame-drop", "frame-corrupt"):
        value = int(rng.integers(1, 30))
    elif kind == "frame-delay":
        value = int(rng.integers(1, 3))
    elif kind == "bus-silent":
        value = int(rng.integers(5, 200))
    return kind, channel, value


def soak_config(level: str, seed: int) -> BenchConfig:
    return load_config(overrides=[f"level={level}", "controller.kind=pose", f"sensors.seed={seed}",
                                  "bus.step_timeout_s=0.2"],
                       base={"load.mass_kg": 10.0, "load.x_m": 0.25, "load.y_m": 0.25})


class _Mil:
    def __init__(self, cfg: BenchConfig, capacity_s: float) -> None:
        from bench.mil import MilBench

        self.b = MilBench(cfg, capacity_s=capacity_s)

    now = property(lambda self: self.b.now)
    state = property(lambda self: self.b.controller.state)

    def run_until(self, t: float) -> None:
        self.b.run_until(t)

    def levitate(self) -> None:
        self.b.levitate()

    def pose(self, on: bool) -> None:
        self.b.set_pose_control(on)

    def inject(self, kind: str, channel: int, value: int) -> None:
        from drivers.frames import FaultInjection, FaultKind

        self.b.emulator.on_fault(FaultInjection(FaultKind[kind.upper().replace("-", "_")], channel, value))

    def trace(self) -> Trace:
        return self.b.trace.view()

    def record_ok(self) -> bool:
        tr = self.b.trace
        return tr.length == self.b.step_index


class _Sil:
    def __init__(self, cfg: BenchConfig, out: Path) -> None:
        from bench.orchestrator import CanBench

        self.b = CanBench(cfg, out)
        self.b.start()
        self.b.set_load(cfg.load.mass_kg, cfg.load.x_m, cfg.load.y_m)

    now = property(lambda self: self.b.now)

    @property
    def state(self) -> State:
        return State[self.b.status()["state"]]

    def run_until(self, t: float) -> None:
        self.b.run_until(t)

    def levitate(self) -> None:
        self.b.levitate()

    def pose(self, on: bool) -> None:
        self.b.set_pose_control(on)

    def inject(self, kind: str, channel: int, value: int) -> None:
        self.b.inject_fault(kind, channel, value)

    def trace(self) -> Trace:
        return self.b.trace()

    def record_ok(self) -> bool:
        from bench.records import CONTROLLER_ROW, PLANT_ROW, read_rows

        plant = read_rows(self.b.out_dir / "plant.bin", PLANT_ROW)
        ctrl = read_rows(self.b.out_dir / "controller.bin", CONTROLLER_ROW)
        return bool(plant.shape[0] >= self.b.n - 1 and ctrl.shape[0] >= self.b.n - 1
                    and np.all(np.diff(plant["n"]) == 1) and np.all(np.diff(ctrl["n"]) == 1))


def _events(bench: Any, rng: np.random.Generator, n_events: int, kinds: Sequence[str], res: SoakResult,
            tag: str, current_max_a: float) -> None:
    bench.pose(False)
    bench.run_until(0.5)
    bench.levitate()
    bench.run_until(0.5 + LIFT_S)
    bench.pose(True)
    for k in range(n_events):
        kind, channel, value = random_fault(rng, kinds)
        t0 = bench.now
        bench.inject(kind, channel, value)
        bench.run_until(t0 + float(rng.uniform(0.1, 0.5)))
        bench.inject("clear", 0, 0)
        state = bench.state
        if state in (State.LANDING, State.FAULT):
            bench.run_until(bench.now + LAND_WAIT_S)
            state = bench.state
        outcome = "held" if state in (State.LEVITATING, State.LIFTING) else "down"
        tr = bench.trace()
        w = tr.t >= t0 - 1e-9
        min_gap = float(np.nanmin(tr.gap[w])) * 1e3
        peak = float(np.nanmax(tr.current[w]))
        dropped = bool(np.any(tr.state[w] == int(State.FAULT)))
        if outcome != "held":
            outcome = "dropped" if dropped else "landed"
        res.events[kind] += 1
        res.outcomes[f"{kind}: {outcome}"] += 1
        res.min_gap_mm = min(res.min_gap_mm, min_gap)
        res.peak_current_a = max(res.peak_current_a, peak)
        label = f"{tag} event {k} {kind} ch {channel} value {value} at {t0:.3f} s"
        if min_gap < MIN_SAFE_GAP_MM:
            res.unsafe.append(f"{label}: min gap {min_gap:.3f} mm")
        if peak > current_max_a + 1e-9:
            res.unsafe.append(f"{label}: current {peak:.3f} A")
        if not bench.record_ok():
            res.unsafe.append(f"{label}: record lost periods")
        if state not in (State.LEVITATING,):
            if state is not State.IDLE:
                bench.run_until(bench.now + LAND_WAIT_S)
            bench.pose(False)
            bench.levitate()
            bench.run_until(bench.now + LIFT_S)
            bench.pose(True)


def soak_mil(runs: int, events_per_run: int, seed: int) -> SoakResult:
    res = SoakResult()
    t0 = time.monotonic()
    for r in range(runs):
        cfg = soak_config("mil", seed + r)
        bench = _Mil(cfg, capacity_s=events_per_run * 1.5 + 10)
        _events(bench, np.random.default_rng([seed, r]), events_per_run, MIL_KINDS, res, f"mil run {r}",
                cfg.tray.current_max_a)
        res.runs += 1
    res.wall_s = time.monotonic() - t0
    return res


def soak_sil(runs: int, events_per_run: int, seed: int, out_dir: Path) -> SoakResult:
    """At the CAN level over the hub, each run ending with a SIGKILL of one process."""
    from bench.recorder import read_recording_counts
    from bench.records import CONTROLLER_ROW, PLANT_ROW, read_rows

    res = SoakResult()
    t0 = time.monotonic()
    for r in range(runs):
        rng = np.random.default_rng([seed, r, 1])
        cfg = soak_config("sil", seed + r)
        out = out_dir / f"sil-{r}"
        bench = _Sil(cfg, out)
        try:
            _events(bench, rng, events_per_run, SIL_KINDS, res, f"sil run {r}", cfg.tray.current_max_a)
            victim = KILLS[r % len(KILLS)]
            res.kills[victim] += 1
            res.detection_s.append(bench.b.kill(victim))
            if victim == "controller":
                bench.b.run_plant_without_controller(1.0)
        finally:
            bench.b.stop()
        plant = read_rows(out / "plant.bin", PLANT_ROW)
        ctrl = read_rows(out / "controller.bin", CONTROLLER_ROW)
        if plant.shape[0] == 0 or ctrl.shape[0] == 0:
            res.unsafe.append(f"sil run {r}: rows unreadable after the kill of {victim}")
        try:
            counts = read_recording_counts(out / "telemetry.rrd")
            if not counts:
                res.unsafe.append(f"sil run {r}: telemetry.rrd empty after the kill of {victim}")
        except Exception as exc:  # an unreadable recording is a lost record
            res.unsafe.append(f"sil run {r}: telemetry.rrd unreadable after the kill of {victim}: {exc}")
        res.runs += 1
    res.wall_s = time.monotonic() - t0
    return res


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m procedures.soak", description=__doc__.split("\n\n")[0])
    ap.add_argument("--level", choices=["mil", "sil"], default="mil")
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--events", type=int, default=12, help="fault events per run")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, help="sil: where the runs go (default: a temporary directory)")
    args = ap.parse_args(argv)
    if args.runs < 1 or args.events < 1:
        print("python -m procedures.soak: --runs and --events must be >= 1", file=sys.stderr)
        return 2
    if args.level == "mil":
        res = soak_mil(args.runs, args.events, args.seed)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            res = soak_sil(args.runs, args.events, args.seed, args.out or Path(tmp))
    print(json.dumps(res.as_dict(), indent=1))
    return 0 if not res.unsafe else 1


if __name__ == "__main__":
    sys.exit(main())
