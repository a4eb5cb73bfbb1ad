"""Tests for the tray controller core (controller/tray_controller.py; SPEC section 2, controllers a-c).

The controller is driven with synthetic sensor frames: every covered magnet (|dx| < L/2) reads the same
gap, uncovered ones read NaN (the gap sensors are "only valid while covered"). With gaps that follow the
supervisor's own gap reference the gap errors are exactly zero, so the PD terms vanish and the commands
must equal the bias currents.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.allocation import nominal_forces
from controller.statemachine import State, SupervisorParams, cosine_ramp
from controller.tray_controller import (
    CONTROLLER_KINDS,
    POSE_KINDS,
    ControllerError,
    ControllerParams,
    ControlOutput,
    SensorFrame,
    TrayController,
    TrayModel,
    TripEnvelope,
)
from plantsim.tray import magnet_positions

MX, MY = magnet_positions()
MODEL = TrayModel(magnet_x_m=tuple(MX), magnet_y_m=tuple(MY))
G = 9.81
WEIGHT = MODEL.mass_kg * G
DT = 1e-3
RAMP_S = 0.2  # short lift ramp for speed (the default 1.5 s one is exercised once)
NO_FLOOR = TripEnvelope(min_gap_m=-1.0)   # the trip's envelope alone: synthetic gaps jump, at absurd speeds
GAP_NOM = MODEL.gap_nom_m
GAP_LANDED = MODEL.gap_landed_m


def _params(kind: str, **kw: object) -> ControllerParams:
    kw.setdefault("supervisor", SupervisorParams(ramp_s=RAMP_S))
    return ControllerParams(kind=kind, dt=DT, model=MODEL, **kw)  # type: ignore[arg-type]


def _gaps(x_cg: float, gap: float) -> np.ndarray:
    return np.where(np.abs(MX - x_cg) < MODEL.length_m / 2, gap, np.nan)


def _lift(ctrl: TrayController, ramp_s: float = RAMP_S) -> tuple[int, ControlOutput]:
    """Levitate at t = 0 from 10 mm with frames that follow the lift ramp; stop in LEVITATING at gap_nom.

    Returns the next step index and the first LEVITATING output."""
    ctrl.levitate(0.0)
    k = 0
    while True:
        t = k * DT
        out = ctrl.step(SensorFrame(t=t, gap_m=_gaps(0.0, cosine_ramp(t, 0.0, ramp_s, GAP_LANDED, GAP_NOM)),
                                    x_m=0.0))
        k += 1
        assert out.state in (State.LIFTING, State.LEVITATING), out.fault_reason
        if out.state is State.LEVITATING:
            return k, out
        assert k < 10 * ramp_s / DT


def _levitated(kind: str, **kw: object) -> tuple[TrayController, int]:
    ctrl = TrayController(_params(kind, **kw))
    k, _ = _lift(ctrl)
    return ctrl, k


def _step(ctrl: TrayController, k: int, gap: np.ndarray | float, x: float = 0.0) -> ControlOutput:
    g = _gaps(x, gap) if np.isscalar(gap) else np.asarray(gap, dtype=float)
    return ctrl.step(SensorFrame(t=k * DT, gap_m=g, x_m=x))


# --------------------------------------------------------------------------------------------------
# parameter validation
# --------------------------------------------------------------------------------------------------


def test_unknown_kind_names_the_kind_and_the_known_ones() -> None:
    with pytest.raises(ControllerError) as exc:
        ControllerParams(kind="fuzzy", dt=DT, model=MODEL)
    msg = str(exc.value)
    assert "fuzzy" in msg
    for kind in CONTROLLER_KINDS:
        assert kind in msg


def test_known_kinds() -> None:
    assert set(CONTROLLER_KINDS) == {"pd", "proposed", "pose", "pose-qp", "local-integrators"}
    for kind in CONTROLLER_KINDS:
        ControllerParams(kind=kind, dt=DT, model=MODEL)


@pytest.mark.parametrize("dt", [0.0, -1e-3, math.nan])
def test_non_positive_dt_is_rejected(dt: float) -> None:
    with pytest.raises(ControllerError, match="dt"):
        ControllerParams(kind="pd", dt=dt, model=MODEL)


def test_negative_delay_is_rejected() -> None:
    with pytest.raises(ControllerError, match="delay_samples"):
        ControllerParams(kind="pd", dt=DT, model=MODEL, delay_samples=-1)


@pytest.mark.parametrize("model", [TrayModel(), TrayModel(magnet_x_m=(0.0, 0.1), magnet_y_m=(0.5,))])
def test_bad_magnet_layout_is_rejected(model: TrayModel) -> None:
    with pytest.raises(ControllerError, match="magnet_x_m"):
        ControllerParams(kind="pd", dt=DT, model=model)


def test_controller_error_is_a_value_error() -> None:
    assert issubclass(ControllerError, ValueError)


@pytest.mark.parametrize("kind", ["pd", "proposed", "local-integrators"])
def test_pose_control_needs_the_pose_kind(kind: str) -> None:
    ctrl = TrayController(_params(kind))
    assert not ctrl.pose_enabled
    with pytest.raises(ControllerError, match=kind):
        ctrl.set_pose_control(True)
    assert not ctrl.pose_enabled
    ctrl.set_pose_control(False)  # switching off is always allowed
    assert not ctrl.pose_enabled


def test_pose_kind_starts_with_pose_control_and_off_resets_it() -> None:
    ctrl = TrayController(_params("pose"))
    assert ctrl.pose_enabled
    ctrl.pose.step(heave_error_m=1e-4, roll_error_rad=1e-3, pitch_error_rad=1e-3, dt=0.1)
    assert ctrl.pose.value.roll_split != 0.0
    ctrl.set_pose_control(False)
    assert not ctrl.pose_enabled
    assert ctrl.pose.value.roll_split == 0.0 and ctrl.pose.value.pitch_force_n == 0.0
    assert ctrl.pose.value.force_n == pytest.approx(WEIGHT / 4)
    ctrl.set_pose_control(True)
    assert ctrl.pose_enabled


@pytest.mark.parametrize("release_s", [0.0, 0.05, 0.5])
def test_pose_control_off_ramps_the_virtual_inputs_to_the_plain_ones(release_s: float) -> None:
    """Bumpless: from the loops' last output to the plain allocation's, linearly over pose_release_s (a
    step swung a 27 kg load levelled at a corner through the trip); back on mid-ramp, from the ramp."""
    ctrl, k = _levitated("pose", pose_release_s=release_s)
    ctrl.pose.step(heave_error_m=2e-5, roll_error_rad=1e-3, pitch_error_rad=-1e-3, dt=0.5)
    start = ctrl.pose.value
    base = WEIGHT / 4
    ctrl.set_pose_control(False)
    n = round(release_s / DT)
    for j in range(n + 3):
        v = _step(ctrl, k + j, GAP_NOM).virtual
        f = min(1.0, j * DT / release_s) if release_s > 0 else 1.0
        assert v.force_n == pytest.approx(start.force_n + f * (base - start.force_n), rel=1e-12, abs=1e-9)
        assert v.roll_split == pytest.approx(start.roll_split * (1 - f), abs=1e-12)
        assert v.pitch_force_n == pytest.approx(start.pitch_force_n * (1 - f), abs=1e-9)
    if release_s < 0.5:
        return
    k += n + 3
    ctrl.set_pose_control(True)
    ctrl.set_pose_control(False)
    half = round(n / 2)
    mid = [_step(ctrl, k + j, GAP_NOM).virtual for j in range(half + 1)][-1]
    assert mid.force_n == pytest.approx(base, rel=1e-9)        # (the loops had nothing left to release)
    ctrl2, k2 = _levitated("pose", pose_release_s=release_s)
    ctrl2.pose.step(heave_error_m=0.0, roll_error_rad=1e-3, pitch_error_rad=0.0, dt=0.5)
    first = ctrl2.pose.value
    ctrl2.set_pose_control(False)
    ramp = [_step(ctrl2, k2 + j, GAP_NOM).virtual for j in range(half + 1)][-1]
    ctrl2.set_pose_control(True)                               # back on half-way: from the ramp's value
    assert ctrl2.pose.value.roll_split == pytest.approx(ramp.roll_split, abs=1e-12)
    assert 0 < ramp.roll_split < first.roll_split


# --------------------------------------------------------------------------------------------------
# levitating at the nominal gap: commands are the bias currents
# --------------------------------------------------------------------------------------------------


def _expected_bias(kind: str) -> np.ndarray:
    under = np.abs(MX) < MODEL.length_m / 2
    if kind == "pd":
        i0 = GAP_NOM * math.sqrt(WEIGHT / (8 * MODEL.k_mag))  # SPEC (a)
        return np.where(under, i0, 0.0)
    fn = nominal_forces(MX, np.sign(MY), force_n=WEIGHT / 4, length_m=MODEL.length_m)
    return np.where(under, GAP_NOM * np.sqrt(fn / MODEL.k_mag), 0.0)


@pytest.mark.parametrize("kind", ["pd", "pose"])  # (b) and local-integrators share pose's bias path
def test_lift_with_default_ramp_follows_the_reference_with_bias_commands(kind: str) -> None:
    ctrl = TrayController(ControllerParams(kind=kind, dt=DT, model=MODEL))
    ctrl.levitate(0.0)
    ramp = SupervisorParams().ramp_s
    for k in range(round(ramp / DT) + 50):
        t = k * DT
        ref = cosine_ramp(t, 0.0, ramp, GAP_LANDED, GAP_NOM)
        out = ctrl.step(SensorFrame(t=t, gap_m=_gaps(0.0, ref), x_m=0.0))
        assert out.gap_ref_m == pytest.approx(ref, abs=1e-15)
        assert out.state is (State.LIFTING if t < ramp else State.LEVITATING)
        np.testing.assert_allclose(out.current_cmd_a, out.bias_current_a, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.current_cmd_a, _expected_bias(kind), rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("kind", CONTROLLER_KINDS)
def test_levitating_at_nominal_gap_commands_equal_bias(kind: str) -> None:
    ctrl, k = _levitated(kind)
    for j in range(50):
        out = _step(ctrl, k + j, GAP_NOM)
    assert out.state is State.LEVITATING
    assert out.fault_reason is None
    assert out.gap_ref_m == GAP_NOM
    np.testing.assert_array_equal(np.flatnonzero(out.active), [0, 1, 2, 3, 10, 11, 12, 13])
    # PD terms are zero: the command is the bias, exactly (up to rounding).
    np.testing.assert_allclose(out.current_cmd_a, out.bias_current_a, rtol=0, atol=1e-12)
    # Pose kinds: the Kalman estimate lags the fast 0.2 s lift ramp by ~3 um at its end, which the heave
    # integrator turns into a few mN of F (1e-5 of it) before the estimate settles at the datum; the
    # virtual inputs are otherwise nominal. The other kinds have no integrator: rounding only.
    # pose-qp: the family is within the coil limits here, so its QP leaves the forces as they are.
    rtol = 1e-4 if kind in POSE_KINDS else 1e-9
    np.testing.assert_allclose(out.current_cmd_a, _expected_bias(kind), rtol=rtol, atol=1e-12)
    if kind in POSE_KINDS:
        assert out.virtual.roll_split == pytest.approx(0.0, abs=1e-12)
        assert out.virtual.pitch_force_n == pytest.approx(0.0, abs=1e-9)
    # And the forces they make at gap_nom carry the tray.
    forces = MODEL.k_mag * (out.current_cmd_a / GAP_NOM) ** 2
    assert forces.sum() == pytest.approx(WEIGHT, rel=2 * rtol)


def test_pd_kind_bias_is_uniform_and_proposed_is_triangular() -> None:
    out_pd = _step(*_levitated("pd"), GAP_NOM)
    on = out_pd.current_cmd_a[out_pd.active]
    assert on.size == 8
    np.testing.assert_allclose(on, on[0], rtol=1e-12)
    assert on[0] == pytest.approx(2.118, abs=1e-3)
    out_b = _step(*_levitated("proposed"), GAP_NOM)
    # Inner magnets (|dx| = 0.125) carry 0.75 F, outer (0.375) 0.25 F: currents in ratio sqrt(3).
    i = out_b.current_cmd_a
    assert i[1] / i[0] == pytest.approx(math.sqrt(3), rel=1e-9)
    assert i[1] == pytest.approx(GAP_NOM * math.sqrt(0.75 * WEIGHT / 4 / MODEL.k_mag), rel=1e-9)


@pytest.mark.parametrize("kind", ["pd", "proposed"])
def test_bias_follows_the_active_set_during_travel(kind: str) -> None:
    """Travel 0 -> 0.25 m (0.5 mm per period) through a handover with gaps at gap_nom.

    (b) keeps the total force and changes no magnet's force by more than ~1 N per period: the switching
    magnets leave and join with a share of at most (margin + hysteresis + one x step) / (L/2) = 0.007 F.
    (a) drops the switching magnet's whole mg/8 = 74 N at once, as in the paper's Fig. 2."""
    ctrl, k = _levitated(kind)
    ctrl.travel(k * DT, until_s=k * DT + 10.0)
    prev_f = None
    max_step = 0.0
    for j, x in enumerate(np.linspace(0.0, 0.25, 501)):
        out = _step(ctrl, k + j, GAP_NOM, x=float(x))
        assert out.state is State.TRAVELLING, out.fault_reason
        for side in (slice(0, 10), slice(10, 20)):
            assert out.active[side].sum() in (3, 4)
        np.testing.assert_allclose(out.current_cmd_a, out.bias_current_a, rtol=0, atol=1e-12)
        f = MODEL.k_mag * (out.current_cmd_a / GAP_NOM) ** 2
        if kind == "proposed":
            # Missing at most the shares of two magnets inside the hysteresis band, 2 * 0.006 F per side.
            assert f.sum() == pytest.approx(WEIGHT, rel=0.006)
        else:
            assert f.sum() == pytest.approx(WEIGHT, rel=1e-9)
        if prev_f is not None:
            max_step = max(max_step, float(np.max(np.abs(f - prev_f))))
        prev_f = f
    if kind == "proposed":
        assert max_step < 0.008 * WEIGHT / 4 + 0.2
    else:
        assert max_step == pytest.approx(WEIGHT / 8, rel=1e-6)


# --------------------------------------------------------------------------------------------------
# faults
# --------------------------------------------------------------------------------------------------


def _pose_gaps(x_cg: float, gap: float, heave: float = 0.0, roll: float = 0.0, pitch: float = 0.0) -> np.ndarray:
    """The covered magnets' gaps of a rigid tray at (heave [m], roll, pitch [rad]) about gap."""
    return np.where(np.abs(MX - x_cg) < MODEL.length_m / 2, gap - (heave + roll * MY - pitch * (MX - x_cg)), np.nan)


