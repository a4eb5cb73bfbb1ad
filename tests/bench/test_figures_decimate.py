"""Decimation to pixel columns (bench.figures.decimate) keeps what a figure shows: per pixel column the
decimated line reaches exactly the raw data's minimum and maximum, and no sample, however short, is lost."""

from __future__ import annotations

from typing import Any

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from bench.figures import decimate

VALUES = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)


def column_of(t: np.ndarray, columns: int, span: tuple[float, float]) -> np.ndarray:
    """The pixel column of each time: ``columns`` equal slices of ``span`` (the last one closed)."""
    lo, hi = span
    return np.clip(np.floor((t - lo) / ((hi - lo) / columns)).astype(np.int64), 0, columns - 1)


@st.composite
def traces(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, int]:
    """Increasing sample times (irregular steps), an (n, m) signal with NaN gaps, a column count below n/2."""
    columns = draw(st.integers(1, 40))
    n = draw(st.integers(2 * columns + 1, 2 * columns + 400))
    m = draw(st.integers(1, 3))
    steps = draw(hnp.arrays(np.float64, n, elements=st.floats(1e-4, 1.0)))
    t = np.cumsum(steps) + draw(st.floats(-100.0, 100.0))
    y = draw(hnp.arrays(np.float64, (n, m), elements=VALUES))
    nan = draw(hnp.arrays(np.bool_, (n, m), elements=st.sampled_from([False, False, False, True])))
    return t, np.where(nan, np.nan, y), columns


@settings(max_examples=80, deadline=None)
@given(traces())
def test_each_columns_min_and_max_are_the_raw_datas(case: tuple[np.ndarray, np.ndarray, int]) -> None:
    t, y, columns = case
    span = (float(t[0]), float(t[-1]))
    xs, ys = decimate(t, y, columns=columns)
    assert xs.shape == ys.shape and ys.shape[0] <= 2 * columns and ys.shape[1] == y.shape[1]
    raw_col = column_of(t, columns, span)
    for j in range(y.shape[1]):
        x, v = xs[:, j], ys[:, j]
        assert np.all(np.diff(x) >= 0)                              # in time order
        at = np.searchsorted(t, x)
        assert np.array_equal(t[at], x)                             # every point at a sample's own time
        finite = np.isfinite(v)
        assert np.array_equal(y[at[finite], j], v[finite])           # ... with that sample's value
        dec_col = column_of(x, columns, span)
        for c in np.unique(raw_col):
            raw = y[raw_col == c, j]
            drawn = v[(dec_col == c) & finite]
            if np.isnan(raw).all():
                assert drawn.size == 0 and np.isnan(v[dec_col == c]).any()   # a break, nothing invented
            else:
                assert drawn.min() == np.nanmin(raw) and drawn.max() == np.nanmax(raw)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(100, 20_000), columns=st.integers(2, 1200), at=st.floats(0.0, 1.0),
       spike=st.floats(1.0, 1e3), noise=st.floats(0.0, 0.5))
def test_a_single_sample_spike_survives(n: int, columns: int, at: float, spike: float, noise: float) -> None:
    t: np.ndarray[Any, np.dtype[np.float64]] = np.arange(n, dtype=np.float64) * 1e-3
    y = np.sin(t * 7.0) * noise
    k = min(int(at * n), n - 1)
    for sign in (1.0, -1.0):
        yk = y.copy()
        yk[k] = sign * spike
        xs, ys = decimate(t, yk, columns=columns)
        extreme = np.nanargmax(ys) if sign > 0 else np.nanargmin(ys)
        assert ys[extreme] == sign * spike and xs[extreme] == t[k]
