"""The EMS plant against its equations (SPEC section 3): constants, force, flux, supply, unipolar, stops."""

from __future__ import annotations

import math

import pytest

from plantsim.ems import EmsParams, EmsPlant, EmsScenario, EmsState, flux_of, force_of


def test_consistent_constants() -> None:
    p = EmsParams()
    assert p.gap_nom_m == pytest.approx(29.03e-3, abs=0.005e-3)
    assert p.k == pytest.approx(1.451e-3, rel=1e-3)
    assert p.voltage_nom_v == pytest.approx(35.0)
    # L(z0) = 2 k / z0 = L0, and I0 holds the nominal mass at z0
    assert 2 * p.k / p.gap_nom_m == pytest.approx(p.inductance_nom_h)
    assert force_of(p, p.current_nom_a, p.gap_nom_m) == pytest.approx(p.mass_kg * p.g_m_s2)


def test_flux_force_and_current_relations() -> None:
    p = EmsParams()
    plant = EmsPlant(p)
    i, z = 4.2, 0.025
    lam = flux_of(p, i, z)
    st = EmsState(z, 0.0, lam)
    assert plant.current(st) == pytest.approx(i)
    assert plant.force(st) == pytest.approx(p.k * (i / z) ** 2)


def test_equilibrium_holds_still() -> None:
    p = EmsParams()
    plant = EmsPlant(p)
    st = plant.equilibrium()
    for _ in range(1000):
        st = plant.step(st, p.voltage_nom_v, 1e-4)
    assert st.depth_m == pytest.approx(p.gap_nom_m, abs=1e-9)
    assert plant.current(st) == pytest.approx(p.current_nom_a, rel=1e-9)


def test_rk4_against_the_flux_ode_at_fixed_gap() -> None:
    """Magnet held at the contact stop (force > mg): lambda' = v - R z lambda / (2k) is linear, exact solution."""
    p = EmsParams()
    plant = EmsPlant(p)
    z = p.gap_contact_m
    lam0 = 1.0                                  # > 2 sqrt(k m g) = 0.50 Wb: pulled against the rail
    st = EmsState(z, 0.0, lam0)
    v, dt, n = 10.0, 1e-4, 500
    for _ in range(n):
        st = plant.step(st, v, dt)
    a = p.resistance_ohm * z / (2 * p.k)
    exact = v / a + (lam0 - v / a) * math.exp(-a * n * dt)
    assert st.flux_wb == pytest.approx(exact, rel=1e-6)
    assert st.depth_m == pytest.approx(z)


def test_supply_limit_is_honoured() -> None:
    lim = EmsPlant(EmsParams(supply_v=42.0))
    free = EmsPlant(EmsParams())
    st = lim.equilibrium()
    a = lim.step(st, 500.0, 1e-3)
    b = free.step(st, 42.0, 1e-3)
    assert a == b


def test_unipolar_current_never_negative() -> None:
    p = EmsParams()
    plant = EmsPlant(p)
    st = plant.equilibrium()
    for _ in range(2000):
        st = plant.step(st, -200.0, 1e-4)
        assert st.flux_wb >= 0.0
    assert st.flux_wb == 0.0
    assert plant.current(st) == 0.0


def test_stops_without_penetration() -> None:
    p = EmsParams()
    plant = EmsPlant(p)
    falling = plant.equilibrium()
    for _ in range(5000):                       # no voltage: the flux decays and the magnet falls
        falling = plant.step(falling, 0.0, 1e-4)
        assert falling.depth_m <= p.rest_depth_m
    assert falling.depth_m == p.rest_depth_m and falling.vel_m_s == 0.0
    rising = plant.equilibrium()
    for _ in range(5000):                       # a large voltage pulls it onto the rail
        rising = plant.step(rising, 200.0, 1e-4)
        assert rising.depth_m >= p.gap_contact_m
    assert rising.depth_m == p.gap_contact_m


def test_max_hold_gap_and_mass_scenario() -> None:
    p = EmsParams(supply_v=42.0)
    # 42 V holds the nominal mass up to ~34.8 mm: +6 mm (35.03 mm) is beyond it
    assert p.max_hold_gap_m() == pytest.approx(34.84e-3, abs=0.02e-3)
    assert p.gap_nom_m + 6e-3 > p.max_hold_gap_m()
    assert p.resistance_ohm * p.current_eq_a(p.gap_nom_m, 6.43) == pytest.approx(42.4, abs=0.1)
    sc = EmsScenario(mass_after_kg=6.43, mass_step_s=0.1, bump_m=5e-4, bump_start_s=0.2, bump_end_s=0.24)
    assert sc.mass(p, 0.0999) == 4.39 and sc.mass(p, 0.1) == 6.43
    assert sc.rail(0.1999) == 0.0 and sc.rail(0.2) == 5e-4 and sc.rail(0.24) == 0.0
