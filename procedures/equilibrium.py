"""Static equilibrium of the tray with the actual controller: where the procedures' theory values come from.

A procedure's limit on a converged state (the tilt a load leaves, the virtual inputs that level it, the pose
the loops hold) is the static equilibrium of the plant's physics closed by the controller's own static
laws, solved numerically for the configuration at hand, not a closed form that holds only near the defaults:

* the plant: magnet forces f_k = K (i_k / gap_k)^2 on the true gaps gap_k = gap_nom - (z + p dy_k - q dx_k),
  their wrench sum_k f_k [1, dy_k, -dx_k] balancing the gravity wrench of tray and load
  (:meth:`plantsim.tray.TrayParams.gravity_wrench`);
* the sensors: each reading is the true gap plus its bias (drawn from ``sensors.seed``, as the emulator
  draws it: :class:`plantsim.sensors.SensorBank`; unknown on real hardware, see ``bias_known``);
* the controller at rest: the derivative terms are zero, so each command is the allocation's bias current
  plus Kp times the measured gap error, clipped to 0..current_max (``controller.allocation``: the same
  functions the controller runs, looked up by kind); with the pose loops converged, each integrator has
  either zeroed its estimated pose error or sits at its clamp (pushed outward), and the Kalman estimate at
  rest is the least-squares plane through the measured gaps (the estimator cannot tell a bias pattern in
  the span of [1, dy, -dx] from a pose: a common bias is a heave, a side-to-side one a roll), so the loops
  hold the true pose at x_b = H^+ bias, the plane through the biases.

Error sources of these predictions (what a tolerance built on them must cover): the Kalman filter's static
error (its model does not know the load, so at rest it sees a small unexplained force: ~0.1 um), sensor
noise through the loop over a finite averaging window (2 um rms at 1 kHz: < 0.1 um on a 1 s mean, and
through f ~ i^2 a force bias of ~1e-6 relative), the current and gap quantisation of the CAN frames
(0.25 mA, averaged by the noise), and integrators not fully converged (their 1 s time constants: e^-5
after 5 s). The numerical solve itself converges to 1e-9 relative.

Feasibility: with the pose loops, :func:`solve` first solves for the virtual inputs with every integrator
free; if that point is outside the integrators' clamps, or puts a command at 0 A or at the driver limit,
this controller cannot level the load (``Equilibrium.levels`` is False, with ``reason`` and the magnets
that saturate), and the equilibrium it does reach (the clamped integrators held, the others converged) is
solved as well, so a procedure can judge the tilt that remains.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt
from scipy.optimize import linprog, root

from bench.config import BenchConfig
from bench.params import controller_params, plant_params, sensor_params
from controller import kernels
from controller.active_set import initial_active
from controller.allocation import (
    bias_currents,
    force_bounds,
    nominal_forces,
    qp_bias_currents,
    uniform_bias_current,
    wrench_rows,
)
from controller.kalman import TrayKalman
from controller.laws import model_kind
from controller.pose import PoseGains, wrench_clamps
from controller.tray_controller import KINDS
from plantsim.sensors import SensorBank
from plantsim.tray import GRAVITY_M_S2

FloatArray = npt.NDArray[np.float64]

POSE_SCALE = 1e-4                       # m, rad: the unknowns of the solve are scaled to O(1)
SOLVE_TOL = 1e-11
CLIP_MARGIN_A = 1e-6                    # a command within this of 0 or of the limit counts as saturated
INTEGRATORS = ("F", "alpha", "F_q")     # heave, roll, pitch loops, in the order of the pose (z, p, q)


class EquilibriumError(ValueError):
    """A configuration the static solve cannot describe (the message names the value and what was expected)."""


def magnet_name(index: int, n_per_side: int = 10) -> str:
    """``L#1`` .. ``R#10``: the paper's names of magnet ``index`` (0..9 left, 10..19 right)."""
    return f"{'L' if index < n_per_side else 'R'}#{index % n_per_side + 1}"


