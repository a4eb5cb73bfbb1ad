"""Kalman-filter pose estimator of the tray (docs/physics.md section 1, eq. 16-26 corrected), re-linearised each step.

State X = [dz, dz', p, p', q, q'] (heave, roll, pitch and rates); measurements dz_k = gap_nom - gap_k of
the active magnets; inputs u_k = i_cmd,k - i_bias,k. About the bias point (gap0, i_k0) each active magnet
contributes a_k = 2 K i_k0^2 / gap0^3 (negative stiffness) and b_k = 2 K i_k0 / gap0^2 with
W_k = [1, dy_k, -dx_k]; then M [dz, p, q]'' = sum a_k W_k^T W_k ([dz, p, q] - pose0) + sum b_k W_k^T u_k,
where pose0 = (gap_nom - gap0, 0, 0). The model is discretised exactly (zero-order hold) by a truncated
series of the augmented matrix exponential.

Two implementations of predict and update, one class each: :class:`TrayKalman`, the compiled kernels of
:mod:`controller.kernels` (one call each per period), and its subclass :class:`ReferenceTrayKalman`, the
readable reference: :func:`linear_model`, :func:`discretize` and filterpy's ``KalmanFilter``. They agree to
rounding (tested, ``tests/controller/test_kernels.py``). The model changes every period (the measured x_cg
moves the lever arms by its noise, the pose loops and the lift ramp move the bias point), so a cache of
discretisations would never hit; the kernel rebuilds and discretises it in a few microseconds instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from controller import kernels

if TYPE_CHECKING:
    from filterpy.kalman import KalmanFilter

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

N_STATE = 6
POSE_ROWS = (0, 2, 4)
RATE_ROWS = (1, 3, 5)


@dataclass(frozen=True)
class LinearModel:
    """Continuous model X' = A X + B u + c (c from the linearisation offset)."""

    a: FloatArray
    b: FloatArray
    c: FloatArray


def measurement_matrix(dx: FloatArray, dy: FloatArray) -> FloatArray:
    """Rows [1, 0, dy_k, 0, -dx_k, 0]: dz_k = z + p dy_k - q dx_k."""
    h = np.zeros((dx.shape[0], N_STATE))
    h[:, 0] = 1.0
    h[:, 2] = dy
    h[:, 4] = -dx
    return h


def linear_model(*, dx: FloatArray, dy: FloatArray, bias_currents_a: FloatArray, gap0_m: float,
                 gap_nom_m: float, k_mag: float, mass_matrix_inv: FloatArray) -> LinearModel:
    """Linearisation of the tray about the bias point of the active magnets (eq. 22-26).

    ``mass_matrix_inv`` is M^-1 of the model's mass matrix diag(m, Ixx, Iyy).
    """
    i0 = bias_currents_a
    b_k = (2 * k_mag / gap0_m**2) * i0
    a_k = b_k * (i0 / gap0_m)
    w_t = np.empty((3, dx.shape[0]))                   # W_k^T as columns
    w_t[0] = 1.0
    w_t[1] = dy
    w_t[2] = -dx
    gain = mass_matrix_inv @ (w_t * b_k)               # 3 x n
    stiff = mass_matrix_inv @ ((w_t * a_k) @ w_t.T)    # C_ij, 3x3
    a = np.zeros((N_STATE, N_STATE))
    a[0, 1] = a[2, 3] = a[4, 5] = 1.0
    a[1::2, 0::2] = stiff
    b = np.zeros((N_STATE, dx.shape[0]))
    b[1::2] = gain
    c = np.zeros(N_STATE)
    c[1::2] = -stiff[:, 0] * (gap_nom_m - gap0_m)      # -C pose0, pose0 = (gap_nom - gap0, 0, 0)
    return LinearModel(a=a, b=b, c=c)


