"""Compiled (numba) kernels of the controller's hot path: the Kalman filter's fused predict (linear model,
zero-order-hold discretisation, propagation) and its fixed-structure update, the per-magnet force
allocation with its bias currents, and the gap PD.

The readable definitions stay in numpy: :func:`controller.kalman.linear_model`,
:func:`controller.kalman.discretize` with filterpy's ``KalmanFilter.predict``/``update`` (Joseph form),
:func:`controller.allocation.nominal_forces` and :func:`controller.allocation.bias_currents`, and
:meth:`controller.pd.GapPd.step_reference`. These kernels compute the same expressions element by
element; ``tests/controller/test_kernels.py`` holds each to its reference (1e-12 relative, the rounding
of a different summation order), and a closed-loop test runs the whole controller both ways.

Why compiled: each period's work is a few hundred numpy calls on arrays of 3 to 20 elements, so the
cost was call overhead (about 1 us a call), not arithmetic. Compiled eagerly at import for the
signatures below and cached on disk (``cache=True``).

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
