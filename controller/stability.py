"""Sampled-data closed-loop stability of the tray loop about hover: a pure check before energising.

The model is the one the bench simulates, linearised about the static equilibrium the configured
controller reaches with the configured load; everything is explicit input, nothing is measured.

What is in the linear loop (per control period T = 1 / rate):

* **plant** (continuous, exact zero-order-hold discretisation): the rigid body in heave, roll and pitch
  with the full mass matrix of tray plus point load, M = diag(m, Ixx, Iyy) + m_l v v^T; each magnet under
  the tray linearised about its equilibrium current i_k and gap g_k: df_k = b_k di_k + a_k ddz_k with
  b_k = 2 K i_k / g_k^2 and a_k = 2 K i_k^2 / g_k^3 (a negative stiffness); the first-order current loop
  di_k/dt = w_c (i_set,k - i_k) of every active magnet's coil driver (bandwidth ``coil_bandwidth_hz``);
* **sampling and delay**: the gaps are sampled at t_n; the command computed from sample n acts over
  [t_(n+D), t_(n+D+1)] (``delay_samples`` = D, the lockstep timing of the bench), optionally a further
  fractional delay (for the delay margin: the command switches part-way through a period);
* **controller**: the per-magnet PD on the gap error with its derivative low-pass, exactly as
  :class:`controller.pd.GapPd` discretises it; the bias currents enter through the linearisation point
  only (they are fixed while the virtual inputs are); for ``kind = "pose"`` also the pose integrators
  on F, F_q, alpha (:class:`controller.pose.PoseIntegrators`) fed by the Kalman filter at its steady-state
  gain (its prediction with the PD part of the delayed command, its update with the active gaps), since
  that is the only path by which the estimator is in the loop; ``local-integrators`` adds one integrator
  per magnet.

Not in it: command clipping (0..i_max) and quantisation, sensor noise and bias (they do not move poles),
the plausibility gate and the supervisor (discrete logic), virtual sensors (only under faults), the
landing pads (the tray hovers clear of them). A verdict is therefore about small motions around the hover
point; what large motions do (the lift from the pads) is the nonlinear simulation's, which the tests
compare with it over a grid of rates and delays.

The report: the spectral radius of the closed-loop transition matrix (stable iff < 1), the slowest-
decaying mode's frequency and the pose axis it moves most, the delay margin (the extra delay, in
periods, the loop tolerates before the radius reaches 1) and the gain margins (the factor on Kp and Kd
above / below which it is unstable). For an unstable loop, :func:`stabilising_rate_hz` finds by bisection
the lowest control rate that would be stable with the same delay in samples.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from controller.allocation import nominal_forces
from controller.tray_controller import ControllerParams

FloatArray = npt.NDArray[np.float64]
GRAVITY_M_S2 = 9.81
POSE_AXES = ("heave", "roll", "pitch")
MAX_DELAY_MARGIN_SAMPLES = 10.0
MAX_GAIN_FACTOR = 100.0


class StabilityError(ValueError):
    """The loop has no equilibrium to linearise about (the message says why)."""


@dataclass(frozen=True)
class PlantModel:
    """The physics the loop acts on (SI): the tray, its magnets, its coil drivers and the point load."""

    mass_kg: float
    ixx_kg_m2: float
    iyy_kg_m2: float
    k_mag: float
    gap_nom_m: float
    coil_bandwidth_hz: float
    current_max_a: float
    length_m: float
    magnet_x_m: tuple[float, ...]
    magnet_y_m: tuple[float, ...]
    load_mass_kg: float = 0.0
    load_x_m: float = 0.0
    load_y_m: float = 0.0

    def mass_matrix(self) -> FloatArray:
        """M = diag(m, Ixx, Iyy) + m_l v v^T, v = [1, y_l, -x_l] (coordinates heave, roll, pitch)."""
        v = np.array([1.0, self.load_y_m, -self.load_x_m])
        return np.diag([self.mass_kg, self.ixx_kg_m2, self.iyy_kg_m2]) + self.load_mass_kg * np.outer(v, v)

    def weight_wrench(self) -> FloatArray:
        """The generalised force [N, N m, N m] the magnets must carry: tray and load weight."""
        v = np.array([1.0, self.load_y_m, -self.load_x_m])
        return GRAVITY_M_S2 * (self.mass_kg * np.array([1.0, 0.0, 0.0]) + self.load_mass_kg * v)


@dataclass(frozen=True)
class LoopSpec:
    """One loop to analyse: the controller's parameters, the plant, and the operating point (x_cg [m]
    of the tray centre, pose loops on or off)."""

    controller: ControllerParams
    plant: PlantModel
    x_cg_m: float = 0.0
    pose_on: bool = False
    gap_ref_m: float | None = None
    """The gap reference [m] of the operating point (None: the nominal gap, hover)."""

    @property
    def gap_ref(self) -> float:
        return self.controller.supervisor.gap_nom_m if self.gap_ref_m is None else self.gap_ref_m


@dataclass(frozen=True)
class Equilibrium:
    """The static operating point: pose (heave [m], roll, pitch [rad]), the active magnets' indices,
    their currents [A] and gaps [m], the virtual inputs (F [N], F_q [N], alpha), and which magnets'
    commands are clipped (at 0 A or the driver limit: their feedback does not reach the coil)."""

    pose: FloatArray
    active: npt.NDArray[np.intp]
    current_a: FloatArray
    gap_m: FloatArray
    virtual: tuple[float, float, float]
    saturated: npt.NDArray[np.bool_]


@dataclass(frozen=True)
class StabilityReport:
    """The verdict about hover (see the module docstring)."""

    spectral_radius: float
    stable: bool
    mode_hz: float
    mode_axis: str
    delay_margin_samples: float
    gain_margin_up: float
    gain_margin_down: float
    rate_hz: float
    delay_samples: int

    @property
    def gain_margin_db(self) -> float:
        return 20 * math.log10(self.gain_margin_up) if self.gain_margin_up > 0 else -math.inf

    def summary(self) -> str:
        """One line: radius, dominant mode and the margins."""
        dm = (f">= {MAX_DELAY_MARGIN_SAMPLES:g}" if self.delay_margin_samples >= MAX_DELAY_MARGIN_SAMPLES
              else f"{self.delay_margin_samples:.2f}")
        return (f"closed-loop spectral radius {self.spectral_radius:.4f} ({self.mode_axis} mode, "
                f"{self.mode_hz:.0f} Hz); delay margin {dm} samples; gain margin x{self.gain_margin_up:.2f} "
                f"up, x{self.gain_margin_down:.2f} down")


# --- the operating point ----------------------------------------------------------------------------------
def _geometry(spec: LoopSpec) -> tuple[npt.NDArray[np.intp], FloatArray, FloatArray, FloatArray]:
    p = spec.plant
    mx, my = np.asarray(p.magnet_x_m), np.asarray(p.magnet_y_m)
    dx = mx - spec.x_cg_m
    active = np.flatnonzero(np.abs(dx) < spec.controller.edge.off_threshold_m)
    if active.shape[0] < 3:
        raise StabilityError(f"only {active.shape[0]} magnets under the tray at x_cg = {spec.x_cg_m} m")
    w = np.column_stack([np.ones(active.shape[0]), my[active], -dx[active]])
    return active, dx[active], np.sign(my[active]), w


def _bias(spec: LoopSpec, dx: FloatArray, side: FloatArray, virtual: tuple[float, float, float],
          gap_ref: float) -> FloatArray:
    c = spec.controller
    k = c.model.k_mag
    if c.kind == "pd":
        weight = c.model.mass_kg * GRAVITY_M_S2
        return np.full(dx.shape[0], gap_ref * math.sqrt(weight / (dx.shape[0] * k)))
    fn = nominal_forces(dx, side, force_n=virtual[0], pitch_force_n=virtual[1], roll_split=virtual[2],
                        length_m=c.model.length_m)
    out: FloatArray = gap_ref * np.sqrt(np.maximum(fn, 0.0) / k)
    return out


def equilibrium(spec: LoopSpec) -> Equilibrium:
    """The static point the loop settles to at its gap reference: with the pose loops on (and for the
    per-magnet integrators) at the reference pose, with the virtual inputs (the integrators' currents)
    that carry tray and load; otherwise the pose where the PD's static errors carry what the bias
    currents do not (commands clipped to 0..i_max as the controller clips them). Newton on the three
    balance equations; StabilityError if it does not converge or nothing is left to hold the tray."""
    c, p = spec.controller, spec.plant
    active, dx, side, w = _geometry(spec)
    gap_ref = spec.gap_ref
    pose_ref = np.array([p.gap_nom_m - gap_ref, 0.0, 0.0])
    weight = p.weight_wrench()
    virtual = (c.model.mass_kg * GRAVITY_M_S2 / 4, 0.0, 0.0)
    kp, i_max = c.pd.kp_a_per_m, c.model.current_max_a

    def forces(pose: FloatArray, virt: tuple[float, float, float]) -> tuple[FloatArray, FloatArray, FloatArray]:
        gap = p.gap_nom_m - w @ pose
        cur = np.clip(_bias(spec, dx, side, virt, gap_ref) + kp * (gap - gap_ref), 0.0, i_max)
        return p.k_mag * (cur / gap) ** 2, cur, gap

    if c.kind == "local-integrators":
        # at the reference, every error zeroed; the per-magnet integrators add the least-norm forces on
        # top of the bias that balance the load (not unique: the drift modes, see _radius)
        gap = np.full(dx.shape[0], gap_ref)
        f0 = p.k_mag * (_bias(spec, dx, side, virtual, gap_ref) / gap) ** 2
        extra = np.linalg.lstsq(w.T, weight - w.T @ f0, rcond=None)[0]
        cur = np.minimum(gap * np.sqrt(np.maximum(f0 + extra, 0.0) / p.k_mag), i_max)
        return _checked(spec, Equilibrium(pose_ref, active, cur, gap, virtual, _clipped(spec, cur)))
    integral_pose = spec.pose_on and c.kind == "pose"

    def residual(v: FloatArray) -> FloatArray:
        f = (forces(pose_ref, (float(v[0]), float(v[1]), float(v[2])))[0] if integral_pose
             else forces(v, virtual)[0])
        r: FloatArray = w.T @ f - weight
        return r

    x = np.array(virtual) if integral_pose else pose_ref.copy()
    scale = np.array([1.0, 1.0, 1e-3]) if integral_pose else np.full(3, 1e-6)
    for _ in range(60):
        r0 = residual(x)
        jac = np.column_stack([(residual(x + h) - r0) / h[i] for i, h in enumerate(np.diag(scale))])
        try:
            step = np.linalg.solve(jac, -r0)
        except np.linalg.LinAlgError:
            raise StabilityError("no static equilibrium: the magnets left cannot hold this load") from None
        x = x + step
        if np.all(np.abs(step) < scale * 1e-6):
            break
    else:
        raise StabilityError("no static equilibrium found for this load (Newton did not converge)")
    if integral_pose:
        virt = (float(x[0]), float(x[1]), float(x[2]))
        _, cur, gap = forces(pose_ref, virt)
        return _checked(spec, Equilibrium(pose_ref, active, cur, gap, virt, _clipped(spec, cur)))
    _, cur, gap = forces(x, virtual)
    return _checked(spec, Equilibrium(x, active, cur, gap, virtual, _clipped(spec, cur)))


def _clipped(spec: LoopSpec, cur: FloatArray) -> npt.NDArray[np.bool_]:
    out: npt.NDArray[np.bool_] = (cur <= 0.0) | (cur >= spec.controller.model.current_max_a)
    return out


def _checked(spec: LoopSpec, eq: Equilibrium) -> Equilibrium:
    if np.any(eq.gap_m <= 0) or np.all(eq.saturated):
        raise StabilityError(f"no hover point with this load: gaps {eq.gap_m.min() * 1e3:.2f}..."
                             f"{eq.gap_m.max() * 1e3:.2f} mm, currents {eq.current_a.min():.2f}..."
                             f"{eq.current_a.max():.2f} A")
    return eq


# --- the closed loop --------------------------------------------------------------------------------------
def _expm(a: FloatArray) -> FloatArray:
    """expm(a) by scaling and squaring with a Taylor series of order 14 on a / 2^s, ||a / 2^s||_1 <= 0.5
    (truncation below 0.5^15 / 15! ~ 2e-17 relative; tested against scipy's expm). A few dozen small
    matrix products: scipy's Pade on these 20-30 state matrices took ~10 ms a call on the bench's VM."""
    norm = float(np.max(np.sum(np.abs(a), axis=0))) if a.size else 0.0
    s = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    x = a / 2.0**s
    eye = np.eye(a.shape[0])
    out: FloatArray = eye.copy()
    for k in range(14, 0, -1):      # Horner: I + x/1 (I + x/2 (... (I + x/14)))
        out = eye + (x @ out) / k
    for _ in range(s):
        out = out @ out
    return out


def _zoh(a: FloatArray, b: FloatArray, tau: float) -> tuple[FloatArray, FloatArray]:
    """(expm(A tau), int_0^tau expm(A s) ds B) from one augmented exponential."""
    n, m = a.shape[0], b.shape[1]
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = a * tau, b * tau
    e = _expm(aug)
    return e[:n, :n], e[:n, n:]


def _steady_kalman_gain(spec: LoopSpec, eq_bias: FloatArray, dx: FloatArray, dy: FloatArray) -> tuple[
        FloatArray, FloatArray, FloatArray]:
    """The controller's own filter model about its bias point (A_d, B_d) and the gain it converges to
    (its covariance recursion iterated from its reset covariance)."""
    from controller.kalman import ReferenceTrayKalman, discretize, linear_model, measurement_matrix

    c = spec.controller
    kf = ReferenceTrayKalman(dt=c.dt, tuning=c.kalman, mass_matrix=c.model.mass_matrix(), k_mag=c.model.k_mag,
                             gap_nom_m=c.model.gap_nom_m)
    model = linear_model(dx=dx, dy=dy, bias_currents_a=eq_bias, gap0_m=spec.gap_ref,
                         gap_nom_m=c.model.gap_nom_m, k_mag=c.model.k_mag, mass_matrix_inv=kf.mass_matrix_inv)
    ad, bd = discretize(model.a, model.b, c.dt)
    h = measurement_matrix(dx, dy)
    r = np.eye(dx.shape[0]) * kf.r_var
    pcov: FloatArray = np.diag([1e-8, 1e-4, 1e-7, 1e-3, 1e-7, 1e-3])
    gain: FloatArray = np.zeros((6, dx.shape[0]))
    for _ in range(20000):
        pm = ad @ pcov @ ad.T + kf.q
        s = h @ pm @ h.T + r
        new_gain: FloatArray = np.asarray(np.linalg.solve(s, h @ pm).T, dtype=np.float64)
        pcov = np.asarray((np.eye(6) - new_gain @ h) @ pm, dtype=np.float64)
        if np.max(np.abs(new_gain - gain)) < 1e-12 * max(1.0, float(np.max(np.abs(new_gain)))):
            gain = new_gain
            break
        gain = new_gain
    # (the filter corrects first, then predicts: the gain of the posterior is K = P- H^T S^-1)
    return ad, bd, gain


class _Prepared:
    """What one operating point's closed loops share (equilibrium, continuous plant, the filter's gain),
    with the plant's discretisations memoised per extra delay."""

    def __init__(self, spec: LoopSpec, eq: Equilibrium | None = None) -> None:
        c, p = spec.controller, spec.plant
        self.spec = spec
        self.eq = equilibrium(spec) if eq is None else eq
        self.active, self.dx, self.side, self.w = _geometry(spec)
        n = self.active.shape[0]
        i0, g0 = self.eq.current_a, self.eq.gap_m
        b_k = 2 * p.k_mag * i0 / g0**2
        a_k = b_k * i0 / g0
        m_inv = np.linalg.inv(p.mass_matrix())
        wc = 2 * math.pi * p.coil_bandwidth_hz
        ns = 6 + n                     # xi = [q (3), q' (3), i (n)]; input: current set-points (n)
        a_c = np.zeros((ns, ns))
        a_c[0:3, 3:6] = np.eye(3)
        a_c[3:6, 0:3] = m_inv @ (self.w.T * a_k) @ self.w
        a_c[3:6, 6:] = m_inv @ (self.w.T * b_k)
        a_c[6:, 6:] = -wc * np.eye(n)
        b_c = np.zeros((ns, n))
        b_c[6:, :] = wc * np.eye(n)
        self.a_c, self.b_c, self.ns, self.n = a_c, b_c, ns, n
        self.pose_loops = spec.pose_on and c.kind == "pose"
        if self.pose_loops:
            bias = _bias(spec, self.dx, self.side, self.eq.virtual, spec.gap_ref)
            self.kf = _steady_kalman_gain(spec, bias, self.dx, np.asarray(p.magnet_y_m)[self.active])
            self.jac = _bias_jacobian(spec, self.dx, self.side, self.eq.virtual)
        self._disc: dict[float, tuple[int, dict[int, FloatArray], FloatArray]] = {}

    def discretised(self, extra_delay_samples: float) -> tuple[int, dict[int, FloatArray], FloatArray]:
        """(plant delay in whole periods, {lag: input matrix}, A_d) for a total delay D + extra."""
        key = round(extra_delay_samples, 12)
        if key not in self._disc:
            dt = self.spec.controller.dt
            d_plant = self.spec.controller.delay_samples + math.floor(key)
            phi = key - math.floor(key)
            if phi < 1e-12:
                ad, g_full = _zoh(self.a_c, self.b_c, dt)
                gammas = {d_plant: g_full}
            else:
                ad, _ = _zoh(self.a_c, self.b_c, dt)
                a_late, g_late = _zoh(self.a_c, self.b_c, (1 - phi) * dt)   # the newer command, at the end
                _, g_early = _zoh(self.a_c, self.b_c, phi * dt)            # the older one, at the start
                gammas = {d_plant: g_late, d_plant + 1: a_late @ g_early}
            self._disc[key] = (d_plant, gammas, ad)
        return self._disc[key]

    def matrix(self, extra_delay_samples: float = 0.0, gain_scale: float = 1.0) -> FloatArray:
        """The closed-loop transition matrix over one period (see :func:`closed_loop`)."""
        c = self.spec.controller
        n, ns, w = self.n, self.ns, self.w
        dt = c.dt
        _, gammas, ad = self.discretised(extra_delay_samples)
        d_int = c.delay_samples
        depth = max(max(gammas), d_int)                  # command slots kept: u_(n-1) .. u_(n-depth)
        local = c.kind == "local-integrators"
        beta = -math.expm1(-2 * math.pi * c.pd.derivative_cutoff_hz * dt)
        kp, kd = c.pd.kp_a_per_m * gain_scale, c.pd.kd_a_s_per_m * gain_scale
        idx: dict[str, slice] = {}
        size = 0

        def block(name: str, k: int) -> None:
            nonlocal size
            idx[name] = slice(size, size + k)
            size += k

        block("xi", ns)
        block("e_prev", n)
        block("d", n)
        for j in range(1, depth + 1):
            block(f"u{j}", n)
        if self.pose_loops:
            block("theta", 3)
            block("xhat", 6)              # the prior x^-_n
            for j in range(1, d_int + 1):
                block(f"th{j}", 3)        # the virtual inputs of the delayed commands (their bias part)
        if local:
            block("li", n)

        def sel(name: str) -> FloatArray:
            out = np.zeros((idx[name].stop - idx[name].start, size))
            out[:, idx[name]] = np.eye(idx[name].stop - idx[name].start)
            return out

        # The period as linear maps of the state at t_n: the gap error e_n = -W q_n (the readings' bias
        # does not move poles), the PD's filtered derivative, the command u_n.
        e_now = np.zeros((n, size))
        e_now[:, idx["xi"].start:idx["xi"].start + 3] = -w
        d_now = (1 - beta) * sel("d") + (beta / dt) * (e_now - sel("e_prev"))
        fb = kp * e_now + kd * d_now
        new: dict[str, FloatArray] = {}
        if local:
            li_now = sel("li") + c.ki_local_a_per_m_s * dt * e_now
            new["li"] = li_now
            fb = fb + li_now
        u_now = fb * (~self.eq.saturated)[:, None]      # a clipped command does not follow its feedback
        if self.pose_loops:
            ad_kf, bd_kf, kgain = self.kf
            h = np.zeros((n, 6))
            h[:, 0], h[:, 2], h[:, 4] = 1.0, w[:, 1], w[:, 2]
            y = np.zeros((n, size))                      # dz readings = W q_n
            y[:, idx["xi"].start:idx["xi"].start + 3] = w
            xprior = sel("xhat")
            xpost = xprior + kgain @ (y - h @ xprior)
            g = c.pose
            theta_now = sel("theta") + dt * np.vstack([
                -g.ki_heave_n_per_m_s * xpost[0], -g.ki_pitch_n_per_rad_s * xpost[4], -g.ki_roll_per_rad_s * xpost[2]])
            u_now = u_now + self.jac @ theta_now
            new["theta"] = theta_now
            # predict with the PD part of the command that acts over the next period (D periods old)
            fb_applied = u_now - self.jac @ theta_now if d_int == 0 else sel(f"u{d_int}") - self.jac @ sel(f"th{d_int}")
            new["xhat"] = ad_kf @ xpost + bd_kf @ fb_applied
            for j in range(d_int, 1, -1):
                new[f"th{j}"] = sel(f"th{j - 1}")
            if d_int >= 1:
                new["th1"] = theta_now
        xi_next = ad @ sel("xi")                        # the plant over [t_n, t_(n+1)]
        for lag, gam in gammas.items():
            xi_next = xi_next + gam @ (u_now if lag == 0 else sel(f"u{lag}"))
        new["xi"] = xi_next
        new["e_prev"] = e_now
        new["d"] = d_now
        for j in range(depth, 1, -1):
            new[f"u{j}"] = sel(f"u{j - 1}")
        if depth >= 1:
            new["u1"] = u_now
        out = np.zeros((size, size))
        for name, rows in new.items():
            out[idx[name], :] = rows
        return out

    def radius(self, extra_delay_samples: float = 0.0, gain_scale: float = 1.0) -> tuple[float, complex, FloatArray]:
        return _radius(self.spec, self.matrix(extra_delay_samples, gain_scale))


def closed_loop(spec: LoopSpec, *, extra_delay_samples: float = 0.0, gain_scale: float = 1.0,
                eq: Equilibrium | None = None) -> FloatArray:
    """The closed-loop transition matrix over one control period (see the module docstring): the state
    is the plant's (pose, rates, coil currents), the PD's (previous error, filtered derivative), the
    commands in flight and, with the pose loops, the virtual inputs and the filter's prior.

    ``extra_delay_samples``: a further delay of the plant's input beyond the controller's D periods (the
    controller's own model keeps D); ``gain_scale``: a factor on Kp and Kd."""
    return _Prepared(spec, eq).matrix(extra_delay_samples, gain_scale)


def _sel(s: slice, k: int, size: int) -> FloatArray:
    out = np.zeros((k, size))
    out[:, s] = np.eye(k)
    return out


def _bias_jacobian(spec: LoopSpec, dx: FloatArray, side: FloatArray, virtual: tuple[float, float, float]) -> \
        FloatArray:
    """d(bias current)/d(F, F_q, alpha) at the operating point [A/N, A/N, A] (numerical, central)."""
    gap_ref = spec.gap_ref
    steps = (1e-3, 1e-3, 1e-6)
    cols = []
    for j, h in enumerate(steps):
        up, dn = list(virtual), list(virtual)
        up[j] += h
        dn[j] -= h
        cols.append((_bias(spec, dx, side, (up[0], up[1], up[2]), gap_ref)
                     - _bias(spec, dx, side, (dn[0], dn[1], dn[2]), gap_ref)) / (2 * h))
    return np.column_stack(cols)


def _radius(spec: LoopSpec, a: FloatArray) -> tuple[float, complex, FloatArray]:
    lam, vec = np.linalg.eig(a)
    mag = np.abs(lam)
    if spec.controller.kind == "local-integrators":
        # n - 3 integrator directions move no force and get no error: eigenvalues exactly 1 (the paper's
        # negative example: with sensor bias the currents drift along them); not a growing mode.
        mag = np.where(np.abs(lam - 1.0) < 1e-9, 0.0, mag)
    k = int(np.argmax(mag))
    return float(mag[k]), complex(lam[k]), vec[:, k]


def analyse(spec: LoopSpec) -> StabilityReport:
    """The verdict with its margins. A pose controller is checked at both operating points (pose loops
    off: tilted by the load; on: level) and the worse one is reported (``spec.pose_on`` is ignored)."""
    reports = [_analyse_one(s) for s in _operating_points(spec)]
    worst = max(reports, key=lambda r: r.spectral_radius)
    return replace(worst, delay_margin_samples=min(r.delay_margin_samples for r in reports),
                   gain_margin_up=min(r.gain_margin_up for r in reports),
                   gain_margin_down=max(r.gain_margin_down for r in reports))


def radius_of(spec: LoopSpec) -> float:
    """The spectral radius alone (for a pose controller the worse of its two operating points)."""
    return max(_Prepared(s).radius()[0] for s in _operating_points(spec))


def _operating_points(spec: LoopSpec) -> list[LoopSpec]:
    """The points to check: for a pose controller pose loops off (tilted by the load) and, where the
    virtual inputs can level the load, on; otherwise the one given. StabilityError if the first has no
    equilibrium."""
    if spec.controller.kind != "pose":
        return [spec]
    off, on = replace(spec, pose_on=False), replace(spec, pose_on=True)
    equilibrium(off)
    try:
        equilibrium(on)
    except StabilityError:          # (the pose loops cannot level this load: they saturate, off is the loop)
        return [off]
    return [off, on]


def _analyse_one(spec: LoopSpec) -> StabilityReport:
    prep = _Prepared(spec)
    rho, lam, vec = prep.radius()
    dt = spec.controller.dt
    mode_hz = abs(np.angle(lam)) / (2 * math.pi * dt)
    pose_part = np.abs(vec[:3]) * np.array([1.0, spec.plant.length_m / 2, spec.plant.length_m / 2])
    axis = POSE_AXES[int(np.argmax(pose_part))]
    stable = rho < 1.0
    delay_margin = up = down = 0.0
    if stable:
        delay_margin = _first_crossing(lambda x: prep.radius(extra_delay_samples=x)[0], 0.0,
                                       MAX_DELAY_MARGIN_SAMPLES, 0.25, 0.005)
        up = _first_crossing(lambda k: prep.radius(gain_scale=math.exp(k))[0], 0.0, math.log(MAX_GAIN_FACTOR),
                             0.1, 0.005)
        down = _first_crossing(lambda k: prep.radius(gain_scale=math.exp(-k))[0], 0.0,
                               math.log(MAX_GAIN_FACTOR), 0.1, 0.005)
    return StabilityReport(spectral_radius=rho, stable=stable, mode_hz=mode_hz, mode_axis=axis,
                           delay_margin_samples=delay_margin, gain_margin_up=math.exp(up),
                           gain_margin_down=math.exp(-down), rate_hz=1.0 / dt,
                           delay_samples=spec.controller.delay_samples)


def _first_crossing(fn: Callable[[float], float], lo: float, hi: float, step: float, tol: float) -> float:
    """The smallest x in [lo, hi] with fn(x) >= 1, to ``tol`` (a scan by ``step``, then bisection);
    hi if there is none. fn(lo) < 1 is assumed (a stability window narrower than ``step`` is missed)."""
    x_prev, x = lo, lo
    while x < hi:
        x = min(hi, x + step)
        if fn(x) >= 1.0:
            a, b = x_prev, x
            while b - a > tol:
                mid = 0.5 * (a + b)
                if fn(mid) >= 1.0:
                    b = mid
                else:
                    a = mid
            return 0.5 * (a + b)
        x_prev = x
    return hi


def stabilising_rate_hz(spec: LoopSpec, max_rate_hz: float = 20000.0) -> float | None:
    """The lowest control rate [Hz] (same delay in samples, same everything else) at which the loop is
    stable, to about 1 Hz, searched upwards from the configured rate; None if none up to max_rate_hz."""
    def rho(rate: float) -> float:
        return radius_of(replace(spec, controller=replace(spec.controller, dt=1.0 / rate)))

    lo = 1.0 / spec.controller.dt
    if rho(lo) < 1.0:
        return lo
    hi = lo
    while True:
        hi = min(max_rate_hz, hi * 1.25)
        if rho(hi) < 1.0:
            break
        if hi >= max_rate_hz:
            return None
        lo = hi
    while hi - lo > 1.0:
        mid = 0.5 * (lo + hi)
        if rho(mid) < 1.0:
            hi = mid
        else:
            lo = mid
    return hi


# --- what a load explains: the instability trip's envelope -------------------------------------------------
def load_step_pose(spec: LoopSpec, wrench: FloatArray, *, horizon_s: float = 0.3) -> tuple[FloatArray, FloatArray]:
    """(peak |pose error| per axis over the horizon, the final pose error) [m, rad, rad] of the linear
    closed loop (about ``spec``'s operating point, with ``spec.plant``'s mass matrix) after a step of the
    generalised force ``wrench`` [N, N m, N m] on the tray at t = 0. (The slowest mode of a loaded loop
    is ~7 Hz: its first overshoot, the largest, comes within 0.1 s.)"""
    prep = _Prepared(spec)
    a = prep.matrix()
    dt = spec.controller.dt
    e_d = np.zeros((prep.ns, 1))
    e_d[3:6, 0] = np.linalg.solve(spec.plant.mass_matrix(), wrench)
    _, g_d = _zoh(prep.a_c, e_d, dt)
    forcing = np.zeros(a.shape[0])
    forcing[:prep.ns] = g_d[:, 0]
    x = np.zeros(a.shape[0])
    peak = np.zeros(3)
    for _ in range(round(horizon_s / dt)):
        x = a @ x + forcing
        peak = np.maximum(peak, np.abs(x[:3]))
    final: FloatArray = np.asarray(np.linalg.solve(np.eye(a.shape[0]) - a, forcing)[:3], dtype=np.float64)
    return peak, final


def error_envelope(spec: LoopSpec, *, load_mass_kg: float, gap_ref_m: float, ramp_s: float) -> FloatArray:
    """The largest pose error (|heave| [m], |roll|, |pitch| [rad] from the reference pose) that a load of
    up to ``load_mass_kg`` anywhere on the tray, placed or removed at once, and the lift or landing ramp
    cause at the gap reference ``gap_ref_m``, with the pose loops off (the PD alone carries the load: the
    largest errors; pose integrators, and the per-magnet ones of ``local-integrators``, take them away).

    Per load at a corner of the tray (each axis's error is linear in the load's wrench, which is linear
    in (m, m x, m y), so its largest value over the loads up to the bound lies at a corner): the exact
    static error of the nonlinear equilibrium with that load, times the overshoot (peak / final value)
    of the linear loop's step response about that equilibrium (where that loop is stable: an unstable
    loop's response says nothing about what a load explains, so only the statics count); plus the error
    of the ramp's peak acceleration (a heave force (m + m_l) a on the unloaded loop, if it is stable).
    A corner load the loop cannot hold at this gap (no equilibrium) is left out."""
    p = spec.plant
    pd_alone = spec.controller
    if pd_alone.kind == "local-integrators":     # (its integrators only take the PD's errors away)
        pd_alone = replace(pd_alone, kind="proposed")
    unloaded = replace(spec, controller=pd_alone, plant=replace(p, load_mass_kg=0.0), pose_on=False,
                       gap_ref_m=gap_ref_m)
    sup = spec.controller.supervisor
    accel = (math.pi / ramp_s) ** 2 * abs(sup.land_target_gap_m - sup.gap_nom_m) / 2
    ramp_peak = np.zeros(3)
    if _Prepared(unloaded).radius()[0] < 1.0:
        ramp_peak, _ = load_step_pose(unloaded, (p.mass_kg + load_mass_kg) * accel * np.array([1.0, 0.0, 0.0]))
    worst = np.zeros(3)
    half_l, half_w = p.length_m / 2, max(abs(y) for y in p.magnet_y_m)
    for sx, sy in ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)) if load_mass_kg > 0 else ():
        loaded = replace(unloaded, plant=replace(p, load_mass_kg=load_mass_kg, load_x_m=sx * half_l,
                                                 load_y_m=sy * half_w))
        try:
            eq = equilibrium(loaded)
        except StabilityError:
            continue
        static = np.abs(eq.pose - np.array([p.gap_nom_m - gap_ref_m, 0.0, 0.0]))
        overshoot = np.ones(3)
        if _Prepared(loaded, eq).radius()[0] < 1.0:
            v = np.array([1.0, loaded.plant.load_y_m, -loaded.plant.load_x_m])
            peak, final = load_step_pose(loaded, -GRAVITY_M_S2 * load_mass_kg * v)
            settled = np.abs(final) > 1e-3 * np.max(np.abs(final))
            overshoot = np.where(settled, peak / np.where(settled, np.abs(final), 1.0), 1.0)
        worst = np.maximum(worst, static * np.maximum(1.0, overshoot))
    out: FloatArray = worst + ramp_peak
    return out
