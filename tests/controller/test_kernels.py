"""The controller's compiled kernels (controller/kernels.py) against their numpy/filterpy references.

Tolerances: the kernels evaluate the same expressions in a different summation order (scalar loops
against numpy/BLAS products over <= 20 terms; a Cholesky solve against filterpy's explicit inverse of a
well-conditioned 8x8 innovation covariance, cond ~ 1e4), so they agree to rounding: ~1e-15 relative per
operation, a few 1e-13 after the solve. 1e-11 relative (of the largest element of the quantity
compared) leaves a margin and still catches any modelling difference, which would be >= 1e-6.
"""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from bench.config import load_config
from bench.params import controller_params, emulator_params, plant_params
from controller import kernels
from controller.allocation import bias_currents, nominal_forces
from controller.kalman import (
    KalmanTuning,
    ReferenceTrayKalman,
    TrayKalman,
    discretize,
    linear_model,
    measurement_matrix,
)
from controller.node import ControllerNode
from controller.pd import GapPd, PdGains
from controller.tray_controller import ReferenceTrayController, TrayController
from drivers.frames import FaultInjection, FaultKind, LoadCommand
from plantsim.emulator import TrayEmulator

RTOL = 1e-11
M = np.diag([60.0, 5.0, 5.0])
M_INV = np.ascontiguousarray(np.linalg.inv(M))
K_MAG, GAP_NOM = 0.41e-3, 5e-3
DY8 = np.array([0.5] * 4 + [-0.5] * 4)


def _close(fast: np.ndarray, ref: np.ndarray, rtol: float = RTOL) -> None:
    np.testing.assert_allclose(fast, ref, rtol=rtol, atol=rtol * float(np.max(np.abs(ref))))


