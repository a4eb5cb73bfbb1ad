"""What the EMS procedures share: the run metrics, the physics-derived predictions their limits come from,
and the measurements of one (design, scenario) run.

Predictions (no bench involved):

* the designed closed loop is linear in the chain coordinates (exactly so for the feedback-linearising law;
  to first order for the linearised law and the PID), so the small-offset response is that of its
  characteristic polynomial from the initial condition (y1, y2, y3) = (e0, 0, 0) (integral designs: the
  integral state starts at 0); its settling time and overshoot set the limits, with margins for the
  one-sample delay, the observer and the quantisation;
* the mass step leaves the non-integral designs at e = kA g (rho - 1) / kP (exact for ``fl``; the
  linearised law's own equilibrium differs from it by -1.8 % at rho = 1.46, hence a 3 % tolerance);
  the integral ones at 0;
* with a supply limit, a magnet at rest at gap z can only be held if R i_eq(z) <= V_s (otherwise the flux
  decays even at full voltage and it falls): whether a design *can* capture an initial offset or hold the
  heavier mass is decided by that inequality, and the measured outcome is compared with it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import openhtf as htf
from openhtf.util import units
from scipy.linalg import expm

from bench.config import BenchConfig
from bench.ems_bench import EmsTrace, ems_controller_params, ems_plant_params
from controller.ems import INTEGRAL_DESIGNS, DesignKind

SETTLE_FACTOR = 1.5            # measured settling <= 1.5 x predicted + margin (delay, observer, quantisation)
SETTLE_MARGIN_S = 0.03
LARGE_SETTLE_FACTOR = 2.5      # large offsets: the linearised designs leave the linear regime
OVERSHOOT_MARGIN_MM = 0.02
STEADY_TOLERANCE_MM = 0.01     # integral designs, and regulation without a load change
OFFSET_TOLERANCE = 0.03        # non-integral designs under the mass step
STEADY_WINDOW_S = 0.1


@dataclass(frozen=True)
class RunMetrics:
    settle_time_s: float
    peak_deviation_mm: float
    overshoot_mm: float
    steady_error_mm: float
    peak_voltage_v: float
    captured: bool
    hit_stop: bool


def metrics(cfg: BenchConfig, tr: EmsTrace, t_event: float, offset_m: float = 0.0) -> RunMetrics:
    """Settling (|z - z_final| within the band from t_event on), peak |z - z0| after t_event, overshoot past
    z0 against the initial offset's sign, steady error (mean over the last 0.1 s), peak |commanded voltage|."""
    plant = ems_plant_params(cfg)
    z0 = plant.gap_nom_m
    t, z = tr.t, tr.gap
    after = t >= t_event - 1e-9
    tail = t >= t[-1] - STEADY_WINDOW_S
    z_final = float(np.mean(z[tail]))
    band = cfg.ems.settle_band_um * 1e-6
    out = np.flatnonzero(after & (np.abs(z - z_final) > band))
    settle = float(t[out[-1]] + (t[1] - t[0]) - t_event) if out.size else 0.0
    dev = z[after] - z0
    peak = float(np.max(np.abs(dev))) if dev.size else 0.0
    sign = 1.0 if offset_m >= 0 else -1.0
    overshoot = float(max(0.0, -sign * float(np.min(sign * dev)))) if offset_m else 0.0
    steady = z_final - z0
    hit = bool(np.any(z <= plant.gap_contact_m + 1e-7) or np.any(z + tr.rail >= plant.rest_depth_m - 1e-7))
    still = float(np.max(np.abs(z[tail] - z_final))) <= band
    captured = bool(still and abs(steady) < 5e-3 and not np.any(z[tail] + tr.rail[tail] >= plant.rest_depth_m - 1e-7))
    return RunMetrics(settle, peak * 1e3, overshoot * 1e3, steady * 1e3,
                      float(np.nanmax(np.abs(tr.voltage_cmd))), captured, hit)


