"""Compiled (numba) kernels of the controller's hot path: the Kalman filter's fused predict (linear model,
zero-order-hold discretisation, propagation) and its fixed-structure update, the per-magnet force
allocation with its bias currents, and the gap PD.

The readable definitions stay in numpy: :func:`controller.kalman.linear_model`,
:func:`controller.kalman.discretize` with filterpy's ``KalmanFilter.predict``/``update`` (Joseph form),
:func:`controller.allocation.nominal_forces` and :func:`controller.allocation.bias_currents`, and
:meth:`controller.pd.GapPd.step_reference`. These kernels compute the same expressions element by
element; ``tests/controller/test_kernels.py`` holds each to its reference (1e-12 relative, the rounding
of a different summation order), and closed-loop tests run the whole controller both ways
(:class:`controller.tray_controller.TrayController` against its numpy/filterpy definition,
:class:`controller.tray_controller.ReferenceTrayController`).

Why compiled: each period's work is a few hundred numpy calls on arrays of 3 to 20 elements, so the
cost was call overhead (about 1 us a call), not arithmetic. Compiled eagerly at import for the
signatures below and cached on disk (``cache=True``).

:func:`sense_period` and :func:`act_period` compose these (plus the sensor plausibility gate,
:func:`gate_sensors`) into the two halves of a whole control period, so the controller makes two
compiled calls a period on state arrays it allocated once (rows F_*, B_*, parameters P_*), instead of
some forty small numpy and kernel calls. They do the same operations in the same order as the earlier
composition in Python, except the gate's plane fit (normal equations here, LAPACK there: equal to
rounding, and only compared with a 0.1 mm threshold).

Pure functions: outputs go into arrays the caller passes (updated in place where the name says so).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

N_STATE = 6
DISCRETIZE_ORDER = 8


@njit("int64(boolean[::1], float64[::1], float64[::1], float64[::1], float64[::1], float64[::1], float64[::1])",
      cache=True, nogil=True)
def _compact(on: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray, a_out: np.ndarray, b_out: np.ndarray,
             c_out: np.ndarray) -> int:
    n = 0
    for k in range(on.shape[0]):
        if on[k]:
            a_out[n], b_out[n], c_out[n] = a[k], b[k], c[k]
            n += 1
    return n


@njit("void(float64[::1], float64[:, ::1], float64[::1], float64[::1], float64[::1], boolean[::1], float64)",
      cache=True, nogil=True)
def kf_update(x: np.ndarray, P: np.ndarray, z_all: np.ndarray, dx_all: np.ndarray, dy_all: np.ndarray,
              on: np.ndarray, r_var: float) -> None:
    """Kalman update in place with measurements z_k = dz_k of the magnets where ``on``, at (dx_k, dy_k),
    rows H_k = [1, 0, dy_k, 0, -dx_k, 0], R = r_var I; Joseph-form covariance, as filterpy's ``update``."""
    m_all = on.shape[0]
    z, dx, dy = np.empty(m_all), np.empty(m_all), np.empty(m_all)
    n = _compact(on, z_all, dx_all, dy_all, z, dx, dy)
    # PHt = P H^T (6 x n); S = H P H^T + R (n x n)
    pht = np.empty((N_STATE, n))
    for i in range(N_STATE):
        for k in range(n):
            pht[i, k] = P[i, 0] + P[i, 2] * dy[k] + P[i, 4] * (-dx[k])
    s = np.empty((n, n))
    for j in range(n):
        for k in range(n):
            s[j, k] = pht[0, k] + dy[j] * pht[2, k] + (-dx[j]) * pht[4, k]
        s[j, j] += r_var
    # Cholesky S = L L^T (S is symmetric positive definite: H P H^T >= 0 plus R > 0)
    low = np.zeros((n, n))
    for j in range(n):
        acc = s[j, j]
        for m in range(j):
            acc -= low[j, m] * low[j, m]
        d = math.sqrt(acc)
        low[j, j] = d
        for i in range(j + 1, n):
            acc = s[i, j]
            for m in range(j):
                acc -= low[i, m] * low[j, m]
            low[i, j] = acc / d
    # K^T = S^-1 (P H^T)^T: solve L L^T K^T = PHt^T column by column of K^T (one per state)
    gain = np.empty((N_STATE, n))
    tmp = np.empty(n)
    for i in range(N_STATE):
        for j in range(n):
            acc = pht[i, j]
            for m in range(j):
                acc -= low[j, m] * tmp[m]
            tmp[j] = acc / low[j, j]
        for j in range(n - 1, -1, -1):
            acc = tmp[j]
            for m in range(j + 1, n):
                acc -= low[m, j] * gain[i, m]
            gain[i, j] = acc / low[j, j]
    # innovation and state
    y = np.empty(n)
    for k in range(n):
        y[k] = z[k] - (x[0] + dy[k] * x[2] + (-dx[k]) * x[4])
    for i in range(N_STATE):
        acc = 0.0
        for k in range(n):
            acc += gain[i, k] * y[k]
        x[i] += acc
    # Joseph form: P = (I - K H) P (I - K H)^T + K R K^T
    ikh = np.zeros((N_STATE, N_STATE))
    for i in range(N_STATE):
        s0 = s2 = s4 = 0.0
        for k in range(n):
            s0 += gain[i, k]
            s2 += gain[i, k] * dy[k]
            s4 += gain[i, k] * (-dx[k])
        ikh[i, 0] = -s0
        ikh[i, 2] = -s2
        ikh[i, 4] = -s4
        ikh[i, i] += 1.0
    tp = np.zeros((N_STATE, N_STATE))
    for i in range(N_STATE):
        for j in range(N_STATE):
            acc = 0.0
            for m in range(N_STATE):
                acc += ikh[i, m] * P[m, j]
            tp[i, j] = acc
    for i in range(N_STATE):
        for j in range(N_STATE):
            acc = 0.0
            for m in range(N_STATE):
                acc += tp[i, m] * ikh[j, m]
            kk = 0.0
            for k in range(n):
                kk += gain[i, k] * gain[j, k]
            P[i, j] = acc + r_var * kk


