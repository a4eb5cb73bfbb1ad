"""The compiled plant step (plantsim/kernels.py) against the numpy reference step of TrayPlant.

Both evaluate the same expressions; only the summation order differs (scalar loops against numpy's
matrix products over <= 20 terms), so they agree to a few 1e-16 relative. 1e-12 leaves a wide margin yet
catches any modelling difference (a wrong sign, a missed contact), which would be >= 1e-6 relative.
"""

from __future__ import annotations

import numpy as np
import pytest

from plantsim.tray import TrayParams, TrayPlant, TrayState

RTOL = 1e-12


def _close(fast: np.ndarray, ref: np.ndarray) -> None:
    # absolute floor: 1e-12 of the largest element (components that cancel to ~0 carry the rounding of
    # the large ones)
    np.testing.assert_allclose(fast, ref, rtol=RTOL, atol=RTOL * float(np.max(np.abs(ref))))


@pytest.mark.parametrize("load", [(0.0, 0.0, 0.0), (10.0, 0.25, 0.25)])
@pytest.mark.parametrize("regime", ["levitated", "on the pads", "at the magnet face"])
def test_compiled_step_equals_the_numpy_reference(load: tuple[float, float, float], regime: str) -> None:
    plant = TrayPlant(TrayParams(load_mass_kg=load[0], load_x_m=load[1], load_y_m=load[2]))
    rng = np.random.default_rng(11)
    z0 = {"levitated": 0.0, "on the pads": -5.0e-3, "at the magnet face": 4.8e-3}[regime]
    for _ in range(50):
        pose = np.array([z0, 0.0, 0.0]) + rng.normal(0.0, [0.3e-3, 0.4e-3, 0.4e-3])
        state = TrayState(pose, rng.normal(0.0, 0.05, 3), rng.uniform(0.0, 6.0, 20))
        command = rng.uniform(-1.0, 9.0, 20)      # outside [0, 8] A too: both clip it
        x0 = rng.uniform(-0.45, 0.55)
        dt = rng.choice([0.25e-3, 0.5e-3])
        fast, f_fast = plant.step_with_forces(state, command, dt, x0, x0 + 2e-5)
        ref, f_ref = plant.step_reference(state, command, dt, x0, x0 + 2e-5)
        _close(fast.pose, ref.pose)
        _close(fast.rate, ref.rate)
        _close(fast.currents, ref.currents)
        _close(f_fast, f_ref)
        np.testing.assert_array_equal(f_fast == 0.0, f_ref == 0.0)   # the same magnets are uncovered


def test_compiled_step_is_deterministic() -> None:
    """MIL and SIL run the same kernel: the same inputs must give the same bits every time."""
    plant = TrayPlant(TrayParams())
    state = TrayState(np.array([1e-4, 2e-4, -1e-4]), np.array([1e-3, 0.0, 2e-3]), np.full(20, 3.0))
    a = plant.step(state, np.full(20, 3.1), 0.5e-3, 0.1, 0.1)
    b = plant.step(state.copy(), np.full(20, 3.1), 0.5e-3, 0.1, 0.1)
    for u, v in ((a.pose, b.pose), (a.rate, b.rate), (a.currents, b.currents)):
        np.testing.assert_array_equal(u, v)


# --- the emulator's fused kernels against the step-by-step definitions, bit for bit -----------------------

def test_fused_period_equals_two_steps_and_the_snapshot() -> None:
    """kernels.advance_period (in place, two RK4 steps, truth at the start) gives exactly the bits of two
    step_with_forces calls and of surface_gaps with NaN where uncovered."""
    from plantsim import kernels

    plant = TrayPlant(TrayParams(load_mass_kg=10.0, load_x_m=0.25, load_y_m=0.25))
    rng = np.random.default_rng(5)
    n = 20
    for _ in range(50):
        state = TrayState(rng.normal(0.0, [0.3e-3, 0.4e-3, 0.4e-3]), rng.normal(0.0, 0.05, 3),
                          rng.uniform(0.0, 6.0, n))
        command = rng.uniform(-1.0, 9.0, n)
        xs = np.sort(rng.uniform(-0.45, 0.55, 3))
        h = 0.5e-3
        s1, forces = plant.step_with_forces(state, command, h, xs[0], xs[1])
        s2, _ = plant.step_with_forces(s1, command, h, xs[1], xs[2])
        gap, cov = np.empty(n), np.empty(n, dtype=bool)
        kernels.surface_gaps(state.pose, plant._mx, plant._my, xs[0], plant.params.gap_nom_m,
                             plant.params.length_m / 2, gap, cov)
        gap[~cov] = np.nan
        st = np.concatenate([state.pose, state.rate, state.currents])
        work = np.full(kernels.work_size(n), np.nan)
        work[:n] = command
        kernels.advance_period(plant.pack, st, work, xs, h, True)
        f_out, start = work[n:2 * n], work[2 * n:4 * n + 3]
        np.testing.assert_array_equal(st, np.concatenate([s2.pose, s2.rate, s2.currents]))
        np.testing.assert_array_equal(f_out, forces)
        np.testing.assert_array_equal(start, np.concatenate([gap, state.pose, state.currents]))


def test_fused_sampling_equals_the_sensor_bank_and_quantisation() -> None:
    """kernels.sample_sensors gives exactly SensorBank.sample_gaps, sample_x and the nodes' quantisation
    from the same stream."""
    from drivers.codec import GAP_LSB_M
    from drivers.nodes import quantize
    from plantsim import kernels
    from plantsim.sensors import SensorBank, SensorParams
    from plantsim.tray import covered, gaps

    params = TrayParams()
    plant = TrayPlant(params)
    sp = SensorParams(seed=9)
    ref, fused = SensorBank(sp), SensorBank(sp)
    rng = np.random.default_rng(6)
    consts = np.array([sp.gap_noise_m, sp.x_noise_m, GAP_LSB_M])
    for _ in range(300):
        pose = rng.normal(0.0, [0.3e-3, 0.4e-3, 0.4e-3])
        x = float(rng.uniform(-0.45, 0.55))
        want = ref.sample_gaps(gaps(params, pose, x), covered(params, x))
        want_x = ref.sample_x(x)
        block, at = fused.take_normals(21)
        out = np.empty(40)
        got_x = kernels.sample_sensors(plant.pack, np.concatenate([pose, np.zeros(23)]), x, fused.gap_bias_m, consts,
                                       block, at, out)
        np.testing.assert_array_equal(out[:20], want)
        np.testing.assert_array_equal(out[20:], quantize(want, GAP_LSB_M))
        assert got_x == want_x