@pytest.mark.parametrize(("pose", "axis", "name"), [
    ((-1.6e-3, 0.0, 0.0), "heave error -1.60 mm", "left magnet #1"),
    ((1.6e-3, 0.0, 0.0), "heave error +1.60 mm", "left magnet #1"),
    ((0.0, 3.2e-3, 0.0), "roll error +3.20 mrad", "left magnet #1"),
    ((0.0, 0.0, -3.3e-3), "pitch error -3.30 mrad", "left magnet #1"),
])
def test_pose_error_beyond_the_envelope_faults_naming_axis_and_magnet(pose: tuple[float, float, float], axis: str,
                                                                     name: str) -> None:
    """The instability trip judges the pose of the plane through the measured gaps against the envelope
    (default: 1.5 mm heave, 3 mrad roll and pitch): beyond it a fault, coils off, settling to IDLE with
    the reason latched; the message names the axis and the magnet with the largest gap error. (The
    gaps jump there in one period: the stopping-gap floor, tested below, is off here.)"""
    ctrl, k = _levitated("proposed", trip=NO_FLOOR)
    out = _step(ctrl, k, _pose_gaps(0.0, GAP_NOM, *pose))
    assert out.state is State.FAULT
    assert out.fault_reason is not None and axis in out.fault_reason and name in out.fault_reason
    assert "instability limit" in out.fault_reason
    np.testing.assert_array_equal(out.current_cmd_a, np.zeros(20))
    settle = ctrl.params.supervisor.fault_settle_s
    for j in range(1, round(settle / DT) + 2):
        out = _step(ctrl, k + j, GAP_LANDED)
        np.testing.assert_array_equal(out.current_cmd_a, np.zeros(20))
        # the loop is off: no model-based estimate (it diverged), the pose the readings say, at rest
        np.testing.assert_allclose(out.estimate, [GAP_NOM - GAP_LANDED, 0, 0, 0, 0, 0], atol=1e-12)
    assert out.state is State.IDLE
    assert out.fault_reason is not None and axis in out.fault_reason


