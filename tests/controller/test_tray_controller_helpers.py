"""Small helpers of the controller's hot path, held to the numpy functions they stand in for."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from controller.tray_controller import first_argmax


@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=1, max_size=6))
def test_first_argmax_is_numpy_argmax(values: list[float]) -> None:
    assert first_argmax(values) == int(np.argmax(np.asarray(values, dtype=np.float64)))


def test_first_argmax_ties_and_nan() -> None:
    assert first_argmax([1.0, 3.0, 3.0, -1.0]) == 1
    assert first_argmax([-1.0, math.nan, 5.0, math.nan]) == 1
    assert first_argmax([-math.inf, -math.inf]) == 0