@njit("void(float64[::1], float64[:, ::1], float64[::1], float64[::1], float64[::1], float64[::1], boolean[::1], "
      "float64, float64, float64, float64[:, ::1], float64, float64[:, ::1])", cache=True, nogil=True)
def kf_predict(x: np.ndarray, P: np.ndarray, dx_all: np.ndarray, dy_all: np.ndarray, bias_all: np.ndarray,
               cmd_all: np.ndarray, on: np.ndarray, gap0: float, gap_nom: float, k_mag: float, m_inv: np.ndarray,
               dt: float, Q: np.ndarray) -> None:
    """Kalman predict in place over dt about the bias point (gap0, bias currents) of the magnets where
    ``on``, at (dx_k, dy_k), with inputs u_k = i_cmd,k - i_bias,k: the model of
    :func:`controller.kalman.linear_model`, discretised by :func:`controller.kalman.discretize`'s series
    (order 8), then x = A_d x + B_d [u, 1], P = A_d P A_d^T + Q."""
    m_all = on.shape[0]
    dx, dy, bias = np.empty(m_all), np.empty(m_all), np.empty(m_all)
    n = _compact(on, dx_all, dy_all, bias_all, dx, dy, bias)
    u = np.empty(m_all)
    j = 0
    for k in range(m_all):
        if on[k]:
            u[j] = cmd_all[k] - bias_all[k]
            j += 1
    # linear model: stiffness C = M^-1 sum a_k W_k^T W_k, input gains M^-1 b_k W_k^T, W_k = [1, dy, -dx]
    ww = np.zeros((3, 3))
    wb_u = np.zeros(3)       # sum_k b_k W_k^T u_k
    for k in range(n):
        b_k = (2 * k_mag / gap0**2) * bias[k]
        a_k = b_k * (bias[k] / gap0)
        w0, w1, w2 = 1.0, dy[k], -dx[k]
        ww[0, 0] += a_k * w0 * w0
        ww[0, 1] += a_k * w0 * w1
        ww[0, 2] += a_k * w0 * w2
        ww[1, 1] += a_k * w1 * w1
        ww[1, 2] += a_k * w1 * w2
        ww[2, 2] += a_k * w2 * w2
        wb_u[0] += b_k * w0 * u[k]
        wb_u[1] += b_k * w1 * u[k]
        wb_u[2] += b_k * w2 * u[k]
    ww[1, 0], ww[2, 0], ww[2, 1] = ww[0, 1], ww[0, 2], ww[1, 2]
    stiff = np.zeros((3, 3))
    force = np.zeros(3)
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for m in range(3):
                acc += m_inv[i, m] * ww[m, j]
            stiff[i, j] = acc
        force[i] = m_inv[i, 0] * wb_u[0] + m_inv[i, 1] * wb_u[1] + m_inv[i, 2] * wb_u[2]
    offset = gap_nom - gap0
    a = np.zeros((N_STATE, N_STATE))
    bu = np.zeros(N_STATE)   # B u + c
    for i in range(3):
        a[2 * i, 2 * i + 1] = 1.0
        for j in range(3):
            a[2 * i + 1, 2 * j] = stiff[i, j]
        bu[2 * i + 1] = force[i] - stiff[i, 0] * offset
    # Horner: Gamma = I + X/2 (I + X/3 (... (I + X/(order+1)))), X = A dt
    ad_t = a * dt
    gamma = np.eye(N_STATE)
    nxt = np.empty((N_STATE, N_STATE))
    for k in range(DISCRETIZE_ORDER, 0, -1):
        for i in range(N_STATE):
            for j in range(N_STATE):
                acc = 0.0
                for m in range(N_STATE):
                    acc += ad_t[i, m] * gamma[m, j]
                nxt[i, j] = acc / (k + 1)
            nxt[i, i] += 1.0
        gamma, nxt = nxt, gamma
    ad = np.empty((N_STATE, N_STATE))
    for i in range(N_STATE):
        for j in range(N_STATE):
            acc = 0.0
            for m in range(N_STATE):
                acc += ad_t[i, m] * gamma[m, j]
            ad[i, j] = acc
        ad[i, i] += 1.0
    # x = A_d x + (Gamma dt) (B u + c)
    xn = np.empty(N_STATE)
    for i in range(N_STATE):
        acc = 0.0
        acc_b = 0.0
        for m in range(N_STATE):
            acc += ad[i, m] * x[m]
            acc_b += gamma[i, m] * dt * bu[m]
        xn[i] = acc + acc_b
    x[:] = xn
    # P = A_d P A_d^T + Q
    tp = np.empty((N_STATE, N_STATE))
    for i in range(N_STATE):
        for j in range(N_STATE):
            acc = 0.0
            for m in range(N_STATE):
                acc += ad[i, m] * P[m, j]
            tp[i, j] = acc
    for i in range(N_STATE):
        for j in range(N_STATE):
            acc = 0.0
            for m in range(N_STATE):
                acc += tp[i, m] * ad[j, m]
            P[i, j] = acc + Q[i, j]


@njit("void(float64[::1], float64[::1], boolean[::1], float64, float64, float64, float64, float64, float64, "
      "float64[::1])", cache=True, nogil=True)
def triangular_bias(dx: np.ndarray, side: np.ndarray, active: np.ndarray, force_n: float, pitch_force_n: float,
                    roll_split: float, length_m: float, gap_ref_m: float, k_mag: float, out: np.ndarray) -> None:
    """Bias currents [A] of controllers (b)/(c) into ``out``: gap_ref sqrt(fn_k / K) on the active magnets
    (0 elsewhere) with fn_k = (1 + side_k alpha) F share(dx_k) - F_q shape(dx_k), as
    :func:`controller.allocation.nominal_forces` and :func:`controller.allocation.bias_currents`."""
    half = length_m / 2
    quarter = length_m / 4
    for k in range(dx.shape[0]):
        if not active[k]:
            out[k] = 0.0
            continue
        d = dx[k]
        share = 1.0 - abs(d) / half
        if share < 0.0:
            share = 0.0
        u = d / quarter
        au = abs(u)
        shape = 0.0
        if au < 2.0:
            sgn = 1.0 if u > 0 else (-1.0 if u < 0 else 0.0)
            shape = sgn * (1.0 - abs(au - 1.0))
        fn = (1.0 + side[k] * roll_split) * force_n * share - pitch_force_n * shape
        if fn < 0.0:
            fn = 0.0
        out[k] = gap_ref_m * math.sqrt(fn / k_mag)


