"""Per-magnet PD on the gap error with a first-order low-pass on the derivative (paper eq. 1)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from controller import kernels

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class PdGains:
    """Kp [A/m], Kd [A s/m], derivative low-pass cut-off [Hz]."""

    kp_a_per_m: float = 1500.0
    kd_a_s_per_m: float = 10.0
    derivative_cutoff_hz: float = 150.0


class GapPd:
    """PD terms Kp e + Kd de/dt for every magnet; a magnet's filter restarts when it becomes active.

    The derivative is the backward difference of e, low-passed by a first-order filter discretised exactly
    for a piecewise-constant input: d += beta ((e - e_prev)/dt - d) with beta = 1 - exp(-w dt), so its time
    constant is 1/w at any rate (backward Euler, beta = w dt / (1 + w dt), would give ~110 Hz at 1 kHz).
    """

    def __init__(self, gains: PdGains, dt: float, n: int, *,
                 state: tuple[FloatArray, FloatArray, BoolArray] | None = None) -> None:
        """``state``: arrays of length n to keep the filter state in (previous error [m], filtered
        derivative [m/s], was active; zeroed here, then updated in place), e.g. rows of a caller's state
        block that a compiled kernel steps (:func:`controller.kernels.act_period`); default: its own."""
        self.gains = gains
        self.dt = dt
        omega = 2 * math.pi * gains.derivative_cutoff_hz
        self._beta = -math.expm1(-omega * dt)
        if state is None:
            state = (np.zeros(n), np.zeros(n), np.zeros(n, dtype=bool))
        self._e_prev, self._d, self._was_active = state
        for a in state:
            if a.shape != (n,) or not a.flags.c_contiguous:
                raise ValueError(f"GapPd state arrays must be contiguous of shape ({n},), got {a.shape}")
            a[:] = 0

    def step(self, error_m: FloatArray, active: BoolArray) -> FloatArray:
        """PD current [A] for each magnet (0 where inactive). error_m may hold NaN where inactive.

        The compiled kernel :func:`controller.kernels.pd_step`; :meth:`step_reference` is the same step in
        numpy (the readable definition it is tested against)."""
        out = np.empty(self._d.shape[0])
        kernels.pd_step(np.ascontiguousarray(error_m, dtype=float), np.ascontiguousarray(active, dtype=bool),
                        self._e_prev, self._d, self._was_active, self._beta, self.dt, self.gains.kp_a_per_m,
                        self.gains.kd_a_s_per_m, out)
        return out

    def step_reference(self, error_m: FloatArray, active: BoolArray) -> FloatArray:
        """:meth:`step` in numpy."""
        e = np.where(active, error_m, 0.0)
        fresh = active & ~self._was_active
        e_prev = np.where(fresh, e, self._e_prev)   # no derivative kick at activation (d is 0 while inactive)
        d = self._d + self._beta * ((e - e_prev) / self.dt - self._d)
        self._e_prev[:] = e
        self._d[:] = np.where(active, d, 0.0)
        self._was_active[:] = active
        out: FloatArray = np.where(active, self.gains.kp_a_per_m * e + self.gains.kd_a_s_per_m * self._d, 0.0)
        return out

    @property
    def beta(self) -> float:
        """The derivative filter's factor 1 - exp(-w dt) [-]."""
        return self._beta

    @property
    def derivative(self) -> FloatArray:
        """Filtered de/dt [m/s] of each magnet."""
        return self._d.copy()
