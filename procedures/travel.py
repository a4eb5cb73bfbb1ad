"""Travel (SPEC S2, paper Fig. 2, 4 and 9): a minimum-jerk move with actuator switchings, with or without a
load on the tray, with pose control off (the paper's travel) or on (``travel.pose_control``).

The limits judge what the move and the switchings add, apart from what a load does statically:

* the pose before the move (mean over 0.2 s) is the load's static tilt: ``load_*`` are judged against the
  static equilibrium of this configuration (:mod:`procedures.equilibrium`; pose control on: the level pose
  the loops hold, or, where this controller cannot level the load, the tilt its clamped loops leave, and
  ``levels_load`` FAILs with the reason), with the bands of eccentric-load;
* during the move and the settle after it, the deviation of the pose from the pose before the move, less
  the change of the load's static tilt with x_cg (the load's part of the static pose: the equilibrium with
  the load minus the one without, solved for every active set the run passes through, interpolated in
  x_cg; zero with pose control on, where the loops hold the pose level): ``peak_pitch_mrad`` <= 0.1,
  ``peak_roll_mrad`` <= 0.1, ``peak_heave_um`` <= 20. Controller (b)'s allocation keeps sum f = m g and
  zero pitch moment for every x_cg, so only the sensor biases stepping at a handover (up to 20 um per
  sensor, a few um on the pose) and the residual share of a magnet at the switching threshold (under 1 N)
  move the tray; controller (a)'s uniform bias pitches it by more than an order of magnitude (the paper's
  Fig. 2), which is not the load's part, so it is not taken off;
* ``switch_force_step_n``: the largest |f(t+10 ms) - f(t-1 ms)| of a switching magnet, less the load's
  static share of that magnet's force at the switching x_cg (a tilted tray puts PD current on its edge
  magnets): <= 3 N.

Error sources of the subtracted static part: those of eccentric-load's tilt (< 0.1 um, urad), its
interpolation in x_cg (7 points per active set: < 1 % of the change) and the quasi-static assumption (the
move's accelerations are under 0.1 m/s^2 and x_cg is driven, not a degree of freedom of the levitation).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import openhtf as htf
from openhtf.util import units

from bench.config import BenchConfig
from bench.params import plant_params
from bench.trace import Trace
from controller.tray_controller import POSE_KINDS
from plantsim.tray import min_jerk
from procedures import analysis, equilibrium
from procedures.common import ProcedureError, check_schedule, make_land_phase, times_near
from procedures.plug import BenchPlug

NAME = "travel"
SUMMARY = "S2: 0.5 m minimum-jerk move (3.09 s + 6.43 s), two actuator switchings"
DEFAULTS: dict[str, Any] = {}
KEYS = ("travel.distance_m", "travel.start_s", "travel.duration_s", "travel.lift_s", "travel.settle_after_s",
        "travel.pose_control", "controller.kind", "load.mass_kg", "load.x_m", "load.y_m")
PEAK_PITCH_LIMIT_MRAD = 0.1
PEAK_ROLL_LIMIT_MRAD = 0.1
PEAK_HEAVE_LIMIT_UM = 20.0
SWITCH_FORCE_STEP_LIMIT_N = 3.0
SWITCH_TIME_TOLERANCE_S = 0.05
BEFORE_S = 0.2
POSE_SETTLE_S = 15.0          # pose control on: the loops converge (1 s time constants) before the move
GRID_POINTS = 7


def duration_s(cfg: BenchConfig) -> float:
    tv = cfg.travel
    return tv.start_s + tv.duration_s + tv.settle_after_s + cfg.controller.lift_duration_s + 1.5


def expected_switch_times(cfg: BenchConfig) -> list[float]:
    """Handover times [s] along the planned trajectory: when the plate edges pass the left magnets.

    The front edge reaches a magnet as the back edge leaves another one L behind (magnets every L/4), so
    each handover appears twice in the edge crossings; it is listed once.
    """
    tv, plant = cfg.travel, plant_params(cfg)
    t = np.linspace(tv.start_s, tv.start_s + tv.duration_s, 20001)
    x = np.array([min_jerk(ti, tv.start_s, tv.duration_s, 0.0, tv.distance_m) for ti in t])
    left_x = np.asarray(plant.magnet_x_m[: len(plant.magnet_x_m) // 2])
    if not tv.distance_m:
        return []
    return sorted({round(x, 4) for x in analysis.expected_switch_times(t, x, left_x, plant.length_m)})


def _load(cfg: BenchConfig) -> tuple[float, float, float]:
    return cfg.load.mass_kg, cfg.load.x_m, cfg.load.y_m


def load_part(cfg: BenchConfig, x_cg: np.ndarray, active: np.ndarray,
              magnets: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The load's part of the static state (pose control off) at each sample: (pose (n, 3) [m, rad], forces
    (n, len(magnets)) [N] of the given magnets), the equilibrium with the load minus the one without, for
    the sample's active set, interpolated in x_cg over GRID_POINTS solves per set (zeros without a load)."""
    n = x_cg.shape[0]
    magnets = np.zeros(0, dtype=int) if magnets is None else magnets
    pose, force = np.zeros((n, 3)), np.zeros((n, magnets.shape[0]))
    if cfg.load.mass_kg == 0.0 or n == 0:
        return pose, force
    keys = np.packbits(active, axis=1)
    for key in np.unique(keys, axis=0):
        rows = np.flatnonzero(np.all(keys == key, axis=1))
        mask = active[rows[0]]
        lo, hi = float(np.min(x_cg[rows])), float(np.max(x_cg[rows]))
        grid = np.linspace(lo, hi, GRID_POINTS) if hi > lo else np.array([lo])
        p_grid, f_grid = np.zeros((grid.shape[0], 3)), np.zeros((grid.shape[0], magnets.shape[0]))
        for g, x in enumerate(grid):
            parts = []
            for load in (_load(cfg), (0.0, 0.0, 0.0)):
                case = equilibrium.case_from_config(cfg, x_cg_m=float(x), load=load, active=mask)
                eq = equilibrium.solve(case, pose_control=False)
                _, cmd, gap = equilibrium.commands(case, eq.pose, eq.virtual)
                f_all = np.zeros(active.shape[1])
                f_all[case.magnets] = case.k_mag * (cmd / np.maximum(gap, case.min_force_gap_m)) ** 2
                parts.append((eq.pose, f_all[magnets]))
            p_grid[g] = parts[0][0] - parts[1][0]
            f_grid[g] = parts[0][1] - parts[1][1]
        for j in range(3):
            pose[rows, j] = np.interp(x_cg[rows], grid, p_grid[:, j])
        for j in range(magnets.shape[0]):
            force[rows, j] = np.interp(x_cg[rows], grid, f_grid[:, j])
    return pose, force


