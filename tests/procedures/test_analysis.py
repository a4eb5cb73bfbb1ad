"""Tests for the trace measurements (procedures/analysis.py) on synthetic signals with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq, root

from bench.config import load_config
from bench.trace import N_MAGNETS, Trace
from controller.allocation import bias_currents, nominal_forces
from plantsim.tray import magnet_positions, min_jerk
from procedures import equilibrium
from procedures.analysis import (
    SwitchEvent,
    crossing_time,
    expected_switch_times,
    overshoot,
    peak_abs,
    settle_time,
    switch_events,
    switch_force_steps,
    switching_times,
    window,
)

G = 9.81


def _second_order_step(t: np.ndarray, zeta: float, wn: float) -> np.ndarray:
    wd = wn * math.sqrt(1 - zeta**2)
    return 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t))


# --------------------------------------------------------------------------------------------------
# settle_time, overshoot, peak_abs
# --------------------------------------------------------------------------------------------------


def test_settle_time_first_order() -> None:
    """y = 1 - exp(-t/tau) enters a 2 % band at tau ln 50 and stays; the answer is the first sample
    inside, so it is within one sample of the exact value."""
    dt, tau = 1e-4, 0.1
    t = np.arange(0, 2.0, dt)
    y = 1 - np.exp(-t / tau)
    ts = settle_time(t, y, final=1.0, band=0.02, t_start=0.0)
    assert tau * math.log(50) <= ts <= tau * math.log(50) + dt


def test_settle_time_is_measured_from_t_start() -> None:
    dt, tau, t0 = 1e-4, 0.1, 1.0
    t = np.arange(0, 3.0, dt)
    y = np.where(t < t0, 0.0, 1 - np.exp(-(t - t0) / tau))
    ts = settle_time(t, y, final=1.0, band=0.02, t_start=t0)
    assert ts == pytest.approx(tau * math.log(50), abs=2 * dt)


def test_settle_time_ignores_samples_before_t_start() -> None:
    t = np.linspace(0, 1, 101)
    y = np.where(t < 0.5, 100.0, 1.0)
    assert settle_time(t, y, final=1.0, band=0.01, t_start=0.5) == 0.0


def test_settle_time_underdamped() -> None:
    """zeta = 0.2, wn = 10 rad/s: the last exit from a 2 % band lies within half a damped period before the
    time the decay envelope exp(-zeta wn t)/sqrt(1 - zeta^2) reaches 2 %."""
    zeta, wn = 0.2, 10.0
    t = np.arange(0, 6.0, 1e-4)
    y = _second_order_step(t, zeta, wn)
    ts = settle_time(t, y, final=1.0, band=0.02, t_start=0.0)
    t_env = -math.log(0.02 * math.sqrt(1 - zeta**2)) / (zeta * wn)
    half_period = math.pi / (wn * math.sqrt(1 - zeta**2))
    assert t_env - half_period <= ts <= t_env
    assert np.all(np.abs(y[t >= ts] - 1.0) <= 0.02)
    assert abs(y[t < ts][-1] - 1.0) > 0.02


def test_settle_time_never_settled_is_inf() -> None:
    t = np.linspace(0, 10, 1001)
    assert settle_time(t, np.sin(t), final=0.0, band=0.1, t_start=0.0) == math.inf
    # Settled but leaves the band at the very last sample: not settled.
    y = np.zeros_like(t)
    y[-1] = 1.0
    assert settle_time(t, y, final=0.0, band=0.1, t_start=0.0) == math.inf


def test_settle_time_always_within_is_zero() -> None:
    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, 1001)
    y = 5e-3 + rng.uniform(-0.5, 0.5, t.size) * 1e-6
    assert settle_time(t, y, final=5e-3, band=1e-6, t_start=0.0) == 0.0


def test_overshoot_second_order() -> None:
    """Peak overshoot of a second-order step is exp(-pi zeta / sqrt(1 - zeta^2)) of the step size."""
    zeta, wn = 0.3, 20.0
    t = np.arange(0, 2.0, 1e-5)
    y = _second_order_step(t, zeta, wn)
    expected = math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    assert overshoot(y, final=1.0, direction=1.0) == pytest.approx(expected, rel=1e-6)


def test_overshoot_of_a_downward_step() -> None:
    """A lift: the gap goes 10 mm -> 5 mm (direction -1); overshoot is how far it dips below 5 mm."""
    zeta, wn = 0.5, 30.0
    t = np.arange(0, 1.0, 1e-5)
    gap = 10e-3 - 5e-3 * _second_order_step(t, zeta, wn)
    expected = 5e-3 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    assert overshoot(gap, final=5e-3, direction=-1.0) == pytest.approx(expected, rel=1e-6)
    # Measured in the other direction it is the largest excursion above 5 mm: the 10 mm start.
    assert overshoot(gap, final=5e-3, direction=1.0) == pytest.approx(5e-3, rel=1e-9)


def test_overshoot_is_zero_without_overshoot() -> None:
    t = np.linspace(0, 1, 1001)
    y = 1 - np.exp(-t / 0.05)
    assert overshoot(y, final=1.0, direction=1.0) == 0.0


def test_peak_abs() -> None:
    assert peak_abs(np.array([0.1, -0.7, 0.3])) == pytest.approx(0.7)


# --------------------------------------------------------------------------------------------------
# synthetic trace: two handovers on each side
# --------------------------------------------------------------------------------------------------

DT = 1e-3
TAU_COIL = 0.53e-3


def _handover_trace() -> Trace:
    """2 s at 1 kHz; left: #1 (0) off at sample 500, #5 (4) on at 504, #2 (1) off at 1300, #6 (5) on at 1302;
    right: 10 off at 501, 14 on at 503. Forces: 20 N on a switching-off magnet decaying with the coil time
    constant after its event sample; 15 N rising on a switching-on one (NaN force before, as uncovered)."""
    n = 2000
    tr = Trace.allocate(n + 100)
    k = np.arange(n)
    tr.t[:n] = k * DT
    act = np.zeros((n, N_MAGNETS), dtype=bool)
    act[:, [0, 1, 2, 3, 10, 11, 12, 13]] = True
    act[500:, 0] = False
    act[504:, 4] = True
    act[1300:, 1] = False
    act[1302:, 5] = True
    act[501:, 10] = False
    act[503:, 14] = True
    tr.active[:n] = act
    force = np.full((n, N_MAGNETS), 30.0)
    for m, k_off in ((0, 500), (1, 1300), (10, 501)):
        after = k > k_off
        force[after, m] = 20.0 * np.exp(-(k[after] - k_off) * DT / TAU_COIL)
        force[~after, m] = 20.0
    for m, k_on in ((4, 504), (5, 1302), (14, 503)):
        after = k > k_on
        force[after, m] = 15.0 * (1 - np.exp(-(k[after] - k_on) * DT / TAU_COIL))
        force[~after, m] = np.nan
    tr.force[:n] = force
    tr.length = n
    return tr


def test_window() -> None:
    tr = _handover_trace()
    mask = window(tr, 0.1, 0.2)
    assert mask.shape == (tr.length,)
    assert mask.sum() == 100
    with pytest.raises(ValueError, match="no samples"):
        window(tr, 5.0, 6.0)


def test_switch_events() -> None:
    tr = _handover_trace()
    ev = switch_events(tr)
    expected = [SwitchEvent(0, 0.5, False), SwitchEvent(10, 0.501, False), SwitchEvent(14, 0.503, True),
                SwitchEvent(4, 0.504, True), SwitchEvent(1, 1.3, False), SwitchEvent(5, 1.302, True)]
    assert [(e.magnet, e.on) for e in ev] == [(e.magnet, e.on) for e in expected]
    np.testing.assert_allclose([e.t for e in ev], [e.t for e in expected], atol=1e-12)


def test_switch_events_window_and_unfilled_rows_ignored() -> None:
    tr = _handover_trace()
    # Garbage beyond length must not create events.
    tr.active[tr.length:] = ~tr.active[tr.length - 1]
    assert len(switch_events(tr)) == 6
    ev = switch_events(tr, t0=1.0, t1=2.0)
    assert [(e.magnet, e.on) for e in ev] == [(1, False), (5, True)]
    assert switch_events(tr, t0=0.5005, t1=0.5035) == [SwitchEvent(10, pytest.approx(0.501), False),  # type: ignore[arg-type]
                                                     SwitchEvent(14, pytest.approx(0.503), True)]  # type: ignore[arg-type]


def test_switching_times_are_left_side_midpoints() -> None:
    tr = _handover_trace()
    times = switching_times(switch_events(tr))
    np.testing.assert_allclose(times, [0.502, 1.301], atol=1e-12)


def test_switching_times_needs_an_off_before_the_on() -> None:
    ev = [SwitchEvent(4, 1.0, True), SwitchEvent(0, 2.0, False), SwitchEvent(13, 2.1, True),
          SwitchEvent(5, 2.2, True)]
    assert switching_times(ev) == [pytest.approx(2.1)]


def test_switch_force_steps() -> None:
    tr = _handover_trace()
    ev = switch_events(tr)
    steps = switch_force_steps(tr, ev)
    # Off: 20 N -> 20 exp(-10 ms / 0.53 ms) ~ 1e-7 N; on: NaN (0) -> 15 (1 - exp(-~10/0.53)) N.
    expected = {0: 20.0, 10: 20.0, 1: 20.0, 4: 15.0, 14: 15.0, 5: 15.0}
    for e, s in zip(ev, steps, strict=True):
        assert s == pytest.approx(expected[e.magnet], abs=1e-4), e
    # A short "after" window catches the step mid-transient.
    short = switch_force_steps(tr, ev[:1], before_s=1e-3, after_s=0.5e-3)
    assert 0.0 < short[0] < 20.0


def test_switch_force_steps_at_end_of_trace() -> None:
    tr = _handover_trace()
    ev = [SwitchEvent(2, tr.t[tr.length - 3], False)]
    assert switch_force_steps(tr, ev) == [pytest.approx(0.0)]


# --------------------------------------------------------------------------------------------------
# crossing_time, expected_switch_times
# --------------------------------------------------------------------------------------------------


def test_crossing_time_interpolates() -> None:
    t = np.linspace(0, 1, 11)
    assert crossing_time(t, 2 * t - 1, 0.3) == pytest.approx(0.65, abs=1e-12)
    assert crossing_time(t, 1 - 2 * t, -0.5) == pytest.approx(0.75, abs=1e-12)
    assert crossing_time(t, 2 * t - 1, 5.0) is None


def test_crossing_time_returns_the_first_crossing() -> None:
    t = np.linspace(0, 4 * math.pi, 4001)
    tc = crossing_time(t, np.sin(t), 0.5)
    assert tc == pytest.approx(math.pi / 6, abs=1e-6)


def test_expected_switch_times_for_the_s2_move() -> None:
    """SPEC S2: min-jerk 0 -> 0.5 m from 3.09 s over 6.43 s; switchings at about 5.40 s and 7.21 s, when
    x_cg = 0.125 m (#1 leaves the back edge, #5 enters the front) and 0.375 m (#2 off, #6 on)."""
    t0, dur = 3.09, 6.43
    t = np.linspace(t0, t0 + dur, 20001)
    x = np.array([min_jerk(ti, t0, dur, 0.0, 0.5) for ti in t])
    left_x = magnet_positions()[0][:10]
    times = expected_switch_times(t, x, left_x, 1.0)
    # Each handover appears twice: the back edge passing one magnet and the front edge the next.
    assert len(times) == 4
    exact = [brentq(lambda s, lv=lv: min_jerk(s, t0, dur, 0.0, 0.5) - lv, t0, t0 + dur) for lv in (0.125, 0.375)]
    np.testing.assert_allclose(times, [exact[0], exact[0], exact[1], exact[1]], atol=1e-6)
    assert times[0] == pytest.approx(5.40, abs=0.01)
    assert times[2] == pytest.approx(7.21, abs=0.01)
    # Symmetric about the middle of the move.
    assert times[0] + times[2] == pytest.approx(2 * t0 + dur, abs=1e-6)


def test_expected_switch_times_short_move_has_none() -> None:
    t = np.linspace(0, 1, 101)
    x = 0.1 * t
    assert expected_switch_times(t, x, magnet_positions()[0][:10], 1.0) == []


# The static tilt under controller (b): procedures.equilibrium against an independent nonlinear solve (S3)
# --------------------------------------------------------------------------------------------------

KP, K_MAG, GAP, MASS = 1500.0, 0.41e-3, 5e-3, 60.0
MX, MY = magnet_positions()
UNDER = np.abs(MX) < 0.5
DX, DY = MX[UNDER], MY[UNDER]
FN = nominal_forces(DX, np.sign(DY), force_n=MASS * G / 4, length_m=1.0)


def _load_wrench(m_l: float, x_l: float = 0.25, y_l: float = 0.25) -> np.ndarray:
    """Generalised gravity of a point load on (z, p, q): -m_l g [1, y_l, -x_l] (SPEC mass-matrix v)."""
    return -m_l * G * np.array([1.0, y_l, -x_l])


def _predict(m_l: float, x_l: float = 0.25, y_l: float = 0.25) -> np.ndarray:
    """The static pose procedures.equilibrium solves for controller (b) and this load (no sensor bias)."""
    cfg = load_config(None, ["controller.kind=proposed", f"load.mass_kg={m_l}", f"load.x_m={x_l}",
                             f"load.y_m={y_l}"])
    return equilibrium.solve(equilibrium.case_from_config(cfg, bias_known=False), pose_control=False).pose


def _nonlinear_equilibrium(wrench: np.ndarray) -> np.ndarray:
    """Static pose of the full nonlinear magnets under controller (b)'s bias + Kp e (the D term is 0 at rest):
    sum_k K ((i0_k + Kp (g_k - g0)) / g_k)^2 W_k = m g e_z - wrench, g_k = g0 - (z + p dy_k - q dx_k)."""
    i0 = bias_currents(FN, GAP, K_MAG)
    w = np.column_stack([np.ones_like(DX), DY, -DX])

    def residual(pose: np.ndarray) -> np.ndarray:
        g = GAP - w @ pose
        f = K_MAG * ((i0 + KP * (g - GAP)) / g) ** 2
        return w.T @ f - np.array([MASS * G, 0.0, 0.0]) + wrench

    # Solve in um / urad so the unknowns are O(100); check the force residual directly.
    sol = root(lambda u: residual(u * 1e-6), np.zeros(3))
    pose = np.asarray(sol.x) * 1e-6
    assert np.max(np.abs(residual(pose))) < 1e-6 * MASS * G
    return pose


def test_static_tilt_for_the_s3_load_matches_spec() -> None:
    """SPEC S3: 10 kg at (+0.25, +0.25) m -> heave about -0.16 mm, pitch about +0.6 mrad, roll about
    -0.17 mrad (accept 15 %: the spec's values are rounded)."""
    z, p, q = _predict(10.0)
    assert z == pytest.approx(-0.16e-3, rel=0.15)
    assert p == pytest.approx(-0.17e-3, rel=0.15)
    assert q == pytest.approx(0.6e-3, rel=0.15)


@pytest.mark.parametrize(("m_l", "x_l", "y_l"), [(10.0, 0.25, 0.25), (1.0, 0.25, 0.25), (25.0, -0.4, 0.1)])
def test_static_tilt_matches_an_independent_nonlinear_equilibrium(m_l: float, x_l: float, y_l: float) -> None:
    got, want = _predict(m_l, x_l, y_l), _nonlinear_equilibrium(_load_wrench(m_l, x_l, y_l))
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-10)


