"""The stability check before energising (controller/stability.py): its pieces against independent
references, and its verdicts against the SPEC's sampled-data figures. (Its agreement with the nonlinear
simulation over a grid of rates and delays is tests/bench/test_stability_check.py.)"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm

from bench.config import load_config
from bench.params import loop_spec
from controller import stability
from controller.stability import (
    StabilityError,
    analyse,
    closed_loop,
    equilibrium,
    error_envelope,
    radius_of,
    stabilising_rate_hz,
)
from procedures.eccentric_load import predicted_tilt


def _spec(*overrides: str, **kw: object) -> stability.LoopSpec:
    return replace(loop_spec(load_config(overrides=list(overrides))), **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize("scale", [1e-3, 0.7, 12.0, 60.0])
def test_matrix_exponential_matches_scipy(scale: float) -> None:
    rng = np.random.default_rng(3)
    a = rng.normal(size=(24, 24))
    a *= scale / np.abs(a).sum(axis=0).max()
    ref = expm(a)
    np.testing.assert_allclose(stability._expm(a), ref, rtol=0, atol=1e-13 * np.abs(ref).max())


def test_defaults_are_stable_with_margins() -> None:
    """1 kHz, one sample of delay, PD 1500 A/m and 10 A s/m: stable; the delay margin under a period (SPEC:
    1 kHz is the practical minimum for a bench whose commands arrive one period late)."""
    r = analyse(_spec())
    assert r.stable and 0.95 < r.spectral_radius < 1.0
    assert 0.5 < r.delay_margin_samples < 1.0
    assert r.gain_margin_up > 1.2 and r.gain_margin_down < 0.5


def test_delay_margin_is_where_the_radius_crosses_one() -> None:
    spec = _spec()
    margin = analyse(spec).delay_margin_samples
    prep = stability._Prepared(spec)
    assert prep.radius(extra_delay_samples=margin - 0.02)[0] < 1.0 < prep.radius(extra_delay_samples=margin + 0.02)[0]
    # a whole extra period beyond the margin is the configuration with delay_samples = 2: unstable too
    assert radius_of(_spec("control.delay_samples=2")) > 1.0


def test_spec_minimum_rates() -> None:
    """SPEC section 2: a sampled-data analysis of these gains gives about 280 Hz with the output applied at
    the sample instant and about 650 Hz with a one-sample delay; roll is the mode that breaks first."""
    r500 = analyse(_spec("control.rate_hz=500"))
    assert not r500.stable and r500.mode_axis == "roll"
    rate = stabilising_rate_hz(_spec("control.rate_hz=500"))
    assert rate is not None and 620 <= rate <= 680
    rate0 = stabilising_rate_hz(_spec("control.rate_hz=200", "control.delay_samples=0"))
    assert rate0 is not None and 260 <= rate0 <= 300
    assert radius_of(_spec("control.rate_hz=300", "control.delay_samples=0")) < 1.0


def test_eccentric_equilibrium_matches_the_pd_stiffness_prediction_and_the_paper() -> None:
    """10 kg at (+0.25, +0.25) m, pose loops off: the nonlinear static solve against the eccentric-load
    procedure's linear stiffness prediction (within its 20 % band) and the paper's tilted state (heave
    about -0.16 mm, pitch +0.6 mrad, roll -0.17 mrad)."""
    cfg = load_config(overrides=["controller.kind=pose", "load.mass_kg=10", "load.x_m=0.25", "load.y_m=0.25"])
    eq = equilibrium(replace(loop_spec(cfg), pose_on=False))
    pred = predicted_tilt(cfg)
    np.testing.assert_allclose(eq.pose, pred, rtol=0.2)
    assert eq.pose[0] == pytest.approx(-0.16e-3, rel=0.1)
    assert eq.pose[1] == pytest.approx(-0.17e-3, rel=0.1) and eq.pose[2] == pytest.approx(0.6e-3, rel=0.1)
    level = equilibrium(replace(loop_spec(cfg), pose_on=True))
    np.testing.assert_allclose(level.pose, 0.0, atol=1e-12)
    assert level.virtual[0] == pytest.approx(70 * 9.81 / 4, rel=0.02)


@settings(max_examples=15, deadline=None)
@given(mass=st.floats(0.0, 30.0), x=st.floats(-0.5, 0.5), y=st.floats(-0.5, 0.5),
       kind=st.sampled_from(["pd", "proposed", "pose"]), pose_on=st.booleans())
def test_equilibrium_balances_the_weight(mass: float, x: float, y: float, kind: str, pose_on: bool) -> None:
    """The operating point the check linearises about carries tray and load: sum W^T f = the weight wrench."""
    spec = _spec(f"controller.kind={kind}", f"load.mass_kg={mass}", f"load.x_m={x}", f"load.y_m={y}",
                 pose_on=pose_on)
    try:
        eq = equilibrium(spec)
    except StabilityError:
        assert kind == "pose" and pose_on       # only the levelled point may be out of the virtual inputs' reach
        return
    p = spec.plant
    dx = np.asarray(p.magnet_x_m)[eq.active]
    w = np.column_stack([np.ones(dx.shape[0]), np.asarray(p.magnet_y_m)[eq.active], -dx])
    forces = p.k_mag * (eq.current_a / eq.gap_m) ** 2
    np.testing.assert_allclose(w.T @ forces, p.weight_wrench(), rtol=1e-6, atol=1e-6)
    assert np.all((eq.current_a >= 0) & (eq.current_a <= p.current_max_a))


def test_closed_loop_without_controller_feedback_is_the_open_loop_plant() -> None:
    """Gain 0: the magnets' negative stiffness alone, an unstable plant (SPEC: a ~11 ms time constant
    with frozen currents): the radius is exp(T / tau) of its fastest mode."""
    spec = _spec()
    a = closed_loop(spec, gain_scale=0.0)
    lam = np.max(np.abs(np.linalg.eigvals(a)))
    eq = equilibrium(spec)
    p = spec.plant
    a_k = 2 * p.k_mag * eq.current_a**2 / eq.gap_m**3
    dx = np.asarray(p.magnet_x_m)[eq.active]
    w = np.column_stack([np.ones(dx.shape[0]), np.asarray(p.magnet_y_m)[eq.active], -dx])
    stiff = np.linalg.solve(p.mass_matrix(), (w.T * a_k) @ w)
    rate = float(np.sqrt(np.max(np.linalg.eigvals(stiff).real)))
    assert lam == pytest.approx(np.exp(rate * spec.controller.dt), rel=1e-6)
    assert 1 / rate == pytest.approx(11e-3, rel=0.3)


def test_error_envelope_bounds_the_linear_responses_and_grows_with_the_load() -> None:
    spec = _spec()
    none = error_envelope(spec, load_mass_kg=0.0, gap_ref_m=5e-3, ramp_s=1.5)
    ten = error_envelope(spec, load_mass_kg=10.0, gap_ref_m=5e-3, ramp_s=1.5)
    thirty = error_envelope(spec, load_mass_kg=30.0, gap_ref_m=5e-3, ramp_s=1.5)
    assert np.all(none < 5e-6)                       # the ramp alone: microns
    assert np.all(ten > none) and np.all(thirty > ten)
    eq = equilibrium(_spec("load.mass_kg=10", "load.x_m=0.5", "load.y_m=0.5"))
    assert np.all(ten >= np.abs(eq.pose) - 1e-12)    # at least the static tilt of the corner load