def discretize(a: FloatArray, b: FloatArray, dt: float, order: int = 8) -> tuple[FloatArray, FloatArray]:
    """Zero-order-hold discretisation: A_d = expm(A dt), B_d = int_0^dt expm(A s) ds B.

    Both come from one truncated series Gamma = sum_k (A dt)^k / (k+1)!: A_d = I + A dt Gamma and
    B_d = Gamma dt B (the top rows of expm([[A, B], [0, 0]] dt)). Accurate while ||A dt|| is small (about
    0.1 at 1 kHz here; the tests compare with scipy's expm).
    """
    n = a.shape[0]
    eye = np.eye(n)
    ad_t = a * dt
    gamma = eye  # Horner: Gamma = I + X/2 (I + X/3 (I + ... (I + X/(order+1))))
    for k in range(order, 0, -1):
        gamma = eye + (ad_t @ gamma) / (k + 1)
    return eye + ad_t @ gamma, (gamma * dt) @ b


def white_acceleration_q(dt: float, accel_psd: FloatArray) -> FloatArray:
    """Discrete process noise of a white-acceleration model for each (position, rate) pair."""
    q = np.zeros((N_STATE, N_STATE))
    block = np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    for axis, psd in enumerate(accel_psd):
        i = 2 * axis
        q[i:i + 2, i:i + 2] = psd * block
    return q


@dataclass(frozen=True)
class KalmanTuning:
    """Measurement std [m] and the observer bandwidth [Hz] that sets the process noise."""

    meas_std_m: float = 5e-6
    observer_hz: float = 60.0


class TrayKalman:
    """The estimator: one predict and one update per control period, with the model rebuilt each time
    (the compiled kernels; :class:`ReferenceTrayKalman` is the same filter in numpy/filterpy)."""

    def __init__(self, *, dt: float, tuning: KalmanTuning, mass_matrix: FloatArray, k_mag: float,
                 gap_nom_m: float, lever_sums: tuple[float, float, float] = (8.0, 2.0, 0.625)) -> None:
        """``lever_sums`` are sum(1), sum(dy^2), sum(dx^2) over a typical active set: they scale the
        white-acceleration noise so that heave, roll and pitch all get about ``observer_hz``."""
        self.dt = dt
        self.k_mag = k_mag
        self.gap_nom_m = gap_nom_m
        self.mass_matrix = mass_matrix
        self.mass_matrix_inv: FloatArray = np.ascontiguousarray(np.linalg.inv(mass_matrix), dtype=np.float64)
        self._r_var = tuning.meas_std_m**2
        omega = 2 * math.pi * tuning.observer_hz
        psd = np.array([omega**4 * self._r_var * dt / s for s in lever_sums])
        self._q = np.ascontiguousarray(white_acceleration_q(dt, psd))
        self.x: FloatArray = np.zeros(N_STATE)
        """Estimate [dz, dz', p, p', q, q'] (SI), updated in place."""
        self.P: FloatArray = np.zeros((N_STATE, N_STATE))
        """Its covariance, updated in place."""
        self.initialized = False

    @property
    def r_var(self) -> float:
        """Measurement variance R [m^2] of one gap reading."""
        return self._r_var

    @property
    def q(self) -> FloatArray:
        """Discrete process noise Q (6 x 6, SI), the array itself."""
        return self._q

    @property
    def state(self) -> FloatArray:
        """Current estimate [dz, dz', p, p', q, q'] (SI), a copy."""
        return self.x.copy()

    def reset(self, dz_meas: FloatArray, dx: FloatArray, dy: FloatArray) -> None:
        """Start from the least-squares pose of the measurements, at rest."""
        h = measurement_matrix(dx, dy)[:, list(POSE_ROWS)]
        pose, *_ = np.linalg.lstsq(h, dz_meas, rcond=None)
        self.x[:] = 0.0
        self.x[list(POSE_ROWS)] = pose
        self.P[:] = np.diag([1e-8, 1e-4, 1e-7, 1e-3, 1e-7, 1e-3])
        self.initialized = True

    def predict_about(self, *, dx: FloatArray, dy: FloatArray, bias_currents_a: FloatArray,
                      command_a: FloatArray, gap0_m: float, active: BoolArray | None = None) -> None:
        """Propagate one period with the command [A] that acts over it, linearised about the bias point
        (gap0, bias currents) of the active magnets at offsets (dx, dy) [m]. With ``active`` the arrays
        are of every magnet and only the active ones count; without it, they are the active ones'."""
        on = np.ones(dx.shape[0], dtype=bool) if active is None else active
        kernels.kf_predict(self.x, self.P, _c(dx), _c(dy), _c(bias_currents_a), _c(command_a), _b(on),
                           float(gap0_m), self.gap_nom_m, self.k_mag, self.mass_matrix_inv, self.dt, self._q)

    def update(self, dz_meas: FloatArray, dx: FloatArray, dy: FloatArray, active: BoolArray | None = None) -> None:
        """Correct with the measured dz_k [m] of the active magnets at offsets (dx, dy) [m] (with
        ``active``: arrays of every magnet, of which only the active ones count)."""
        on = np.ones(dz_meas.shape[0], dtype=bool) if active is None else active
        kernels.kf_update(self.x, self.P, _c(dz_meas), _c(dx), _c(dy), _b(on), self._r_var)


