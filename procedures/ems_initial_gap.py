"""EMS initial gap (Seo Fig. 4.1): the magnet released at z0 + 0.2 mm, +6 mm and -6 mm (at rest, with the
flux that held it there), with the configured supply, and the +-6 mm runs again with a 42 V supply.

Limits from the physics (``procedures.ems_common``): the small offset settles as the designed linear closed
loop predicts; whether a large offset can be captured at all is decided by the supply (R i_eq(z) <= V_s),
and the outcome is recorded against that, not against the paper's claim.
"""

from __future__ import annotations

from typing import Any

import openhtf as htf

from bench.config import BenchConfig
from bench.ems_bench import check_ems_config, initial_gap_scenario, with_supply
from procedures.ems_common import OFFSET_FIELDS, fill, metrics, offset_measurements, offset_tag
from procedures.ems_plug import EmsBenchPlug

NAME = "ems-initial-gap"
OFFSETS_M = (0.2e-3, 6e-3, -6e-3)
LIMITED_OFFSETS_M = (6e-3, -6e-3)
PAPER_SUPPLY_V = 42.0


def offset_runs(cfg: BenchConfig) -> list[tuple[str, float, BenchConfig]]:
    """(tag, offset, config) of every run: the configured supply, then the 42 V supply for +-6 mm."""
    cfg42 = with_supply(cfg, True, PAPER_SUPPLY_V)
    return [(offset_tag(o), o, cfg) for o in OFFSETS_M] + [(offset_tag(o) + "_42v", o, cfg42)
                                                          for o in LIMITED_OFFSETS_M]


def duration_s(cfg: BenchConfig) -> float:
    return cfg.ems.run_s * len(offset_runs(cfg))


def make_phase(cfg: BenchConfig, designs: tuple[str, ...]) -> Any:
    runs = offset_runs(cfg)
    ms = [m for d in designs for tag, o, c in runs
          for m in offset_measurements(c, f"{d.replace('-', '_')}_{tag}", d, o)]  # type: ignore[arg-type]

    @htf.measures(*ms)
    @htf.plug(bench=EmsBenchPlug)
    def initial_gap(test: Any, bench: EmsBenchPlug) -> None:
        for d in designs:
            for tag, o, c in runs:
                tr = bench.simulate(d, initial_gap_scenario(c, o), tag, cfg=c)  # type: ignore[arg-type]
                fill(test, f"{d.replace('-', '_')}_{tag}", metrics(c, tr, 0.0, o), OFFSET_FIELDS)

    return initial_gap


def phases(cfg: BenchConfig) -> list[Any]:
    check_ems_config(cfg)
    return [make_phase(cfg, (cfg.ems.design,))]