# --- predictions ---------------------------------------------------------------------------------------
def chain_response(poly: tuple[float, ...], x0: np.ndarray, t: np.ndarray) -> np.ndarray:
    """States of the companion-form system with characteristic polynomial ``poly`` from ``x0``."""
    n = len(poly) - 1
    A = np.zeros((n, n))
    A[:-1, 1:] = np.eye(n - 1)
    A[-1, :] = -np.asarray(poly[1:][::-1], dtype=float)
    dt = float(t[1] - t[0])
    step = expm(A * dt)
    out = np.empty((t.shape[0], n))
    x = np.asarray(x0, dtype=float)
    for k in range(t.shape[0]):
        out[k] = x
        x = step @ x
    return out


@dataclass(frozen=True)
class Prediction:
    settle_time_s: float
    overshoot_mm: float


def predict_offset(cfg: BenchConfig, design: DesignKind, offset_m: float, duration_s: float = 2.0) -> Prediction:
    """The designed closed loop's response to an initial offset (linear; see the module docstring)."""
    params = ems_controller_params(cfg, design)
    poly = params.closed_loop_polynomial()
    integral = design in INTEGRAL_DESIGNS
    n = len(poly) - 1
    x0 = np.zeros(n)
    x0[1 if integral else 0] = offset_m
    t = np.arange(0.0, duration_s, 1e-4)
    y = chain_response(poly, x0, t)[:, 1 if integral else 0]
    band = cfg.ems.settle_band_um * 1e-6
    out = np.flatnonzero(np.abs(y) > band)
    settle = float(t[out[-1]]) if out.size else 0.0
    sign = 1.0 if offset_m >= 0 else -1.0
    return Prediction(settle, max(0.0, -float(np.min(sign * y))) * 1e3)


def predicted_mass_offset_mm(cfg: BenchConfig, design: DesignKind) -> float:
    """e = kA g (rho - 1) / kP for the non-integral chain designs, 0 for the integral ones."""
    if design in INTEGRAL_DESIGNS:
        return 0.0
    c = ems_controller_params(cfg, design).chain
    plant = ems_plant_params(cfg)
    rho = cfg.ems.mass_after_kg / plant.mass_kg
    return c.ka * plant.g_m_s2 * (rho - 1.0) / c.kp * 1e3


def pid_stable_at_mass(cfg: BenchConfig) -> bool:
    """Whether the PID's loop, linearised at z0 with the heavier mass, is still stable: the force gain
    per unit voltage falls by rho while the open-loop stiffness does not, so its s^1 coefficient
    (c/rho) Kp - b can turn negative."""
    params = ems_controller_params(cfg, "pid")
    plant = ems_plant_params(cfg)
    from controller.ems import pid_plant_constants

    a, b, c = pid_plant_constants(params.model)
    c_new = c * plant.mass_kg / cfg.ems.mass_after_kg
    g = params.pid
    poly = [1.0, a, c_new * g.kd_v_s_per_m, c_new * g.kp_v_per_m - b, c_new * g.ki_v_per_m_s]
    return bool(np.all(np.real(np.roots(poly)) < 0))


def roa_captured(cfg: BenchConfig, tr: EmsTrace) -> bool:
    """Region-of-attraction verdict: back near z0 (within 0.5 mm), still (spread under 0.1 mm over the last
    0.1 s) and on neither stop at the end of the run (a touch on the way is allowed)."""
    plant = ems_plant_params(cfg)
    tail = tr.t >= tr.t[-1] - STEADY_WINDOW_S
    z = tr.gap[tail]
    return bool(abs(float(np.mean(z)) - plant.gap_nom_m) < 0.5e-3 and float(np.ptp(z)) < 0.1e-3
                and float(np.max(z + tr.rail[tail])) < plant.rest_depth_m - 1e-7
                and float(np.min(z)) > plant.gap_contact_m + 1e-7)


