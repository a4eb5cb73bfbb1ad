"""Control laws of the single EMS magnet (docs/physics.md section 2): pure cores, stepped with explicit measurements.

Designs (``DESIGNS``), all commanding the coil voltage from the measured gap z and current i:

* ``fl``: the exact feedback-linearising law. With y1 = z - z0, y2 = z', y3 = g - (k/m) i^2 / z^2 (= z''),
  y3' = -(i / (m z)) (v - R i), so v = R i - m z u / i turns the magnet into the chain y1' = y2, y2' = y3,
  y3' = u, closed by u = -kP y1 - kV y2 - kA y3 (stable iff kP, kA > 0 and kA kV > kP). Singular at i = 0:
  the law divides by max(i, ``current_guard_a``).
* ``linear``: the same law linearised at (z0, I0): y3 ~ (2g/z0) dz - (2g/I0) di and
  v = V0 + R di - (m z0 / I0) u, a linear state feedback on dz, dz', di with the same closed-loop poles.
* ``fl-i``, ``linear-i``: the integral variants; the chain gets y0 = integral(y1) dt in front and
  u = -kI y0 - kP y1 - kV y2 - kA y3 (a 4th-order pole set). The integrator freezes while the last command
  exceeded the supply (conditional-integration anti-windup; the controller knows its driver's rating).
* ``pid``: a classical gap-only PID to voltage, v = V0 + Kp e + Ki integral(e) + Kd e', e = z - z0, with a
  filtered derivative of the measured gap. The physics pins it: with voltage in and gap out the closed loop
  is s^4 + (R/L0) s^3 + ..., so the sum of its poles is -R/L0 = -70 rad/s whatever the gains. The default
  places all four at -R/(4 L0) = -17.5 rad/s.

State estimate (the nodes measure gap and current only): the chain designs estimate z' with a discrete
three-state observer (gap, velocity, acceleration bias) driven by the design's own model acceleration y3
(the nonlinear y3 for ``fl``, the linearised one for ``linear``) and corrected by the measured gap. The bias
state makes the velocity estimate unbiased in steady state even when the model is wrong (a mass step), so
the steady offsets are the law's, not the observer's. Its poles default to 300 rad/s (5x the control
bandwidth).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
from scipy.signal import place_poles

DesignKind = Literal["fl", "linear", "fl-i", "linear-i", "pid"]
DESIGNS: tuple[str, ...] = get_args(DesignKind)
INTEGRAL_DESIGNS = frozenset({"fl-i", "linear-i", "pid"})


class GainError(ValueError):
    """Gains that cannot stabilise the design (the message names the values and the violated condition)."""


@dataclass(frozen=True)
class EmsModel:
    """What the controller knows of the magnet: the nominal parameters (it does not see mass changes)."""

    mass_kg: float
    k: float
    resistance_ohm: float
    gap_nom_m: float
    current_nom_a: float
    g_m_s2: float = 9.81

    @property
    def voltage_nom_v(self) -> float:
        return self.resistance_ohm * self.current_nom_a

    @property
    def flux_nom_wb(self) -> float:
        return 2.0 * self.k * self.current_nom_a / self.gap_nom_m

    @property
    def electrical_rate_rad_s(self) -> float:
        """R / L0 = R z0 / (2 k)."""
        return self.resistance_ohm * self.gap_nom_m / (2.0 * self.k)


@dataclass(frozen=True)
class ChainGains:
    """u = -ki y0 - kp y1 - kv y2 - ka y3 (ki = 0 for the non-integral designs)."""

    kp: float
    kv: float
    ka: float
    ki: float = 0.0

    def polynomial(self, integral: bool) -> tuple[float, ...]:
        """Closed-loop characteristic polynomial of the chain, highest power first."""
        return (1.0, self.ka, self.kv, self.kp, self.ki) if integral else (1.0, self.ka, self.kv, self.kp)


@dataclass(frozen=True)
class PidGains:
    kp_v_per_m: float
    ki_v_per_m_s: float
    kd_v_s_per_m: float
    derivative_cutoff_rad_s: float = 400.0


def butterworth(order: int, omega_rad_s: float) -> tuple[float, ...]:
    """Monic Butterworth polynomial of ``order`` at radius ``omega_rad_s``, highest power first."""
    poles = [omega_rad_s * complex(math.cos(th), math.sin(th))
             for th in (math.pi * (2 * k + order - 1) / (2 * order) for k in range(1, order + 1))]
    return tuple(float(c) for c in np.real(np.poly(poles)))


def chain_gains(omega_rad_s: float, integral: bool) -> ChainGains:
    """Gains that place the chain's poles on a Butterworth pattern at ``omega_rad_s`` (3rd order, or 4th
    order for the integral variants)."""
    if not omega_rad_s > 0:
        raise GainError(f"pole radius must be > 0 rad/s, got {omega_rad_s}")
    c = butterworth(4 if integral else 3, omega_rad_s)
    if integral:
        return ChainGains(kp=c[3], kv=c[2], ka=c[1], ki=c[4])
    return ChainGains(kp=c[3], kv=c[2], ka=c[1])


def check_stability(g: ChainGains, integral: bool) -> None:
    """Routh-Hurwitz for the closed chain; raises :class:`GainError` naming the values."""
    vals = f"kP={g.kp:.6g}, kV={g.kv:.6g}, kA={g.ka:.6g}" + (f", kI={g.ki:.6g}" if integral else "")
    if not (g.kp > 0 and g.ka > 0 and g.kv > 0 and (g.ki > 0 or not integral)):
        raise GainError(f"unstable gains ({vals}): every gain must be > 0")
    if not g.ka * g.kv > g.kp:
        raise GainError(f"unstable gains ({vals}): need kA kV > kP, got kA kV = {g.ka * g.kv:.6g} <= "
                        f"kP = {g.kp:.6g}")
    if integral and not g.ka * g.kv * g.kp > g.kp ** 2 + g.ka ** 2 * g.ki:
        raise GainError(f"unstable gains ({vals}): need kA kV kP > kP^2 + kA^2 kI, got "
                        f"{g.ka * g.kv * g.kp:.6g} <= {g.kp ** 2 + g.ka ** 2 * g.ki:.6g}")


def pid_plant_constants(model: EmsModel) -> tuple[float, float, float]:
    """(a, b, c) of the linearised voltage-to-gap plant dz = -c dv / (s^3 + a s^2 - b) at (z0, I0)."""
    lam = model.flux_nom_wb
    a = model.electrical_rate_rad_s
    b = model.resistance_ohm * lam ** 2 / (4 * model.k ** 2 * model.mass_kg)
    c = lam / (2 * model.k * model.mass_kg)
    return a, b, c


def pid_gains(model: EmsModel, derivative_cutoff_rad_s: float = 400.0) -> PidGains:
    """All four closed-loop poles at -(R/L0)/4 (their sum is pinned at -R/L0, see the module docstring);
    the derivative filter is ignored in the placement (it sits well above)."""
    a, b, c = pid_plant_constants(model)
    p = a / 4.0
    return PidGains(kp_v_per_m=(4 * p ** 3 + b) / c, ki_v_per_m_s=p ** 4 / c, kd_v_s_per_m=6 * p ** 2 / c,
                    derivative_cutoff_rad_s=derivative_cutoff_rad_s)


def pid_polynomial(model: EmsModel, g: PidGains) -> tuple[float, ...]:
    """Closed-loop polynomial of the linearised plant with the PID (ideal derivative)."""
    a, b, c = pid_plant_constants(model)
    return (1.0, a, c * g.kd_v_s_per_m, c * g.kp_v_per_m - b, c * g.ki_v_per_m_s)


@dataclass(frozen=True)
class EmsControllerParams:
    design: DesignKind
    dt: float
    model: EmsModel
    chain: ChainGains
    pid: PidGains
    observer_rad_s: float = 300.0
    current_guard_a: float = 0.25
    supply_v: float | None = None
    integral_limit_m_s: float = 0.05

    def __post_init__(self) -> None:
        if self.design not in DESIGNS:
            raise ValueError(f"design {self.design!r}: expected one of {', '.join(DESIGNS)}")
        if self.design != "pid":
            check_stability(self.chain, self.integral)

    @property
    def integral(self) -> bool:
        return self.design in INTEGRAL_DESIGNS

    def closed_loop_polynomial(self) -> tuple[float, ...]:
        """The designed closed-loop polynomial (chain, or the linearised plant with the PID)."""
        if self.design == "pid":
            return pid_polynomial(self.model, self.pid)
        return self.chain.polynomial(self.integral)


@dataclass(frozen=True)
class EmsOutput:
    voltage_v: float
    u: float
    """The chain's input (m/s^3); NaN for the PID."""
    y1_m: float
    y2_m_s: float
    y3_m_s2: float
    integral_m_s: float


