"""Statistical checks of the seeded gap and x sensors (plantsim/sensors.py).

Tolerances are a number of standard errors of the estimator used (stated at each assertion); with 5 or
more standard errors a correct implementation fails with probability < 1e-6, and since every stream is
seeded the outcome is deterministic anyway.
"""

from __future__ import annotations

import numpy as np
import pytest

from plantsim.sensors import SensorBank, SensorParams
from plantsim.tray import TrayParams, covered, gaps

N_SAMPLES = 5000


def _true_gaps(n: int) -> np.ndarray:
    """A slowly varying set of true gaps (20 sensors) so that the readings depend on the truth."""
    t = np.arange(n)[:, None]
    return 5e-3 + 0.2e-3 * np.sin(2 * np.pi * t / 997 + np.arange(20)[None, :])


def _sample(bank: SensorBank, truth: np.ndarray) -> np.ndarray:
    every = np.ones(20, dtype=bool)
    return np.array([bank.sample_gaps(row, every) for row in truth])


def test_seeded_streams_are_reproducible() -> None:
    truth = _true_gaps(50)
    a, b = SensorBank(SensorParams(seed=42)), SensorBank(SensorParams(seed=42))
    np.testing.assert_array_equal(a.gap_bias_m, b.gap_bias_m)
    np.testing.assert_array_equal(_sample(a, truth), _sample(b, truth))
    np.testing.assert_array_equal([a.sample_x(0.3) for _ in range(20)], [b.sample_x(0.3) for _ in range(20)])
    c = SensorBank(SensorParams(seed=43))
    assert np.all(c.gap_bias_m != a.gap_bias_m)
    assert not np.array_equal(_sample(c, truth), _sample(SensorBank(SensorParams(seed=42)), truth))


def test_noiseless_unbiased_sensor_reads_the_truth() -> None:
    bank = SensorBank(SensorParams(gap_noise_m=0.0, gap_bias_bound_m=0.0, x_noise_m=0.0))
    truth = _true_gaps(10)
    np.testing.assert_array_equal(_sample(bank, truth), truth)
    assert bank.sample_x(0.123) == 0.123


def test_bias_within_bound_uniform_and_fixed() -> None:
    bound = 20e-6
    biases = np.concatenate([SensorBank(SensorParams(seed=s)).gap_bias_m for s in range(200)])
    assert biases.shape == (4000,)
    assert np.abs(biases).max() <= bound
    # Uniform on [-B, B]: with 4000 draws P(max |b| < 0.99 B) = 0.99^4000 ~ 4e-18, so the bound is used.
    assert np.abs(biases).max() > 0.99 * bound
    # std B/sqrt(3) = 11.55 um; the sample std of 4000 uniform draws has relative s.e. ~ 0.7 %: allow 5 %.
    assert biases.std() == pytest.approx(bound / np.sqrt(3), rel=0.05)
    # Mean 0 with s.e. 11.55 um / sqrt(4000) = 0.18 um: allow 5 s.e. = 0.9 um.
    assert abs(biases.mean()) < 0.9e-6

    # One bank: the error (reading - truth) averages to that bank's fixed bias, and the same bias in the
    # first and the second half of the run. The mean of N samples of 2 um noise has s.e. 2 um / sqrt(N).
    bank = SensorBank(SensorParams(seed=5))
    truth = _true_gaps(N_SAMPLES)
    err = _sample(bank, truth) - truth
    se = 2e-6 / np.sqrt(N_SAMPLES)
    np.testing.assert_allclose(err.mean(axis=0), bank.gap_bias_m, rtol=0, atol=5 * se)
    half = N_SAMPLES // 2
    np.testing.assert_allclose(err[:half].mean(axis=0), err[half:].mean(axis=0), rtol=0,
                               atol=5 * se * 2)  # difference of two half-means: s.e. 2 se
    # The biases differ between sensors (not one common offset): spread far above the noise s.e.
    assert err.mean(axis=0).std() > 100 * se