def holdable(cfg: BenchConfig, gap_m: float, mass_kg: float | None = None) -> bool:
    """Whether the supply can hold ``mass_kg`` at ``gap_m`` at all (always true when unlimited)."""
    return gap_m <= ems_plant_params(cfg).max_hold_gap_m(mass_kg)


# --- measurements ----------------------------------------------------------------------------------------
def offset_measurements(cfg: BenchConfig, prefix: str, design: DesignKind, offset_m: float) -> list[Any]:
    """Measurements (with physics limits) of an initial-offset run of ``design``."""
    plant = ems_plant_params(cfg)
    pred = predict_offset(cfg, design, offset_m)
    z_init = min(plant.rest_depth_m, plant.gap_nom_m + offset_m)
    can_hold = holdable(cfg, z_init)
    large = abs(offset_m) > 1e-3
    mm, s, v = units.MILLIMETRE, units.SECOND, units.VOLT
    judged = plant.supply_v is None or not can_hold or not large
    captured = htf.Measurement(f"{prefix}_captured").doc(
        f"settled back at z0; physics: the supply {'can' if can_hold else 'cannot'} hold the magnet at "
        f"{z_init * 1e3:.2f} mm (max holdable gap {plant.max_hold_gap_m() * 1e3:.2f} mm)" + (
            "" if judged else "; holdable, but whether a design gets there within the supply depends on its "
                              "voltage demand: recorded"))
    ms: list[Any] = [
        captured.equals(can_hold) if judged else captured,
        htf.Measurement(f"{prefix}_peak_voltage_v").with_units(v).doc("peak |commanded voltage|"),
        htf.Measurement(f"{prefix}_peak_deviation_mm").with_units(mm).doc("peak |z - z0|"),
    ]
    if can_hold and judged:
        factor = LARGE_SETTLE_FACTOR if large and design not in ("fl", "fl-i") else SETTLE_FACTOR
        ms += [
            htf.Measurement(f"{prefix}_settle_time_s").with_units(s)
            .in_range(maximum=round(factor * pred.settle_time_s + SETTLE_MARGIN_S, 4))
            .doc(f"predicted {pred.settle_time_s:.4f} s (linear closed loop)"),
            htf.Measurement(f"{prefix}_overshoot_mm").with_units(mm)
            .in_range(maximum=round((1.5 if large else 1.2) * pred.overshoot_mm + OVERSHOOT_MARGIN_MM, 4))
            .doc(f"predicted {pred.overshoot_mm:.4f} mm"),
            htf.Measurement(f"{prefix}_steady_error_mm").with_units(mm)
            .in_range(-STEADY_TOLERANCE_MM, STEADY_TOLERANCE_MM),
        ]
    else:
        ms += [htf.Measurement(f"{prefix}_settle_time_s").with_units(s).doc("recorded (not holdable)"),
               htf.Measurement(f"{prefix}_overshoot_mm").with_units(mm).doc("recorded (not holdable)"),
               htf.Measurement(f"{prefix}_steady_error_mm").with_units(mm).doc("recorded (not holdable)")]
    return ms


