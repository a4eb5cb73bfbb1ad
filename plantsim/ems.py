"""Physics of the single EMS magnet (docs/physics.md section 2), as pure functions and a small stepped plant.

Vertical axis positive downward. The rail surface sits at depth ``d(t)`` (the rail profile; a bump toward
the magnet is d > 0), the magnet at depth ``h``; the gap is z = h - d. The magnet pulls the mass up:

    F = k (i / z)^2,   L(z) = 2 k / z,   lambda = L(z) i = 2 k i / z   (flux linkage, the electrical state)
    lambda' = v - R i,   m h'' = m g - F.

In flux terms F = lambda^2 / (4 k) does not depend on the gap, and the current is i = lambda z / (2 k).

Consistency with the paper's data (m, R, L0 = L(z0), I0) fixes z0 = L0 I0^2 / (2 m g) = 29.03 mm,
k = L0 z0 / 2 = 1.451e-3 N m^2/A^2 and V0 = R I0 = 35 V.

Driver and stops, modelled honestly:

* **supply limit**: the applied voltage is the command clipped to +-V_supply (an asymmetric half bridge
  applies +V_s or -V_s while current flows);
* **unipolar current**: the bridge's diodes block reverse current, so once the flux (and the current) is
  zero a negative voltage cannot drive it negative: lambda' = max(v - R i, 0) at lambda = 0, and lambda is
  clamped at 0 after each integration stage;
* **mechanical stops**: the magnet touches the rail at ``gap_contact_m`` (it moves with the rail) and rests
  on a lower stop fixed at depth ``rest_depth_m``; both are inelastic (no penetration, the velocity into the
  stop is removed, and an acceleration into a stop is held by the stop's reaction).

Nothing here knows about clocks, buses or logging: :meth:`EmsPlant.step` advances the state by an explicit
``dt`` with explicit inputs (voltage, mass, rail depth at both ends of the step).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

GRAVITY_M_S2 = 9.81
EDGE_TOL_S = 1e-9   # scenario edges at sample instants are not missed by float rounding of t


@dataclass(frozen=True)
class EmsParams:
    """Physical parameters of the EMS rig (docs/physics.md section 2). SI units throughout."""

    mass_kg: float = 4.39
    resistance_ohm: float = 7.0
    inductance_nom_h: float = 0.1
    """L0 = L(z0), the inductance at the nominal gap."""
    current_nom_a: float = 5.0
    """I0, the current that holds the nominal mass at z0."""
    gap_contact_m: float = 2.0e-3
    """The magnet touches the rail (pole-face liner) at this gap."""
    rest_depth_m: float = 40.0e-3
    """Lower stop: the magnet rests here (depth below the undisturbed rail surface, i.e. gap 40 mm)."""
    supply_v: float | None = None
    """|v| <= supply_v; None: unlimited."""
    g_m_s2: float = GRAVITY_M_S2

    def __post_init__(self) -> None:
        for name in ("mass_kg", "resistance_ohm", "inductance_nom_h", "current_nom_a", "gap_contact_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"EmsParams.{name}={getattr(self, name)!r} must be > 0")
        if not self.rest_depth_m > self.gap_contact_m:
            raise ValueError(f"EmsParams: rest_depth_m={self.rest_depth_m} must exceed "
                             f"gap_contact_m={self.gap_contact_m}")
        if self.supply_v is not None and not self.supply_v > 0:
            raise ValueError(f"EmsParams.supply_v={self.supply_v!r} must be > 0 or None (unlimited)")

    @property
    def gap_nom_m(self) -> float:
        """z0 = L0 I0^2 / (2 m g)."""
        return self.inductance_nom_h * self.current_nom_a ** 2 / (2 * self.mass_kg * self.g_m_s2)

    @property
    def k(self) -> float:
        """Magnet constant k = L0 z0 / 2 [N m^2 / A^2]: F = k (i / z)^2."""
        return self.inductance_nom_h * self.gap_nom_m / 2

    @property
    def voltage_nom_v(self) -> float:
        """V0 = R I0."""
        return self.resistance_ohm * self.current_nom_a

    def flux_eq_wb(self, mass_kg: float | None = None) -> float:
        """The flux linkage that holds ``mass_kg`` (default: the nominal mass) at any gap: 2 sqrt(k m g)."""
        m = self.mass_kg if mass_kg is None else mass_kg
        return 2.0 * math.sqrt(self.k * m * self.g_m_s2)

    def current_eq_a(self, gap_m: float, mass_kg: float | None = None) -> float:
        """Current that holds ``mass_kg`` at ``gap_m``: z sqrt(m g / k)."""
        m = self.mass_kg if mass_kg is None else mass_kg
        return gap_m * math.sqrt(m * self.g_m_s2 / self.k)

    def max_hold_gap_m(self, mass_kg: float | None = None) -> float:
        """The largest gap at which the supply can hold ``mass_kg`` (inf if unlimited): R i_eq(z) = V_s.

        Beyond it the flux needed to hold the mass decays even at full voltage (lambda' = V_s - R i < 0), so
        the magnet falls: no controller can pull it in from there."""
        if self.supply_v is None:
            return math.inf
        m = self.mass_kg if mass_kg is None else mass_kg
        return self.supply_v / (self.resistance_ohm * math.sqrt(m * self.g_m_s2 / self.k))


@dataclass(frozen=True)
class EmsState:
    """Magnet depth h [m] (positive down, from the undisturbed rail surface), its velocity [m/s] and the
    coil's flux linkage lambda [Wb]. The gap is ``h - rail_depth``."""

    depth_m: float
    vel_m_s: float
    flux_wb: float


def gap_of(state: EmsState, rail_m: float) -> float:
    return state.depth_m - rail_m


def current_of(params: EmsParams, flux_wb: float, gap_m: float) -> float:
    """i = lambda z / (2 k)."""
    return flux_wb * gap_m / (2.0 * params.k)


def force_of(params: EmsParams, current_a: float, gap_m: float) -> float:
    """F = k (i / z)^2 (upward)."""
    return params.k * (current_a / gap_m) ** 2


def flux_of(params: EmsParams, current_a: float, gap_m: float) -> float:
    """lambda = L(z) i = 2 k i / z."""
    return 2.0 * params.k * current_a / gap_m


def applied_voltage(params: EmsParams, v_cmd: float) -> float:
    """The bridge output: the command clipped to the supply."""
    vs = params.supply_v
    if vs is None:
        return v_cmd
    return min(vs, max(-vs, v_cmd))


class EmsPlant:
    """The magnet, stepped with RK4 over explicit inputs."""

    def __init__(self, params: EmsParams) -> None:
        self.params = params
        self._inv2k = 1.0 / (2.0 * params.k)
        self._inv4k = 1.0 / (4.0 * params.k)

    def equilibrium(self, offset_m: float = 0.0, mass_kg: float | None = None) -> EmsState:
        """At rest at gap z0 + offset (clamped to the stops), with the flux that holds ``mass_kg`` there."""
        p = self.params
        depth = min(p.rest_depth_m, max(p.gap_contact_m, p.gap_nom_m + offset_m))
        return EmsState(depth, 0.0, p.flux_eq_wb(mass_kg))

    def _deriv(self, depth: float, vel: float, flux: float, v: float, mass: float, rail: float,
               rail_vel: float) -> tuple[float, float, float]:
        p = self.params
        flux = max(flux, 0.0)
        gap = depth - rail
        dflux = v - p.resistance_ohm * flux * gap * self._inv2k
        if flux <= 0.0 and dflux < 0.0:
            dflux = 0.0                       # diodes block: no reverse current
        acc = p.g_m_s2 - flux * flux * self._inv4k / mass
        if gap <= p.gap_contact_m and acc < 0.0 and vel <= rail_vel:
            acc = 0.0                         # held against the rail
        elif depth >= p.rest_depth_m and acc > 0.0 and vel >= 0.0:
            acc = 0.0                         # resting on the lower stop
        return vel, acc, dflux

    def step(self, state: EmsState, v_cmd: float, dt: float, *, mass_kg: float | None = None,
             rail0_m: float = 0.0, rail1_m: float = 0.0) -> EmsState:
        """Advance by dt [s] with the voltage command held (clipped to the supply), mass ``mass_kg`` and the
        rail depth going linearly from ``rail0_m`` to ``rail1_m`` over the step."""
        p = self.params
        m = p.mass_kg if mass_kg is None else mass_kg
        v = applied_voltage(p, v_cmd)
        rv = (rail1_m - rail0_m) / dt
        rm = 0.5 * (rail0_m + rail1_m)
        h, w, lam = state.depth_m, state.vel_m_s, state.flux_wb
        k1 = self._deriv(h, w, lam, v, m, rail0_m, rv)
        k2 = self._deriv(h + 0.5 * dt * k1[0], w + 0.5 * dt * k1[1], lam + 0.5 * dt * k1[2], v, m, rm, rv)
        k3 = self._deriv(h + 0.5 * dt * k2[0], w + 0.5 * dt * k2[1], lam + 0.5 * dt * k2[2], v, m, rm, rv)
        k4 = self._deriv(h + dt * k3[0], w + dt * k3[1], lam + dt * k3[2], v, m, rail1_m, rv)
        h += dt / 6.0 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        w += dt / 6.0 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        lam = max(0.0, lam + dt / 6.0 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2]))
        # stops: no penetration, inelastic
        if h - rail1_m < p.gap_contact_m:
            h = rail1_m + p.gap_contact_m
            w = max(w, rv)
        if h > p.rest_depth_m:
            h = p.rest_depth_m
            w = min(w, 0.0)
        return EmsState(h, w, lam)

    def current(self, state: EmsState, rail_m: float = 0.0) -> float:
        return current_of(self.params, state.flux_wb, state.depth_m - rail_m)

    def force(self, state: EmsState) -> float:
        return state.flux_wb * state.flux_wb * self._inv4k


@dataclass(frozen=True)
class EmsScenario:
    """What happens to the magnet during a run: where it starts, a mass step, a rail bump (SI)."""

    offset_m: float = 0.0
    """Initial gap z0 + offset, at rest, with the flux that holds the initial mass there."""
    mass_after_kg: float | None = None
    mass_step_s: float = 0.0
    bump_m: float = 0.0
    """Rail protrusion toward the magnet (gap reduced by this) between bump_start_s and bump_end_s."""
    bump_start_s: float = 0.0
    bump_end_s: float = 0.0
    duration_s: float = 1.0

    def mass(self, params: EmsParams, t: float) -> float:
        if self.mass_after_kg is not None and t >= self.mass_step_s - EDGE_TOL_S:
            return self.mass_after_kg
        return params.mass_kg

    def rail(self, t: float) -> float:
        """Rail depth d(t) [m]: a rectangular bump (edges at the bump times, which fall on sample instants)."""
        if self.bump_m and self.bump_start_s - EDGE_TOL_S <= t < self.bump_end_s - EDGE_TOL_S:
            return self.bump_m
        return 0.0
