"""Checks of the tray Kalman filter (controller/kalman.py) against the plant it models.

The linear model is compared with finite-difference Jacobians of plantsim.tray.TrayPlant, the
discretisation with scipy's expm, and the filter with a closed-loop MIL run (bench.mil.MilBench).
"""

from __future__ import annotations

import copy

import numpy as np
import numpy.typing as npt
import pytest
import scipy.linalg

from bench.config import load_config
from bench.mil import MilBench
from controller.allocation import bias_currents, nominal_forces
from controller.kalman import discretize, linear_model, measurement_matrix, white_acceleration_q
from plantsim.tray import GRAVITY_M_S2, TrayParams, TrayPlant, covered, gaps

G = GRAVITY_M_S2
PARAMS = TrayParams()  # no load: what the controller's model assumes
PLANT = TrayPlant(PARAMS)
MX, MY = np.asarray(PARAMS.magnet_x_m), np.asarray(PARAMS.magnet_y_m)
M_INV: npt.NDArray[np.float64] = np.asarray(np.linalg.inv(PARAMS.mass_matrix()), dtype=np.float64)

# Central-difference steps: the force ~ gap^-2 varies on the scale of the 5 mm gap; the truncation error
# of a central difference of g^-2 is 2 (h/gap)^2 relative = 8e-10 for h = 0.1 um, and rounding of the
# ~10 m/s^2 accelerations gives eps 10 / (2h) / 4e3 (1/s^2) ~ 3e-12 relative. Angles use h / 0.5 m so
# that the largest surface motion is the same 0.1 um. The force is exactly quadratic in the current, so
# the current difference (1 mA) is exact but for rounding.
H_POSE = np.array([1e-7, 2e-7, 2e-7])
H_CURRENT = 1e-3
# Relative tolerance on the Jacobians (scaled by the largest entry): 1e-6 is 1000x the observed 8e-10 and
# still 100x tighter than any modelling slip (a wrong sign or lever flips entries of relative size ~0.1).
RTOL_JAC = 1e-6


