"""pose-qp's allocation (controller.allocation.project_forces, kernels.qp_bias): the paper's forces wherever
they are within the coil limits, else the nearest distribution that is, with the same wrench."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from controller import allocation, kernels
from controller.allocation import (
    force_bounds,
    nominal_forces,
    project_forces,
    qp_bias_currents,
    qp_weights,
    wrench_rows,
)

MX = np.concatenate([-0.375 + 0.25 * np.arange(10)] * 2)
MY = np.concatenate([np.full(10, 0.5), np.full(10, -0.5)])
SIDE = np.sign(MY)
K_MAG, GAP, I_MAX, HEAD = 0.41e-3, 5e-3, 8.0, 0.1
LO, HI = force_bounds(GAP, K_MAG, I_MAX, HEAD)


def test_kernel_constants_equal_the_reference() -> None:
    for name in ("QP_MAX_ITER", "QP_MAX_HALVINGS", "QP_TOL_N", "QP_WEIGHT_FLOOR", "QP_REGULARISATION", "QP_ARMIJO"):
        assert getattr(kernels, name) == getattr(allocation, name), name


@settings(max_examples=40, deadline=None)
@given(x_cg=st.floats(-0.3, 0.6), force=st.floats(100.0, 300.0), frac=st.floats(-0.45, 0.45),
       alpha=st.floats(-0.5, 0.5))
def test_within_the_family_s_reach_the_forces_are_the_family_s(x_cg: float, force: float, frac: float,
                                                               alpha: float) -> None:
    dx = MX - x_cg
    active = np.abs(dx) < 0.499
    fq = frac * force * (1 - abs(alpha))
    c = nominal_forces(dx[active], SIDE[active], force_n=force, pitch_force_n=fq, roll_split=alpha)
    lam = np.zeros(3)
    f, it, res = project_forces(c, wrench_rows(dx[active], MY[active]), qp_weights(dx[active], 1.0), 0.0, HI, lam)
    assert it == 0 and res == 0.0
    np.testing.assert_array_equal(f, np.clip(c, 0.0, HI))


@settings(max_examples=40, deadline=None)
@given(x_cg=st.floats(-0.1, 0.35), mass=st.floats(0.0, 30.0), xl=st.floats(-0.5, 0.5), yl=st.floats(-0.5, 0.5),
       warm=st.booleans())
def test_any_carriable_wrench_is_met_within_bounds_at_the_optimum(x_cg: float, mass: float, xl: float, yl: float,
                                                                  warm: bool) -> None:
    """Virtual inputs of a tray + load (the closed form, unclamped): the QP meets their wrench with forces in
    [lo, hi], and its solution is the optimum (scipy's SLSQP on the same problem agrees)."""
    dx = MX - x_cg
    active = np.abs(dx) < 0.499
    total = (60.0 + mass) * 9.81
    force = total / 4
    alpha, fq = mass * 9.81 * yl / (2 * force), -mass * 9.81 * xl
    c = nominal_forces(dx[active], SIDE[active], force_n=force, pitch_force_n=fq, roll_split=alpha)
    rows, w = wrench_rows(dx[active], MY[active]), qp_weights(dx[active], 1.0)
    lam = np.array([5.0, -30.0, 100.0]) if warm else np.zeros(3)
    f, it, res = project_forces(c, rows, w, LO, HI, lam)
    assert res <= allocation.QP_TOL_N * (1 + np.max(np.abs(rows @ c)))
    assert np.all(f >= LO) and np.all(f <= HI)
    assert it <= 12
    ref = minimize(lambda g: 0.5 * np.sum((g - c) ** 2 / w), np.clip(c, LO, HI), method="SLSQP",
                   constraints=[{"type": "eq", "fun": lambda g: rows @ g - rows @ c}], bounds=[(LO, HI)] * c.shape[0],
                   options={"ftol": 1e-14, "maxiter": 500})
    assert 0.5 * np.sum((f - c) ** 2 / w) <= ref.fun * (1 + 1e-6) + 1e-6


@pytest.mark.parametrize("seed", range(4))
def test_kernel_equals_the_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(200):
        x_cg = rng.uniform(-0.3, 0.6)
        dx = MX - x_cg
        active = np.abs(dx) < 0.499
        mass, xl, yl = rng.uniform(0, 30), rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)
        force = (60 + mass) * 9.81 / 4
        v = (force, -mass * 9.81 * xl, mass * 9.81 * yl / (2 * force))
        lam0 = rng.normal(0.0, 30.0, 3) if rng.random() < 0.5 else np.zeros(3)
        ref, it_ref, _res_ref = qp_bias_currents(dx, MY, SIDE, active, force_n=v[0], pitch_force_n=v[1],
                                                roll_split=v[2], length_m=1.0, gap_ref_m=GAP, k_mag=K_MAG,
                                                current_max_a=I_MAX, headroom_a=HEAD, lam=lam0.copy())
        state = np.zeros(kernels.N_QP_STATE)
        state[:3] = lam0
        out = np.empty(20)
        it = kernels.qp_bias(dx, MY, SIDE, active, v[0], v[1], v[2], 1.0, GAP, K_MAG, LO, HI, state, out)
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-7)
        assert abs(it - it_ref) <= 1
        assert np.all(out[~active] == 0.0)