def test_pose_error_within_the_envelope_does_not_fault() -> None:
    ctrl, k = _levitated("proposed", trip=NO_FLOOR)
    out = _step(ctrl, k, _pose_gaps(0.0, GAP_NOM, -1.4e-3, 2.8e-3, -2.8e-3))
    assert out.state is State.LEVITATING
    assert out.fault_reason is None


@pytest.mark.parametrize(("index", "offset_m"), [(1, 2.0e-3), (12, -1.6e-3), (3, 3.0e-3)])
def test_one_reading_off_the_plane_is_a_sensor_fault_not_an_instability(index: int, offset_m: float) -> None:
    """A single reading far off the plane of the others (a sensor fault: a jump in its bias) is this
    period's outlier: it runs on the predicted gap (its magnet keeps its feed-forward share) and neither
    trips the controller nor reaches the PD; masked once the gate's count is reached."""
    ctrl, k = _levitated("proposed")
    ref = _step(ctrl, k, GAP_NOM)
    gaps = _gaps(0.0, GAP_NOM)
    gaps[index] += offset_m
    for j in range(1, ctrl.params.sensor_gate_count + 2):
        out = _step(ctrl, k + j, gaps)
        assert out.state is State.LEVITATING, out.fault_reason
        assert out.active[index]
        assert out.current_cmd_a[index] == pytest.approx(ref.current_cmd_a[index], abs=0.05)
    assert ctrl.masked == {index}


