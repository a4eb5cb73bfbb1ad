"""Compiled (numba) kernels of the tray plant's hot path: one RK4 step of the rigid body with its magnets,
landing pads, magnet-face stop and first-order current loops.

The readable definition is the numpy code of :class:`plantsim.tray.TrayPlant` (``_wrench`` and
``step_reference``); these kernels compute the same expressions magnet by magnet, in scalar loops, so a
period costs two kernel calls instead of about a hundred numpy calls on 3- to 20-element arrays (which
is where the time went: call overhead, not arithmetic). ``tests/plantsim/test_kernels.py`` holds the
kernel to the numpy reference to rounding (1e-12 relative).

Pure functions of explicit arrays; the outputs are written into arrays the caller passes. Compiled
eagerly at import for the signatures below and cached on disk (``cache=True``): the first import on a
machine compiles (a few seconds, once), later imports load the cache.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# Layout of the float64 constants vector ``c`` (built once by TrayPlant).
C_HALF_L, C_HALF_W, C_K_MAG, C_GAP_NOM, C_MIN_GAP, C_PAD_FLOOR, C_CONTACT, C_PAD_K, C_PAD_C, C_TAU, C_I_MAX = range(11)
N_CONST = 11


@njit("UniTuple(float64, 3)(float64, float64, float64, float64, float64, float64, float64[::1], float64[::1], "
      "float64[::1], float64[::1], float64[::1], float64[::1], boolean, float64[::1])",
      cache=True, nogil=True)
def wrench(z: float, p: float, q: float, vz: float, vp: float, vq: float, cur: np.ndarray, dx: np.ndarray,
           my: np.ndarray, gravity: np.ndarray, c: np.ndarray, pad_xy: np.ndarray,
           want_forces: bool, forces: np.ndarray) -> tuple[float, float, float]:
    """Generalised force (z, p, q) on the tray; the magnet forces go to ``forces`` if ``want_forces``.

    ``dx`` are the offsets x_k - x_cg; ``pad_xy`` is (x, y) of the four pads, flattened.
    """
    half_l, half_w = c[C_HALF_L], c[C_HALF_W]
    k_mag, gap_nom, min_gap = c[C_K_MAG], c[C_GAP_NOM], c[C_MIN_GAP]
    contact = c[C_CONTACT]
    tilt = abs(p) * half_w + abs(q) * half_l
    stop = z + tilt > contact
    qz, qp, qq = gravity[0], gravity[1], gravity[2]
    for k in range(dx.shape[0]):
        d = dx[k]
        covered = abs(d) < half_l
        f = 0.0
        dz = z + p * my[k] + q * (-d)
        if covered:
            g = gap_nom - dz
            if g < min_gap:
                g = min_gap
            r = cur[k] / g
            f = k_mag * (r * r)
            if stop and dz > contact:
                f_stop = -c[C_PAD_K] * (dz - contact)
                qz += f_stop
                qp += f_stop * my[k]
                qq += f_stop * (-d)
        if want_forces:
            forces[k] = f
        qz += f
        qp += f * my[k]
        qq += f * (-d)
    if z - tilt < c[C_PAD_FLOOR]:
        for j in range(4):
            px, py = pad_xy[2 * j], pad_xy[2 * j + 1]
            corner = z + p * py + q * (-px)
            corner_rate = vz + vp * py + vq * (-px)
            pen = c[C_PAD_FLOOR] - corner
            if pen > 0:
                fp = c[C_PAD_K] * pen - c[C_PAD_C] * corner_rate
                if fp > 0:
                    qz += fp
                    qp += fp * py
                    qq += fp * (-px)
    return qz, qp, qq


@njit(cache=True, nogil=True)
def _rk4(pose: np.ndarray, rate: np.ndarray, i0: np.ndarray, command: np.ndarray, dt: float, x_cg: float,
         mx: np.ndarray, my: np.ndarray, gravity: np.ndarray, m_inv: np.ndarray, c: np.ndarray,
         pad_xy: np.ndarray, pose_out: np.ndarray, rate_out: np.ndarray, cur_out: np.ndarray,
         forces_out: np.ndarray) -> None:
    """The body of :func:`rk4_step` (outputs must not alias inputs), shared with :func:`advance_period`."""
    n = mx.shape[0]
    i_max = c[C_I_MAX]
    decay_half = math.exp(-0.5 * dt / c[C_TAU])
    decay_full = decay_half * decay_half
    dx = np.empty(n)
    i_half = np.empty(n)
    for k in range(n):
        dx[k] = mx[k] - x_cg
        t = command[k]
        if t < 0.0:
            t = 0.0
        elif t > i_max:
            t = i_max
        i_half[k] = t + (i0[k] - t) * decay_half
        cur_out[k] = t + (i0[k] - t) * decay_full
    z0, p0, q0 = pose[0], pose[1], pose[2]
    vz0, vp0, vq0 = rate[0], rate[1], rate[2]
    h = 0.5 * dt
    # stage 1 (also the forces returned)
    g0, g1, g2 = wrench(z0, p0, q0, vz0, vp0, vq0, i0, dx, my, gravity, c, pad_xy, True, forces_out)
    a1z = m_inv[0, 0] * g0 + m_inv[0, 1] * g1 + m_inv[0, 2] * g2
    a1p = m_inv[1, 0] * g0 + m_inv[1, 1] * g1 + m_inv[1, 2] * g2
    a1q = m_inv[2, 0] * g0 + m_inv[2, 1] * g1 + m_inv[2, 2] * g2
    # stage 2
    z2, p2, q2 = z0 + h * vz0, p0 + h * vp0, q0 + h * vq0
    vz2, vp2, vq2 = vz0 + h * a1z, vp0 + h * a1p, vq0 + h * a1q
    g0, g1, g2 = wrench(z2, p2, q2, vz2, vp2, vq2, i_half, dx, my, gravity, c, pad_xy, False, forces_out)
    a2z = m_inv[0, 0] * g0 + m_inv[0, 1] * g1 + m_inv[0, 2] * g2
    a2p = m_inv[1, 0] * g0 + m_inv[1, 1] * g1 + m_inv[1, 2] * g2
    a2q = m_inv[2, 0] * g0 + m_inv[2, 1] * g1 + m_inv[2, 2] * g2
    # stage 3
    z3, p3, q3 = z0 + h * vz2, p0 + h * vp2, q0 + h * vq2
    vz3, vp3, vq3 = vz0 + h * a2z, vp0 + h * a2p, vq0 + h * a2q
    g0, g1, g2 = wrench(z3, p3, q3, vz3, vp3, vq3, i_half, dx, my, gravity, c, pad_xy, False, forces_out)
    a3z = m_inv[0, 0] * g0 + m_inv[0, 1] * g1 + m_inv[0, 2] * g2
    a3p = m_inv[1, 0] * g0 + m_inv[1, 1] * g1 + m_inv[1, 2] * g2
    a3q = m_inv[2, 0] * g0 + m_inv[2, 1] * g1 + m_inv[2, 2] * g2
    # stage 4
    z4, p4, q4 = z0 + dt * vz3, p0 + dt * vp3, q0 + dt * vq3
    vz4, vp4, vq4 = vz0 + dt * a3z, vp0 + dt * a3p, vq0 + dt * a3q
    g0, g1, g2 = wrench(z4, p4, q4, vz4, vp4, vq4, cur_out, dx, my, gravity, c, pad_xy, False, forces_out)
    a4z = m_inv[0, 0] * g0 + m_inv[0, 1] * g1 + m_inv[0, 2] * g2
    a4p = m_inv[1, 0] * g0 + m_inv[1, 1] * g1 + m_inv[1, 2] * g2
    a4q = m_inv[2, 0] * g0 + m_inv[2, 1] * g1 + m_inv[2, 2] * g2
    w = dt / 6
    pose_out[0] = z0 + w * (vz0 + 2 * vz2 + 2 * vz3 + vz4)
    pose_out[1] = p0 + w * (vp0 + 2 * vp2 + 2 * vp3 + vp4)
    pose_out[2] = q0 + w * (vq0 + 2 * vq2 + 2 * vq3 + vq4)
    rate_out[0] = vz0 + w * (a1z + 2 * a2z + 2 * a3z + a4z)
    rate_out[1] = vp0 + w * (a1p + 2 * a2p + 2 * a3p + a4p)
    rate_out[2] = vq0 + w * (a1q + 2 * a2q + 2 * a3q + a4q)


@njit("void(float64[::1], float64[::1], float64[::1], float64[::1], float64, float64, float64[::1], "
      "float64[::1], float64[::1], float64[:, ::1], float64[::1], float64[::1], "
      "float64[::1], float64[::1], float64[::1], float64[::1])", cache=True, nogil=True)
def rk4_step(pose: np.ndarray, rate: np.ndarray, i0: np.ndarray, command: np.ndarray, dt: float, x_cg: float,
             mx: np.ndarray, my: np.ndarray, gravity: np.ndarray, m_inv: np.ndarray, c: np.ndarray,
             pad_xy: np.ndarray, pose_out: np.ndarray, rate_out: np.ndarray, cur_out: np.ndarray,
             forces_out: np.ndarray) -> None:
    """One classical RK4 step of (pose, rate) over dt with the exact current-loop solution; x_cg fixed over
    the step (the caller passes its mid-step value). Writes the new pose, rate and currents, and the magnet
    forces at the start of the step. Mirrors :meth:`plantsim.tray.TrayPlant.step_reference`."""
    _rk4(pose, rate, i0, command, dt, x_cg, mx, my, gravity, m_inv, c, pad_xy, pose_out, rate_out, cur_out,
         forces_out)


@njit("void(float64[::1], float64[::1], float64[::1], float64, float64, float64, float64[::1], boolean[::1])",
      cache=True, nogil=True)
def surface_gaps(pose: np.ndarray, mx: np.ndarray, my: np.ndarray, x_cg: float, gap_nom: float, half_l: float,
                 gap_out: np.ndarray, covered_out: np.ndarray) -> None:
    """True gap under every magnet, gap_nom - (z + p y_k - q dx_k), and whether the plate covers it
    (|dx_k| < L/2), as :func:`plantsim.tray.gaps` and :func:`plantsim.tray.covered`."""
    z, p, q = pose[0], pose[1], pose[2]
    for k in range(mx.shape[0]):
        d = mx[k] - x_cg
        covered_out[k] = abs(d) < half_l
        gap_out[k] = gap_nom - (z + p * my[k] - q * d)


# --- the emulator's period, fused ---------------------------------------------------------------------
# Layout of the plant pack ``pk`` (built once per TrayPlant, :attr:`plantsim.tray.TrayPlant.pack`): the
# constants vector c, the generalised gravity force, M^-1 (row-major), the pads' (x, y), then x_k and y_k
# of the n magnets. Layout of the emulator state ``st``: pose (z, p, q), rate, then the n coil currents.
P_CONST, P_GRAV, P_MINV, P_PAD, P_MX = 0, N_CONST, N_CONST + 3, N_CONST + 12, N_CONST + 20
S_POSE, S_RATE, S_CUR = 0, 3, 6
# Sensor constants ``sc``: gap noise rms [m], x noise rms [m], gap LSB [m].
SC_GAP_NOISE, SC_X_NOISE, SC_GAP_LSB = 0, 1, 2


@njit("float64(float64[::1], float64[::1], float64, float64[::1], float64[::1], float64[::1], int64, "
      "float64[::1])", cache=True, nogil=True)
def sample_sensors(pk: np.ndarray, st: np.ndarray, x_cg: float, bias: np.ndarray, sc: np.ndarray,
                   normals: np.ndarray, at: int, out: np.ndarray) -> float:
    """Every sensor at one instant: the n gap readings [m] (true gap + bias + noise where covered, NaN
    elsewhere) to ``out[:n]``, the same quantised to the gap LSB to ``out[n:2n]``; returns the x reading
    [m]. The standard normal draws are ``normals[at:at + n]`` for the gaps, then ``normals[at + n]`` for
    x, as :class:`plantsim.sensors.SensorBank` draws them; the expressions are those of
    :func:`surface_gaps`, :meth:`SensorBank.sample_gaps`, :meth:`SensorBank.sample_x` and
    :func:`drivers.nodes.quantize`, in the same order (bit-identical, tested)."""
    n = bias.shape[0]
    half_l, gap_nom = pk[P_CONST + C_HALF_L], pk[P_CONST + C_GAP_NOM]
    z, p, q = st[S_POSE], st[S_POSE + 1], st[S_POSE + 2]
    gap_noise, lsb = sc[SC_GAP_NOISE], sc[SC_GAP_LSB]
    for k in range(n):
        d = pk[P_MX + k] - x_cg
        if abs(d) < half_l:
            g = gap_nom - (z + p * pk[P_MX + n + k] - q * d)
            r = g + bias[k] + normals[at + k] * gap_noise
            out[k] = r
            out[n + k] = np.rint(r / lsb) * lsb
        else:
            out[k] = np.nan
            out[n + k] = np.nan
    return x_cg + normals[at + n] * sc[SC_X_NOISE]


def work_size(n: int) -> int:
    """Length of the work array of :func:`advance_period` for n magnets: the set-points [A] (n), the
    magnet forces [N] (n), the truth at the start (2 n + 3: gaps, pose, currents), then scratch (2 n + 6)."""
    return 6 * n + 9


@njit("void(float64[::1], float64[::1], float64[::1], float64[::1], float64, boolean)", cache=True, nogil=True)
def advance_period(pk: np.ndarray, st: np.ndarray, work: np.ndarray, xs: np.ndarray, h: float,
                   snapshot: bool) -> None:
    """Integrate the state ``st`` in place over len(xs) - 1 RK4 steps of h [s] with the set-points
    ``work[:n]`` [A] held; ``xs`` is x_cg [m] at the step boundaries (each step uses its mid-point, as
    :meth:`plantsim.tray.TrayPlant.step_with_forces`). The magnet forces [N] at the start of the first
    step go to ``work[n:2n]``; with ``snapshot`` the truth at the start goes to ``work[2n:4n+3]``: the n
    gaps [m] (NaN where uncovered), the pose, the n currents [A] (layout: :func:`work_size`)."""
    n = st.shape[0] - S_CUR
    command, forces_out, start_out = work[:n], work[n:2 * n], work[2 * n:4 * n + 3]
    pose_new, rate_new = work[4 * n + 3:4 * n + 6], work[4 * n + 6:4 * n + 9]
    cur_new, scratch = work[4 * n + 9:5 * n + 9], work[5 * n + 9:6 * n + 9]
    c = pk[P_CONST:P_CONST + N_CONST]
    gravity = pk[P_GRAV:P_GRAV + 3]
    m_inv = pk[P_MINV:P_MINV + 9].reshape(3, 3)
    pad_xy = pk[P_PAD:P_PAD + 8]
    mx, my = pk[P_MX:P_MX + n], pk[P_MX + n:P_MX + 2 * n]
    pose, rate, cur = st[S_POSE:S_POSE + 3], st[S_RATE:S_RATE + 3], st[S_CUR:S_CUR + n]
    if snapshot:
        gap_nom, half_l = c[C_GAP_NOM], c[C_HALF_L]
        z, p, q = pose[0], pose[1], pose[2]
        x0 = xs[0]
        for k in range(n):
            d = mx[k] - x0
            start_out[k] = gap_nom - (z + p * my[k] - q * d) if abs(d) < half_l else np.nan
            start_out[n + 3 + k] = cur[k]
        start_out[n], start_out[n + 1], start_out[n + 2] = z, p, q
    for j in range(xs.shape[0] - 1):
        _rk4(pose, rate, cur, command, h, 0.5 * (xs[j] + xs[j + 1]), mx, my, gravity, m_inv, c, pad_xy,
             pose_new, rate_new, cur_new, forces_out if j == 0 else scratch)
        pose[:] = pose_new
        rate[:] = rate_new
        cur[:] = cur_new
