"""The reduced model of a tray run: the plant's physics closed by the controller's static laws and its PD,
noise-free, driven by the run's own travel position and active set. What the travel procedure takes apart
a run's pose with.

Why a model, not the static equilibrium alone: along a move a tray that carries an eccentric load (or sits
on biased sensors) without pose loops has a static pose that depends on the active set and *jumps* at each
handover (the incoming magnet starts with the PD's current for the gap error the tilt leaves under it, the
outgoing one loses the share the tilt gave it), and the tray follows that jump dynamically (the closed
loop's ~12 Hz modes, damped by Kd). The static equilibrium says where the tray goes; this model says how it
gets there, so the load's and the sensors' part of the motion can be taken off the measured motion, which
leaves what the move and the allocation do.

The model (SI units), per control period dt of the run (t, x_cg and the controller's active set from its
trace), substepped so that the explicit integration stays accurate at any rate:

* plant: :class:`plantsim.tray.TrayPlant` (the rigid body with the load's mass matrix and gravity, the
  magnet law f = K (i / gap)^2 on covered magnets, first-order coil current loops at
  ``tray.coil_bandwidth_hz``), stepped with its own RK4;
* sensors: true gaps plus the seeded biases (or none), no noise; x_cg true (the x sensor's 0.1 mm noise
  is an error source);
* controller: the kind's bias currents for the active set at x_cg (``procedures.equilibrium.BIAS_LAWS``:
  the controller's own allocation functions) with the virtual inputs (F, alpha, F_q) = (m g / 4, 0, 0),
  or with the pose loops: the controller's own integrators (:class:`controller.pose.PoseIntegrators`,
  clamps and all) on the least-squares pose of the measured gaps (what the Kalman filter converges to);
  plus the PD Kp e + Kd d with the derivative low-passed exactly as :class:`controller.pd.GapPd` (restarted
  on activation), clipped to 0..current_max; the commands act ``control.delay_samples`` periods later.

Left out (the error sources of a prediction from it): gap noise (2 um rms; averaged by the loop, it moves
no peak by more than a few um, urad through the tray's inertia), the x sensor's noise (0.1 mm rms: under
2e-4 of a triangular share, < 0.1 N per magnet), the Kalman filter's dynamics where the pose loops use it
(a 60 Hz observer against 1 s integrators), the CAN frames' quantisation (0.25 mA, 1 um) and the plausibility
gate and predicted gaps of sensor faults (none in a travel run).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np
import numpy.typing as npt

from bench.config import BenchConfig
from bench.params import controller_params, plant_params, sensor_params
from controller import kernels
from controller.pose import PoseIntegrators, wrench_clamps
from plantsim.sensors import SensorBank
from plantsim.tray import TrayPlant, TrayState

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

MAX_SUBSTEP_S = 0.5e-3


@dataclass(frozen=True)
class ModelRun:
    """The model's pose (n, 3) [m, rad], magnet forces (n, 20) [N] and coil currents (n, 20) [A] at the
    run's samples."""

    pose: FloatArray
    force: FloatArray
    current: FloatArray