def switch_load_shares(cfg: BenchConfig, tr: Trace, events: list[analysis.SwitchEvent]) -> list[float]:
    """The load's static share [N] of each switching magnet's force, on the side where it is active."""
    out = []
    view = tr.view()
    for e in events:
        i = int(np.searchsorted(view.t, e.t))
        i = min(i if e.on else max(i - 1, 0), view.length - 1)   # the period where the magnet is active
        _, f = load_part(cfg, view.x_cg[i:i + 1], view.active[i:i + 1], np.array([e.magnet]))
        out.append(abs(float(f[0, 0])))
    return out


def phases(cfg: BenchConfig) -> list[Any]:
    tv, ramp = cfg.travel, cfg.controller.lift_duration_s
    pose_on = tv.pose_control
    if pose_on and cfg.controller.kind not in POSE_KINDS:
        raise ProcedureError(f"travel.pose_control = true needs controller.kind in {POSE_KINDS} "
                             f"(got {cfg.controller.kind!r})")
    check_schedule(NAME, [("travel.lift_s", tv.lift_s), ("levitated", tv.lift_s + ramp),
                          ("travel.start_s - 0.2 s", tv.start_s - BEFORE_S)]
                   + ([(f"levitated + {POSE_SETTLE_S:g} s (pose loops converged)",
                        tv.lift_s + ramp + POSE_SETTLE_S), ("travel.start_s", tv.start_s + 1e-9)] if pose_on else []))
    expected = expected_switch_times(cfg)
    try:
        case = equilibrium.case_from_config(cfg)
    except equilibrium.EquilibriumError as exc:
        raise ProcedureError(str(exc)) from exc
    before = equilibrium.solve(case, pose_control=pose_on)
    from procedures.eccentric_load import (
        RESIDUAL_FLOOR_UM,
        RESIDUAL_FLOOR_URAD,
        RESIDUAL_TOLERANCE,
        TILT_FLOOR_UM,
        TILT_FLOOR_URAD,
        TILT_TOLERANCE,
        _pose_band,
    )
    band = (_pose_band(before.pose, RESIDUAL_TOLERANCE, RESIDUAL_FLOOR_UM, RESIDUAL_FLOOR_URAD) if pose_on
            else _pose_band(before.pose, TILT_TOLERANCE, TILT_FLOOR_UM, TILT_FLOOR_URAD))
    what = ("the pose the loops hold" if pose_on and before.levels else
            "the tilt the clamped loops leave" if pose_on else "the static tilt under the PD")
    src = f"predicted ({what}, procedures.equilibrium)"

    def rng(j: int, scale: float) -> tuple[float, float]:
        return (float(f"{(before.pose[j] - band[j]) * scale:.5g}"), float(f"{(before.pose[j] + band[j]) * scale:.5g}"))

    level_ms = [htf.Measurement("levels_load").equals(True).doc(
        "pose control on: this controller levels the load" + ("" if before.levels else f": it cannot, {before.reason}"))
    ] if pose_on else []

    @htf.measures(
        *level_ms,
        htf.Measurement("load_heave_um").with_units(units.Unit("µm")).in_range(*rng(0, 1e6))
        .doc(f"mean heave over 0.2 s before the move; {src}: {before.pose[0] * 1e6:+.3f} um"),
        htf.Measurement("load_roll_mrad").with_units(units.MILLIRADIAN).in_range(*rng(1, 1e3))
        .doc(f"mean roll before the move; predicted {before.pose[1] * 1e3:+.5f} mrad"),
        htf.Measurement("load_pitch_mrad").with_units(units.MILLIRADIAN).in_range(*rng(2, 1e3))
        .doc(f"mean pitch before the move; predicted {before.pose[2] * 1e3:+.5f} mrad"),
    )
    @htf.plug(bench=BenchPlug)
    def lift(test: Any, bench: BenchPlug) -> None:
        if cfg.controller.kind in POSE_KINDS:
            bench.set_pose_control(pose_on)
        bench.run_until(tv.lift_s)
        bench.mark("lift")
        bench.levitate()
        bench.run_until(tv.start_s)
        tr = bench.trace
        w = analysis.window(tr, tv.start_s - BEFORE_S, tv.start_s)
        if pose_on:
            test.measurements.levels_load = bool(before.levels)
        test.measurements.load_heave_um = float(np.mean(tr.z[w])) * 1e6
        test.measurements.load_roll_mrad = float(np.mean(tr.roll[w])) * 1e3
        test.measurements.load_pitch_mrad = float(np.mean(tr.pitch[w])) * 1e3

    move_doc = "the move's and switchings' part: |pose - pose before the move - change of the load's static part|"

    @htf.measures(
        htf.Measurement("peak_pitch_mrad").with_units(units.MILLIRADIAN).in_range(maximum=PEAK_PITCH_LIMIT_MRAD)
        .doc(move_doc + ", pitch"),
        htf.Measurement("peak_roll_mrad").with_units(units.MILLIRADIAN).in_range(maximum=PEAK_ROLL_LIMIT_MRAD)
        .doc(move_doc + ", roll"),
        htf.Measurement("peak_heave_um").with_units(units.Unit("µm")).in_range(maximum=PEAK_HEAVE_LIMIT_UM)
        .doc(move_doc + ", heave, during the move and the settle after it"),
        htf.Measurement("load_part_change_mrad").with_units(units.MILLIRADIAN)
        .doc("recorded: the largest change of the load's static pitch and roll over the move (taken off above)"),
        htf.Measurement("switch_force_step_n").with_units(units.NEWTON)
        .in_range(maximum=SWITCH_FORCE_STEP_LIMIT_N)
        .doc("largest |f(t+10 ms) - f(t-1 ms)| of a magnet switching on or off, less the load's static share of "
             "its force there"),
        htf.Measurement("switch_times_s").with_units(units.SECOND)
        .with_validator(times_near(expected, SWITCH_TIME_TOLERANCE_S))
        .doc("mid-time of each left-side handover (one magnet off, the next on)"),
        htf.Measurement("switch_count").in_range(len(expected) * 4, len(expected) * 4)
        .doc("on/off changes over both sides: 4 per handover"),
        htf.Measurement("final_x_m").with_units(units.METRE).in_range(tv.distance_m - 1e-3, tv.distance_m + 1e-3),
    )
    @htf.plug(bench=BenchPlug)
    def travel(test: Any, bench: BenchPlug) -> None:
        t0, t1 = tv.start_s, tv.start_s + tv.duration_s + tv.settle_after_s
        bench.move(tv.distance_m, tv.duration_s, start_s=t0)
        bench.run_until(t1)
        tr = bench.trace
        w0 = analysis.window(tr, t0 - BEFORE_S, t0)
        during = analysis.window(tr, t0, t1)
        pose_before = np.array([float(np.mean(s[w0])) for s in (tr.z, tr.roll, tr.pitch)])
        pose = np.column_stack([tr.z[during], tr.roll[during], tr.pitch[during]])
        x, act = tr.x_cg[during], tr.active[during]
        if pose_on:
            part = np.zeros_like(pose)
        else:
            part, _ = load_part(cfg, x, act)
            part0, _ = load_part(cfg, tr.x_cg[w0][-1:], tr.active[w0][-1:])
            part = part - part0
        dev = pose - pose_before - part
        events = analysis.switch_events(tr, t0, t1)
        test.measurements.peak_heave_um = analysis.peak_abs(dev[:, 0]) * 1e6
        test.measurements.peak_roll_mrad = analysis.peak_abs(dev[:, 1]) * 1e3
        test.measurements.peak_pitch_mrad = analysis.peak_abs(dev[:, 2]) * 1e3
        test.measurements.load_part_change_mrad = float(np.max(np.abs(part[:, 1:]))) * 1e3 if part.size else 0.0
        steps = analysis.switch_force_steps(tr, events)
        shares = [0.0] * len(events) if pose_on else switch_load_shares(cfg, tr, events)
        test.measurements.switch_force_step_n = max((s - f for s, f in zip(steps, shares, strict=True)),
                                                    default=0.0)
        test.measurements.switch_times_s = [round(x, 4) for x in analysis.switching_times(events)]
        test.measurements.switch_count = len(events)
        test.measurements.final_x_m = float(tr.x_cg[-1])

    return [lift, travel, make_land_phase(cfg)]