@dataclass(frozen=True)
class StaticCase:
    """Everything the static solve needs, from the configuration (SI units)."""

    kind: str
    magnets: npt.NDArray[np.intp]       # indices of the active magnets at x_cg
    dx: FloatArray                      # x_k - x_cg of the active magnets [m]
    dy: FloatArray                      # y_k [m]
    bias_m: FloatArray                  # their sensor biases [m] (zeros where unknown)
    wrench_n: FloatArray                # gravity wrench on tray and load [N, N m, N m] (z, p, q)
    model_weight_n: float               # the tray weight the controller knows (m g) [N]
    k_mag: float
    gap_nom_m: float
    gap_ref_m: float
    min_force_gap_m: float
    current_max_a: float
    kp_a_per_m: float
    length_m: float
    pose: PoseGains                     # the clamps the kind's integrators use
    qp_headroom_a: float
    bias_known: bool = True
    n_per_side: int = 10
    kalman: TrayKalman | None = None    # the controller's estimator (a fresh one: its rest estimate is solved)

    @property
    def side(self) -> FloatArray:
        return np.sign(self.dy)

    @property
    def rows(self) -> FloatArray:
        return wrench_rows(self.dx, self.dy)

    @property
    def base_force_n(self) -> float:
        return self.model_weight_n / 4

    @property
    def allocation(self) -> int:
        return KINDS[self.kind].allocation

    @property
    def has_pose_loops(self) -> bool:
        return KINDS[self.kind].pose_loops

    def names(self, mask: npt.NDArray[np.bool_]) -> list[str]:
        return [magnet_name(int(k), self.n_per_side) for k in self.magnets[mask]]


def case_from_config(cfg: BenchConfig, *, x_cg_m: float = 0.0, bias_known: bool | None = None,
                     load: tuple[float, float, float] | None = None,
                     active: npt.NDArray[np.bool_] | None = None) -> StaticCase:
    """The static case of ``cfg`` hovering at x_cg [m] (magnets of the edge rule's initial set, or the
    magnets where ``active``, a mask over all of them) with the configured load (or ``load`` = (mass [kg],
    x [m], y [m]) instead). ``bias_known``: use the seeded sensor biases (default: unless the level is
    ``hil``, whose sensors are real)."""
    plant = plant_params(cfg)
    if load is not None:
        plant = replace(plant, load_mass_kg=load[0], load_x_m=load[1], load_y_m=load[2])
    params = controller_params(cfg, plant)
    if not params.qp_headroom_a < plant.current_max_a / 2:
        raise EquilibriumError(f"controller.qp_headroom_a = {params.qp_headroom_a:g} A: expected below half of "
                               f"tray.current_max_a ({plant.current_max_a / 2:g} A)")
    mx, my = np.asarray(plant.magnet_x_m), np.asarray(plant.magnet_y_m)
    active = initial_active(params.edge, mx, x_cg_m) if active is None else np.asarray(active, dtype=bool)
    known = cfg.level != "hil" if bias_known is None else bias_known
    bias = SensorBank(sensor_params(cfg)).gap_bias_m if known else np.zeros(mx.shape[0])
    kind = model_kind(cfg.controller.kind)      # (a plugin law: the shipped kind it is modelled as)
    pose = wrench_clamps(params.pose) if KINDS[kind].allocation == kernels.ALLOC_QP else params.pose
    return StaticCase(kind=kind, magnets=np.flatnonzero(active), dx=mx[active] - x_cg_m,
                      dy=my[active], bias_m=bias[active], wrench_n=plant.gravity_wrench(),
                      model_weight_n=cfg.tray.mass_kg * GRAVITY_M_S2, k_mag=plant.k_mag,
                      gap_nom_m=plant.gap_nom_m, gap_ref_m=plant.gap_nom_m, min_force_gap_m=plant.min_force_gap_m,
                      current_max_a=plant.current_max_a, kp_a_per_m=params.pd.kp_a_per_m, length_m=plant.length_m,
                      pose=pose, qp_headroom_a=params.qp_headroom_a, bias_known=known,
                      n_per_side=mx.shape[0] // 2,
                      kalman=TrayKalman(dt=params.dt, tuning=params.kalman, mass_matrix=params.model.mass_matrix(),
                                        k_mag=params.model.k_mag, gap_nom_m=params.model.gap_nom_m))


# --- the controller's static laws ---------------------------------------------------------------------
def _uniform(case: StaticCase, v: FloatArray) -> FloatArray:
    n = case.dx.shape[0]
    return np.full(n, uniform_bias_current(case.model_weight_n, n, case.gap_ref_m, case.k_mag))