QP_MAX_ITER = 30          # (the constants of controller.allocation.project_forces, repeated: this module
QP_MAX_HALVINGS = 50      # imports nothing of the controller; tests/controller/test_kernels.py holds them
QP_TOL_N = 1e-9           # equal)
QP_WEIGHT_FLOOR = 0.02
QP_REGULARISATION = 1e-10
QP_ARMIJO = 1e-4


@njit("float64(float64[::1], float64[::1], float64[::1], float64[::1], float64[::1], float64[::1], int64)",
      cache=True, nogil=True)
def _qp_eval(c: np.ndarray, w: np.ndarray, a1: np.ndarray, a2: np.ndarray, lam: np.ndarray, f: np.ndarray,
             n: int) -> float:
    """f = clip(c + w A^T lam) in place is done by the caller; here the dual value for f, lam, r (r in
    lam[3:6])."""
    acc = 0.0
    for k in range(n):
        d = f[k] - c[k]
        acc += d * d / w[k]
    return 0.5 * acc + lam[0] * lam[3] + lam[1] * lam[4] + lam[2] * lam[5]


@njit("int64(float64[::1], float64[::1], float64[::1], float64[::1], float64, float64, float64[::1], "
      "float64[::1], int64)", cache=True, nogil=True)
def qp_project(c: np.ndarray, a1: np.ndarray, a2: np.ndarray, w: np.ndarray, lo: float, hi: float,
               lam: np.ndarray, f: np.ndarray, n: int) -> int:
    """:func:`controller.allocation.project_forces` on the first n entries: forces nearest to c (metric
    1/w) with the wrench of c over the rows [1, a1, a2], within [lo, hi], into ``f``; ``lam`` (length 7):
    [0:3] the multipliers (warm start in, result out), [3:6] scratch (the residual), [6] receives max
    |residual|. Returns the Newton iterations."""
    t0 = t1 = t2 = 0.0
    m00 = m01 = m02 = m11 = m12 = m22 = 0.0
    for k in range(n):
        t0 += c[k]
        t1 += a1[k] * c[k]
        t2 += a2[k] * c[k]
        m00 += w[k]
        m01 += w[k] * a1[k]
        m02 += w[k] * a2[k]
        m11 += w[k] * a1[k] * a1[k]
        m12 += w[k] * a1[k] * a2[k]
        m22 += w[k] * a2[k] * a2[k]
    tol = QP_TOL_N * (1.0 + max(abs(t0), abs(t1), abs(t2)))
    trial = np.empty(7)
    ft = np.empty(n)
    r0 = r1 = r2 = 0.0
    for k in range(n):
        v = c[k] + w[k] * (lam[0] + a1[k] * lam[1] + a2[k] * lam[2])
        v = lo if v < lo else (hi if v > hi else v)
        f[k] = v
        r0 += v
        r1 += a1[k] * v
        r2 += a2[k] * v
    r0, r1, r2 = t0 - r0, t1 - r1, t2 - r2
    it = 0
    h = np.empty((3, 4))
    while max(abs(r0), abs(r1), abs(r2)) > tol and it < QP_MAX_ITER:
        h00 = h01 = h02 = h11 = h12 = h22 = 0.0
        for k in range(n):
            y = c[k] + w[k] * (lam[0] + a1[k] * lam[1] + a2[k] * lam[2])
            if lo < y < hi:
                h00 += w[k]
                h01 += w[k] * a1[k]
                h02 += w[k] * a2[k]
                h11 += w[k] * a1[k] * a1[k]
                h12 += w[k] * a1[k] * a2[k]
                h22 += w[k] * a2[k] * a2[k]
        e = QP_REGULARISATION
        h[0, 0], h[0, 1], h[0, 2], h[0, 3] = h00 + e * m00, h01 + e * m01, h02 + e * m02, r0
        h[1, 0], h[1, 1], h[1, 2], h[1, 3] = h01 + e * m01, h11 + e * m11, h12 + e * m12, r1
        h[2, 0], h[2, 1], h[2, 2], h[2, 3] = h02 + e * m02, h12 + e * m12, h22 + e * m22, r2
        for col in range(3):                       # Gaussian elimination, partial pivoting
            piv = col
            for rr in range(col + 1, 3):
                if abs(h[rr, col]) > abs(h[piv, col]):
                    piv = rr
            if piv != col:
                for cc in range(4):
                    h[col, cc], h[piv, cc] = h[piv, cc], h[col, cc]
            for rr in range(col + 1, 3):
                fac = h[rr, col] / h[col, col]
                for cc in range(col, 4):
                    h[rr, cc] -= fac * h[col, cc]
        d2 = h[2, 3] / h[2, 2]
        d1 = (h[1, 3] - h[1, 2] * d2) / h[1, 1]
        d0 = (h[0, 3] - h[0, 1] * d1 - h[0, 2] * d2) / h[0, 0]
        lam[3], lam[4], lam[5] = r0, r1, r2
        g0 = _qp_eval(c, w, a1, a2, lam, f, n)
        slope = r0 * d0 + r1 * d1 + r2 * d2
        step = 1.0
        accepted = False
        s0 = s1 = s2 = 0.0
        for _ in range(QP_MAX_HALVINGS):
            trial[0], trial[1], trial[2] = lam[0] + step * d0, lam[1] + step * d1, lam[2] + step * d2
            s0 = s1 = s2 = 0.0
            for k in range(n):
                v = c[k] + w[k] * (trial[0] + a1[k] * trial[1] + a2[k] * trial[2])
                v = lo if v < lo else (hi if v > hi else v)
                ft[k] = v
                s0 += v
                s1 += a1[k] * v
                s2 += a2[k] * v
            s0, s1, s2 = t0 - s0, t1 - s1, t2 - s2
            trial[3], trial[4], trial[5] = s0, s1, s2
            if _qp_eval(c, w, a1, a2, trial, ft, n) >= g0 + QP_ARMIJO * step * slope:
                accepted = True
                break
            step *= 0.5
        it += 1
        if not accepted:
            break
        lam[0], lam[1], lam[2] = trial[0], trial[1], trial[2]
        for k in range(n):
            f[k] = ft[k]
        r0, r1, r2 = s0, s1, s2
    lam[6] = max(abs(r0), abs(r1), abs(r2))
    return it


