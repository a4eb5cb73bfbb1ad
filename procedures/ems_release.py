"""EMS release (Seo Fig. 4.1, one point of it): the magnet released at rest at z0 + ``ems.release_offset_mm``
(with the flux that held it there) with the configured design and supply, and the region of attraction of
that design and supply measured the way ``ems-compare`` measures it.

Made for campaigns over initial gap x design x supply (``campaigns/ems-release.toml``): the run records
whether this release is captured (:func:`procedures.ems_common.roa_captured`, the region-of-attraction
criterion, after ``ems.roa_run_s``) and the boundaries of the contiguous captured interval
(:func:`procedures.ems_compare.roa_boundary`: a walk from +-0.2 mm in ``ems.roa_step_mm`` steps and a
bisection to 0.1 mm; the outermost captured offset on each side), so the campaign's ``[expect]`` can say
"captured inside the interval, not captured outside it" from the run's own measurements. A release that
disagrees shows a region that is not one interval (a hole, or an island beyond the boundary the walk found).

Limits: ``roa_lo_mm`` <= -0.2 and ``roa_hi_mm`` >= 0.2 (the small offsets are captured), and with a limited
supply ``roa_hi_mm`` at or before the largest gap the supply can hold (as ``ems-compare``); ``captured``
is recorded, not limited: whether it is right is the campaign's expectation.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import openhtf as htf
from openhtf.util import units

from bench.config import BenchConfig
from bench.ems_bench import check_ems_config, ems_plant_params, initial_gap_scenario
from procedures.common import ProcedureError
from procedures.ems_common import holdable, roa_captured
from procedures.ems_compare import SMALL_OFFSET_MM, physical_range_mm, roa_boundary
from procedures.ems_plug import EmsBenchPlug

NAME = "ems-release"


def duration_s(cfg: BenchConfig) -> float:
    """Bench time: the release, then about the walk over the configured range plus two bisections."""
    e = cfg.ems
    walk = (e.roa_max_mm - e.roa_min_mm) / e.roa_step_mm + 2 + 2 * np.ceil(np.log2(max(e.roa_step_mm / 0.1, 1.0)))
    return float(e.roa_run_s * (1 + walk))


def phases(cfg: BenchConfig) -> list[Any]:
    check_ems_config(cfg)
    e = cfg.ems
    stop_lo, stop_hi = physical_range_mm(cfg)
    if not stop_lo <= e.release_offset_mm <= stop_hi:
        raise ProcedureError(f"ems.release_offset_mm = {e.release_offset_mm:g} mm: expected an offset the magnet can "
                             f"rest at, between the rail contact {stop_lo:.3g} mm and the lower stop {stop_hi:.3g} mm")
    plant = ems_plant_params(cfg)
    hold_mm = (plant.max_hold_gap_m() - plant.gap_nom_m) * 1e3
    supply = "unlimited" if plant.supply_v is None else f"{plant.supply_v:g} V"
    z_init = plant.gap_nom_m + e.release_offset_mm * 1e-3
    criterion = (f"after ems.roa_run_s = {e.roa_run_s:g} s within 0.5 mm of z0, still (spread < 0.1 mm over the last "
                 "0.1 s) and on neither stop")

    def captured_at(bench: EmsBenchPlug, off_mm: float, label: str) -> bool:
        tr = bench.simulate_mil(e.design, initial_gap_scenario(cfg, off_mm * 1e-3, e.roa_run_s),
                                label=label)
        return roa_captured(cfg, tr)

    @htf.measures(
        htf.Measurement("captured").doc(f"{e.design}, supply {supply}, released at {e.release_offset_mm:+g} mm: "
                                        f"{criterion}; recorded (the campaign judges it against the region)"),
        htf.Measurement("holdable").doc(f"the supply can hold the magnet at {z_init * 1e3:.2f} mm "
                                        f"(max holdable gap {plant.max_hold_gap_m() * 1e3:.2f} mm)"),
    )
    @htf.plug(bench=EmsBenchPlug)
    def release(test: Any, bench: EmsBenchPlug) -> None:
        test.measurements.captured = captured_at(bench, e.release_offset_mm, f"release {e.release_offset_mm:+g} mm")
        test.measurements.holdable = bool(holdable(cfg, min(z_init, plant.rest_depth_m)))

    hi = htf.Measurement("roa_hi_mm").with_units(units.MILLIMETRE)
    hi = hi.in_range(SMALL_OFFSET_MM, round(hold_mm, 4) if np.isfinite(hold_mm) else None)

    @htf.measures(
        htf.Measurement("roa_lo_mm").with_units(units.MILLIMETRE).in_range(maximum=-SMALL_OFFSET_MM)
        .doc(f"most negative captured offset of the contiguous interval from -{SMALL_OFFSET_MM} mm (ems-compare's "
             f"walk and bisection to 0.1 mm); {criterion}"),
        hi.doc("most positive captured offset of the contiguous interval"
               + (f"; the supply cannot hold beyond +{hold_mm:.2f} mm" if np.isfinite(hold_mm) else "")),
        htf.Measurement("roa_lo_at_stop").doc("every offset down to the rail contact is captured"),
        htf.Measurement("roa_hi_at_stop").doc("every offset up to the lower stop is captured"),
    )
    @htf.plug(bench=EmsBenchPlug)
    def region_of_attraction(test: Any, bench: EmsBenchPlug) -> None:
        for side, sign, edge, stop in (("lo", -1.0, max(e.roa_min_mm, stop_lo), stop_lo),
                                       ("hi", 1.0, min(e.roa_max_mm, stop_hi), stop_hi)):
            bound, at_stop, _ = roa_boundary(lambda x: captured_at(bench, x, f"region of attraction {x:+.2f} mm"),
                                             sign, sign * SMALL_OFFSET_MM, edge, stop, e.roa_step_mm)
            setattr(test.measurements, f"roa_{side}_mm", round(bound, 4))
            setattr(test.measurements, f"roa_{side}_at_stop", at_stop)

    return [release, region_of_attraction]
