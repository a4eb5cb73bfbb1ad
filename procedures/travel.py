"""Travel (S2 of docs/physics.md, paper Fig. 2, 4 and 9): a minimum-jerk move with actuator switchings, with or
without a load on the tray, with pose control off (the paper's travel) or on (``travel.pose_control``).

What the verdict judges, and why (issue 13). A tray that carries an eccentric load without pose loops
hovers tilted, and along a move its static pose changes with the active set and *jumps* at each handover:
the incoming magnet starts with the PD's current for the gap error the tilt leaves under it (a 30 kg load
at (0.45, 0.45) m: 218 N within 10 ms, the pitch 7.7 -> 1.9 mrad), the outgoing one loses the share the
tilt gave it. That jolt is real physics, but it is the PD's stiffness acting on the load's tilt, the same
with any allocation: controllers (a) and (b) differ only in the allocation, and the paper's claim (Fig. 2,
9) is the allocation's. So the run's pose is taken apart with the reduced model of the run
(:mod:`procedures.tray_model`: the plant's physics closed by this controller's static laws, PD and delays,
noise-free, driven by the run's own x_cg and active set), run three times: A with the load and the seeded
sensor biases, C without the load, B with neither:

* ``peak_pitch_mrad``, ``peak_roll_mrad`` <= 0.1 and ``peak_heave_um`` <= 20 (the move's part): the
  deviation of the measured pose from the pose before the move (mean over 0.2 s) less the model's load
  and sensor part (A - B, each relative to its own pose before the move), i.e. what the move and the
  allocation do to an ideal tray (B) plus whatever the run does that the model does not (run - A: noise,
  the error sources of the model). Controller (b) keeps it at a few um and hundredths of a mrad for any
  load; (a)'s uniform bias pitches an ideal tray by more than an order of magnitude (Fig. 2);
* ``switch_force_step_n`` <= 3 N + 5 % of the load's part of the step the model plans: the largest step
  of a switching magnet's g = its measured force less the model's load and sensor part of it
  (f_A - f_B): the jump between the lines g follows before (t-11 ms to t-1 ms) and after (t+10 ms to
  t+20 ms) the switching, at the switching (:func:`force_steps`), so that a fast move's intended ramp of
  the shares is not taken for a step. The load's part of a handover step is tens of N (the incoming
  magnet's PD current for the gap error the tilt leaves under it: 84 N for 25 kg at (0.14, -0.09) m,
  180 N for 27 kg at (0.28, -0.18) m), and the tray follows it with a ~3 N/ms decay inside the
  after-line's window, where the run's force differs from the model's by ~1 N per sample (the gap noise
  the model leaves out, through the PD): per step 1.5 .. 3.2 % of the load's part in the heavy runs
  measured (before the tolerance, 3 of 8 random heavy runs of (b) failed at 3.05 .. 3.28 N); (a)'s own
  steps are 60 .. 100 N;
* ``load_motion_*`` (the load's part, A - C): the largest change of the pose the load
  alone causes during the move, from the model. Recorded with pose control off (the PD's tilt, the same
  for any allocation; pose control levels it); with pose control on it is judged with the move's limits
  (the loops hold the loaded tray level through the handovers: the issue's "the load's tilt is gone");
* ``model_residual_*``: the largest |run - A| (recorded; it is what the limits above see of the model's
  error sources, see :mod:`procedures.tray_model`; at mil a few um and urad);
* ``model_min_gap_mm``: the smallest gap of model A (recorded: a load the PD cannot carry through the
  handovers brings the tray to the magnets; the run's own ``min_gap_mm`` of the landing phase judges it);
* before the move, ``load_*``: the static tilt against the static equilibrium of this configuration
  (:mod:`procedures.equilibrium`; pose control on: the pose the loops hold, or, where this controller cannot
  level the load, the tilt its clamped loops leave, and ``levels_load`` FAILs with the reason), with the
  bands of eccentric-load.

Loads the move cannot carry (exit 2, before the run): the load keys' ranges (30 kg anywhere on the tray)
are wider than what the PD's stiffness carries without pose loops. The same reduced model over the
*planned* move (and the static equilibrium of the hover the lift ends in, which every kind reaches with
(b)'s bias before any loop has levelled it) must keep the tray's pose (heave, roll, pitch) within 0.9 of
the instability trip's envelope (``bench.params.trip_envelope``: what loads up to
``controller.trip_load_kg`` explain; a heavier load than the trip was computed for would trip the run
during the lift), the gaps 0.5 mm above the trip's floor ``controller.trip_min_gap_m`` and the safety
limit (a 30 kg load at (0.45, 0.45) m brings the tray to 0.63 mm along a 1.5 m move) and the currents
within ``tray.current_max_a``. That is physics of the configuration, not
of a controller: pose control off, the check is (b)'s, so that (a) with an accepted load FAILs on its own.

At ``hil`` the sensor biases are unknown: the model runs without them and their part (a handover changes
the active set's mean bias: up to ~20 um of heave) counts as the move's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import openhtf as htf
from openhtf.util import units

from bench.config import BenchConfig
from bench.params import controller_params, plant_params, sensor_params, trip_envelope
from bench.trace import Trace
from controller.active_set import initial_active, update_active
from controller.tray_controller import POSE_KINDS
from plantsim.sensors import SensorBank
from plantsim.tray import min_jerk
from procedures import analysis, equilibrium, tray_model
from procedures.common import MIN_SAFE_GAP_MM, ProcedureError, check_schedule, make_land_phase, times_near
from procedures.plug import BenchPlug

NAME = "travel"
PEAK_PITCH_LIMIT_MRAD = 0.1
PEAK_ROLL_LIMIT_MRAD = 0.1
PEAK_HEAVE_LIMIT_UM = 20.0
SWITCH_FORCE_STEP_LIMIT_N = 3.0
SWITCH_TIME_TOLERANCE_S = 0.05
BEFORE_S = 0.2
POSE_SETTLE_S = 15.0          # pose control on: the loops converge (1 s time constants) before the move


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


MIN_JERK_PEAK_SPEED = 15.0 / 8.0              # peak speed of a min-jerk move, per |distance| / duration
MIN_JERK_PEAK_ACCEL = 10.0 / math.sqrt(3.0)    # peak acceleration, per |distance| / duration^2


def travel_span_m(cfg: BenchConfig) -> tuple[float, float]:
    """(lo, hi) [m]: the x_cg where every position within L/2 of the tray centre has a magnet, so the triangular
    shares of the magnets under the tray sum to 2 per side with zero moment (paper eq. 5): from the first
    magnet less one pitch plus L/2 to the last plus one pitch less L/2 (-0.125 .. 1.625 m on the 10-magnet
    track). Beyond it the allocation misses a magnet's share (the PD carries it: the tray sinks and tilts),
    and a little further the sensors under the tray run out (fewer than 3 per side beyond -0.374 / 2.124 m:
    the controller's "only N valid gap sensors" fault). The edge rule's margin and hysteresis do not move
    it: at either end of the span the magnet that would be missing sits exactly at the plate edge, where
    its share is 0 and the edge rule has already switched the last real one beyond it off."""
    plant = plant_params(cfg)
    xs = np.unique(np.asarray(plant.magnet_x_m))
    pitch = float(np.min(np.diff(xs))) if xs.shape[0] > 1 else plant.length_m
    half = plant.length_m / 2
    return float(xs[0] - pitch + half), float(xs[-1] + pitch - half)


def check_move(cfg: BenchConfig) -> None:
    """ProcedureError (exit 2) for a move the track or the travel drive cannot do, naming the value and the
    allowed range: the end x_cg (from x_cg = 0) outside :func:`travel_span_m`, or the min-jerk profile's peak
    speed or acceleration beyond ``travel.max_speed_m_s`` / ``travel.max_accel_m_s2``."""
    tv = cfg.travel
    lo, hi = travel_span_m(cfg)
    if not lo - 1e-12 <= tv.distance_m <= hi + 1e-12:
        raise ProcedureError(f"travel.distance_m = {tv.distance_m:g} m: the move from x_cg = 0 must end within the "
                             f"track span {lo:g} .. {hi:g} m (where every position under the tray has a magnet)")
    speed = MIN_JERK_PEAK_SPEED * abs(tv.distance_m) / tv.duration_s
    if speed > tv.max_speed_m_s:
        raise ProcedureError(f"travel.distance_m = {tv.distance_m:g} m in travel.duration_s = {tv.duration_s:g} s "
                             f"peaks at {speed:.3g} m/s, beyond the drive's travel.max_speed_m_s = "
                             f"{tv.max_speed_m_s:g} m/s: expected duration_s >= "
                             f"{MIN_JERK_PEAK_SPEED * abs(tv.distance_m) / tv.max_speed_m_s:.3g} s")
    accel = MIN_JERK_PEAK_ACCEL * abs(tv.distance_m) / tv.duration_s**2
    if accel > tv.max_accel_m_s2:
        raise ProcedureError(f"travel.distance_m = {tv.distance_m:g} m in travel.duration_s = {tv.duration_s:g} s "
                             f"peaks at {accel:.3g} m/s^2, beyond the drive's travel.max_accel_m_s2 = "
                             f"{tv.max_accel_m_s2:g} m/s^2: expected duration_s >= "
                             f"{math.sqrt(MIN_JERK_PEAK_ACCEL * abs(tv.distance_m) / tv.max_accel_m_s2):.3g} s")


STEP_MODEL_TOLERANCE = 0.05   # the model's error on the load's part of a switching step (see the module doc)
TRIP_MARGIN = 0.9             # the planned pose must stay within this fraction of the instability trip's envelope
GAP_MARGIN_MM = 0.5           # and the planned smallest gap this far above the trip's floor and the safety limit


@dataclass(frozen=True)
class PlannedMove:
    """What the reduced model predicts for the planned move with this load (see :func:`planned_move`)."""

    max_gap_error_m: float      # largest |measured gap - reference| of an active magnet
    worst_magnet: str
    where: str                  # "at the hover" (the static tilt the lift ends in) or "along the move"
    max_pose: tuple[float, float, float]   # largest |heave| [m], |roll|, |pitch| [rad] from the reference pose
    min_gap_m: float            # smallest true gap of a covered magnet
    peak_current_a: float
    load_step_n: float          # largest load's part (model A - B) of a switching magnet's force step


def hover_plan(cfg: BenchConfig) -> PlannedMove:
    """The hover's static tilt, the static equilibrium of (b) without loops: every kind lifts with (b)'s
    triangular bias before any loop has levelled the load, and (a)'s uniform one only adds its own tilt
    (what the PD's stiffness does with this load is the configuration's, not the controller's)."""
    b_cfg = replace(cfg, controller=replace(cfg.controller, kind="proposed"))
    hover = equilibrium.case_from_config(b_cfg, bias_known=cfg.level != "hil")
    eq = equilibrium.solve(hover, pose_control=False)
    deflection = eq.pose[0] + eq.pose[1] * hover.dy - eq.pose[2] * hover.dx
    e_hover = np.abs(hover.bias_m - deflection)
    i = int(np.argmax(e_hover))
    return PlannedMove(max_gap_error_m=float(e_hover[i]), worst_magnet=equilibrium.magnet_name(int(hover.magnets[i])),
                       where="at the hover", max_pose=_abs_pose(np.asarray(eq.pose)[None, :3]),
                       min_gap_m=float(hover.gap_nom_m - np.max(deflection)),
                       peak_current_a=float(np.max(eq.commands_a)), load_step_n=0.0)


def planned_move(cfg: BenchConfig) -> PlannedMove:
    """:func:`hover_plan`; pose control off, also the reduced model (:mod:`procedures.tray_model`) of (b)
    over the planned move (x_cg on the min-jerk profile at the control rate, the edge rule's active set)
    from that hover, with the configured load and (not at hil) the seeded sensor biases (A), and with
    neither (B). (Pose control on, the loops hold the loaded tray level through the move,
    ``load_motion_*`` judges that, and a handover under a level tray has no load step: the hover is all
    there is to check.)"""
    tv = cfg.travel
    b_cfg = replace(cfg, controller=replace(cfg.controller, kind="proposed"))
    biased = cfg.level != "hil"
    out = hover_plan(cfg)
    if tv.pose_control and cfg.controller.kind in POSE_KINDS:
        return out
    plant, params = plant_params(b_cfg), controller_params(b_cfg, plant_params(b_cfg))
    t = np.arange(tv.start_s - BEFORE_S, tv.start_s + tv.duration_s + tv.settle_after_s + 1e-12, params.dt)
    x = np.array([min_jerk(ti, tv.start_s, tv.duration_s, 0.0, tv.distance_m) for ti in t])
    mx, my = np.asarray(plant.magnet_x_m), np.asarray(plant.magnet_y_m)
    act = np.empty((t.shape[0], mx.shape[0]), dtype=bool)
    act[0] = initial_active(params.edge, mx, float(x[0]))
    for k in range(1, t.shape[0]):
        act[k] = update_active(params.edge, act[k - 1], mx, float(x[k]))
    a = tray_model.simulate(b_cfg, t, x, act, load=_load(cfg), biased=biased)
    b = tray_model.simulate(b_cfg, t, x, act, load=NO_LOAD, biased=False)
    bias = SensorBank(sensor_params(b_cfg)).gap_bias_m if biased else np.zeros(mx.shape[0])
    dx = mx[None, :] - x[:, None]
    gap = plant.gap_nom_m - (a.pose[:, :1] + a.pose[:, 1:2] * my[None, :] - a.pose[:, 2:3] * dx)
    error = np.where(act, np.abs(gap + bias[None, :] - plant.gap_nom_m), 0.0)
    flat = np.unravel_index(int(np.argmax(error)), error.shape)
    move_pose = _abs_pose(a.pose[:, :3])
    limits = _trip_limits(cfg)
    if float(error[flat]) > out.max_gap_error_m or _ratio(move_pose, limits) > _ratio(out.max_pose, limits):
        out = replace(out, max_gap_error_m=float(error[flat]), worst_magnet=equilibrium.magnet_name(int(flat[1])),
                      where="along the move",
                      max_pose=_abs_pose(np.array([out.max_pose, move_pose])))
    changes = np.argwhere(act[1:] != act[:-1])
    events = [analysis.SwitchEvent(int(m), float(t[n + 1]), bool(act[n + 1, m])) for n, m in changes]
    covered = np.abs(dx) < plant.length_m / 2
    return replace(out, min_gap_m=min(out.min_gap_m, float(np.min(np.where(covered, gap, np.inf)))),
                   peak_current_a=max(out.peak_current_a, float(np.max(a.current))),
                   load_step_n=max(force_steps(t, a.force - b.force, events), default=0.0))


def _abs_pose(pose: np.ndarray) -> tuple[float, float, float]:
    peak = np.max(np.abs(pose), axis=0)
    return float(peak[0]), float(peak[1]), float(peak[2])


def _trip_limits(cfg: BenchConfig) -> tuple[float, float, float]:
    """The instability trip's envelope at the nominal gap (heave [m], roll, pitch [rad])."""
    env = trip_envelope(cfg)
    return env.heave_m, env.roll_rad, env.pitch_rad


def _ratio(pose: tuple[float, float, float], limits: tuple[float, float, float]) -> float:
    return max(p / lim for p, lim in zip(pose, limits, strict=True))


def check_load(cfg: BenchConfig, plan: PlannedMove) -> None:
    """ProcedureError (exit 2) for a load the tray cannot carry through this run (see the module doc: the
    load range is narrower than the load keys' where the PD's tilt reaches the instability trip or the
    magnets); ``plan`` from :func:`planned_move` or, without a move, :func:`hover_plan`."""
    ld, c = cfg.load, cfg.controller
    what = (f"load.mass_kg = {ld.mass_kg:g} kg at load.x_m = {ld.x_m:g}, load.y_m = {ld.y_m:g} m"
            + ("" if plan.where == "at the hover" else
               " with pose control" if cfg.travel.pose_control else " without pose control"))
    hint = "expected a lighter or more central load" + (
        ", or pose control (controller.kind=pose-qp, travel.pose_control=true)"
        if plan.where == "along the move" and not cfg.travel.pose_control else
        "" if plan.where == "along the move" else
        " (the lift ends in this tilt with any controller, before a pose loop has levelled it)")
    limits = _trip_limits(cfg)
    for axis, value, limit, unit, scale in zip(("heave", "roll", "pitch"), plan.max_pose, limits,
                                               ("mm", "mrad", "mrad"), (1e3, 1e3, 1e3), strict=True):
        if value > TRIP_MARGIN * limit:
            raise ProcedureError(
                f"{what}: the model puts the tray's {axis} {value * scale:.2f} {unit} from the reference "
                f"{plan.where} (largest gap error {plan.max_gap_error_m * 1e3:.2f} mm at {plan.worst_magnet}); "
                f"expected within {TRIP_MARGIN:g} x the instability trip's {limit * scale:.2f} {unit} (what "
                f"controller.trip_load_kg = {c.trip_load_kg:g} kg explains); {hint}")
    floor_mm = max(MIN_SAFE_GAP_MM, c.trip_min_gap_m * 1e3) + GAP_MARGIN_MM
    if plan.min_gap_m * 1e3 < floor_mm:
        raise ProcedureError(
            f"{what}: the model brings the tray to a gap of {plan.min_gap_m * 1e3:.2f} mm {plan.where}; "
            f"expected at least {floor_mm:g} mm (the instability trip's floor controller.trip_min_gap_m = "
            f"{c.trip_min_gap_m * 1e3:g} mm, the safety limit {MIN_SAFE_GAP_MM:g} mm, + {GAP_MARGIN_MM:g} mm); "
            f"{hint}")
    if plan.peak_current_a > cfg.tray.current_max_a:
        raise ProcedureError(
            f"{what}: the model needs {plan.peak_current_a:.2f} A {plan.where}; expected within "
            f"tray.current_max_a = {cfg.tray.current_max_a:g} A; {hint}")


def _load(cfg: BenchConfig) -> tuple[float, float, float]:
    return cfg.load.mass_kg, cfg.load.x_m, cfg.load.y_m


NO_LOAD = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class MoveParts:
    """The run's pose taken apart over the move window (see the module doc): each (n, 3) [m, rad] relative
    to its pose before the move, forces (n, 20) [N]."""

    measured: np.ndarray        # run
    model: np.ndarray           # A: load and sensor biases
    model_unloaded: np.ndarray  # C: sensor biases
    ideal: np.ndarray           # B: neither
    force_measured: np.ndarray
    force_model: np.ndarray
    force_ideal: np.ndarray
    model_min_gap_m: float

    @property
    def move(self) -> np.ndarray:
        """What the move and the allocation do: measured less the model's load and sensor part."""
        out: np.ndarray = self.measured - (self.model - self.ideal)
        return out

    @property
    def load(self) -> np.ndarray:
        out: np.ndarray = self.model - self.model_unloaded
        return out

    @property
    def residual(self) -> np.ndarray:
        out: np.ndarray = self.measured - self.model
        return out

    @property
    def force_move(self) -> np.ndarray:
        out: np.ndarray = self.force_measured - (self.force_model - self.force_ideal)
        return out


def move_parts(cfg: BenchConfig, tr: Trace, t0: float, t1: float) -> tuple[MoveParts, np.ndarray]:
    """The parts of the run over [t0 - BEFORE_S, t1] and the index rows of that window in the trace."""
    rows = np.flatnonzero((tr.t >= t0 - BEFORE_S) & (tr.t <= t1))
    t, x, act = tr.t[rows], tr.x_cg[rows], tr.active[rows]
    before = t < t0
    biased = cfg.level != "hil"
    pose_on = cfg.travel.pose_control

    def rel(p: np.ndarray) -> np.ndarray:
        out: np.ndarray = p - p[before].mean(axis=0)
        return out

    a = tray_model.simulate(cfg, t, x, act, load=_load(cfg), biased=biased, pose_control=pose_on)
    c = (a if cfg.load.mass_kg == 0.0 else
         tray_model.simulate(cfg, t, x, act, load=NO_LOAD, biased=biased, pose_control=pose_on))
    b = c if not biased else tray_model.simulate(cfg, t, x, act, load=NO_LOAD, biased=False, pose_control=pose_on)
    measured = np.column_stack([tr.z[rows], tr.roll[rows], tr.pitch[rows]])
    plant = plant_params(cfg)
    mx, my = np.asarray(plant.magnet_x_m), np.asarray(plant.magnet_y_m)
    dx = mx[None, :] - x[:, None]
    gap = plant.gap_nom_m - (a.pose[:, :1] + a.pose[:, 1:2] * my[None, :] - a.pose[:, 2:3] * dx)
    covered = np.abs(dx) < plant.length_m / 2
    parts = MoveParts(measured=rel(measured), model=rel(a.pose), model_unloaded=rel(c.pose), ideal=rel(b.pose),
                      force_measured=np.nan_to_num(tr.force[rows]), force_model=a.force, force_ideal=b.force,
                      model_min_gap_m=float(np.min(np.where(covered, gap, np.inf))))
    return parts, rows


def force_steps(t: np.ndarray, force: np.ndarray, events: list[analysis.SwitchEvent], before_s: float = 1e-3,
                after_s: float = 10e-3) -> list[float]:
    """The step [N] of each switching magnet k's force series ``force`` (n, 20) at times ``t``: the line
    through g_k at t_s - before - 10 ms and t_s - before, and the line through g_k at t_s + after and
    t_s + after + 10 ms, both evaluated at the switching time t_s; the step is their difference. So the
    allocation's intended ramp of a share as the tray moves (F dshare/dt: 3 N in 11 ms at 1 m/s) is not
    taken for a step at any speed, while a jump of the force (the PD's current on a magnet entering under a
    tilt, a uniform bias switched on) is. ``after_s`` spans many coil time constants (0.53 ms) and the
    command's one-period delay, so the after-line is the settled force. Error: the share's curvature over
    the 21 ms (min-jerk accelerations: < 0.01 N) and the gap noise through the force (~0.03 N)."""
    out = []
    n = t.shape[0]

    def at(time: float) -> int:
        return min(max(int(np.searchsorted(t, time)), 0), n - 1)

    def line(g: np.ndarray, i: int, j: int, time: float) -> float:
        if t[j] <= t[i]:
            return float(g[j])
        return float(g[i] + (g[j] - g[i]) * (time - t[i]) / (t[j] - t[i]))

    for e in events:
        g = force[:, e.magnet]
        b0, b1 = at(e.t - before_s - 10e-3), at(e.t - before_s)
        a0, a1 = at(e.t + after_s), at(e.t + after_s + 10e-3)
        out.append(abs(line(g, a0, a1, e.t) - line(g, b0, b1, e.t)))
    return out


def phases(cfg: BenchConfig) -> list[Any]:
    tv, ramp = cfg.travel, cfg.controller.lift_duration_s
    pose_on = tv.pose_control
    if pose_on and cfg.controller.kind not in POSE_KINDS:
        raise ProcedureError(f"travel.pose_control = true needs controller.kind in {POSE_KINDS} "
                             f"(got {cfg.controller.kind!r})")
    check_schedule(NAME, [("travel.lift_s", tv.lift_s), ("levitated", tv.lift_s + ramp)]
                   + ([(f"levitated + {POSE_SETTLE_S:g} s (pose loops converged)", tv.lift_s + ramp + POSE_SETTLE_S)]
                      if pose_on else [])
                   + [("travel.start_s - 0.2 s", tv.start_s - BEFORE_S + (1e-9 if pose_on else 0.0))])
    check_move(cfg)
    plan = planned_move(cfg)
    check_load(cfg, plan)
    step_limit = float(f"{SWITCH_FORCE_STEP_LIMIT_N + STEP_MODEL_TOLERANCE * plan.load_step_n:.4g}")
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

    move_doc = ("the move's part: |pose - pose before the move - the model's load and sensor part| over the move "
                "and the settle after it")
    load_ms = []
    for name, unit, scale_doc, limit in (("heave_um", units.Unit("µm"), "heave", PEAK_HEAVE_LIMIT_UM),
                                         ("roll_mrad", units.MILLIRADIAN, "roll", PEAK_ROLL_LIMIT_MRAD),
                                         ("pitch_mrad", units.MILLIRADIAN, "pitch", PEAK_PITCH_LIMIT_MRAD)):
        m = htf.Measurement(f"load_motion_{name}").with_units(unit)
        if pose_on:
            m = m.in_range(maximum=limit).doc(f"the load's part of the {scale_doc} during the move (model A - C): "
                                              "pose control holds the loaded tray level through the handovers")
        else:
            m = m.doc(f"recorded: the load's part of the {scale_doc} during the move (model A - C): the PD's tilt, "
                      "the same with any allocation; pose control levels it")
        load_ms.append(m)
        load_ms.append(htf.Measurement(f"model_residual_{name}").with_units(unit).doc(
            f"recorded: largest |run - model A| of the {scale_doc} (what the limits see of the model's error sources)"))

    @htf.measures(
        htf.Measurement("peak_pitch_mrad").with_units(units.MILLIRADIAN).in_range(maximum=PEAK_PITCH_LIMIT_MRAD)
        .doc(move_doc + ", pitch"),
        htf.Measurement("peak_roll_mrad").with_units(units.MILLIRADIAN).in_range(maximum=PEAK_ROLL_LIMIT_MRAD)
        .doc(move_doc + ", roll"),
        htf.Measurement("peak_heave_um").with_units(units.Unit("µm")).in_range(maximum=PEAK_HEAVE_LIMIT_UM)
        .doc(move_doc + ", heave"),
        *load_ms,
        htf.Measurement("model_min_gap_mm").with_units(units.MILLIMETRE)
        .doc("recorded: smallest gap of the model's loaded tray over the move (the run's min_gap_mm judges the run)"),
        htf.Measurement("switch_force_step_n").with_units(units.NEWTON)
        .in_range(maximum=step_limit)
        .doc("largest step of a magnet switching on or off: the jump of g between its trend before (t-11..t-1 ms) "
             "and after (t+10..t+20 ms), g = its force less the model's load and sensor part of it; limit "
             f"{SWITCH_FORCE_STEP_LIMIT_N:g} N + {STEP_MODEL_TOLERANCE:g} x the load's part of the step the model "
             f"plans ({plan.load_step_n:.3g} N: the model's error on it)"),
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
        parts, rows = move_parts(cfg, tr, t0, t1)
        during = tr.t[rows] >= t0
        move, load, res = parts.move[during], parts.load[during], parts.residual[during]
        for j, (name, scale) in enumerate((("heave_um", 1e6), ("roll_mrad", 1e3), ("pitch_mrad", 1e3))):
            setattr(test.measurements, f"peak_{name}", analysis.peak_abs(move[:, j]) * scale)
            setattr(test.measurements, f"load_motion_{name}", analysis.peak_abs(load[:, j]) * scale)
            setattr(test.measurements, f"model_residual_{name}", analysis.peak_abs(res[:, j]) * scale)
        test.measurements.model_min_gap_mm = parts.model_min_gap_m * 1e3
        events = analysis.switch_events(tr, t0, t1)
        steps = force_steps(tr.t[rows], parts.force_move, events)
        test.measurements.switch_force_step_n = max(steps, default=0.0)
        test.measurements.switch_times_s = [round(x, 4) for x in analysis.switching_times(events)]
        test.measurements.switch_count = len(events)
        test.measurements.final_x_m = float(tr.x_cg[-1])

    return [lift, travel, make_land_phase(cfg)]