@njit("int64(float64[::1], float64[::1], float64[::1], boolean[::1], float64, float64, float64, float64, float64, "
      "float64, float64, float64, float64[::1], float64[::1])", cache=True, nogil=True)
def qp_bias(dx: np.ndarray, dy: np.ndarray, side: np.ndarray, active: np.ndarray, force_n: float,
            pitch_force_n: float, roll_split: float, length_m: float, gap_ref_m: float, k_mag: float, lo: float,
            hi: float, lam: np.ndarray, out: np.ndarray) -> int:
    """Controller (d)'s bias currents [A] into ``out`` (0 where inactive), as
    :func:`controller.allocation.qp_bias_currents`: the family's (unclipped) forces for F [N], F_q [N],
    alpha on the active magnets, projected into [lo, hi] [N] by :func:`qp_project` (``lam`` as there),
    then gap_ref sqrt(f / K). Returns the Newton iterations."""
    n_all = dx.shape[0]
    c, a1, a2, w, f = np.empty(n_all), np.empty(n_all), np.empty(n_all), np.empty(n_all), np.empty(n_all)
    half = length_m / 2
    quarter = length_m / 4
    n = 0
    for k in range(n_all):
        out[k] = 0.0
        if not active[k]:
            continue
        d = dx[k]
        share = 1.0 - abs(d) / half
        if share < 0.0:
            share = 0.0
        u = d / quarter
        au = abs(u)
        shape = 0.0
        if au < 2.0:
            sgn = 1.0 if u > 0 else (-1.0 if u < 0 else 0.0)
            shape = sgn * (1.0 - abs(au - 1.0))
        c[n] = (1.0 + side[k] * roll_split) * force_n * share - pitch_force_n * shape
        a1[n] = dy[k]
        a2[n] = -d
        w[n] = share + QP_WEIGHT_FLOOR
        n += 1
    if n == 0:
        lam[6] = 0.0
        return 0
    it = qp_project(c, a1, a2, w, lo, hi, lam, f, n)
    j = 0
    for k in range(n_all):
        if active[k]:
            v = f[j]
            out[k] = gap_ref_m * math.sqrt((v if v > 0.0 else 0.0) / k_mag)
            j += 1
    return it


@njit("void(float64[::1], boolean[::1], float64[::1], float64[::1], boolean[::1], float64, float64, float64, "
      "float64, float64[::1])", cache=True, nogil=True)
def pd_step(error: np.ndarray, active: np.ndarray, e_prev: np.ndarray, d: np.ndarray, was_active: np.ndarray,
            beta: float, dt: float, kp: float, kd: float, out: np.ndarray) -> None:
    """One step of :class:`controller.pd.GapPd` in place (state e_prev, d, was_active; PD current to
    ``out``), as :meth:`controller.pd.GapPd.step_reference`."""
    for k in range(error.shape[0]):
        on = active[k]
        e = error[k] if on else 0.0
        ep = e if (on and not was_active[k]) else e_prev[k]
        dk = d[k] + beta * ((e - ep) / dt - d[k])
        e_prev[k] = e
        d[k] = dk if on else 0.0
        was_active[k] = on
        out[k] = kp * e + kd * d[k] if on else 0.0


@njit("Tuple((int64, float64))(float64[::1], float64[::1], float64, float64, float64, boolean, boolean[::1], "
      "float64[::1], boolean[::1])", cache=True, nogil=True)
def active_set(gap: np.ndarray, mx: np.ndarray, x_cg: float, off_m: float, on_m: float, has_prev: bool,
               geometric: np.ndarray, dx_out: np.ndarray, active_out: np.ndarray) -> tuple[int, float]:
    """The geometric active set with edge hysteresis, updated in place (as
    :func:`controller.active_set.initial_active` without history, else
    :func:`controller.active_set.update_active`), dx_k = x_k - x_cg, and the magnets both geometric and
    with a finite reading; returns their count and the sum of their readings."""
    n = 0
    total = 0.0
    for k in range(mx.shape[0]):
        d = mx[k] - x_cg
        dx_out[k] = d
        ad = abs(d)
        g = ad < off_m if (not has_prev or geometric[k]) else ad < on_m
        geometric[k] = g
        a = g and math.isfinite(gap[k])
        active_out[k] = a
        if a:
            n += 1
            total += gap[k]
    return n, total


@njit("void(float64[::1], float64[::1], float64, boolean[::1], float64, float64[::1])", cache=True, nogil=True)
def command_currents(bias: np.ndarray, feedback: np.ndarray, scale: float, active: np.ndarray, i_max: float,
                     out: np.ndarray) -> None:
    """Coil commands: clip((bias + feedback) scale, 0, i_max) on the active magnets, 0 elsewhere."""
    for k in range(bias.shape[0]):
        if active[k]:
            v = (bias[k] + feedback[k]) * scale
            out[k] = 0.0 if v < 0.0 else (i_max if v > i_max else v)
        else:
            out[k] = 0.0


@njit("int64(float64[::1], boolean[::1])", cache=True, nogil=True)
def worst_error(error: np.ndarray, active: np.ndarray) -> int:
    """Index of the largest |error| among the active magnets (0 if none), as
    argmax(where(active, |error|, -1))."""
    best, worst = -1.0, 0
    for k in range(error.shape[0]):
        v = abs(error[k]) if active[k] else -1.0
        if v > best:
            best, worst = v, k
    return worst