def test_gap_noise_rms_white_and_independent() -> None:
    bank = SensorBank(SensorParams(seed=11))
    truth = _true_gaps(N_SAMPLES)
    noise = _sample(bank, truth) - truth - bank.gap_bias_m
    n = noise.size  # 1e5 values
    # Sample rms of n Gaussian values: relative s.e. 1/sqrt(2n) = 0.22 %; allow 5 s.e. ~ 1.1 %.
    rms = np.sqrt(np.mean(noise**2))
    assert rms == pytest.approx(2e-6, rel=5 / np.sqrt(2 * n))
    # Each sensor on its own (N = 5000: s.e. 1 %): allow 5 %.
    np.testing.assert_allclose(np.sqrt(np.mean(noise**2, axis=0)), 2e-6, rtol=0.05)
    # White in time and uncorrelated across sensors: correlation coefficients have s.e. 1/sqrt(N).
    z = noise / noise.std(axis=0)
    lag1 = np.mean(z[1:] * z[:-1], axis=0)
    assert np.abs(lag1).max() < 5 / np.sqrt(N_SAMPLES)
    corr = np.corrcoef(z.T) - np.eye(20)
    assert np.abs(corr).max() < 5 / np.sqrt(N_SAMPLES)


def test_x_sensor_noise() -> None:
    bank = SensorBank(SensorParams(seed=3))
    xs = np.array([bank.sample_x(0.25) for _ in range(N_SAMPLES)]) - 0.25
    # Unbiased: mean s.e. 0.1 mm / sqrt(N) = 1.4 um, allow 5 s.e.; rms s.e. 1 %, allow 5 %.
    assert abs(xs.mean()) < 5 * 0.1e-3 / np.sqrt(N_SAMPLES)
    assert np.sqrt(np.mean(xs**2)) == pytest.approx(0.1e-3, rel=0.05)


@pytest.mark.parametrize("x_cg", [0.0, 0.125, 0.3, 2.0])
def test_nan_where_uncovered(x_cg: float) -> None:
    params = TrayParams()
    pose = np.array([20e-6, -30e-6, 10e-6])
    cov = covered(params, x_cg)
    bank = SensorBank(SensorParams(seed=2))
    reading = bank.sample_gaps(gaps(params, pose, x_cg), cov)
    np.testing.assert_array_equal(np.isfinite(reading), cov)
    assert np.all(np.isnan(reading[~cov]))
    # x_cg = 2.0: only #9 and #10 of each side are under the plate (end of the track).
    # Covered readings are the true gap within bias bound + 6 sigma of noise.
    true = gaps(params, pose, x_cg)
    assert np.all(np.abs(reading[cov] - true[cov]) < 20e-6 + 6 * 2e-6)
    assert cov.sum() == (6 if x_cg == 0.125 else 8 if x_cg in (0.0, 0.3) else 4)


def test_normals_in_blocks_are_the_stream_drawn_one_call_at_a_time() -> None:
    """SensorBank fetches its normals NORMAL_BLOCK at a time: every sample still gets exactly the draws it
    got one generator call per sample (across block refills too)."""
    from plantsim.sensors import NORMAL_BLOCK

    params = SensorParams(seed=5)
    bank = SensorBank(params)
    rng = np.random.default_rng(params.seed)
    np.testing.assert_array_equal(bank.gap_bias_m, rng.uniform(-params.gap_bias_bound_m, params.gap_bias_bound_m, 20))
    every = np.ones(20, dtype=bool)
    truth = np.full(20, 5e-3)
    for _ in range(3 * NORMAL_BLOCK // 21 + 5):
        np.testing.assert_array_equal(bank.sample_gaps(truth, every),
                                      truth + bank.gap_bias_m + rng.standard_normal(20) * params.gap_noise_m)
        assert bank.sample_x(0.1) == float(0.1 + rng.standard_normal() * params.x_noise_m)