def _observer_gains(dt: float, omega: float) -> tuple[tuple[float, ...], tuple[float, float, float]]:
    """(F row-major, L) of the current-estimator observer on (z, w, bias) with poles near exp(-omega dt)."""
    F = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    H = np.array([[1.0, 0.0, 0.0]])
    poles = np.exp(-omega * dt * np.array([0.9, 1.0, 1.1]))
    K = place_poles(F.T, (H @ F).T, poles).gain_matrix
    L = K.ravel()
    return tuple(float(x) for x in F.ravel()), (float(L[0]), float(L[1]), float(L[2]))


class EmsController:
    """One design, stepped once per control period with the measured gap [m] and current [A]."""

    def __init__(self, params: EmsControllerParams) -> None:
        self.params = params
        m = params.model
        self._k_over_m = m.k / m.mass_kg
        _, self._L = _observer_gains(params.dt, params.observer_rad_s)
        self.reset()
        self._lin_v_per_u = m.mass_kg * m.gap_nom_m / m.current_nom_a

    def reset(self) -> None:
        self._obs: tuple[float, float, float] | None = None   # predicted (z, w, bias) for this sample
        self._integral = 0.0
        self._last_v = 0.0
        self._last_gap = math.nan
        self._deriv = 0.0
        self._last_z: float | None = None
        self._last_i = self.params.model.current_nom_a

    def _y3(self, z: float, i: float) -> float:
        m = self.params.model
        if self.params.design in ("linear", "linear-i"):
            return 2 * m.g_m_s2 / m.gap_nom_m * (z - m.gap_nom_m) - 2 * m.g_m_s2 / m.current_nom_a * (
                i - m.current_nom_a)
        return m.g_m_s2 - self._k_over_m * (i / z) ** 2

    def _velocity(self, z: float, a_model: float) -> float:
        """Correct the predicted observer state with z, return w, and predict the next sample's state."""
        dt = self.params.dt
        if self._obs is None:
            zp, wp, bp = z, 0.0, -a_model
        else:
            zp, wp, bp = self._obs
        e = z - zp
        l1, l2, l3 = self._L
        zc, wc, bc = zp + l1 * e, wp + l2 * e, bp + l3 * e
        acc = a_model + bc
        self._obs = (zc + dt * wc + 0.5 * dt * dt * acc, wc + dt * acc, bc)
        return wc

    def step(self, gap_m: float, current_a: float) -> EmsOutput:
        """The voltage command for the samples of one period (NaN samples: the last valid ones stand in)."""
        p, m = self.params, self.params.model
        z = gap_m if math.isfinite(gap_m) else (self._last_z if self._last_z is not None else m.gap_nom_m)
        i = current_a if math.isfinite(current_a) else self._last_i
        self._last_z, self._last_i = z, i
        z = max(z, 1e-4)
        y1 = z - m.gap_nom_m
        windup = p.supply_v is not None and abs(self._last_v) >= p.supply_v
        if p.design == "pid":
            g = p.pid
            if self._last_gap == self._last_gap:  # not NaN
                wc = g.derivative_cutoff_rad_s
                self._deriv = (self._deriv + wc * (z - self._last_gap)) / (1.0 + wc * p.dt)
            self._last_gap = z
            v = m.voltage_nom_v + g.kp_v_per_m * y1 + g.ki_v_per_m_s * self._integral + g.kd_v_s_per_m * self._deriv
            out = EmsOutput(v, math.nan, y1, self._deriv, math.nan, self._integral)
        else:
            y3 = self._y3(z, i)
            y2 = self._velocity(z, y3)
            c = p.chain
            u = -c.kp * y1 - c.kv * y2 - c.ka * y3 - (c.ki * self._integral if p.integral else 0.0)
            if p.design in ("fl", "fl-i"):
                v = m.resistance_ohm * i - m.mass_kg * z * u / max(i, p.current_guard_a)
            else:
                v = m.voltage_nom_v + m.resistance_ohm * (i - m.current_nom_a) - self._lin_v_per_u * u
            out = EmsOutput(v, u, y1, y2, y3, self._integral)
        if p.integral and not windup:
            lim = p.integral_limit_m_s
            self._integral = min(lim, max(-lim, self._integral + p.dt * y1))
        self._last_v = v
        return out