def test_static_tilt_signs_and_symmetry() -> None:
    """A load at the centre only sinks the tray; at +x it pitches the front down (q > 0), at +y it rolls the
    left side down (p < 0). At x_cg = 0 the magnet layout is symmetric, so the axes decouple."""
    z, p, q = _predict(10.0, 0.0, 0.0)
    assert z < 0 and p == pytest.approx(0.0, abs=1e-12) and q == pytest.approx(0.0, abs=1e-12)
    z, p, q = _predict(10.0, 0.25, 0.0)
    assert q > 0 and p == pytest.approx(0.0, abs=1e-12)
    z, p, q = _predict(10.0, 0.0, 0.25)
    assert p < 0 and q == pytest.approx(0.0, abs=1e-12)


def _descending_trace(pitch_rate_rad_s: float) -> Trace:
    """A tray settling onto its pads at 2 mm/s at its centre, pitching at ``pitch_rate_rad_s``."""
    n = 400
    tr = Trace.allocate(n)
    tr.t[:] = np.arange(n) * 1e-3
    tr.z[:] = -4.5e-3 - 2e-3 * tr.t          # 0.5 mm above the pads' floor (z = -5 mm) at t = 0
    tr.roll[:] = 0.0
    tr.pitch[:] = pitch_rate_rad_s * tr.t
    tr.length = n
    return tr


def test_touchdown_speed_is_the_fastest_corner_not_the_centre() -> None:
    from bench.config import load_config
    from procedures.common import touchdown_speed

    cfg = load_config()
    assert touchdown_speed(_descending_trace(0.0), cfg) == pytest.approx(2e-3, rel=1e-6)
    # pitching at 0.02 rad/s: the leading corners (x = +0.5 m) go down 2 + 10 mm/s
    assert touchdown_speed(_descending_trace(0.02), cfg) == pytest.approx(12e-3, rel=1e-6)
    after = np.zeros(400, dtype=bool)
    assert touchdown_speed(_descending_trace(0.02), cfg, after) == 0.0