def simulate(cfg: BenchConfig, t: FloatArray, x_cg: FloatArray, active: BoolArray, *,
             load: tuple[float, float, float], biased: bool, pose_control: bool = False) -> ModelRun:
    """The reduced model over the samples ``t`` [s] with the run's true ``x_cg`` [m] and the controller's
    ``active`` set (n, 20), from the static equilibrium of the first sample's set (at rest), with the load
    (mass [kg], x [m], y [m]) and the seeded sensor biases or none. ``pose_control``: the pose loops run
    (kinds that have them)."""
    from procedures import equilibrium

    n = t.shape[0]
    plant_p = replace(plant_params(cfg), load_mass_kg=load[0], load_x_m=load[1], load_y_m=load[2])
    params = controller_params(cfg, plant_p)
    plant = TrayPlant(plant_p)
    mx, my = np.asarray(plant_p.magnet_x_m), np.asarray(plant_p.magnet_y_m)
    bias = SensorBank(sensor_params(cfg)).gap_bias_m if biased else np.zeros(mx.shape[0])
    case0 = equilibrium.case_from_config(cfg, x_cg_m=float(x_cg[0]), load=load, active=active[0], bias_known=biased)
    if not biased:
        case0 = replace(case0, bias_m=np.zeros(case0.dx.shape[0]))
    loops = pose_control and case0.has_pose_loops
    eq = equilibrium.solve(case0, pose_control=loops)
    gains = wrench_clamps(params.pose) if case0.allocation == kernels.ALLOC_QP else params.pose
    integ = PoseIntegrators(gains, case0.base_force_n)
    if loops:
        integ._force, integ._roll_split, integ._pitch_force = (float(eq.virtual[0]), float(eq.virtual[1]),
                                                              float(eq.virtual[2]))
    v = np.array([case0.base_force_n, 0.0, 0.0]) if not loops else eq.virtual.copy()
    law = equilibrium.BIAS_LAWS[case0.allocation]
    gap_nom, gap_ref = plant_p.gap_nom_m, plant_p.gap_nom_m
    kp, kd = params.pd.kp_a_per_m, params.pd.kd_a_s_per_m
    i_max = plant_p.current_max_a
    pd_dt = params.dt
    beta = -math.expm1(-2 * math.pi * params.pd.derivative_cutoff_hz * pd_dt)
    delay = params.delay_samples

    # The bias currents depend only on (x_cg, the active set, the virtual inputs): remembered, they cost
    # nothing while the tray hovers before and after the move (and through the whole run without pose loops
    # at a fixed x). The case per set is case0's fields with the set's own: copied without dataclasses.replace
    # (which re-runs the constructor: a third of the period's time here).
    remembered: dict[tuple[float, bytes, bytes], FloatArray] = {}
    base_fields = {f.name: getattr(case0, f.name) for f in fields(case0)}

    def bias_currents(x: float, mask: BoolArray, v: FloatArray) -> FloatArray:
        key = (x, mask.tobytes(), v.tobytes())
        hit = remembered.get(key)
        if hit is not None:
            return hit
        out = np.zeros(mx.shape[0])
        if mask.any():
            case = object.__new__(type(case0))
            vars(case).update(base_fields, magnets=np.flatnonzero(mask), dx=mx[mask] - x, dy=my[mask],
                              bias_m=bias[mask])
            out[mask] = law(case, v)
        remembered[key] = out
        return out

    # the initial state: at rest at the equilibrium, currents = the commands there
    pose = eq.pose.copy()
    dx0 = mx - x_cg[0]
    gap0 = gap_nom - (pose[0] + pose[1] * my - pose[2] * dx0)
    e0 = np.where(active[0], gap0 + bias - gap_ref, 0.0)
    cmd0 = np.where(active[0], np.clip(bias_currents(float(x_cg[0]), active[0], v) + kp * e0, 0.0, i_max), 0.0)
    state = TrayState(pose=pose, rate=np.zeros(3), currents=cmd0.copy())
    pending = [cmd0.copy() for _ in range(delay)]
    e_prev, d_filt, was = e0.copy(), np.zeros(mx.shape[0]), active[0].copy()
    out_pose, out_force, out_current = np.empty((n, 3)), np.empty((n, mx.shape[0])), np.empty((n, mx.shape[0]))
    for k in range(n):
        x, mask = float(x_cg[k]), active[k]
        dx = mx - x
        gap = gap_nom - (state.pose[0] + state.pose[1] * my - state.pose[2] * dx)
        meas = gap + bias
        if loops:
            rows = np.column_stack([np.ones(int(mask.sum())), my[mask], -dx[mask]])
            est = np.linalg.lstsq(rows, gap_nom - meas[mask], rcond=None)[0]
            vi = integ.step(heave_error_m=-est[0], roll_error_rad=-est[1], pitch_error_rad=-est[2], dt=pd_dt)
            v = np.array([vi.force_n, vi.roll_split, vi.pitch_force_n])
        e = np.where(mask, meas - gap_ref, 0.0)
        fresh = mask & ~was
        e_prev = np.where(fresh, e, e_prev)
        d_filt = np.where(mask, d_filt + beta * ((e - e_prev) / pd_dt - d_filt), 0.0)
        e_prev, was = e, mask.copy()
        raw = bias_currents(x, mask, v) + kp * e + kd * d_filt
        cmd = np.where(mask, np.clip(raw, 0.0, i_max), 0.0)
        pending.append(cmd)
        applied = pending.pop(0)
        out_pose[k] = state.pose
        out_force[k] = plant.forces(state, x)
        out_current[k] = state.currents
        if k + 1 < n:
            span = float(t[k + 1] - t[k])
            subs = max(1, math.ceil(span / MAX_SUBSTEP_S - 1e-9))
            h = span / subs
            for s in range(subs):
                xa = x + (float(x_cg[k + 1]) - x) * s / subs
                xb = x + (float(x_cg[k + 1]) - x) * (s + 1) / subs
                state = plant.step(state, applied, h, xa, xb)
    return ModelRun(out_pose, out_force, out_current)