def _family(case: StaticCase, v: FloatArray) -> FloatArray:
    fn = nominal_forces(case.dx, case.side, force_n=float(v[0]), pitch_force_n=float(v[2]),
                        roll_split=float(v[1]), length_m=case.length_m)
    return bias_currents(fn, case.gap_ref_m, case.k_mag)


def _qp(case: StaticCase, v: FloatArray) -> FloatArray:
    out, _, _ = qp_bias_currents(case.dx, case.dy, case.side, np.ones(case.dx.shape[0], dtype=bool),
                                 force_n=float(v[0]), pitch_force_n=float(v[2]), roll_split=float(v[1]),
                                 length_m=case.length_m, gap_ref_m=case.gap_ref_m, k_mag=case.k_mag,
                                 current_max_a=case.current_max_a, headroom_a=case.qp_headroom_a,
                                 lam=np.zeros(3))
    return out


BIAS_LAWS: dict[int, Callable[[StaticCase, FloatArray], FloatArray]] = {
    kernels.ALLOC_UNIFORM: _uniform, kernels.ALLOC_FAMILY: _family, kernels.ALLOC_QP: _qp}
"""The bias currents [A] of the active magnets for the virtual inputs v = (F [N], alpha, F_q [N]), by the
kind's allocation (the controller's own functions)."""


