"""Compiled (numba) arithmetic of the emulated coil drivers (drivers/nodes.py), bit-identical to the numpy
expressions it replaces (tested in tests/drivers/test_kernels.py): per call it saves the overhead of a
handful of numpy calls on ten-element arrays, which is all the cost there is.

Pure functions of explicit arrays; outputs are written into arrays the caller passes. Compiled eagerly at
import and cached on disk (``cache=True``), as plantsim/kernels.py.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit("float64(float64[::1], int64, float64, float64[::1])", cache=True, nogil=True)
def clip_setpoints(want: np.ndarray, start: int, limit: float, out: np.ndarray) -> float:
    """``out[:] = np.minimum(np.maximum(want[start:start + len(out)], 0.0), limit)`` [A], as numpy
    computes it (NaN propagates; max(-0.0, 0.0) is 0.0); returns the Python ``max()`` of that slice
    (its first element, replaced by every later one that is greater: NaN-order semantics included)."""
    n = out.shape[0]
    top = want[start]
    for k in range(n):
        v = want[start + k]
        if v > top:
            top = v
        if not (v > 0.0 or v != v):
            v = 0.0
        if not (v < limit or v != v):
            v = limit
        out[k] = v
    return top
