"""EMS mass step (Seo Fig. 4.2): the mass goes from 4.39 kg to 6.43 kg at ``ems.mass_step_s``; the
controller is not told. The non-integral designs must keep the predicted offset e = kA g (rho - 1) / kP,
the integral ones must remove it. Run again with a 42 V supply: holding 6.43 kg at z0 needs 42.4 V, so the
outcome there is compared with what the supply allows.
"""

from __future__ import annotations

from typing import Any

import openhtf as htf

from bench.config import BenchConfig
from bench.ems_bench import check_ems_config, mass_step_scenario, with_supply
from procedures.ems_common import MASS_FIELDS, fill, mass_measurements, metrics
from procedures.ems_plug import EmsBenchPlug

NAME = "ems-mass-step"
PAPER_SUPPLY_V = 42.0


def mass_runs(cfg: BenchConfig) -> list[tuple[str, BenchConfig]]:
    return [("mass", cfg), ("mass_42v", with_supply(cfg, True, PAPER_SUPPLY_V))]


def duration_s(cfg: BenchConfig) -> float:
    return 2 * mass_step_scenario(cfg).duration_s


def make_phase(cfg: BenchConfig, designs: tuple[str, ...]) -> Any:
    runs = mass_runs(cfg)
    ms = [m for d in designs for tag, c in runs
          for m in mass_measurements(c, f"{d.replace('-', '_')}_{tag}", d)]  # type: ignore[arg-type]

    @htf.measures(*ms)
    @htf.plug(bench=EmsBenchPlug)
    def mass_step(test: Any, bench: EmsBenchPlug) -> None:
        for d in designs:
            for tag, c in runs:
                tr = bench.simulate(d, mass_step_scenario(c), tag, cfg=c)  # type: ignore[arg-type]
                fill(test, f"{d.replace('-', '_')}_{tag}", metrics(c, tr, c.ems.mass_step_s), MASS_FIELDS)

    return mass_step


def phases(cfg: BenchConfig) -> list[Any]:
    check_ems_config(cfg)
    return [make_phase(cfg, (cfg.ems.design,))]
