"""Measurement script (not a campaign runner): a procedure over random configurations at ``mil``, one after
the other in this process, and the count of outcomes with the measurements that failed.

    python -m bench.sweep eccentric-load --runs 100 --seed 1 --kind pose [--set KEY=VALUE ...]
        [--vary load.mass_kg=0:30 --vary load.x_m=-0.5:0.5 ...] [--json OUT.json]

Each run's varied values are drawn uniformly from the given ranges (default, by procedure: the keys of
issue 13's campaigns, over their declared ranges), ``sensors.seed`` at random too; the run directory is
removed after its record is read. For eccentric-load the allocation check's prediction (levels_load) is
compared with what the run did (its residual pose within the level band of its prediction).
Printed: per run one line (values, outcome, failing measurements), then the counts.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_VARY: dict[str, dict[str, tuple[float, float]]] = {
    "eccentric-load": {"load.mass_kg": (0.0, 30.0), "load.x_m": (-0.5, 0.5), "load.y_m": (-0.5, 0.5)},
    "travel": {"load.mass_kg": (0.0, 30.0), "load.x_m": (-0.5, 0.5), "load.y_m": (-0.5, 0.5),
               "travel.distance_m": (-0.125, 1.625), "travel.duration_s": (2.5, 10.0)},
    "levitation": {"load.mass_kg": (0.0, 30.0), "load.x_m": (-0.5, 0.5), "load.y_m": (-0.5, 0.5)},
}
FAST_SCHEDULE: dict[str, list[str]] = {
    "eccentric-load": ["eccentric.lift_s=0.5", "eccentric.pose_on_s=3.5", "eccentric.pose_off_s=20.5",
                       "eccentric.land_s=22", "eccentric.end_s=24.5"],
    "travel": ["travel.lift_s=0.5", "travel.start_s=3"],
    "levitation": ["levitation.lift_s=0.5"],
}


def _parse_vary(items: Sequence[str]) -> dict[str, tuple[float, float]]:
    out = {}
    for item in items:
        key, _, rng = item.partition("=")
        lo, _, hi = rng.partition(":")
        try:
            out[key.strip()] = (float(lo), float(hi))
        except ValueError:
            raise SystemExit(f"--vary {item!r}: expected KEY=LO:HI with numbers") from None
    return out


def failing(record: dict[str, Any]) -> list[str]:
    """Names (and values) of the measurements that failed in an OpenHTF record."""
    out = []
    for phase in record["phases"]:
        for name, m in phase["measurements"].items():
            if m.get("outcome") == "FAIL":
                out.append(f"{name}={m.get('measured_value')!r}")
    return out


def measured(record: dict[str, Any]) -> dict[str, Any]:
    return {n: m.get("measured_value") for p in record["phases"] for n, m in p["measurements"].items()}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.sweep", description=__doc__.split("\n\n")[0])
    ap.add_argument("procedure")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--kind", default=None, help="controller.kind (default: the procedure's)")
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    ap.add_argument("--vary", action="append", default=[])
    ap.add_argument("--full-schedule", action="store_true", help="the procedure's own schedule (slower)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    from bench.runner import run_procedure
    from procedures.common import ProcedureError

    vary = _parse_vary(args.vary) or DEFAULT_VARY.get(args.procedure, {})
    rng = np.random.default_rng(args.seed)
    base = ["level=mil", *([] if args.full_schedule else FAST_SCHEDULE.get(args.procedure, [])), *args.overrides]
    if args.kind:
        base.append(f"controller.kind={args.kind}")
    counts: Counter[str] = Counter()
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="sweep-"))
    t_start = time.perf_counter()
    try:
        for i in range(args.runs):
            values = {k: round(float(rng.uniform(lo, hi)), 4) for k, (lo, hi) in vary.items()}
            seed = int(rng.integers(0, 2**31))
            sets = [*base, *(f"{k}={v}" for k, v in values.items()), f"sensors.seed={seed}"]
            t0 = time.perf_counter()
            try:
                res = run_procedure(args.procedure, tmp / f"run{i}", overrides=sets, progress=False, figures=False)
            except ProcedureError as exc:        # exit 2: a configuration the procedure refuses (and says why)
                counts["REFUSED"] += 1
                rows.append({"values": values, "seed": seed, "outcome": "REFUSED", "error": str(exc)})
                print(f"{i:4d} {values} seed={seed}: REFUSED {exc}", flush=True)
                continue
            except Exception as exc:
                counts["ERROR"] += 1
                rows.append({"values": values, "seed": seed, "outcome": "ERROR", "error": str(exc)})
                print(f"{i:4d} {values} seed={seed}: ERROR {exc}", flush=True)
                continue
            record = json.loads((res.out_dir / "record.json").read_text())
            fails = failing(record)
            m = measured(record)
            row = {"values": values, "seed": seed, "outcome": res.outcome, "failing": fails,
                   "wall_s": round(time.perf_counter() - t0, 2), "measured": m}
            key = res.outcome + ("" if not fails else ": " + ", ".join(sorted({f.split("=")[0] for f in fails})))
            if m.get("fault") not in (None, "none"):
                key = f"{res.outcome}: controller fault ({str(m['fault']).split(' at ')[0]})"
            if "levels_load" in m:
                row["levels_load"] = m["levels_load"]
                key += f" [predicted {'levels' if m['levels_load'] else 'cannot level'}]"
            if "fault" in m and m["fault"] not in (None, "none"):
                row["fault"] = m["fault"]
            counts[key] += 1
            rows.append(row)
            print(f"{i:4d} {values} seed={seed}: {res.outcome} {' '.join(fails)[:300]}", flush=True)
            shutil.rmtree(res.out_dir, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    total = time.perf_counter() - t_start
    print(f"\n{args.procedure} ({args.kind or 'default kind'}), {args.runs} runs, {total:.0f} s:")
    for key, n in counts.most_common():
        print(f"  {n:4d}  {key}")
    if args.json is not None:
        args.json.write_text(json.dumps({"procedure": args.procedure, "kind": args.kind, "counts": dict(counts),
                                         "runs": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