# --- the fused control period ----------------------------------------------------------------------------
# The controller's per-magnet state lives in two arrays it owns, one row per quantity (index = magnet):
# ``fw`` (float64) and ``bw`` (boolean). The rows, and the entries of the parameter vector ``pv``:
(F_MX, F_MY, F_SIDE, F_GAP, F_DX, F_DZ, F_ERROR, F_BIAS, F_FEEDBACK, F_COMMAND, F_GATE, F_LOCAL, F_PD_E_PREV,
 F_PD_D, F_FB_HELD) = range(15)
N_FROWS = 15
"""fw rows: magnet x [m], magnet y [m], side (+1 left, -1 right), the period's working gap [m] (NaN =
no reading), dx = x_k - x_cg [m], dz = gap_nom - gap [m], gap error [m], bias current [A], feedback
current [A], coil command [A], the plausibility gate's leaky count [-], the local integrators' current [A]
(an input, used only with ``local``), the PD's previous error [m] and filtered derivative [m/s], the
feedback current [A] of the magnet's last measured period (what a magnet on a predicted gap holds)."""
B_GEOMETRIC, B_ACTIVE, B_MEASURED, B_VIRTUAL, B_MASKED, B_NEWLY, B_NONE, B_PD_WAS_ACTIVE = range(8)
N_BROWS = 8
"""bw rows: under the tray (edge hysteresis), active (geometric with a reading), measured (active on a
real reading), on a virtual (predicted) gap, masked by the gate (latched), masked this period, all False,
the PD's was-active."""
L_COMMAND, L_BIAS = range(2)
"""Rows of each slot of the delay line's float block: the command [A] and the bias currents [A]."""
(P_GAP_NOM, P_VIRTUAL_HALF, P_EDGE_OFF, P_EDGE_ON, P_MIN_VALID, P_GATE_M, P_GATE_COUNT, P_GATE_DECAY, P_R_VAR,
 P_K_MAG, P_I_MAX, P_DT, P_LENGTH, P_WEIGHT, P_PD_BETA, P_PD_DT, P_KP, P_KD, P_QP_HEADROOM, P_MIN_EST) = range(20)
N_PARAMS = 20
"""pv entries: gap_nom [m], |dx| limit of a virtual sensor [m], edge off/on thresholds [m], min valid
sensors, gate threshold [m], gate count, gate decay, measurement variance R [m^2], K_mag [N m^2/A^2],
current limit [A], control period [s], tray length [m], tray weight [N], PD derivative filter beta,
PD dt [s], Kp [A/m], Kd [A s/m], the QP allocation's current headroom [A], min sensors for the estimator
(with the rows spanning the pose)."""
ALLOC_UNIFORM, ALLOC_FAMILY, ALLOC_QP = range(3)
"""act_period's ``allocation``: controller (a)'s uniform bias, the paper's family (b, c), the family
projected into the coil limits (d, ``pose-qp``)."""
N_QP_STATE = 7
"""The QP state block: multipliers (warm start) [0:3], scratch [3:6], last max |residual| [N, N m] [6]."""
OBSERVABLE_DET = 1e-12
"""The measured rows [1, dy_k, -dx_k] span heave, roll and pitch when det(sum w w^T) exceeds this [m^4]:
three sensors at distinct places of a 1 m tray give 1e-3 or more, a degenerate set (one side only, or
all at one dx) gives rounding, 1e-17."""


@njit("boolean(boolean[::1], float64[::1], float64[::1], float64)", cache=True, nogil=True)
def pose_observable(on: np.ndarray, dx: np.ndarray, dy: np.ndarray, min_count: float) -> bool:
    """Whether the readings where ``on`` (at offsets dx_k, dy_k [m]) pin heave, roll and pitch: at least
    ``min_count`` of them, with rows [1, dy_k, -dx_k] of rank 3 (det of the normal matrix above
    OBSERVABLE_DET). The estimator stays corrected by them, so its prediction may stand in for a missing
    reading (a virtual sensor)."""
    a00 = a01 = a02 = a11 = a12 = a22 = 0.0
    n = 0
    for k in range(on.shape[0]):
        if on[k]:
            w1, w2 = dy[k], -dx[k]
            a00 += 1.0
            a01 += w1
            a02 += w2
            a11 += w1 * w1
            a12 += w1 * w2
            a22 += w2 * w2
            n += 1
    if n < min_count or n < 3:
        return False
    det = a00 * (a11 * a22 - a12 * a12) - a01 * (a01 * a22 - a12 * a02) + a02 * (a01 * a12 - a11 * a02)
    return det > OBSERVABLE_DET


@njit("boolean(float64[::1], boolean[::1], float64[::1], float64[::1], float64[::1])", cache=True, nogil=True)
def plane_fit(value: np.ndarray, on: np.ndarray, dx: np.ndarray, dy: np.ndarray, out: np.ndarray) -> bool:
    """Least-squares rigid-body fit value_k = c0 + c1 dy_k - c2 dx_k over the readings where ``on``
    (normal equations, Cramer's rule) into ``out`` (c0, c1, c2): with value = dz (or minus a gap error)
    that is the pose (heave [m], roll, pitch [rad]) the readings say. False (out untouched) with fewer
    than 3 readings or rows that do not span the pose (:data:`OBSERVABLE_DET`)."""
    a00 = a01 = a02 = a11 = a12 = a22 = b0 = b1 = b2 = 0.0
    n = 0
    for k in range(on.shape[0]):
        if on[k]:
            w1, w2, v = dy[k], -dx[k], value[k]
            a00 += 1.0
            a01 += w1
            a02 += w2
            a11 += w1 * w1
            a12 += w1 * w2
            a22 += w2 * w2
            b0 += v
            b1 += w1 * v
            b2 += w2 * v
            n += 1
    det = a00 * (a11 * a22 - a12 * a12) - a01 * (a01 * a22 - a12 * a02) + a02 * (a01 * a12 - a11 * a02)
    if n < 3 or not det > OBSERVABLE_DET:
        return False
    out[0] = (b0 * (a11 * a22 - a12 * a12) - a01 * (b1 * a22 - a12 * b2) + a02 * (b1 * a12 - a11 * b2)) / det
    out[1] = (a00 * (b1 * a22 - a12 * b2) - b0 * (a01 * a22 - a12 * a02) + a02 * (a01 * b2 - b1 * a02)) / det
    out[2] = (a00 * (a11 * b2 - b1 * a12) - a01 * (a01 * b2 - b1 * a02) + b0 * (a01 * a12 - a11 * a02)) / det
    return True


