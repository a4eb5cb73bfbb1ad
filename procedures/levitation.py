"""Levitation (S1 of docs/physics.md): lift from the pads to 5 mm on a cosine ramp, hover, land.

Limits: settled within the ramp time (the tray tracks the reference to within ``settle_band_um`` by the
end of the 1.5 s ramp), overshoot under 50 um, and the safe end of every procedure. With a load on the
tray (``[load]``) the hover state and the lift current are those of the static equilibrium of the
configuration (:mod:`procedures.equilibrium`; with the pose loops of a pose kind, the pose they hold):

* ``hover_gap_mm``: the predicted mean true gap of the active magnets +-0.05 mm (the sensor biases, a few
  um, are in the prediction; the band is the old one around 5 mm);
* ``peak_current_a``: lift-off from the landed gap needs, on each magnet, the force it carries at hover at
  the landed gap: i = gap_landed sqrt(f_k / K) (5.2 A for the bare tray's inner magnets); allowed 16 %
  more for the ramp's acceleration and the PD's lag (6.0 A for the bare tray, the paper's figure).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import openhtf as htf
from openhtf.util import units

from bench.config import BenchConfig
from procedures import analysis, equilibrium
from procedures.common import ProcedureError, check_schedule, make_land_phase
from procedures.plug import BenchPlug

NAME = "levitation"
OVERSHOOT_LIMIT_UM = 50.0
PEAK_CURRENT_MARGIN = 0.16
HOVER_GAP_BAND_MM = 0.05


def hover_prediction(cfg: BenchConfig) -> tuple[float, float]:
    """(mean true gap of the active magnets at hover [m], predicted lift-off current [A])."""
    from bench.params import plant_params

    try:
        case = equilibrium.case_from_config(cfg)
    except equilibrium.EquilibriumError as exc:
        raise ProcedureError(str(exc)) from exc
    eq = equilibrium.solve(case, pose_control=True)
    _, cmd, gap = equilibrium.commands(case, eq.pose, eq.virtual)
    force = case.k_mag * (cmd / np.maximum(gap, case.min_force_gap_m)) ** 2
    lift = float(np.max(plant_params(cfg).gap_landed_m * np.sqrt(force / case.k_mag)))
    return float(np.mean(gap)), lift


def duration_s(cfg: BenchConfig) -> float:
    lev = cfg.levitation
    return lev.lift_s + 2 * cfg.controller.lift_duration_s + lev.hold_s + 1.5


def phases(cfg: BenchConfig) -> list[Any]:
    lev, ramp = cfg.levitation, cfg.controller.lift_duration_s
    check_schedule(NAME, [("levitation.lift_s", lev.lift_s), ("end of hold", lev.lift_s + ramp + lev.hold_s)])
    gap_pred, lift_a = hover_prediction(cfg)
    peak_limit = round(lift_a * (1 + PEAK_CURRENT_MARGIN), 3)
    gap_mm = gap_pred * 1e3

    @htf.measures(
        htf.Measurement("settle_time_s").with_units(units.SECOND).in_range(maximum=ramp)
        .doc(f"from the lift command until |z - z_final| stays within {lev.settle_band_um} um"),
        htf.Measurement("overshoot_um").with_units(units.Unit("µm")).in_range(maximum=OVERSHOOT_LIMIT_UM),
        htf.Measurement("peak_current_a").with_units(units.AMPERE).in_range(maximum=peak_limit)
        .doc(f"predicted lift-off current {lift_a:.3f} A (the hover forces at the landed gap) + 16 percent"),
        htf.Measurement("hover_gap_mm").with_units(units.MILLIMETRE)
        .in_range(round(gap_mm - HOVER_GAP_BAND_MM, 4), round(gap_mm + HOVER_GAP_BAND_MM, 4))
        .doc(f"mean true gap of the active magnets over the last half second of hover; predicted {gap_mm:.4f} mm"),
        htf.Measurement("hover_heave_rms_um").with_units(units.Unit("µm")).in_range(maximum=5.0)
        .doc("heave noise while hovering (2 um sensor noise through the PD)"),
    )
    @htf.plug(bench=BenchPlug)
    def lift_and_hover(test: Any, bench: BenchPlug) -> None:
        bench.run_until(lev.lift_s)
        bench.mark("lift")
        bench.levitate()
        t_end = lev.lift_s + ramp + lev.hold_s
        bench.run_until(t_end)
        tr = bench.trace
        hover = analysis.window(tr, t_end - 0.5, t_end)
        z_final = float(np.mean(tr.z[hover]))
        lifted = tr.t >= lev.lift_s
        test.measurements.settle_time_s = analysis.settle_time(tr.t, tr.z, z_final, lev.settle_band_um * 1e-6,
                                                               lev.lift_s)
        test.measurements.overshoot_um = analysis.overshoot(tr.z[lifted], z_final, +1.0) * 1e6
        test.measurements.peak_current_a = float(np.nanmax(tr.current[lifted]))
        active_gaps = np.where(tr.active[hover], tr.gap[hover], np.nan)
        test.measurements.hover_gap_mm = float(np.nanmean(active_gaps)) * 1e3
        test.measurements.hover_heave_rms_um = float(np.std(tr.z[hover])) * 1e6

    return [lift_and_hover, make_land_phase(cfg)]
