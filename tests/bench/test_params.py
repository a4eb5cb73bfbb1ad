"""bench.params: the landing ramp's drop speed from the derivative filter's noise (closed form vs the filter)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.config import load_config
from bench.params import DROP_SPEED_FLOOR_M_S, DROP_SPEED_NOISE_SIGMAS, drop_speed, trip_envelope
from controller.pd import GapPd, PdGains


@pytest.mark.parametrize("noise_um, rate_hz, cutoff_hz", [(2.0, 1000, 150.0), (100.0, 1000, 150.0),
                                                          (30.0, 2000, 400.0), (50.0, 700, 60.0)])
def test_the_drop_speed_is_the_noise_of_the_pds_own_derivative_filter(noise_um: float, rate_hz: int,
                                                                       cutoff_hz: float) -> None:
    """The closed form's rms against the PD's filter driven by white gap noise (60,000 samples: the rms
    of the estimate is within about 1 % at 3 sigma; the tolerance 2 %)."""
    cfg = load_config(overrides=[f"sensors.noise_um={noise_um}", f"control.rate_hz={rate_hz}",
                                 f"controller.derivative_cutoff_hz={cutoff_hz}"])
    dt = 1.0 / rate_hz
    pd = GapPd(PdGains(1.0, 1.0, cutoff_hz), dt, 1)
    noise = np.random.default_rng(3).normal(0.0, noise_um * 1e-6, 60_000)
    on = np.ones(1, dtype=bool)
    d = np.empty(noise.shape[0])
    for k, e in enumerate(noise):
        pd.step_reference(np.array([e]), on)
        d[k] = pd.derivative[0]
    rms = float(np.sqrt(np.mean(d[100:] ** 2)))
    expected = max(DROP_SPEED_FLOOR_M_S, DROP_SPEED_NOISE_SIGMAS * rms)
    assert drop_speed(cfg) == pytest.approx(expected, rel=0.02)
    assert trip_envelope(cfg).drop_speed_m_s == drop_speed(cfg)


def test_the_floor_holds_at_the_default_noise() -> None:
    cfg = load_config()
    assert drop_speed(cfg) == DROP_SPEED_FLOOR_M_S and not math.isnan(drop_speed(cfg))