@njit("int64(float64[::1], float64[::1], boolean[::1], float64[::1], float64[::1], boolean[::1], float64, float64, "
      "float64, float64, float64[::1])", cache=True, nogil=True)
def stopping_gap(gap: np.ndarray, error: np.ndarray, on: np.ndarray, e_prev: np.ndarray, d: np.ndarray,
                 was_active: np.ndarray, beta: float, dt: float, reaction_s: float, g_acc: float,
                 out: np.ndarray) -> int:
    """The gap [m] each magnet where ``on`` would still close to if the coils were switched off now: its
    gap minus what it closes at its present speed v (the PD's derivative filter advanced by this period's
    error, as :func:`pd_step` will: state e_prev, d, was_active, filter factor beta, period dt [s]) over
    the reaction time ``reaction_s`` [s] (command delay and coil decay), and then v^2 / (2 g) while only
    gravity ``g_acc`` [m/s^2] decelerates it (a tray rising into the magnets is stopped by nothing else).
    Returns the index of the smallest (-1 if none is on) and puts (that gap [m], its closing speed [m/s])
    into ``out``."""
    best, k_best, v_best = math.inf, -1, 0.0
    for k in range(gap.shape[0]):
        if not on[k]:
            continue
        e = error[k]
        ep = e_prev[k] if was_active[k] else e
        dk = d[k] + beta * ((e - ep) / dt - d[k])
        v = -dk if dk < 0.0 else 0.0          # closing (the gap shrinking) [m/s]
        g = gap[k] - v * reaction_s - v * v / (2.0 * g_acc)
        if g < best:
            best, k_best, v_best = g, k, v
    out[0], out[1] = best, v_best
    return k_best


@njit("int64(float64[::1], float64[::1], float64[::1], float64[::1], boolean[::1], boolean[::1], float64[::1], "
      "float64[::1])", cache=True, nogil=True)
def gate_sensors(gap: np.ndarray, dx: np.ndarray, dy: np.ndarray, gate: np.ndarray, measured: np.ndarray,
                 newly: np.ndarray, pv: np.ndarray, fit: np.ndarray) -> int:
    """The sensor plausibility gate of
    :meth:`controller.tray_controller.ReferenceTrayController._gate_sensors`: the least-squares plane
    dz = c0 + c1 dy - c2 dx through the measured readings (3x3 normal equations, Gaussian elimination
    with partial pivoting), the leaky count ``gate`` of the worst-fitting one up by
    1 if it is off by more than pv[P_GATE_M] [m], every other one down by pv[P_GATE_DECAY] (floored at 0);
    ``newly`` marks the sensors whose count reaches pv[P_GATE_COUNT]. Nothing with fewer than
    pv[P_MIN_VALID] readings. ``fit`` (length 3) receives the plane's coefficients (scratch). Returns the
    index of the worst-fitting reading if it is off by more than pv[P_GATE_M] (this period's outlier),
    else -1."""
    n_all = gap.shape[0]
    gap_nom = pv[P_GAP_NOM]
    count = 0
    for k in range(n_all):
        newly[k] = False
        if measured[k]:
            count += 1
    if count < pv[P_MIN_VALID]:
        return -1
    a = np.zeros((3, 4))     # [A | b] of the normal equations A c = b, A = sum w w^T, b = sum w dz
    for k in range(n_all):
        if measured[k]:
            w0, w1, w2 = 1.0, dy[k], -dx[k]
            dz = gap_nom - gap[k]
            a[0, 0] += w0 * w0
            a[0, 1] += w0 * w1
            a[0, 2] += w0 * w2
            a[1, 1] += w1 * w1
            a[1, 2] += w1 * w2
            a[2, 2] += w2 * w2
            a[0, 3] += w0 * dz
            a[1, 3] += w1 * dz
            a[2, 3] += w2 * dz
    a[1, 0], a[2, 0], a[2, 1] = a[0, 1], a[0, 2], a[1, 2]
    for col in range(3):
        piv = col
        for r in range(col + 1, 3):
            if abs(a[r, col]) > abs(a[piv, col]):
                piv = r
        if piv != col:
            for c in range(4):
                a[col, c], a[piv, c] = a[piv, c], a[col, c]
        for r in range(col + 1, 3):
            f = a[r, col] / a[col, col]
            for c in range(col, 4):
                a[r, c] -= f * a[col, c]
    for r in range(2, -1, -1):
        acc = a[r, 3]
        for c in range(r + 1, 3):
            acc -= a[r, c] * fit[c]
        fit[r] = acc / a[r, r]
    worst, worst_res = -1, -1.0
    for k in range(n_all):
        if measured[k]:
            res = abs((gap_nom - gap[k]) - (fit[0] + fit[1] * dy[k] + fit[2] * (-dx[k])))
            if res > worst_res:       # the first of equal ones, as argmax
                worst, worst_res = k, res
    flag = worst_res > pv[P_GATE_M]
    for k in range(n_all):
        if measured[k]:
            g = gate[k] + (1.0 if (flag and k == worst) else -pv[P_GATE_DECAY])
            gate[k] = g if g > 0.0 else 0.0
            newly[k] = gate[k] >= pv[P_GATE_COUNT]
    return worst if flag else -1


