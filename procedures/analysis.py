"""Pure measurement functions on a run's :class:`~bench.trace.Trace` (SI in, SI out).

Procedures call these to turn time series into the figures their measurements declare; the tests
check each on synthetic signals whose answers are known.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from bench.trace import Trace

FloatArray = npt.NDArray[np.float64]


def window(trace: Trace, t0: float, t1: float) -> npt.NDArray[np.bool_]:
    """Rows with t0 <= t < t1; raises if the window holds no sample."""
    mask = trace.between(t0, t1)
    if not mask.any():
        raise ValueError(f"no samples between {t0} s and {t1} s (trace covers "
                         f"{trace.t[0] if trace.length else float('nan')}..{trace.t[trace.length - 1]} s)")
    return mask


def settle_time(t: FloatArray, y: FloatArray, final: float, band: float, t_start: float) -> float:
    """Time after t_start [s] from which |y - final| <= band holds to the end; inf if it never does.

    NaN samples count as outside the band; no sample after t_start is an error.
    """
    after = t >= t_start
    tt, yy = t[after], y[after]
    if tt.size == 0:
        raise ValueError(f"no samples at or after t_start={t_start} s")
    outside = np.flatnonzero(~(np.abs(yy - final) <= band))
    if outside.size == 0:
        return 0.0
    last = outside[-1]
    if last == tt.size - 1:
        return float("inf")
    return float(tt[last + 1] - t_start)


def overshoot(y: FloatArray, final: float, direction: float) -> float:
    """How far y goes past final in the direction of travel (>= 0); NaN samples are ignored."""
    return float(max(0.0, np.nanmax(direction * (y - final))))


def peak_abs(y: FloatArray) -> float:
    return float(np.max(np.abs(y)))


@dataclass(frozen=True)
class SwitchEvent:
    """A change of the active set: magnet index, bench time [s], True when it switched on."""

    magnet: int
    t: float
    on: bool


def switch_events(trace: Trace, t0: float = -np.inf, t1: float = np.inf) -> list[SwitchEvent]:
    """Every on/off change of a magnet in the controller's active set between t0 and t1."""
    tr = trace.view()
    changes = np.argwhere(tr.active[1:] != tr.active[:-1])
    out = [SwitchEvent(int(k), float(tr.t[n + 1]), bool(tr.active[n + 1, k])) for n, k in changes]
    return sorted((e for e in out if t0 <= e.t < t1), key=lambda e: (e.t, e.magnet))


def switching_times(events: list[SwitchEvent], n_per_side: int = 10) -> list[float]:
    """One time per handover on the left side: the midpoint of an off and the next on [s]."""
    left = [e for e in events if e.magnet < n_per_side]
    times, pending_off = [], None
    for e in left:
        if not e.on:
            pending_off = e.t
        elif pending_off is not None:
            times.append(0.5 * (pending_off + e.t))
            pending_off = None
    return times


def switch_force_steps(trace: Trace, events: list[SwitchEvent], before_s: float = 1e-3,
                       after_s: float = 10e-3) -> list[float]:
    """|f_k(t_s + after) - f_k(t_s - before)| [N] of each switching magnet across its event.

    ``after_s`` spans many coil time constants (0.53 ms) so the step is the settled one.
    """
    tr = trace.view()
    steps = []
    for e in events:
        i0 = int(np.searchsorted(tr.t, e.t - before_s))
        i1 = min(int(np.searchsorted(tr.t, e.t + after_s)), tr.length - 1)
        f0, f1 = np.nan_to_num(tr.force[i0, e.magnet]), np.nan_to_num(tr.force[i1, e.magnet])
        steps.append(float(abs(f1 - f0)))
    return steps


def crossing_time(t: FloatArray, x: FloatArray, level: float) -> float | None:
    """First time [s] the signal x crosses level (linear interpolation), None if it never does."""
    s = np.sign(x - level)
    idx = np.flatnonzero(s[1:] != s[:-1])
    if idx.size == 0:
        return None
    i = int(idx[0])
    if x[i + 1] == x[i]:
        return float(t[i])
    return float(t[i] + (level - x[i]) * (t[i + 1] - t[i]) / (x[i + 1] - x[i]))


def expected_switch_times(t: FloatArray, x_cg: FloatArray, magnet_x: FloatArray, length_m: float) -> list[float]:
    """When the plate edge passes the left magnets' positions (x_cg = x_k +- L/2), from the trajectory."""
    times = []
    lo, hi = float(np.min(x_cg)), float(np.max(x_cg))
    for xk in np.unique(magnet_x):
        for edge in (xk + length_m / 2, xk - length_m / 2):
            if lo < edge < hi:
                tc = crossing_time(t, x_cg, edge)
                if tc is not None:
                    times.append(tc)
    return sorted(times)


def loop_statistics(period_s: np.ndarray, latency_s: np.ndarray, missing: np.ndarray) -> dict[str, float]:
    """Percentiles [ms] of the loop period and latency, and counts, from the controller's rows."""
    out: dict[str, float] = {"periods": float(period_s.shape[0]), "deadline_misses": float(np.count_nonzero(missing))}
    for name, values in (("loop_period", period_s), ("latency", latency_s)):
        v = values[np.isfinite(values)] * 1e3
        for label, q in (("p50", 50.0), ("p99", 99.0), ("p999", 99.9), ("max", 100.0)):
            out[f"{name}_{label}_ms"] = float(np.percentile(v, q)) if v.size else float("nan")
    return out