def _filter_state(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    x = rng.normal(0.0, [1e-4, 1e-2, 2e-4, 2e-2, 2e-4, 2e-2])
    a = rng.normal(0.0, 1.0, (6, 6)) * np.sqrt([1e-8, 1e-4, 1e-7, 1e-3, 1e-7, 1e-3])[:, None]
    return x, np.ascontiguousarray(a @ a.T + np.diag([1e-10, 1e-6, 1e-9, 1e-5, 1e-9, 1e-5]))


@pytest.mark.parametrize("seed", range(5))
def test_kf_update_equals_filterpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x, p = _filter_state(rng)
    n = int(rng.choice([6, 7, 8]))
    dx = rng.uniform(-0.45, 0.45, n)
    dy = rng.choice([0.5, -0.5], n)
    z = rng.normal(0.0, 1e-4, n)
    r_var = (5e-6) ** 2
    kf = KalmanFilter(dim_x=6, dim_z=n)
    kf.x, kf.P = x[:, None].copy(), p.copy()
    kf.update(z[:, None], R=np.eye(n) * r_var, H=measurement_matrix(dx, dy))
    xf, pf = x.copy(), p.copy()
    kernels.kf_update(xf, pf, z, np.ascontiguousarray(dx), np.ascontiguousarray(dy), np.ones(n, dtype=bool), r_var)
    _close(xf, kf.x[:, 0])
    _close(pf, kf.P)


@pytest.mark.parametrize("seed", range(5))
def test_kf_predict_equals_linear_model_discretize_and_filterpy(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    x, p = _filter_state(rng)
    dx = np.array([-0.375, -0.125, 0.125, 0.375] * 2) - rng.uniform(-0.1, 0.1)
    bias = rng.uniform(1.5, 4.5, 8)
    u = rng.normal(0.0, 0.3, 8)
    gap0 = rng.uniform(4.5e-3, 9e-3)
    dt = 1e-3
    q = np.ascontiguousarray(np.diag(rng.uniform(1e-14, 1e-10, 6)))
    lm = linear_model(dx=dx, dy=DY8, bias_currents_a=bias, gap0_m=gap0, gap_nom_m=GAP_NOM, k_mag=K_MAG,
                      mass_matrix_inv=M_INV)
    ad, bd = discretize(lm.a, np.column_stack([lm.b, lm.c]), dt)
    kf = KalmanFilter(dim_x=6, dim_z=8)
    kf.x, kf.P = x[:, None].copy(), p.copy()
    kf.predict(u=np.append(u, 1.0)[:, None], B=bd, F=ad, Q=q)
    xf, pf = x.copy(), p.copy()
    kernels.kf_predict(xf, pf, dx, DY8, bias, bias + u, np.ones(8, dtype=bool), gap0, GAP_NOM, K_MAG, M_INV, dt, q)
    _close(xf[0::2], kf.x[0::2, 0])     # poses and rates separately: they differ by ~100x in scale
    _close(xf[1::2], kf.x[1::2, 0])
    _close(pf, kf.P)


def test_tray_kalman_fast_and_reference_agree_over_many_steps() -> None:
    """Alternating update/predict for 200 periods: the two implementations stay together (the filter is
    stable, so rounding differences do not grow)."""
    rng = np.random.default_rng(5)
    fast, ref = (cls(dt=1e-3, tuning=KalmanTuning(), mass_matrix=M, k_mag=K_MAG, gap_nom_m=GAP_NOM)
                 for cls in (TrayKalman, ReferenceTrayKalman))
    dx = np.array([-0.375, -0.125, 0.125, 0.375] * 2) - 0.05
    z = rng.normal(0.0, 1e-4, 8)
    for kf in (fast, ref):
        kf.reset(z, dx, DY8)
    for _ in range(200):
        z = z + rng.normal(0.0, 2e-6, 8)
        bias = rng.uniform(2.5, 3.5, 8)
        cmd = bias + rng.normal(0.0, 0.05, 8)
        for kf in (fast, ref):
            kf.update(z, dx, DY8)
            kf.predict_about(dx=dx, dy=DY8, bias_currents_a=bias, command_a=cmd, gap0_m=5.2e-3)
    _close(fast.x[0::2], ref.x[0::2], 1e-9)
    _close(fast.x[1::2], ref.x[1::2], 1e-9)
    _close(fast.P, ref.P, 1e-9)


@pytest.mark.parametrize("virtual", [(147.15, 0.0, 0.0), (171.7, -20.0, -0.15), (120.0, 30.0, 0.4)])
def test_triangular_bias_equals_nominal_forces_and_bias_currents(virtual: tuple[float, float, float]) -> None:
    mx = np.concatenate([-0.375 + 0.25 * np.arange(10)] * 2)
    side = np.sign(np.concatenate([np.full(10, 0.5), np.full(10, -0.5)]))
    for x_cg in np.linspace(-0.3, 0.6, 37):
        dx = mx - x_cg
        active = np.abs(dx) < 0.499
        fn = nominal_forces(dx, side, force_n=virtual[0], pitch_force_n=virtual[1], roll_split=virtual[2])
        ref = np.where(active, bias_currents(fn, 5.1e-3, K_MAG), 0.0)
        out = np.empty(20)
        kernels.triangular_bias(dx, side, active, *virtual, 1.0, 5.1e-3, K_MAG, out)
        np.testing.assert_allclose(out, ref, rtol=1e-14, atol=0)


def test_pd_kernel_equals_the_numpy_step() -> None:
    rng = np.random.default_rng(9)
    fast, ref = GapPd(PdGains(), 1e-3, 20), GapPd(PdGains(), 1e-3, 20)
    active = np.zeros(20, dtype=bool)
    for _ in range(300):
        flip = rng.random(20) < 0.05          # magnets switch on and off (activation without a kick)
        active = active ^ flip
        error = np.where(active, rng.normal(0.0, 1e-4, 20), np.nan)   # NaN where inactive, as the controller
        np.testing.assert_allclose(fast.step(error, active), ref.step_reference(error, active), rtol=1e-14,
                                   atol=1e-18)
    np.testing.assert_allclose(fast.derivative, ref.derivative, rtol=1e-14, atol=1e-18)


@pytest.mark.parametrize(("kind", "load"), [
    ("pose", (10.0, 0.25, 0.25)),       # the triangular bias with pose loops
    ("pd", (10.0, 0.25, 0.25)),         # the uniform bias
    ("pose-qp", (28.0, 0.42, 0.4)),     # the QP allocation, projecting (the family cannot level this load)
])
def test_controller_fast_and_reference_give_the_same_commands(kind: str, load: tuple[float, float, float]) -> None:
    """The whole controller both ways on the same frames: the plant is closed around the fast one, the
    reference controller reads the same samples. Lift, pose control on an eccentric load, a travel with
    actuator switching, pose control's release during it, a side's gap frame lost for 20 periods (the
    hold, the ride-through, the readings' return): every period's active set and state are identical,
    commands agree to 1e-9 A."""
    cfg = load_config(overrides=[f"controller.kind={kind}"])
    emu = TrayEmulator(emulator_params(cfg))
    emu.on_load_command(LoadCommand(*load))
    projected = 0
    params = controller_params(cfg, plant_params(cfg))
    fast, ref = ControllerNode(TrayController(params)), ControllerNode(ReferenceTrayController(params))
    dt = params.dt
    for n in range(round(4.0 / dt)):
        t = n * dt
        if n == 100:
            for node in (fast, ref):
                node.controller.levitate(t)
        if n == 2000 and kind in ("pose", "pose-qp"):
            for node in (fast, ref):
                node.controller.set_pose_control(True)
        if n == 2500:
            emu.profile.add(t, 1.2, 0.3)
            for node in (fast, ref):
                node.controller.travel(t, until_s=t + 1.2)
        if n == 3000 and kind in ("pose", "pose-qp"):   # the release ramp, during the move
            for node in (fast, ref):
                node.controller.set_pose_control(False)
        left, right, pos = emu.on_sync(n)
        if 3300 <= n < 3320:      # a side's gap frame lost for 20 periods: held, then the ride-through
            left = None
        cmd = fast.step(n, t, left, right, pos)
        ref.step(n, t, left, right, pos)
        a, b = fast.last_output, ref.last_output
        assert a is not None and b is not None
        assert a.state is b.state
        np.testing.assert_array_equal(a.active, b.active)
        np.testing.assert_allclose(a.current_cmd_a, b.current_cmd_a, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.bias_current_a, b.bias_current_a, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.estimate, b.estimate, rtol=1e-9, atol=1e-12, equal_nan=True)
        assert fast.controller.qp_iterations == ref.controller.qp_iterations
        projected += fast.controller.qp_iterations > 0
        emu.queue_command(cmd)
        emu.advance_period()
    assert a is not None
    if kind in ("pose", "pose-qp"):
        assert a.state.name == "LEVITATING"   # (pd with this load and move faults, in both the same way)
    if kind == "pose-qp":
        assert projected > 100               # the projection ran (iterations: the family alone would clip)


@pytest.mark.parametrize("seed", range(6))
def test_gate_kernel_fits_the_least_squares_plane_and_blames_the_worst(seed: int) -> None:
    """kernels.gate_sensors against np.linalg.lstsq: the same worst reading and leaky counts."""
    rng = np.random.default_rng(40 + seed)
    mx = np.concatenate([-0.375 + 0.25 * np.arange(10)] * 2)
    my = np.concatenate([np.full(10, 0.5), np.full(10, -0.5)])
    dx = mx - rng.uniform(-0.1, 0.4)
    measured = np.abs(dx) < 0.499
    measured[rng.integers(0, 20)] = False                      # one reading missing
    idx = np.flatnonzero(measured)
    pose = rng.normal(0.0, [1e-4, 3e-4, 3e-4])
    gap = GAP_NOM - (pose[0] + pose[1] * my - pose[2] * dx) + rng.normal(0.0, 2e-6, 20)
    bad = int(rng.choice(idx))
    gap[bad] += 0.5e-3 if seed % 2 else 0.05e-3              # beyond / within the 0.1 mm gate
    gap[~measured] = np.nan
    pv = np.zeros(kernels.N_PARAMS)
    pv[kernels.P_GAP_NOM], pv[kernels.P_MIN_VALID], pv[kernels.P_GATE_M] = GAP_NOM, 6, 0.1e-3
    pv[kernels.P_GATE_COUNT], pv[kernels.P_GATE_DECAY] = 3, 0.25
    gate = rng.choice([0.0, 0.5, 2.0], 20)
    expected = gate.copy()
    rows = np.column_stack([np.ones(idx.shape[0]), my[idx], -dx[idx]])
    coef = np.linalg.lstsq(rows, GAP_NOM - gap[idx], rcond=None)[0]
    residual = np.abs(GAP_NOM - gap[idx] - rows @ coef)
    worst = int(np.argmax(residual))
    step = np.full(idx.shape[0], -0.25)
    step[worst] = 1.0 if residual[worst] > 0.1e-3 else -0.25
    expected[idx] = np.maximum(expected[idx] + step, 0.0)
    newly, fit = np.zeros(20, dtype=bool), np.empty(3)
    kernels.gate_sensors(gap, dx, my, gate, measured, newly, pv, fit)
    _close(fit, coef, 1e-9)
    np.testing.assert_array_equal(gate, expected)
    np.testing.assert_array_equal(newly, measured & (expected >= 3))
    if seed % 2:                                                # the biased one is blamed
        assert idx[worst] == bad and residual[worst] > 0.1e-3


@pytest.mark.parametrize(("fault", "delay", "kind"), [(FaultInjection(FaultKind.SENSOR_BIAS, 1, 500), 1, "pose"),
                                                      (FaultInjection(FaultKind.SENSOR_LOST, 12), 1, "pose"),
                                                      (FaultInjection(FaultKind.SENSOR_NOISY, 2, 300), 0, "pose"),
                                                      (None, 2, "pose"),
                                                      (None, 1, "local-integrators")])
def test_controller_fast_and_reference_agree_under_sensor_faults(fault: FaultInjection | None, delay: int,
                                                                 kind: str) -> None:
    """The fused kernel path against the reference on the same frames with a biased (masked by the gate),
    lost (virtual sensor) or noisy sensor, other command delays, the local integrators, and a landing to
    idle: same active sets, masks and states, commands to 1e-9 A."""
    # (two samples of delay at 1 kHz is just unstable, spectral radius 1.004: allowed, the paths must agree anyway)
    cfg = load_config(overrides=[f"controller.kind={kind}", f"control.delay_samples={delay}",
                                 "control.allow_unstable=true"])
    emu = TrayEmulator(emulator_params(cfg))
    params = controller_params(cfg, plant_params(cfg))
    fast, ref = ControllerNode(TrayController(params)), ControllerNode(ReferenceTrayController(params))
    dt = params.dt
    states = set()
    for n in range(round(4.4 / dt)):
        t = n * dt
        if n == 100:
            for node in (fast, ref):
                node.controller.levitate(t)
        if n == 1700 and kind == "pose":
            for node in (fast, ref):
                node.controller.set_pose_control(True)
        if n == 1800 and fault is not None:
            emu.on_fault(fault)
        if n == 2500:
            for node in (fast, ref):
                node.controller.land(t)
        left, right, pos = emu.on_sync(n)
        cmd = fast.step(n, t, left, right, pos)
        ref.step(n, t, left, right, pos)
        a, b = fast.last_output, ref.last_output
        assert a is not None and b is not None
        assert a.state is b.state and a.fault_reason == b.fault_reason
        np.testing.assert_array_equal(a.active, b.active)
        np.testing.assert_allclose(a.current_cmd_a, b.current_cmd_a, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.bias_current_a, b.bias_current_a, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.estimate, b.estimate, rtol=1e-9, atol=1e-12, equal_nan=True)
        assert fast.controller.masked == ref.controller.masked
        states.add(a.state.name)
        emu.queue_command(cmd)
        emu.advance_period()
    assert a is not None
    assert states == {"IDLE", "LIFTING", "LEVITATING", "LANDING"} and a.state.name == "IDLE"
    if fault is not None and fault.kind is not FaultKind.SENSOR_LOST:
        assert fast.controller.masked == {fault.channel}