@njit("Tuple((int64, float64, int64, int64, int64, boolean, int64, int64, boolean))(float64[::1], float64, boolean, "
      "boolean, boolean, boolean, float64, float64[:, ::1], boolean[:, ::1], float64[::1], float64[::1], "
      "float64[:, ::1])", cache=True, nogil=True)
def sense_period(gap_in: np.ndarray, x_cg: float, kf_on: bool, levitated: bool, has_prev: bool,
                 ride_through: bool, gap_ref: float, fw: np.ndarray, bw: np.ndarray, pv: np.ndarray,
                 x: np.ndarray, P: np.ndarray) -> tuple[int, float, int, int, int, bool, int, int, bool]:
    """The sensing half of a control period, in place on the controller's rows ``fw``/``bw`` (see
    F_*/B_*) and the Kalman state (x, P), as the reference controller's period
    (:meth:`controller.tray_controller.ReferenceTrayController.step`) does it:

    readings ``gap_in`` [m] with the masked sensors taken out; with the filter running (``kf_on``) and
    the tray ``levitated``, a virtual gap (the prior's surface height) for a magnet under the tray
    (|dx| below the edge rule's off threshold, pv[P_VIRTUAL_HALF]) without a reading; the active set at
    x_cg [m] (edge hysteresis, :func:`active_set`); virtual gaps dropped again unless the real ones pin
    the estimate (:func:`pose_observable`; in every levitated state, ramps included) or the controller
    rides a short outage through on the prediction (``ride_through``: a whole side's sample frame missing
    for a few periods must not switch that side off); the plausibility
    gate (:func:`gate_sensors`, levitated only; masks latch in B_MASKED): a sensor masked now, and this
    period's outlier, run on the predicted gap too while the rest pin the estimate (a masked one is
    dropped otherwise, an outlier stays measured); the Kalman update with the measured ones
    (:func:`kf_update`, only with ``kf_on``, at least 3 and levitated); the gap errors against gap_ref [m].

    Returns (readings under the tray before the virtual/gate steps and the sum of their gaps [m] (for the
    last-gap memory), final active count, measured count, sensors masked now, virtual gaps in use, index
    of the largest measured |error| (:func:`worst_error`), readings of magnets outside the active set
    (the plate is over them: one entering or leaving at the edge, between the on and off thresholds),
    whether virtual gaps were needed that the measured ones do not pin (kept only with ``ride_through``))."""
    n_all = gap_in.shape[0]
    gap, dx, dz, error = fw[F_GAP], fw[F_DX], fw[F_DZ], fw[F_ERROR]
    mx, my = fw[F_MX], fw[F_MY]
    masked, virtual, measured, active = bw[B_MASKED], bw[B_VIRTUAL], bw[B_MEASURED], bw[B_ACTIVE]
    gap_nom = pv[P_GAP_NOM]
    n_virtual = 0
    for k in range(n_all):
        gap[k] = math.nan if masked[k] else gap_in[k]
        d = mx[k] - x_cg
        fill = False
        if kf_on and levitated and not math.isfinite(gap[k]) and abs(d) < pv[P_VIRTUAL_HALF]:
            gap[k] = gap_nom - ((x[0] + x[2] * my[k]) - x[4] * d)
            fill = True
            n_virtual += 1
        virtual[k] = fill
    n_first, gap_sum = active_set(gap, mx, x_cg, pv[P_EDGE_OFF], pv[P_EDGE_ON], has_prev, bw[B_GEOMETRIC], dx,
                                  active)
    n_active = n_first
    n_measured = 0
    n_edge = 0
    for k in range(n_all):
        measured[k] = active[k] and not virtual[k]
        if measured[k]:
            n_measured += 1
        elif not active[k] and not masked[k] and math.isfinite(gap_in[k]):
            n_edge += 1
    unpinned = n_virtual > 0 and not pose_observable(measured, dx, my, pv[P_MIN_EST])
    if unpinned and not ride_through:
        # predicted gaps only while the real ones pin the estimate (in every levitated state: on the lift
        # and landing ramps too, so the active set does not change when a ramp starts), or for the
        # ride-through of a short outage
        for k in range(n_all):
            if virtual[k]:
                if active[k]:
                    n_active -= 1
                    active[k] = False
                gap[k] = math.nan
                virtual[k] = False
        n_virtual = 0
    n_newly = 0
    if levitated and kf_on and n_measured:
        newly = bw[B_NEWLY]
        suspect = gate_sensors(gap, dx, my, fw[F_GATE], measured, newly, pv, np.empty(3))
        n_out = 0
        for k in range(n_all):
            if newly[k]:
                masked[k] = True
                n_newly += 1
            if newly[k] or k == suspect:
                measured[k] = False
                n_out += 1
        if n_out:
            n_measured -= n_out
            keep = pose_observable(measured, dx, my, pv[P_MIN_EST])
            for k in range(n_all):
                if not (newly[k] or k == suspect):
                    continue
                if keep:     # on the gap the prior predicts, as a lost sensor
                    gap[k] = gap_nom - ((x[0] + x[2] * my[k]) - x[4] * dx[k])
                    virtual[k] = True
                    n_virtual += 1
                elif newly[k]:
                    gap[k] = math.nan
                    active[k] = False
                    n_active -= 1
                else:        # an outlier the estimate cannot do without stays measured
                    measured[k] = True
                    n_measured += 1
    for k in range(n_all):
        dz[k] = gap_nom - gap[k]
        error[k] = gap[k] - gap_ref
    if levitated and n_measured >= 3 and kf_on:
        kf_update(x, P, dz, dx, my, measured, pv[P_R_VAR])
    return (n_first, gap_sum, n_active, n_measured, n_newly, n_virtual > 0, worst_error(error, measured), n_edge,
            unpinned)


@njit("int64(int64, boolean, boolean, boolean, boolean, int64, float64, float64, float64, float64, float64, "
      "float64[:, ::1], boolean[:, ::1], float64[::1], float64[:, :, ::1], boolean[:, ::1], int64, float64[::1], "
      "float64[:, ::1], float64[:, ::1], float64[:, ::1], float64[::1])", cache=True, nogil=True)