def _bias_point(x_cg: float, gap_ref: float, *, force_n: float = 60 * G / 4, pitch_force_n: float = 0.0,
                roll_split: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Active mask and bias currents (zero elsewhere) as controllers (b)/(c) compute them."""
    cov = covered(PARAMS, x_cg)
    fn = nominal_forces(MX - x_cg, np.sign(MY), force_n=force_n, pitch_force_n=pitch_force_n,
                        roll_split=roll_split, length_m=PARAMS.length_m)
    return cov, np.where(cov, bias_currents(fn, gap_ref, PARAMS.k_mag), 0.0)


def _fd_jacobians(pose0: np.ndarray, currents: np.ndarray, x_cg: float,
                  active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    zero = np.zeros(3)

    def acc(pose: np.ndarray, i: np.ndarray) -> np.ndarray:
        return PLANT.accelerations(pose, zero, i, x_cg)

    j_pose = np.empty((3, 3))
    for j in range(3):
        e = np.zeros(3)
        e[j] = H_POSE[j]
        j_pose[:, j] = (acc(pose0 + e, currents) - acc(pose0 - e, currents)) / (2 * H_POSE[j])
    idx = np.flatnonzero(active)
    j_cur = np.empty((3, idx.size))
    for c, k in enumerate(idx):
        e = np.zeros(currents.shape[0])
        e[k] = H_CURRENT
        j_cur[:, c] = (acc(pose0, currents + e) - acc(pose0, currents - e)) / (2 * H_CURRENT)
    return j_pose, j_cur


def _assert_close_scaled(got: np.ndarray, want: np.ndarray, rtol: float) -> None:
    scale = np.abs(want).max()
    assert scale > 0
    err = np.abs(got - want).max() / scale
    assert err < rtol, f"relative error {err:.3g} >= {rtol:g}\ngot\n{got}\nwant\n{want}"


# --------------------------------------------------------------------------------------------------
# linear model vs the plant
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("x_cg", [0.0, 0.1, 0.2, 0.33])
@pytest.mark.parametrize("z0", [0.0, 20e-6, -50e-6])
def test_linear_model_matches_plant_jacobian(x_cg: float, z0: float) -> None:
    """A (rows 1,3,5 x columns 0,2,4) and B (rows 1,3,5) are the plant's d(acc)/d(pose), d(acc)/d(i).

    The operating point is the hover point at heave z0 (gap_ref = gap0 = gap_nom - z0, so bias currents
    carry m g there); z0 = 0 is the nominal gap.
    """
    gap0 = PARAMS.gap_nom_m - z0
    active, i0 = _bias_point(x_cg, gap0)
    pose0 = np.array([z0, 0.0, 0.0])
    # The bias point is an equilibrium of the plant (accelerations are rounding only) ...
    np.testing.assert_allclose(PLANT.accelerations(pose0, np.zeros(3), i0, x_cg), 0.0, atol=1e-12 * G)
    lm = linear_model(dx=MX[active] - x_cg, dy=MY[active], bias_currents_a=i0[active], gap0_m=gap0,
                      gap_nom_m=PARAMS.gap_nom_m, k_mag=PARAMS.k_mag, mass_matrix_inv=M_INV)
    # ... and of the linear model: A X0 + c = 0 at X0 = pose0 (c only shifts the linearisation point).
    x0 = np.zeros(6)
    x0[0::2] = pose0
    np.testing.assert_allclose(lm.a @ x0 + lm.c, 0.0, atol=1e-12 * G)
    j_pose, j_cur = _fd_jacobians(pose0, i0, x_cg, active)
    _assert_close_scaled(lm.a[1::2, 0::2], j_pose, RTOL_JAC)
    _assert_close_scaled(lm.b[1::2], j_cur, RTOL_JAC)
    # The kinematic rows: pose' = rate exactly, and the inputs act on accelerations only.
    expected_kin = np.zeros((3, 6))
    expected_kin[[0, 1, 2], [1, 3, 5]] = 1.0
    np.testing.assert_array_equal(lm.a[0::2], expected_kin)
    np.testing.assert_array_equal(lm.b[0::2], 0.0)
    # Negative stiffness: heave/roll/pitch diagonal entries > 0 (unstable without feedback), heave
    # C11 = sum a_k / m = 2 (m g) / gap0 / m = 2 g / gap0 because a_k = 2 f_k / gap0 and sum f = m g.
    assert lm.a[1, 0] == pytest.approx(2 * G / gap0, rel=1e-12)
    assert lm.a[3, 2] > 0 and lm.a[5, 4] > 0


@pytest.mark.parametrize(
    ("x_cg", "virtual"),
    [
        (0.1, {"force_n": 1.1 * 60 * G / 4, "pitch_force_n": 30.0, "roll_split": 0.2}),
        (0.33, {"force_n": 0.9 * 60 * G / 4, "pitch_force_n": -40.0, "roll_split": -0.3}),
    ],
)
def test_linear_model_with_pose_virtual_inputs(x_cg: float, virtual: dict[str, float]) -> None:
    """With F, F_q and alpha the bias currents are no equilibrium and C has heave-roll/heave-pitch
    coupling; the Jacobian is still the local derivative of the plant at the bias point."""
    active, i0 = _bias_point(x_cg, PARAMS.gap_nom_m, **virtual)
    lm = linear_model(dx=MX[active] - x_cg, dy=MY[active], bias_currents_a=i0[active],
                      gap0_m=PARAMS.gap_nom_m, gap_nom_m=PARAMS.gap_nom_m, k_mag=PARAMS.k_mag,
                      mass_matrix_inv=M_INV)
    j_pose, j_cur = _fd_jacobians(np.zeros(3), i0, x_cg, active)
    assert abs(j_pose[0, 1]) > 1e-2 * abs(j_pose[0, 0]) and abs(j_pose[0, 2]) > 1e-2 * abs(j_pose[0, 0])
    _assert_close_scaled(lm.a[1::2, 0::2], j_pose, RTOL_JAC)
    _assert_close_scaled(lm.b[1::2], j_cur, RTOL_JAC)


def test_linear_model_with_arbitrary_currents_has_all_couplings() -> None:
    """Random bias currents make every C_ij nonzero (incl. C23 = -sum a dx dy / Ixx, SPEC section 7)."""
    x_cg = 0.2
    active = covered(PARAMS, x_cg)
    i0 = np.where(active, np.random.default_rng(5).uniform(2.0, 4.0, 20), 0.0)
    lm = linear_model(dx=MX[active] - x_cg, dy=MY[active], bias_currents_a=i0[active],
                      gap0_m=PARAMS.gap_nom_m, gap_nom_m=PARAMS.gap_nom_m, k_mag=PARAMS.k_mag,
                      mass_matrix_inv=M_INV)
    j_pose, j_cur = _fd_jacobians(np.zeros(3), i0, x_cg, active)
    assert np.abs(j_pose).min() > 1e-3 * np.abs(j_pose).max()  # a full matrix: a real test of each entry
    _assert_close_scaled(lm.a[1::2, 0::2], j_pose, RTOL_JAC)
    _assert_close_scaled(lm.b[1::2], j_cur, RTOL_JAC)


@pytest.mark.parametrize("pose", [(1e-6, 2e-6, -2e-6), (-2e-6, -1e-6, 3e-6), (0.5e-6, 4e-6, 1e-6)])
def test_linear_model_near_the_operating_point(pose: tuple[float, float, float]) -> None:
    """At poses a few um from the bias point, the plant Jacobian drifts from A at second order only.

    a_k ~ gap^-3 changes by 3 dz_k / gap (to first order), so with max |dz_k| = d every entry moves by at
    most 3 (d / gap) [M^-1 sum a_k |W_k|^T |W_k|]_ij (+ FD error); allow 4 d / gap. The linear prediction
    A dX + c of the acceleration has an error of order (3/2)(d / gap) relative to the first-order term;
    allow 3 d / gap.
    """
    x_cg = 0.1
    active, i0 = _bias_point(x_cg, PARAMS.gap_nom_m)
    lm = linear_model(dx=MX[active] - x_cg, dy=MY[active], bias_currents_a=i0[active],
                      gap0_m=PARAMS.gap_nom_m, gap_nom_m=PARAMS.gap_nom_m, k_mag=PARAMS.k_mag,
                      mass_matrix_inv=M_INV)
    pose_a = np.array(pose)
    d = np.abs(PARAMS.gap_nom_m - gaps(PARAMS, pose_a, x_cg)[active]).max()
    j_pose, _ = _fd_jacobians(pose_a, i0, x_cg, active)
    a_pose = lm.a[1::2, 0::2]
    a_k = 2 * PARAMS.k_mag * i0[active] ** 2 / PARAMS.gap_nom_m**3
    w_abs = np.abs(np.array([np.ones(int(active.sum())), MY[active], -(MX[active] - x_cg)]))
    bound = 4 * d / PARAMS.gap_nom_m * (M_INV @ ((w_abs * a_k) @ w_abs.T)) + RTOL_JAC * np.abs(a_pose).max()
    np.testing.assert_array_less(np.abs(a_pose - j_pose), bound)
    # ... and the drift is really there and resolved by the FD (observed 1.8-4 d / gap of the largest entry,
    # 1000x the FD error).
    assert np.abs(a_pose - j_pose).max() > 0.5 * d / PARAMS.gap_nom_m * np.abs(a_pose).max()
    acc = PLANT.accelerations(pose_a, np.zeros(3), i0, x_cg)
    lin = a_pose @ pose_a + lm.c[1::2]
    assert np.abs(acc - lin).max() <= 3 * d / PARAMS.gap_nom_m * np.abs(lin).max()


# --------------------------------------------------------------------------------------------------
# discretisation, measurement and process noise
# --------------------------------------------------------------------------------------------------


def _expm_reference(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    n, m = a.shape[0], b.shape[1]
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = a
    aug[:n, n:] = b
    e = scipy.linalg.expm(aug * dt)
    return e[:n, :n], e[:n, n:]


def _rel(got: np.ndarray, want: np.ndarray) -> float:
    return float(np.linalg.norm(got - want) / np.linalg.norm(want))


@pytest.mark.parametrize("x_cg", [0.0, 0.2, 0.33])
def test_discretize_matches_expm_for_the_tray_model(x_cg: float) -> None:
    active, i0 = _bias_point(x_cg, PARAMS.gap_nom_m, force_n=1.05 * 60 * G / 4, pitch_force_n=20.0,
                             roll_split=0.1)
    lm = linear_model(dx=MX[active] - x_cg, dy=MY[active], bias_currents_a=i0[active],
                      gap0_m=PARAMS.gap_nom_m, gap_nom_m=PARAMS.gap_nom_m, k_mag=PARAMS.k_mag,
                      mass_matrix_inv=M_INV)
    b_aug = np.column_stack([lm.b, lm.c])  # as TrayKalman.predict folds the offset into B
    for dt in (1e-3, 0.5e-3):
        # spectral radius of A dt: sqrt(C_max) dt ~ 0.11 at 1 kHz
        assert np.abs(np.linalg.eigvals(lm.a)).max() * dt < 0.15
        ad, bd = discretize(lm.a, b_aug, dt)
        ad_ref, bd_ref = _expm_reference(lm.a, b_aug, dt)
        # Truncation after (A dt)^9 / 10!: ~1e-15 relative; scipy's expm is accurate to ~1e-15: 1e-12.
        assert _rel(ad, ad_ref) < 1e-12
        assert _rel(bd, bd_ref) < 1e-12
    # The comparison is sensitive: a 3rd-order series is 1e-6 off.
    ad3, _ = discretize(lm.a, b_aug, 1e-3, order=3)
    assert _rel(ad3, _expm_reference(lm.a, b_aug, 1e-3)[0]) > 1e-8


def test_discretize_matches_expm_for_random_matrices() -> None:
    rng = np.random.default_rng(2024)
    dt = 1e-3
    for _ in range(20):
        a = rng.standard_normal((6, 6))
        a *= 0.1 / np.linalg.norm(a * dt, 2)  # ||A dt||_2 = 0.1
        b = rng.standard_normal((6, 5))
        ad, bd = discretize(a, b, dt)
        ad_ref, bd_ref = _expm_reference(a, b, dt)
        # Truncation 0.1^9 / 10! ~ 3e-16: rounding dominates; 1e-12 relative.
        assert _rel(ad, ad_ref) < 1e-12
        assert _rel(bd, bd_ref) < 1e-12


def test_measurement_matrix_reproduces_surface_heights() -> None:
    rng = np.random.default_rng(8)
    for x_cg in (0.0, 0.17, 0.33):
        active = covered(PARAMS, x_cg)
        dx, dy = MX[active] - x_cg, MY[active]
        h = measurement_matrix(dx, dy)
        assert h.shape == (active.sum(), 6)
        for _ in range(5):
            x = rng.standard_normal(6) * np.array([1e-4, 1e-2, 1e-4, 1e-2, 1e-4, 1e-2])
            z, p, q = x[0], x[2], x[4]
            np.testing.assert_allclose(h @ x, z + p * dy - q * dx, rtol=1e-13, atol=1e-19)
            # ... the same convention as the plant: dz_k = gap_nom - gap_k (rates do not enter).
            np.testing.assert_allclose(h @ x, PARAMS.gap_nom_m - gaps(PARAMS, x[0::2], x_cg)[active],
                                       rtol=0, atol=1e-17)


def test_white_acceleration_q_blocks_and_psd() -> None:
    dt = 1e-3
    psd = np.array([3.0, 0.5, 7.0])
    q = white_acceleration_q(dt, psd)
    np.testing.assert_array_equal(q, q.T)
    # Positive semi-definite: eigenvalues >= -rounding (entries ~ 7e-3, eps ~ 1e-18).
    assert np.linalg.eigvalsh(q).min() > -1e-18
    block = np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    expected = scipy.linalg.block_diag(*(s * block for s in psd))
    np.testing.assert_allclose(q, expected, rtol=1e-14, atol=0)
    # The block is the exact discretisation of a double integrator driven by white acceleration (Van
    # Loan: Q_d = int_0^dt e^{F s} G G^T e^{F^T s} ds with F = [[0,1],[0,0]], G = [0,1]^T).
    f = np.array([[0.0, 1.0], [0.0, 0.0]])
    gg = np.array([[0.0, 0.0], [0.0, 1.0]])
    vl = scipy.linalg.expm(np.block([[-f, gg], [np.zeros((2, 2)), f.T]]) * dt)
    np.testing.assert_allclose(vl[2:, 2:].T @ vl[:2, 2:], block, rtol=1e-10)
    # Each 2x2 block is positive definite (det = psd^2 dt^4 / 12 > 0).
    for i, s in enumerate(psd):
        det = np.linalg.det(q[2 * i:2 * i + 2, 2 * i:2 * i + 2])
        assert det == pytest.approx(s**2 * dt**4 / 12, rel=1e-9)


# --------------------------------------------------------------------------------------------------
# the filter in a closed loop (MIL: TrayPlant + SensorBank + TrayController "proposed")
# --------------------------------------------------------------------------------------------------

HOVER_FROM_S = 2.5   # lift at t=0, 1.5 s cosine ramp, then 1 s to settle
RECORD_S = 0.5


def _truth6(bench: MilBench) -> np.ndarray:
    st = bench.emulator.state
    return np.array([st.pose[0], st.rate[0], st.pose[1], st.rate[1], st.pose[2], st.rate[2]])


@pytest.fixture(scope="module")
def hover() -> dict[str, object]:
    bench = MilBench(load_config(), capacity_s=HOVER_FROM_S + RECORD_S + 1)
    bench.levitate()
    bench.run_until(HOVER_FROM_S)
    n0 = bench.step_index
    prior, truth = [], []
    for _ in range(round(RECORD_S / bench.dt)):
        bench.step()
        # After step n the filter holds its prediction for t_{n+1}; bench.emulator.state is the truth at t_{n+1}.
        prior.append(bench.controller.kalman.state)
        truth.append(_truth6(bench))
    tr = bench.trace
    sl = slice(n0, tr.length)
    post = np.column_stack([tr.z_hat[sl], tr.roll_hat[sl], tr.pitch_hat[sl]])   # posterior at t_n
    pose = np.column_stack([tr.z[sl], tr.roll[sl], tr.pitch[sl]])               # truth at t_n
    return {"bench": bench, "post_err": post - pose, "prior": np.array(prior), "truth": np.array(truth)}


def _active_levers(bench: MilBench) -> tuple[np.ndarray, np.ndarray]:
    active = bench.controller._active
    assert active is not None
    x_cg = bench.emulator.profile.position(bench.now)
    return np.column_stack([np.ones(int(active.sum())), MY[active], -(MX[active] - x_cg)]), active


def test_kalman_hover_error_is_the_unobservable_bias_plus_noise(hover: dict[str, object]) -> None:
    bench = hover["bench"]
    err = hover["post_err"]
    assert isinstance(bench, MilBench) and isinstance(err, np.ndarray)
    assert bench.controller.state.name == "LEVITATING"
    w, active = _active_levers(bench)
    assert active.sum() == 8
    # The filter sees dz_k - b_k; a bias pattern is indistinguishable from a pose change, so the estimate
    # converges to truth minus the least-squares pose of the biases (heave, roll, pitch).
    ls_bias = np.linalg.lstsq(w, bench.emulator.sensors.gap_bias_m[active], rcond=None)[0]
    # Worst case over any biases within +-B (B = 20 um): |LS| <= B * sum |row of pinv(W)|; plus 3 sigma of
    # the per-sample LS noise, sigma = 2 um * norm(row of pinv(W)) (the filter averages more than that).
    pinv = np.linalg.pinv(w)
    bound = 20e-6 * np.abs(pinv).sum(axis=1) + 3 * 2e-6 * np.linalg.norm(pinv, axis=1)
    assert np.all(np.abs(err).max(axis=0) < bound), (np.abs(err).max(axis=0), bound)
    # Sharper: mean error = -LS(bias) within 1 um of surface motion (heave m, roll x 0.5 m, pitch x
    # 0.375 m). The mean of 500 samples of posterior noise (<1 um, correlation ~3 ms) is ~0.1 um; the
    # rest is the model's small mismatch (coil lag, linearisation). Observed offsets ~0.2 um.
    lever = np.array([1.0, 0.5, 0.375])
    np.testing.assert_array_less(np.abs(err.mean(axis=0) + ls_bias) * lever, 1e-6)
    # The scatter about the mean is a fraction of the 2 um sensor noise (observer averaging): < 2 um.
    np.testing.assert_array_less(err.std(axis=0) * lever, 2e-6)


def test_kalman_hover_rates_near_zero(hover: dict[str, object]) -> None:
    bench = hover["bench"]
    prior, truth = hover["prior"], hover["truth"]
    assert isinstance(bench, MilBench) and isinstance(prior, np.ndarray) and isinstance(truth, np.ndarray)
    kf = bench.controller.kalman
    rate_err = prior[:, 1::2] - truth[:, 1::2]
    # The true tray hovers: no mean rate (mean of 500 samples of a ~1e-4 rms jitter: < 2e-5).
    np.testing.assert_array_less(np.abs(truth[:, 1::2].mean(axis=0)), 2e-5)
    # Scatter: the filter's own posterior/prior std sqrt(P) is conservative here (it assumes R = (5 um)^2,
    # the sensors have 2 um): rms error < sqrt(P_rate).
    p_rate = np.sqrt(np.diag(kf.P)[1::2])
    np.testing.assert_array_less(np.sqrt(np.mean(rate_err**2, axis=0)), p_rate)
    # Mean rate offset: the bias-induced pose error e makes the model predict a spurious acceleration
    # C_ii e that the ~60 Hz observer (l1 ~ sqrt(2) w, l2 ~ w^2) balances with a rate offset
    # ~ sqrt(2) C_ii e / w. Allow twice that (with the actual LS bias) plus the 2e-5 noise of the mean.
    w, active = _active_levers(bench)
    ls_bias = np.linalg.lstsq(w, bench.emulator.sensors.gap_bias_m[active], rcond=None)[0]
    x_cg = bench.emulator.profile.position(bench.now)
    _, i0 = _bias_point(x_cg, PARAMS.gap_nom_m)
    lm = linear_model(dx=MX[active] - x_cg, dy=MY[active], bias_currents_a=i0[active],
                      gap0_m=PARAMS.gap_nom_m, gap_nom_m=PARAMS.gap_nom_m, k_mag=PARAMS.k_mag,
                      mass_matrix_inv=M_INV)
    c_diag = np.diag(lm.a[1::2, 0::2])
    omega = 2 * np.pi * bench.cfg.estimator.observer_hz
    allowed = 2 * np.sqrt(2) * c_diag * np.abs(ls_bias) / omega + 2e-5
    np.testing.assert_array_less(np.abs(prior[:, 1::2].mean(axis=0)), allowed)
    # In absolute terms: below 0.3 mm/s (heave) and 0.6 mrad/s (roll, pitch), i.e. < 1 um of motion per
    # control period.
    np.testing.assert_array_less(np.abs(prior[:, 1::2].mean(axis=0)), [3e-4, 6e-4, 6e-4])


@pytest.mark.parametrize(("axis", "offset"), [(0, 100e-6), (2, 200e-6), (4, -100e-6 / 0.375)])
def test_kalman_recovers_from_a_wrong_estimate(hover: dict[str, object], axis: int, offset: float) -> None:
    """100 um of surface error (heave; roll 200 urad at y = 0.5 m; pitch at dx = 0.375 m) is gone in 50 ms.

    The "proposed" controller does not use the estimate, so a deep copy with a perturbed filter follows
    exactly the same trajectory and measurements: the difference of the two estimates is the filter's
    own error dynamics, free of noise and bias.
    """
    base = hover["bench"]
    assert isinstance(base, MilBench)
    ref = copy.deepcopy(base)
    pert = copy.deepcopy(base)
    pert.controller.kalman.x[axis] += offset
    lever = [1.0, 1.0, 0.5, 1.0, 0.375, 1.0][axis]
    diff, abs_err = [], []
    for _ in range(60):
        ref.step()
        pert.step()
        np.testing.assert_array_equal(pert.emulator.state.pose, ref.emulator.state.pose)  # same truth
        diff.append((pert.controller.kalman.state - ref.controller.kalman.state)[axis] * lever)
        abs_err.append((pert.controller.kalman.state - _truth6(pert))[axis] * lever)
    diff_a, abs_a = np.abs(np.array(diff)), np.abs(np.array(abs_err))
    # A ~60 Hz observer (w = 377 rad/s, damped) decays by > 10x in 20 ms and > 100x in 50 ms.
    assert diff_a[19] < 10e-6
    np.testing.assert_array_less(diff_a[49:], 1e-6)
    # Against the truth (incl. the ~5 um bias offset and noise): below 10 um from 50 ms on.
    np.testing.assert_array_less(abs_a[49:], 10e-6)
    assert diff_a[0] > 20e-6  # the perturbation was real and not wiped out by one update
