"""Gap sensors (one under each magnet) and the travel-position sensor, with seeded noise and bias.

A gap sensor reads only while the tray covers it; otherwise it reports ``NaN`` ("no target").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class SensorParams:
    """Noise and bias of the sensors. SI units except where the name says otherwise."""

    gap_noise_m: float = 2e-6
    gap_bias_bound_m: float = 20e-6
    x_noise_m: float = 0.1e-3
    seed: int = 1
    n_gap: int = 20

    def __post_init__(self) -> None:
        for name in ("gap_noise_m", "gap_bias_bound_m", "x_noise_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"SensorParams.{name}={getattr(self, name)!r} must be >= 0")


NORMAL_BLOCK = 4096
"""Standard normal draws fetched from the generator at a time (see :meth:`SensorBank.take_normals`)."""


class SensorBank:
    """Samples the gap sensors and the x sensor. The random stream is owned here and seeded.

    The stream: the biases (``n_gap`` uniform draws) at construction, then per gap sample ``n_gap``
    standard normal draws and per x sample one, in the order the samples are taken. The normals are
    fetched from the generator NORMAL_BLOCK at a time and handed out in order (:meth:`take_normals`):
    numpy's generator fills an array element by element from the same stream, so the values each sample
    gets are exactly those of drawing them one call at a time (tested); only the generator runs ahead.
    """

    def __init__(self, params: SensorParams) -> None:
        self.params = params
        self._rng = np.random.default_rng(params.seed)
        self.gap_bias_m: FloatArray = self._rng.uniform(-params.gap_bias_bound_m, params.gap_bias_bound_m,
                                                        params.n_gap)
        self._normals: FloatArray = np.empty(0)
        self._next = 0

    def take_normals(self, count: int) -> tuple[FloatArray, int]:
        """The next ``count`` standard normal draws of the stream, as (block, start): they are
        ``block[start:start + count]`` (valid until the next call)."""
        at = self._next
        if at + count > self._normals.shape[0]:
            self._normals = np.concatenate([self._normals[at:], self._rng.standard_normal(max(NORMAL_BLOCK, count))])
            at = 0
        self._next = at + count
        return self._normals, at

    def sample_gaps(self, true_gaps: FloatArray, is_covered: npt.NDArray[np.bool_]) -> FloatArray:
        """Readings [m]: true gap + fixed bias + white noise where covered, NaN elsewhere."""
        n = true_gaps.shape[0]
        block, at = self.take_normals(n)
        noise = block[at:at + n] * self.params.gap_noise_m
        return np.where(is_covered, true_gaps + self.gap_bias_m + noise, np.nan)

    def sample_x(self, true_x_m: float) -> float:
        """Travel position reading [m]."""
        block, at = self.take_normals(1)
        return float(true_x_m + block[at] * self.params.x_noise_m)