class ReferenceTrayKalman(TrayKalman):
    """:class:`TrayKalman` in numpy/filterpy: the readable definition its kernels are tested against
    (:func:`linear_model`, :func:`discretize`, filterpy's ``predict`` and ``update``), and the filter of
    :class:`controller.tray_controller.ReferenceTrayController`.

    A subclass in this module, next to the model functions it is written in: the state, reset and tuning
    are the compiled filter's own, only predict and update differ, so each class has one implementation
    and no flag. filterpy is imported on the first predict or update (see :meth:`_filterpy`)."""

    def predict_about(self, *, dx: FloatArray, dy: FloatArray, bias_currents_a: FloatArray,
                      command_a: FloatArray, gap0_m: float, active: BoolArray | None = None) -> None:
        """:meth:`TrayKalman.predict_about` (same arguments and units) as :func:`linear_model` of the active
        magnets and :meth:`predict`."""
        on = np.ones(dx.shape[0], dtype=bool) if active is None else active
        model = linear_model(dx=dx[on], dy=dy[on], bias_currents_a=bias_currents_a[on], gap0_m=gap0_m,
                             gap_nom_m=self.gap_nom_m, k_mag=self.k_mag, mass_matrix_inv=self.mass_matrix_inv)
        self.predict(model, command_a[on] - bias_currents_a[on])

    def predict(self, model: LinearModel, u: FloatArray) -> None:
        """Propagate one period with the input u [A] that acts over it (offset c folded into B):
        :func:`discretize`, filterpy's ``predict``."""
        n_in = model.b.shape[1]
        b_aug = np.empty((N_STATE, n_in + 1))
        b_aug[:, :n_in] = model.b
        b_aug[:, n_in] = model.c
        ad, bd = discretize(model.a, b_aug, self.dt)
        u_aug = np.empty((n_in + 1, 1))
        u_aug[:n_in, 0] = u
        u_aug[n_in, 0] = 1.0
        kf = self._filterpy(n_in)
        kf.predict(u=u_aug, B=bd, F=ad, Q=self._q)
        self._take(kf)

    def update(self, dz_meas: FloatArray, dx: FloatArray, dy: FloatArray, active: BoolArray | None = None) -> None:
        """:meth:`TrayKalman.update` (same arguments and units) with :func:`measurement_matrix` and
        filterpy's ``update``."""
        on = np.ones(dz_meas.shape[0], dtype=bool) if active is None else active
        z = dz_meas[on]
        h = measurement_matrix(dx[on], dy[on])
        r = np.eye(z.shape[0]) * self._r_var
        kf = self._filterpy(z.shape[0])
        kf.update(z[:, None], R=r, H=h)
        self._take(kf)

    def _filterpy(self, dim_z: int) -> KalmanFilter:
        # Imported here: filterpy pulls in scipy.stats, about half of a bench process's start-up
        # (1.3 of 2.6 s measured with -X importtime), and only the reference implementation needs it.
        from filterpy.kalman import KalmanFilter

        kf = KalmanFilter(dim_x=N_STATE, dim_z=dim_z)
        kf.x = self.x[:, None].copy()
        kf.P = self.P.copy()
        kf.Q = self._q
        return kf

    def _take(self, kf: KalmanFilter) -> None:
        self.x[:] = kf.x[:, 0]
        self.P[:] = kf.P


def _b(a: BoolArray) -> BoolArray:
    return np.ascontiguousarray(a, dtype=np.bool_)


def _c(a: FloatArray) -> FloatArray:
    """A C-contiguous float64 array (the kernels' layout), without a copy when it already is one."""
    return np.ascontiguousarray(a, dtype=np.float64)