def act_period(allocation: int, levitated: bool, on_virtual: bool, local: bool, kf_on: bool, n_active: int,
               force_n: float, pitch_force_n: float, roll_split: float, gap_ref: float, scale: float,
               fw: np.ndarray, bw: np.ndarray, pv: np.ndarray, line: np.ndarray, line_active: np.ndarray,
               period: int, x: np.ndarray, P: np.ndarray, m_inv: np.ndarray, Q: np.ndarray,
               qp: np.ndarray) -> int:
    """The acting half of a control period, after :func:`sense_period` (same rows), as the reference
    controller's period (:meth:`controller.tray_controller.ReferenceTrayController.step`) does it:

    bias currents on the active magnets (``allocation`` ALLOC_UNIFORM: controller (a)'s one current for
    n_active magnets; ALLOC_FAMILY: :func:`triangular_bias` for the virtual inputs F [N], F_q [N], alpha;
    ALLOC_QP: :func:`qp_bias`, the same family projected into the coil limits at gap_ref with the headroom
    pv[P_QP_HEADROOM], warm-started from and updating the state block ``qp`` (N_QP_STATE)); the PD
    (:func:`pd_step`, state in rows F_PD_*, B_PD_WAS_ACTIVE; with every magnet inactive unless
    ``levitated``) plus F_LOCAL if ``local``; the clipped commands at coil scale ``scale``
    (:func:`command_currents`), a magnet on a virtual gap (``on_virtual``) at its scaled bias plus its held
    feedback (F_FB_HELD, the PD running on measured magnets only, B_MEASURED); 0 A
    unless levitated. Then the delay line of applied commands (D = line.shape[0] slots of [command, bias]
    (rows L_*) and line_active; slot ``period`` mod D holds the oldest, written D periods ago; D = 0: no
    delay) and, with ``kf_on``, the Kalman predict with the command that acts over the next period
    (:func:`kf_predict`, about gap_ref [m] and the current dx). Returns the QP's Newton iterations (0 for
    the other allocations)."""
    n_all = fw.shape[1]
    dx, bias, feedback, command = fw[F_DX], fw[F_BIAS], fw[F_FEEDBACK], fw[F_COMMAND]
    active = bw[B_ACTIVE]
    iterations = 0
    if allocation == ALLOC_UNIFORM:
        share = 0.0
        if n_active > 0:
            share = gap_ref * math.sqrt(pv[P_WEIGHT] / (n_active * pv[P_K_MAG]))
        for k in range(n_all):
            bias[k] = share if active[k] else 0.0
    elif allocation == ALLOC_QP:
        k_mag, i_max, head = pv[P_K_MAG], pv[P_I_MAX], pv[P_QP_HEADROOM]
        top = i_max - head if i_max - head > head else head
        iterations = qp_bias(dx, fw[F_MY], fw[F_SIDE], active, force_n, pitch_force_n, roll_split, pv[P_LENGTH],
                             gap_ref, k_mag, k_mag * (head / gap_ref) ** 2, k_mag * (top / gap_ref) ** 2, qp, bias)
    else:
        triangular_bias(dx, fw[F_SIDE], active, force_n, pitch_force_n, roll_split, pv[P_LENGTH], gap_ref,
                        pv[P_K_MAG], bias)
    i_max = pv[P_I_MAX]
    held = fw[F_FB_HELD]
    if levitated:
        # The PD on real readings only: a magnet on a predicted gap restarts its derivative when its reading
        # returns (no step from the prediction to the reading, in the command or in the trip's speed).
        measured = bw[B_MEASURED]
        pd_step(fw[F_ERROR], measured, fw[F_PD_E_PREV], fw[F_PD_D], bw[B_PD_WAS_ACTIVE], pv[P_PD_BETA],
                pv[P_PD_DT], pv[P_KP], pv[P_KD], feedback)
        if local:
            lc = fw[F_LOCAL]
            for k in range(n_all):
                feedback[k] = feedback[k] + lc[k]
        for k in range(n_all):
            if measured[k]:
                held[k] = feedback[k]
            elif not active[k]:
                held[k] = 0.0
        command_currents(bias, feedback, scale, active, i_max, command)
        if on_virtual:
            # A magnet on a predicted gap: its share's current at that gap plus the feedback of its last
            # reading, held (the load's share it carried: without it a side whose sample frame was lost
            # sank onto its pads in 18 ms), no feedback on the prediction.
            virtual, gap = bw[B_VIRTUAL], fw[F_GAP]
            for k in range(n_all):
                if active[k] and virtual[k]:
                    v = (bias[k] + held[k]) * scale * (gap[k] / gap_ref)
                    command[k] = 0.0 if v < 0.0 else (v if v < i_max else i_max)
    else:
        for k in range(n_all):
            held[k] = 0.0
        pd_step(fw[F_ERROR], bw[B_NONE], fw[F_PD_E_PREV], fw[F_PD_D], bw[B_PD_WAS_ACTIVE], pv[P_PD_BETA],
                pv[P_PD_DT], pv[P_KP], pv[P_KD], feedback)
        for k in range(n_all):
            command[k] = 0.0
    # the one-sample (in general: D-sample) delay of the applied commands
    depth = line.shape[0]
    slot = period % depth if depth else 0
    if depth == 0:
        a_cmd, a_bias, a_active = command, bias, active
    else:
        a_cmd, a_bias, a_active = line[slot, L_COMMAND], line[slot, L_BIAS], line_active[slot]
    if kf_on:
        any_on = False
        for k in range(n_all):
            if a_active[k]:
                any_on = True
                break
        if any_on:
            kf_predict(x, P, dx, fw[F_MY], a_bias, a_cmd, a_active, gap_ref, pv[P_GAP_NOM], pv[P_K_MAG], m_inv,
                       pv[P_DT], Q)
    if depth:
        for k in range(n_all):
            line[slot, L_COMMAND, k] = command[k]
            line[slot, L_BIAS, k] = bias[k]
            line_active[slot, k] = active[k]
    return iterations
