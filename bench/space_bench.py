"""Benchmark: what a run writes against what the free-space check expected, and what the provisional
record costs.

    python -m bench.space_bench [--procedure NAME ...] [--level mil|sil ...] [--out DIR]

For each procedure and level: one run (figures on, as `maglev-bench run` does by default), then per artefact
the estimate (:func:`bench.records.estimate_run_bytes`) beside the size on the disk at the end
(``frames.bin`` is merged into the CAN log and the journals into trace.parquet, then removed, when the bench
stops: their estimates are part of the peak, not of the end), the whole directory, and the wall time of each
provisional ``record.json`` write (at start-up, at each phase start and end, every 2 s between; temporary
file, fsync, rename, fsync of the directory).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

from bench.config import load_config
from bench.records import estimate_run_bytes
from bench.runner import run_procedure
from procedures import get_procedure


def _size(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size if path.exists() else 0


def measure(procedure: str, level: str, root: Path) -> None:
    proc = get_procedure(procedure)
    cfg = load_config(overrides=[f"level={level}"], base=dict(proc.defaults))
    est = estimate_run_bytes(level=cfg.level, rig=cfg.rig, rate_hz=cfg.control.rate_hz,
                             duration_s=proc.duration_s(cfg), figures=True,
                             telemetry_record=cfg.telemetry.enabled and cfg.telemetry.record,
                             record_rate_hz=cfg.telemetry.record_rate_hz, can_log=cfg.bus.log)
    res = run_procedure(procedure, root / f"{procedure}-{level}", overrides=[f"level={level}"], progress=False)
    out = res.out_dir
    total = _size(out)
    print(f"\n{procedure} at {level}: {res.outcome}, {est.periods} periods estimated; run directory "
          f"{total / 1e6:.2f} MB at the end, estimate {est.total / 1e6:.2f} MB ({est.total / total:.2f}x)")
    print(f"  {'artefact':<24} {'estimate MB':>12} {'actual MB':>10}")
    small = total
    for name, size in sorted(est.artefacts.items(), key=lambda kv: -kv[1]):
        actual = _size(out / name) if name not in ("small files + reserve",) else None
        if actual is not None:
            small -= actual
        merged = name in ("frames.bin", "plant.bin", "controller.bin") or name.startswith("can.log (")
        shown = "(merged)" if merged and not actual else ("" if actual is None else f"{actual / 1e6:.3f}")
        print(f"  {name:<24} {size / 1e6:>12.3f} {shown:>10}")
    print(f"  {'the other files':<24} {'':>12} {small / 1e6:>10.3f}")
    writes = [s for _, s in res.provisional_writes]
    if writes:
        print(f"  provisional record.json: {len(writes)} writes, median {statistics.median(writes) * 1e3:.2f} ms, "
              f"max {max(writes) * 1e3:.2f} ms; per moment: "
              + ", ".join(f"{what} {s * 1e3:.1f}" for what, s in res.provisional_writes[:12]) + " ms")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.space_bench", description=__doc__.split("\n")[0])
    ap.add_argument("--procedure", action="append", help="default: levitation, travel, eccentric-load")
    ap.add_argument("--level", action="append", choices=["mil", "sil"], help="default: both")
    ap.add_argument("--out", type=Path, help="where the runs go (default: a temporary directory)")
    args = ap.parse_args(argv)
    sys.argv = sys.argv[:1]      # (OpenHTF parses sys.argv when imported)
    root = args.out or Path(tempfile.mkdtemp(prefix="space-bench-"))
    for level in args.level or ["mil", "sil"]:
        for procedure in args.procedure or ["levitation", "travel", "eccentric-load"]:
            measure(procedure, level, root)
    print(f"\nruns in {root}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