@pytest.mark.parametrize("speed_m_s", [0.001, 0.05, 0.15])
def test_a_gap_closing_below_the_floor_trips_whatever_the_envelope(speed_m_s: float) -> None:
    """The tray pitches so that the magnets at dx = +0.375 m close at a steady speed v: the trip fires when
    the gap they would still close to if switched off now, gap - v t_r - v^2 / (2 g) (t_r = 2.5 ms), falls
    below the 2 mm floor, and not before (to the derivative filter's lag and a period's travel)."""
    ctrl, k = _levitated("proposed", trip=TripEnvelope(heave_m=1.0, roll_rad=1.0, pitch_rad=1.0, reaction_s=2.5e-3))
    rate = speed_m_s / 0.375
    stop_at = 2.0e-3 + speed_m_s * 2.5e-3 + speed_m_s**2 / (2 * G)
    for j in range(round(3.5 / speed_m_s * 1e-3 / DT) + 1):
        gap = GAP_NOM + (-rate * j * DT) * 0.375
        out = _step(ctrl, k + j, _pose_gaps(0.0, GAP_NOM, pitch=-rate * j * DT))
        if out.state is State.FAULT:
            break
        assert gap > stop_at - 2 * speed_m_s * DT, (gap, stop_at)
    assert out.state is State.FAULT and out.fault_reason is not None
    assert "left magnet #4" in out.fault_reason and "below the 2.00 mm instability limit" in out.fault_reason
    assert gap == pytest.approx(stop_at, abs=3 * speed_m_s * DT + 5e-6), (gap, stop_at, out.fault_reason)