def commands(case: StaticCase, pose: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(raw commands before the clip [A], commands [A], true gaps [m]) at rest at pose (z, p, q) with v."""
    dz = pose[0] + pose[1] * case.dy - pose[2] * case.dx
    gap = case.gap_nom_m - dz
    error = gap + case.bias_m - case.gap_ref_m
    raw = BIAS_LAWS[case.allocation](case, v) + case.kp_a_per_m * error
    return raw, np.clip(raw, 0.0, case.current_max_a), gap


def wrench_residual(case: StaticCase, pose: FloatArray, v: FloatArray) -> FloatArray:
    """Net generalised force [N, N m, N m] on the tray at rest: magnets plus gravity (0 at equilibrium)."""
    _, cmd, gap = commands(case, pose, v)
    f = case.k_mag * (cmd / np.maximum(gap, case.min_force_gap_m)) ** 2
    out: FloatArray = case.rows @ f + case.wrench_n
    return out


def bias_plane(case: StaticCase) -> FloatArray:
    """x_b (z [m], p, q [rad]): the least-squares plane through the sensor biases, the pose the loops hold
    when their estimate is level (the estimator takes this part of the biases for a pose)."""
    h = case.rows.T
    out: FloatArray = np.asarray(np.linalg.lstsq(h, case.bias_m, rcond=None)[0], dtype=np.float64)
    return out


KALMAN_REST_PERIODS = 3000
KALMAN_REST_TOL_M = 1e-12


def kalman_rest_estimate(case: StaticCase, pose: FloatArray, v: FloatArray) -> FloatArray:
    """The controller's Kalman estimate (z [m], p, q [rad]) of a tray at rest at ``pose`` with the
    virtual inputs v: its own filter (:class:`controller.kalman.TrayKalman`, the compiled path) fed the
    constant readings and commands of that state, update then predict each period as the controller
    does, until the estimate stops moving. Not the least-squares plane of the readings: the filter's model
    knows neither the load nor the PD's steady share of the force (Kp times the bias residuals), and at rest
    it explains the unexplained force by a small pose offset (~0.1-5 um, urad)."""
    kf = case.kalman
    if kf is None:
        return pose - bias_plane(case)
    _, cmd, gap = commands(case, pose, v)
    dz_meas = case.gap_nom_m - (gap + case.bias_m)
    bias = BIAS_LAWS[case.allocation](case, v)
    kf.reset(dz_meas, case.dx, case.dy)
    prev = kf.x[[0, 2, 4]].copy()
    for n in range(KALMAN_REST_PERIODS):
        kf.update(dz_meas, case.dx, case.dy)
        now = kf.x[[0, 2, 4]].copy()
        if n > 50 and float(np.max(np.abs(now - prev))) < KALMAN_REST_TOL_M:
            break
        prev = now
        kf.predict_about(dx=case.dx, dy=case.dy, bias_currents_a=bias, command_a=cmd, gap0_m=case.gap_ref_m)
    return now


def clamp_bounds(case: StaticCase, v: FloatArray) -> list[tuple[float, float]]:
    """(lo, hi) of each integrator (F [N], alpha, F_q [N]) at v, as :class:`controller.pose.PoseIntegrators`."""
    g, base = case.pose, case.base_force_n
    alpha = float(np.clip(v[1], -g.alpha_max, g.alpha_max))
    force = float(np.clip(v[0], g.force_min_fraction * base, g.force_max_fraction * base))
    fq = g.fq_max_fraction * force * (1.0 - abs(alpha) if g.fq_scales_with_alpha else 1.0)
    return [(g.force_min_fraction * base, g.force_max_fraction * base), (-g.alpha_max, g.alpha_max), (-fq, fq)]


@dataclass(frozen=True)
class Equilibrium:
    """A static equilibrium (or the finding that there is none) of a :class:`StaticCase`."""

    converged: bool
    pose: FloatArray                    # true (z [m], p [rad], q [rad])
    virtual: FloatArray                 # (F [N], alpha, F_q [N]) the integrators hold
    commands_a: FloatArray              # per active magnet
    levels: bool                        # pose loops: every pose error zeroed, no command clipped
    clamped: tuple[str, ...] = ()       # integrators at a clamp
    saturated: tuple[str, ...] = ()     # "L#4 at 0 A", "R#1 at 8 A"
    reason: str = ""
    family_negative: tuple[str, ...] = ()   # family kinds: magnets whose family force is < 0 at the free point
    free_virtual: FloatArray = field(default_factory=lambda: np.full(3, np.nan))  # v with every loop free


def _saturated(case: StaticCase, raw: FloatArray) -> tuple[str, ...]:
    lo = raw <= CLIP_MARGIN_A
    hi = raw >= case.current_max_a - CLIP_MARGIN_A
    return tuple([f"{n} at 0 A" for n in case.names(lo)]
                 + [f"{n} at {case.current_max_a:g} A" for n in case.names(hi)])


def _scale(case: StaticCase) -> FloatArray:
    """Scales of the six unknowns (pose, then F, alpha, F_q) for the solver."""
    base = case.base_force_n
    return np.array([POSE_SCALE, POSE_SCALE, POSE_SCALE, base, 0.1, base * 0.1])


def _solve(fun: Callable[[FloatArray], FloatArray], u0: FloatArray, scale: FloatArray) -> tuple[FloatArray, bool]:
    """Root of the dimensionless residuals ``fun`` (MINPACK's hybrid method on unknowns scaled to O(1));
    converged when every residual is below 1e-8 (1e-8 of the weight: ~1e-5 N)."""
    sol = root(lambda s: fun(s * scale), u0 / scale, method="hybr", options={"xtol": SOLVE_TOL})
    u = np.asarray(sol.x) * scale
    ok = bool(np.all(np.isfinite(u)) and np.max(np.abs(fun(u))) < 1e-8)
    return u, ok


def _linear_tilt(case: StaticCase, v: FloatArray) -> FloatArray:
    """First-order pose under the unbalanced wrench at v (the starting point of the nonlinear solve)."""
    i0 = np.maximum(BIAS_LAWS[case.allocation](case, v), 1e-3)
    a = 2 * case.k_mag * i0**2 / case.gap_nom_m**3
    b = 2 * case.k_mag * i0 / case.gap_nom_m**2
    stiff = (case.rows * (case.kp_a_per_m * b - a)) @ case.rows.T
    try:
        out: FloatArray = np.asarray(np.linalg.solve(stiff, wrench_residual(case, np.zeros(3), v)), dtype=np.float64)
    except np.linalg.LinAlgError:
        return np.zeros(3)
    return out


def closed_form_virtual(case: StaticCase) -> FloatArray:
    """(F, alpha, F_q) of the paper's closed form from the gravity wrench alone: 4 F = total weight,
    2 alpha F W = roll moment, F_q L = pitch moment (no sensor bias, no PD share, linear magnets)."""
    w = -case.wrench_n
    force = w[0] / 4
    width = 2 * float(np.max(np.abs(case.dy)))
    return np.array([force, w[1] / (2 * force * width) if force else 0.0, w[2] / case.length_m])


def solve(case: StaticCase, *, pose_control: bool) -> Equilibrium:
    """The static equilibrium of ``case`` with the pose loops on (kinds that have them) or off."""
    eq_scale = np.full(3, max(abs(float(case.wrench_n[0])), 1.0))
    scale = _scale(case)
    if not (pose_control and case.has_pose_loops):
        v = np.array([case.base_force_n, 0.0, 0.0])
        x, ok = _solve(lambda x: wrench_residual(case, x, v) / eq_scale, _linear_tilt(case, v), scale[:3])
        raw, cmd, _ = commands(case, x, v)
        sat = _saturated(case, raw)
        return Equilibrium(ok, x, v, cmd, levels=False, saturated=sat,
                           reason="" if ok else "no static equilibrium: the magnets do not hold the tray")
    x_b = bias_plane(case)
    ref = np.array([case.gap_nom_m - case.gap_ref_m, 0.0, 0.0])      # the loops' references (z, p, q)
    shift = np.zeros(3)
    for _ in range(8):
        # the loops hold the pose whose *estimate* is the reference: the least-squares estimate (pose - x_b)
        # plus the filter's own rest offset (shift), found by a fixed-point iteration (it varies slowly)
        eq = _loops(case, ref + x_b - shift, x_b, eq_scale, scale)
        if case.kalman is None or not eq.converged:
            break
        offset = kalman_rest_estimate(case, eq.pose, eq.virtual) - (eq.pose - x_b)
        done = float(np.max(np.abs(offset - shift))) < 1e-11
        shift = offset
        if done:
            break
    return eq


def _loops(case: StaticCase, x_ref: FloatArray, x_b: FloatArray, eq_scale: FloatArray,
           scale: FloatArray) -> Equilibrium:
    """:func:`solve` with the pose loops for the held pose x_ref (where the estimate equals the reference)."""
    v0 = closed_form_virtual(case)
    v_free, ok_free = _solve(lambda v: wrench_residual(case, x_ref, v) / eq_scale, v0, scale[3:])
    raw, cmd, _ = commands(case, x_ref, v_free)
    family_negative: tuple[str, ...] = ()
    if case.allocation == kernels.ALLOC_FAMILY:
        fn = nominal_forces(case.dx, case.side, force_n=float(v_free[0]), pitch_force_n=float(v_free[2]),
                            roll_split=float(v_free[1]), length_m=case.length_m)
        family_negative = tuple(case.names(fn < 0))
    bounds = clamp_bounds(case, v_free)
    outside = [j for j in range(3) if not bounds[j][0] <= v_free[j] <= bounds[j][1]]
    sat = _saturated(case, raw)
    qp_short = ""
    if case.allocation == kernels.ALLOC_QP:
        c = nominal_forces(case.dx, case.side, force_n=float(v_free[0]), pitch_force_n=float(v_free[2]),
                           roll_split=float(v_free[1]), length_m=case.length_m)
        lo, hi = force_bounds(case.gap_ref_m, case.k_mag, case.current_max_a, case.qp_headroom_a)
        if not carriable_wrench(case.rows, case.rows @ c, lo, hi):
            qp_short = (f"no distribution within [{lo:.3g}, {hi:.4g}] N per magnet (the coil limits less "
                        f"{case.qp_headroom_a:g} A headroom) makes the wrench")
    if ok_free and not outside and not sat and not qp_short:
        return Equilibrium(True, x_ref, v_free, cmd, levels=True, family_negative=family_negative,
                           free_virtual=v_free)
    reasons = []
    if not ok_free:
        reasons.append("no virtual inputs balance the load")
    for j in outside:
        lo_j, hi_j = bounds[j]
        reasons.append(f"{INTEGRATORS[j]} would need {_fmt(j, v_free[j])}, beyond its clamp "
                       f"[{_fmt(j, lo_j)}, {_fmt(j, hi_j)}]")
    if family_negative:
        reasons.append("the paper's force family would need " + ", ".join(family_negative) + " below 0 N")
    if sat:
        reasons.append("commands saturate: " + ", ".join(sat))
    if qp_short:
        reasons.append(qp_short)
    reached = _clamped_equilibrium(case, x_ref, v_free if ok_free else v0, scale, eq_scale)
    return replace(reached, levels=False, reason="; ".join(reasons), family_negative=family_negative,
                   free_virtual=v_free)


def _fmt(j: int, value: float) -> str:
    return f"{value:+.4g}" if j == 1 else f"{value:+.4g} N"


def _clamped_equilibrium(case: StaticCase, x_ref: FloatArray, v_start: FloatArray, scale: FloatArray,
                         eq_scale: FloatArray) -> Equilibrium:
    """The equilibrium the pose loops reach when some integrators end at their clamps: each integrator either
    zeroes its estimated pose error (holds x_ref on its axis) or holds at its clamp with its error pushing
    outward; found by an active-set iteration over the three integrators."""
    bounds = clamp_bounds(case, v_start)
    at: dict[int, int] = {}          # integrator -> 0 (lo) or 1 (hi)
    for j in range(3):
        if v_start[j] < bounds[j][0]:
            at[j] = 0
        elif v_start[j] > bounds[j][1]:
            at[j] = 1
    u = np.concatenate([x_ref, np.clip(v_start, [b[0] for b in bounds], [b[1] for b in bounds])])
    ok = False
    for _ in range(8):
        def fun(w: FloatArray, at: dict[int, int] = at) -> FloatArray:
            x, v = w[:3], w[3:]
            bnd = clamp_bounds(case, v)
            loops = [(v[j] - bnd[j][at[j]]) / scale[3 + j] if j in at else (x[j] - x_ref[j]) / POSE_SCALE
                     for j in range(3)]
            return np.concatenate([wrench_residual(case, x, v) / eq_scale, loops])

        u_new, ok = _solve(fun, u, scale)
        if ok:
            u = u_new
        x, v = u[:3], u[3:]
        bnd = clamp_bounds(case, v)
        changed = False
        for j in range(3):
            err = -(x[j] - x_ref[j])       # reference minus estimate: what the integrator integrates
            if j in at and (err > 0) != (at[j] == 1):
                del at[j]                   # its error pulls it back inside: free again
                changed = True
            elif j not in at and not bnd[j][0] - 1e-12 <= v[j] <= bnd[j][1] + 1e-12:
                at[j] = 0 if v[j] < bnd[j][0] else 1
                changed = True
        if not changed:
            break
    x, v = u[:3], u[3:]
    raw, cmd, _ = commands(case, x, v)
    return Equilibrium(ok, x, v, cmd, levels=False, clamped=tuple(INTEGRATORS[j] for j in sorted(at)),
                       saturated=_saturated(case, raw))


def carriable_wrench(rows: FloatArray, target: FloatArray, lo: float, hi: float) -> bool:
    """Whether some forces lo <= f_k <= hi [N] make the wrench ``target`` (rows @ f = target): a linear
    feasibility problem (scipy's HiGHS)."""
    n = rows.shape[1]
    res = linprog(np.zeros(n), A_eq=rows, b_eq=target, bounds=[(lo, hi)] * n, method="highs")
    return bool(res.status == 0)


def carriable(case: StaticCase) -> bool:
    """Whether the magnets under the tray can carry tray and load level at all: a non-negative force
    distribution within the coil limit at the nominal gap (0 <= f_k <= K (i_max / gap_nom)^2) makes the
    gravity wrench's opposite. Independent of the controller."""
    hi = case.k_mag * (case.current_max_a / case.gap_nom_m) ** 2
    return carriable_wrench(case.rows, -case.wrench_n, 0.0, hi)


def virtual_sensitivity(case: StaticCase, bias_bound_m: float) -> FloatArray:
    """Half-width of (F [N], alpha, F_q [N]) over sensor biases within +-bias_bound (first order: the sum of
    |d v / d b_k| bias_bound over the active sensors, by central differences of the solve): the band a
    prediction must allow where the biases are not known (real sensors)."""
    eq = solve(case, pose_control=True)
    if not eq.converged:
        return np.full(3, math.inf)
    h = max(bias_bound_m, 1e-7) * 0.5
    out = np.zeros(3)
    for k in range(case.dx.shape[0]):
        dv = []
        for sgn in (1.0, -1.0):
            b = case.bias_m.copy()
            b[k] += sgn * h
            dv.append(solve(replace(case, bias_m=b), pose_control=True).virtual)
        out += np.abs((dv[0] - dv[1]) / (2 * h)) * bias_bound_m
    return out