def mass_measurements(cfg: BenchConfig, prefix: str, design: DesignKind, limited_run: bool = False) -> list[Any]:
    plant = ems_plant_params(cfg)
    e = predicted_mass_offset_mm(cfg, design)
    z_eq = plant.gap_nom_m + e * 1e-3
    can_hold = holdable(cfg, z_eq, cfg.ems.mass_after_kg)
    mm, v = units.MILLIMETRE, units.VOLT
    ms: list[Any] = [
        htf.Measurement(f"{prefix}_captured").equals(can_hold).doc(
            f"holds the heavier mass; physics: holding {cfg.ems.mass_after_kg} kg at {z_eq * 1e3:.2f} mm needs "
            f"{plant.resistance_ohm * plant.current_eq_a(z_eq, cfg.ems.mass_after_kg):.1f} V"),
        htf.Measurement(f"{prefix}_peak_voltage_v").with_units(v).doc("peak |commanded voltage|"),
        htf.Measurement(f"{prefix}_peak_deviation_mm").with_units(mm).doc("peak |z - z0| after the step"),
        htf.Measurement(f"{prefix}_settle_time_s").with_units(units.SECOND).doc("after the step"),
        htf.Measurement(f"{prefix}_hit_stop").doc("the magnet touched a stop"),
    ]
    stop_mm = (plant.rest_depth_m - plant.gap_nom_m) * 1e3
    if can_hold and design == "pid" and not pid_stable_at_mass(cfg):
        ms[0] = htf.Measurement(f"{prefix}_captured").doc(
            f"recorded: linearised at {cfg.ems.mass_after_kg} kg the PID loop is unstable ((c/rho) Kp < b); the "
            f"magnet falls toward the lower stop at +{stop_mm:.2f} mm and the integrator may pull it back")
        ms.append(htf.Measurement(f"{prefix}_steady_error_mm").with_units(mm).doc("recorded (PID unstable here)"))
    elif not can_hold:
        ms.append(htf.Measurement(f"{prefix}_steady_error_mm").with_units(mm).doc("recorded (not holdable)"))
    elif design in INTEGRAL_DESIGNS:
        ms.append(htf.Measurement(f"{prefix}_steady_error_mm").with_units(mm)
                  .in_range(-STEADY_TOLERANCE_MM, STEADY_TOLERANCE_MM).doc("integral design: offset removed"))
    else:
        tol = OFFSET_TOLERANCE * e
        ms.append(htf.Measurement(f"{prefix}_steady_error_mm").with_units(mm)
                  .in_range(round(e - tol, 4), round(e + tol, 4))
                  .doc(f"predicted e = kA g (rho - 1) / kP = {e:.4f} mm"))
    return ms


def bump_measurements(cfg: BenchConfig, prefix: str, design: DesignKind) -> list[Any]:
    bump_mm = cfg.ems.bump_mm
    pred = predict_offset(cfg, design, -bump_mm * 1e-3)
    mm = units.MILLIMETRE
    return [
        htf.Measurement(f"{prefix}_peak_deviation_mm").with_units(mm).in_range(maximum=round(2.0 * bump_mm, 4))
        .doc("peak |z - z0|: the rail step itself plus the magnet's response"),
        htf.Measurement(f"{prefix}_settle_time_s").with_units(units.SECOND)
        .in_range(maximum=round(2 * SETTLE_FACTOR * pred.settle_time_s + SETTLE_MARGIN_S, 4))
        .doc(f"after the bump ends; two steps of the linear response, predicted {pred.settle_time_s:.4f} s each"),
        htf.Measurement(f"{prefix}_steady_error_mm").with_units(mm).in_range(-STEADY_TOLERANCE_MM,
                                                                              STEADY_TOLERANCE_MM),
        htf.Measurement(f"{prefix}_peak_voltage_v").with_units(units.VOLT).doc("peak |commanded voltage|"),
    ]


def fill(test: Any, prefix: str, m: RunMetrics, names: tuple[str, ...]) -> None:
    for name in names:
        setattr(test.measurements, f"{prefix}_{name}", getattr(m, name))


OFFSET_FIELDS = ("captured", "peak_voltage_v", "peak_deviation_mm", "settle_time_s", "overshoot_mm",
                 "steady_error_mm")
MASS_FIELDS = ("captured", "peak_voltage_v", "peak_deviation_mm", "settle_time_s", "hit_stop", "steady_error_mm")
BUMP_FIELDS = ("peak_deviation_mm", "settle_time_s", "steady_error_mm", "peak_voltage_v")


def offset_tag(offset_m: float) -> str:
    mm = offset_m * 1e3
    return ("p" if mm >= 0 else "m") + f"{abs(mm):g}".replace(".", "p") + "mm"


def scenario_label(design: str, tag: str) -> str:
    return f"{design}/{tag}"