def test_resting_on_the_pads_is_explained_on_the_lift_ramp() -> None:
    """Lifting, a tray still on its pads (a heavy load not yet off them) sits up to the landed gap below
    the ramp: no trip; levitating, the same fall is one."""
    ctrl = TrayController(_params("proposed"))
    ctrl.levitate(0.0)
    for k in range(round(0.8 * RAMP_S / DT)):
        out = _step(ctrl, k, GAP_LANDED)
        assert out.state is State.LIFTING, out.fault_reason
    ctrl2, k2 = _levitated("proposed")
    out = _step(ctrl2, k2, _pose_gaps(0.0, GAP_NOM, -(GAP_LANDED - GAP_NOM)))
    assert out.state is State.FAULT


@pytest.mark.parametrize("n_lost", [3, 5])
def test_too_few_valid_sensors_land_on_the_ramp_while_the_estimator_sees_the_pose(n_lost: int) -> None:
    """Fewer than min_valid_sensors but enough for heave, roll and pitch: after the grace time a
    controlled landing (LANDING with the reason latched), the magnets still energised."""
    ctrl, k = _levitated("pd")
    gaps = _gaps(0.0, GAP_NOM)
    gaps[[0, 11, 3, 13, 2][:n_lost]] = np.nan
    grace = round(ctrl.params.sensor_grace_s / DT)
    for j in range(grace):
        out = _step(ctrl, k + j, gaps)
        assert out.state is State.LEVITATING
    out = _step(ctrl, k + grace + 1, gaps)
    assert out.state is State.LANDING
    assert out.fault_reason is not None and f"only {8 - n_lost} valid" in out.fault_reason
    assert str(ctrl.params.min_valid_sensors) in out.fault_reason and "landing on the ramp" in out.fault_reason
    assert out.current_cmd_a.max() > 1.0


