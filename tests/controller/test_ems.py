"""The EMS control laws: the chain of integrators, the mass-step offsets, the stability check, the gains."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from bench.config import ConfigError, load_config
from bench.ems_bench import ems_controller_params, ems_model, ems_plant_params, mass_step_scenario, simulate_mil
from controller.ems import (
    ChainGains,
    EmsController,
    GainError,
    butterworth,
    chain_gains,
    check_stability,
    pid_polynomial,
)
from plantsim.ems import EmsParams, EmsPlant

CFG = load_config(overrides=["rig=ems"])


def _y3(p: EmsParams, z: float, i: float) -> float:
    return p.g_m_s2 - p.k / p.mass_kg * (i / z) ** 2


def _chain_error(design: str, offset_m: float, dt: float, t_end: float = 0.15) -> float:
    """max |dy3/dt - u| / max |u| along a closed-loop trajectory (no delay, command held over dt), with
    y3 computed from the plant's true state and dy3/dt by a forward difference."""
    p = EmsParams()
    plant = EmsPlant(p)
    ctrl = EmsController(replace(ems_controller_params(CFG, design), dt=dt))  # type: ignore[arg-type]
    st = plant.equilibrium(offset_m)
    errs, us = [], []
    for _ in range(round(t_end / dt)):
        z, i = st.depth_m, plant.current(st)
        out = ctrl.step(z, i)
        nxt = plant.step(st, out.voltage_v, dt)
        dy3 = (_y3(p, nxt.depth_m, plant.current(nxt)) - _y3(p, z, i)) / dt
        errs.append(abs(dy3 - out.u))
        us.append(abs(out.u))
        st = nxt
    return max(errs) / max(us)


def test_linearising_law_yields_the_chain_of_integrators() -> None:
    """y3' = u along the trajectory from a 2 mm offset. The command is held over each step while z and i move,
    so the residual is first order in dt: it must be small and shrink about tenfold with dt."""
    coarse = _chain_error("fl", 2e-3, 1e-4)
    fine = _chain_error("fl", 2e-3, 1e-5)
    assert fine < 2e-3
    assert coarse / fine == pytest.approx(10.0, rel=0.35)


def test_the_linearised_law_does_not_give_the_chain() -> None:
    """Negative control: the same check fails for the linearised law away from z0."""
    assert _chain_error("linear", 6e-3, 1e-5) > 0.05


def _offset_mm(design: str) -> float:
    tr = simulate_mil(CFG, design, mass_step_scenario(CFG))  # type: ignore[arg-type]
    return float(np.mean(tr.gap[tr.t >= tr.t[-1] - 0.1]) - ems_plant_params(CFG).gap_nom_m) * 1e3


def test_mass_step_offsets() -> None:
    p = ems_plant_params(CFG)
    g = chain_gains(60.0, integral=False)
    rho = 6.43 / 4.39
    e = g.ka * p.g_m_s2 * (rho - 1) / g.kp * 1e3
    assert e == pytest.approx(2.533, abs=0.002)
    # exact for the feedback-linearising law (residual: gap/current quantisation, 0.1 um and 1 mA)
    assert _offset_mm("fl") == pytest.approx(e, rel=2e-3)
    # the linearised law: its own equilibrium 2 g kA (sqrt(rho) - 1) / (kP - 2 g kA (sqrt(rho) - 1) / z0)
    s = math.sqrt(rho) - 1
    e_lin = 2 * p.g_m_s2 * g.ka * s / (g.kp - 2 * p.g_m_s2 * g.ka * s / p.gap_nom_m) * 1e3
    lin = _offset_mm("linear")
    assert lin == pytest.approx(e_lin, rel=2e-3)
    assert lin == pytest.approx(e, rel=0.03)
    for design in ("fl-i", "linear-i"):
        assert abs(_offset_mm(design)) < 0.005, design


def test_stability_condition_rejects_bad_gains() -> None:
    check_stability(ChainGains(kp=216000.0, kv=7200.0, ka=120.0), integral=False)
    with pytest.raises(GainError, match=r"kA kV > kP.*kA kV = 1e\+06 <= kP = 2e\+06"):
        check_stability(ChainGains(kp=2e6, kv=1e4, ka=100.0), integral=False)
    with pytest.raises(GainError, match="must be > 0"):
        check_stability(ChainGains(kp=-1.0, kv=1.0, ka=1.0), integral=False)
    with pytest.raises(GainError, match=r"kA kV kP > kP\^2 \+ kA\^2 kI"):
        check_stability(ChainGains(kp=1e5, kv=1e4, ka=100.0, ki=1e9), integral=True)


def test_stability_check_at_configuration_time() -> None:
    bad = load_config(overrides=["rig=ems", "ems.gains=explicit", "ems.explicit_kp=2e6", "ems.explicit_kv=1e4",
                                 "ems.explicit_ka=100"])
    with pytest.raises(ConfigError, match=r"ems\.explicit.*kP=2e\+06, kV=10000, kA=100.*kA kV > kP"):
        ems_controller_params(bad, "fl")


def test_gains_from_the_poles() -> None:
    assert butterworth(3, 60.0) == pytest.approx((1.0, 120.0, 7200.0, 216000.0))
    g = chain_gains(60.0, integral=True)
    poles = np.roots([1.0, g.ka, g.kv, g.kp, g.ki])
    assert np.abs(poles) == pytest.approx(np.full(4, 60.0))
    # the gap-only PID: the sum of its closed-loop poles is pinned at -R/L0 = -70 rad/s
    model = ems_model(ems_plant_params(CFG))
    pid = ems_controller_params(CFG, "pid").pid
    roots = np.roots(pid_polynomial(model, pid))
    assert float(np.sum(roots).real) == pytest.approx(-70.0, rel=1e-3)
    assert np.all(roots.real < 0)


def test_velocity_observer_is_unbiased_with_a_wrong_model() -> None:
    """At rest with a wrong model acceleration (a heavier mass), the bias state absorbs it: z'_hat -> 0."""
    p = ems_plant_params(CFG)
    ctrl = EmsController(ems_controller_params(CFG, "fl"))
    i = p.current_eq_a(p.gap_nom_m, 6.43)         # what holds 6.43 kg: the model sees y3 = g (1 - rho) != 0
    out = None
    for _ in range(500):
        out = ctrl.step(p.gap_nom_m, i)
    assert out is not None
    assert abs(out.y2_m_s) < 1e-9
    assert out.y3_m_s2 == pytest.approx(p.g_m_s2 * (1 - 6.43 / 4.39), rel=1e-6)
