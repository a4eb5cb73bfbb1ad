"""The coil drivers' compiled set-point clipping (drivers/kernels.py) against the numpy and Python
expressions it replaced, bit for bit, special values included (NaN, signed zeros, infinities, the limit)."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.frames import CoilCommand, CoilFault, Side
from drivers.kernels import clip_setpoints
from drivers.nodes import CoilDriverNode

SPECIAL = np.array([-0.0, 0.0, -1.0, np.nan, 9.0, 8.0, -np.inf, np.inf, 3.0, 1e-300, -1e-300, 7.999999, 8.000001])


@pytest.mark.parametrize("limit", [8.0, 5.0])
def test_clip_equals_numpy_and_python_max(limit: float) -> None:
    rng = np.random.default_rng(3)
    for trial in range(2000):
        want = rng.choice(SPECIAL, 20) if trial % 2 else rng.uniform(-2.0, 10.0, 20)
        for start in (0, 10):
            out = np.empty(10)
            top = clip_setpoints(want, start, limit, out)
            values = tuple(want[start:start + 10].tolist())
            ref = np.minimum(np.maximum(np.array(values), 0.0), limit)
            assert out.tobytes() == ref.tobytes()
            ref_top = max(values)
            assert (top > limit) == (ref_top > limit)
            assert top == ref_top or (top != top and ref_top != ref_top)


def test_driver_takes_a_command_as_before() -> None:
    """Clipped, OVERCURRENT above the limit, zeros when disabled, stale counters refused."""
    drv = CoilDriverNode(Side.RIGHT)
    currents = tuple([1.0] * 10 + [-1.0, 2.0, 9.0, 3.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    drv.on_command(CoilCommand(5, currents), 0.0)
    np.testing.assert_array_equal(drv.setpoints(0.0), [0.0, 2.0, 8.0, 3.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    assert drv.fault & CoilFault.OVERCURRENT
    drv.on_command(CoilCommand(5, currents), 0.001)
    assert drv.fault & CoilFault.STALE_COMMAND and drv.rejected_stale == 1
    drv.on_command(CoilCommand(6, currents, enable=False), 0.001)
    np.testing.assert_array_equal(drv.setpoints(0.001), np.zeros(10))
    with pytest.raises(ValueError, match="expected 20"):
        drv.on_command(CoilCommand(7, (1.0,) * 12), 0.002)


def test_gaps_from_samples_fast_path_equals_the_general_one() -> None:
    from drivers.frames import GapSample
    from drivers.nodes import gaps_from_samples

    left = GapSample(Side.LEFT, 3, (None, 0.005, 0.0051, None, None, 0.0049, None, None, None, 0.005))
    right = GapSample(Side.RIGHT, 3, tuple(0.005 + 1e-7 * k for k in range(10)))
    want = np.array([np.nan, 0.005, 0.0051, np.nan, np.nan, 0.0049, np.nan, np.nan, np.nan, 0.005,
                     *(0.005 + 1e-7 * k for k in range(10))])
    got = gaps_from_samples(left, right)
    assert got.dtype == np.float64 and got.tobytes() == want.tobytes()
    np.testing.assert_array_equal(gaps_from_samples(None, right)[10:], want[10:])
    assert np.isnan(gaps_from_samples(None, right)[:10]).all()
    np.testing.assert_array_equal(gaps_from_samples(right, left), want)   # placed by side, not by argument
