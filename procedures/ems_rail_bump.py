"""EMS rail bump (Seo Fig. 4.3): the rail protrudes 0.5 mm toward the magnet between 0.20 s and 0.24 s.

Limits: the peak gap deviation stays under twice the bump (the rail step itself plus the magnet's
response), the magnet settles after the bump within twice the linear closed loop's settling time, and
returns to z0.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import openhtf as htf

from bench.config import BenchConfig
from bench.ems_bench import check_ems_config, rail_bump_scenario
from procedures.ems_common import BUMP_FIELDS, bump_measurements, fill, metrics
from procedures.ems_plug import EmsBenchPlug

NAME = "ems-rail-bump"


def duration_s(cfg: BenchConfig) -> float:
    return rail_bump_scenario(cfg).duration_s


def make_phase(cfg: BenchConfig, designs: tuple[str, ...]) -> Any:
    ms = [m for d in designs for m in bump_measurements(cfg, f"{d.replace('-', '_')}_bump", d)]  # type: ignore[arg-type]
    e = cfg.ems

    @htf.measures(*ms)
    @htf.plug(bench=EmsBenchPlug)
    def rail_bump(test: Any, bench: EmsBenchPlug) -> None:
        for d in designs:
            tr = bench.simulate(d, rail_bump_scenario(cfg), "bump")  # type: ignore[arg-type]
            peak = metrics(cfg, tr, e.bump_start_s)
            settle = metrics(cfg, tr, e.bump_end_s)
            fill(test, f"{d.replace('-', '_')}_bump", replace(settle, peak_deviation_mm=peak.peak_deviation_mm),
                 BUMP_FIELDS)

    return rail_bump


def phases(cfg: BenchConfig) -> list[Any]:
    check_ems_config(cfg)
    return [make_phase(cfg, (cfg.ems.design,))]