def test_sensors_of_one_side_only_drop_the_tray() -> None:
    """Four sensors of one side: roll is unobservable, so the loop cannot hold: FAULT, coils off."""
    ctrl, k = _levitated("pd")
    gaps = _gaps(0.0, GAP_NOM)
    gaps[:10] = np.nan
    for j in range(round(ctrl.params.sensor_grace_s / DT) + 2):
        out = _step(ctrl, k + j, gaps)
    assert out.state is State.FAULT
    assert out.fault_reason is not None and "only 4 valid" in out.fault_reason
    np.testing.assert_array_equal(out.current_cmd_a, np.zeros(20))


def test_min_valid_sensors_is_enough_and_the_lost_magnets_run_on_the_estimate() -> None:
    ctrl, k = _levitated("pd")
    gaps = _gaps(0.0, GAP_NOM)
    gaps[[0, 13]] = np.nan  # 6 left = min_valid_sensors
    out = _step(ctrl, k, gaps)
    assert out.state is State.LEVITATING
    # The magnets without a reading keep their share on the gap the estimator predicts there.
    assert out.active[0] and out.active[13]
    assert out.current_cmd_a[0] > 0.0 and out.current_cmd_a[13] > 0.0
    i0 = GAP_NOM * math.sqrt(WEIGHT / (8 * MODEL.k_mag))
    np.testing.assert_allclose(out.bias_current_a[out.active], i0, rtol=1e-12)


# --------------------------------------------------------------------------------------------------
# command limits
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", CONTROLLER_KINDS)
def test_commands_stay_within_limits(kind: str) -> None:
    """Random gap errors up to +-1.4 mm (just inside the fault limit) every period: the PD then asks for far
    more than 8 A and far less than 0 A; every command must stay in [0, current_max]. (Readings this wild
    are implausible, so the plausibility gate is opened wide here: it would mask them; and they jump at
    absurd speeds, so the trip's stopping-gap floor is off.)"""
    ctrl, k = _levitated(kind, sensor_gate_m=1.0, trip=NO_FLOOR)
    rng = np.random.default_rng(7)
    i_max = MODEL.current_max_a
    hit_lo = hit_hi = False
    for j in range(300):
        gaps = _gaps(0.0, GAP_NOM) + rng.uniform(-1.4e-3, 1.4e-3, 20)
        out = _step(ctrl, k + j, gaps)
        assert out.state is State.LEVITATING, out.fault_reason
        cmd = out.current_cmd_a
        assert np.all(np.isfinite(cmd))
        assert np.all((cmd >= 0.0) & (cmd <= i_max))
        assert np.all(cmd[~out.active] == 0.0)
        hit_lo |= bool(np.any(cmd[out.active] == 0.0))
        hit_hi |= bool(np.any(cmd[out.active] == i_max))
    assert hit_lo and hit_hi  # the clamps were exercised


# --------------------------------------------------------------------------------------------------
# landing
# --------------------------------------------------------------------------------------------------


def test_landing_ramps_the_commands_to_zero() -> None:
    ctrl, k = _levitated("proposed")
    sp = ctrl.params.supervisor
    t_land = k * DT
    ctrl.land(t_land)
    n = round((sp.ramp_s + sp.coil_off_ramp_s) / DT) + 5
    for j in range(n):
        t = (k + j) * DT
        ref = cosine_ramp(t, t_land, sp.ramp_s, GAP_NOM, sp.land_target_gap_m)
        out = _step(ctrl, k + j, ref)
        scale = 1.0 - min(1.0, max(0.0, (t - t_land - sp.ramp_s) / sp.coil_off_ramp_s))
        if out.state is State.LANDING:
            np.testing.assert_allclose(out.current_cmd_a, scale * out.bias_current_a, rtol=0, atol=1e-12)
    assert out.state is State.IDLE
    np.testing.assert_array_equal(out.current_cmd_a, np.zeros(20))
