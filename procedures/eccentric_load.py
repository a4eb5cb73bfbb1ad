"""Eccentric load (S3 of docs/physics.md, paper Fig. 11): a point load off-centre, pose control off, on, off.

Every theory value is the static equilibrium of this configuration (:mod:`procedures.equilibrium`: the
plant's magnets and gravity closed by the controller's own allocation, PD and pose loops, with the seeded
sensor biases and the controller's Kalman filter at rest), solved before the run:

* ``levels_load`` (phase ``allocation_check``, before the lift): whether this controller can level this
  load: the virtual inputs that level it lie within its integrators' clamps and put no command at 0 A or
  at the driver limit (``pose``: the paper's family needs a magnet below 0 N for a heavy load near a
  corner; ``pose-qp`` projects its forces into the coil limits and levels every load the magnets can
  carry). Where it cannot, the measurement FAILs with the reason and the saturating magnets, and the
  pose-on measurements are judged against the equilibrium the clamped loops reach instead (so the
  verdict is FAIL for that reason, never PASS, and the bench shows that it knew what would happen);
* tilted state (pose control off): the equilibrium pose under the PD with the family's bias (nonlinear
  magnets, sensor biases). Tolerance: 2 % of the prediction, at least 1 um / 2 urad: the solve is exact to
  1e-9; what remains is sensor noise through the loop over the 1 s window and the CAN quantisation
  (measured agreement ~0.05 um, urad);
* pose control on: heave, roll and pitch settle within 6 s (1 s integral time constants; the paper: 5 s)
  towards the predicted equilibrium (within 10 percent of their initial distance from it, at least 5 um /
  10 urad: single samples carry the hover noise); the residual pose is the predicted held pose (the plane through
  the sensor biases, which the estimator cannot see, plus the Kalman filter's rest offset): tolerance 1 %
  of it, at least 1 um / 2 urad (noise and quantisation as above, and the integrators' convergence: the
  window starts at least RESIDUAL_AFTER_S = 12 s after pose control on: 12 time constants, e^-12 of the tilt);
* converged virtual inputs F, F_q, alpha: those of the same equilibrium (the closed form alpha = m_l g y_l
  / (2 F W) misses the share of the moments the PD's terms carry on biased sensors: up to ~1e-2 in alpha);
  tolerance 0.3 % of F, 1 % of F_q and alpha plus 0.3 N, 0.3 N and 5e-4 (the residual pose's tolerance
  through the stiffness: 2 urad of pitch is ~0.2 N of F_q);
* pose control off again: the tilt returns to the first tilted state's prediction, same band.

At level ``hil`` the sensor biases are unknown: the predictions use none, and every band above widens by
the first-order effect of biases within +-``sensors.bias_um`` (sum over the sensors of |d value / d b_k| b).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import openhtf as htf
from openhtf.util import units

from bench.config import BenchConfig
from controller.tray_controller import POSE_KINDS
from procedures import analysis, equilibrium
from procedures.common import ProcedureError, check_schedule, make_land_phase
from procedures.plug import BenchPlug, OperatorPlug

NAME = "eccentric-load"
TILT_TOLERANCE = 0.02
TILT_FLOOR_UM, TILT_FLOOR_URAD = 1.0, 2.0
RESIDUAL_TOLERANCE = 0.01
RESIDUAL_FLOOR_UM, RESIDUAL_FLOOR_URAD = 1.0, 2.0
SETTLE_LIMIT_S = 6.0
SETTLE_FRACTION = 0.1
SETTLE_FLOOR_UM, SETTLE_FLOOR_URAD = 5.0, 10.0   # ~5x the hover noise of single samples (1 um, 2 urad rms)
FORCE_TOLERANCE, FORCE_FLOOR_N = 0.003, 0.3
MOMENT_TOLERANCE, FQ_FLOOR_N, ALPHA_FLOOR = 0.01, 0.3, 5e-4
AVERAGE_S = 1.0
RESIDUAL_WINDOW_S = 5.0
RESIDUAL_AFTER_S = 12.0


def duration_s(cfg: BenchConfig) -> float:
    return cfg.eccentric.end_s + 1.0


@dataclass(frozen=True)
class Theory:
    """The predictions of one configuration (SI): the tilted state, the state with pose control on, and
    the half-widths of their bands (pose (z, p, q), virtual inputs (F, alpha, F_q))."""

    tilted: equilibrium.Equilibrium
    held: equilibrium.Equilibrium
    carriable: bool
    tilt_band: np.ndarray
    held_band: np.ndarray
    virtual_band: np.ndarray


def _pose_band(pose: np.ndarray, tolerance: float, floor_um: float, floor_urad: float) -> np.ndarray:
    return np.maximum(np.abs(pose) * tolerance, np.array([floor_um * 1e-6, floor_urad * 1e-6, floor_urad * 1e-6]))


def theory(cfg: BenchConfig) -> Theory:
    """Solve the static equilibria of ``cfg`` (pose control off and on) and their bands (module docstring)."""
    case = equilibrium.case_from_config(cfg)
    tilted = equilibrium.solve(case, pose_control=False)
    held = equilibrium.solve(case, pose_control=True)
    v = held.virtual
    tilt_band = _pose_band(tilted.pose, TILT_TOLERANCE, TILT_FLOOR_UM, TILT_FLOOR_URAD)
    held_band = _pose_band(held.pose, RESIDUAL_TOLERANCE, RESIDUAL_FLOOR_UM, RESIDUAL_FLOOR_URAD)
    virtual_band = np.array([max(abs(v[0]) * FORCE_TOLERANCE, FORCE_FLOOR_N),
                             max(abs(v[1]) * MOMENT_TOLERANCE, ALPHA_FLOOR),
                             max(abs(v[2]) * MOMENT_TOLERANCE, FQ_FLOOR_N)])
    if not case.bias_known:     # real sensors: widen by the first-order effect of biases within the bound
        b = cfg.sensors.bias_um * 1e-6
        virtual_band = virtual_band + equilibrium.virtual_sensitivity(case, b)
        plane = np.abs(np.linalg.pinv(case.rows.T)).sum(axis=1) * b      # |H^+| b: the held pose's spread
        held_band = held_band + plane
        tilt_band = tilt_band + plane
    return Theory(tilted, held, equilibrium.carriable(case), tilt_band, held_band, virtual_band)


def predicted_tilt(cfg: BenchConfig) -> np.ndarray:
    """Static (z [m], roll [rad], pitch [rad]) of the tray under the load with pose control off."""
    case = equilibrium.case_from_config(cfg)
    return equilibrium.solve(case, pose_control=False).pose


def theory_virtual_inputs(cfg: BenchConfig) -> tuple[float, float, float]:
    """(F [N], F_q [N], alpha) the pose loops converge to (the static equilibrium with them on)."""
    v = equilibrium.solve(equilibrium.case_from_config(cfg), pose_control=True).virtual
    return float(v[0]), float(v[2]), float(v[1])


def _range(centre: float, half: float, scale: float = 1.0, digits: int = 5) -> tuple[float, float]:
    lo, hi = (centre - half) * scale, (centre + half) * scale
    return float(f"{lo:.{digits}g}"), float(f"{hi:.{digits}g}")


def levelling_text(th: Theory, kind: str) -> str:
    """What the allocation check says, for the record: the levelling virtual inputs, or why not."""
    v = th.held.free_virtual if not th.held.levels else th.held.virtual
    head = (f"{kind}: levelling needs F = {v[0]:.2f} N, alpha = {v[1]:+.4f}, F_q = {v[2]:+.2f} N; the magnets "
            f"{'can' if th.carriable else 'cannot'} carry this load level at all")
    if th.held.levels:
        return head + "; this controller levels it"
    clamped = f" (the loops end with {', '.join(th.held.clamped)} at the clamp)" if th.held.clamped else ""
    return head + f"; this controller cannot: {th.held.reason}{clamped}"


def phases(cfg: BenchConfig) -> list[Any]:
    ec = cfg.eccentric
    if cfg.controller.kind not in POSE_KINDS:
        raise ProcedureError(f"eccentric-load needs controller.kind in {POSE_KINDS} (got {cfg.controller.kind!r}): "
                             "it switches pose control on and off")
    check_schedule(NAME, [("eccentric.lift_s", ec.lift_s),
                          ("levitated", ec.lift_s + cfg.controller.lift_duration_s),
                          ("eccentric.pose_on_s - 1 s", ec.pose_on_s - AVERAGE_S),
                          ("eccentric.pose_on_s + settle limit", ec.pose_on_s + SETTLE_LIMIT_S),
                          (f"eccentric.pose_on_s + {RESIDUAL_AFTER_S:g} s (converged)",
                           ec.pose_on_s + RESIDUAL_AFTER_S),
                          (f"eccentric.pose_off_s - {RESIDUAL_WINDOW_S:g} s (residual window)",
                           ec.pose_off_s - RESIDUAL_WINDOW_S + 1e-9),
                          ("eccentric.pose_off_s", ec.pose_off_s + 1e-9),
                          ("eccentric.pose_off_s + controller.pose_release_s (released)",
                           ec.pose_off_s + cfg.controller.pose_release_s + 2e-9),
                          ("eccentric.land_s - 1 s", ec.land_s - AVERAGE_S + 3e-9),
                          ("eccentric.land_s", ec.land_s + 2e-9),
                          ("eccentric.end_s", ec.end_s + 2e-9)])
    try:
        th = theory(cfg)
    except equilibrium.EquilibriumError as exc:
        raise ProcedureError(str(exc)) from exc
    tilt, tband = th.tilted.pose, th.tilt_band
    held, hband = th.held.pose, th.held_band
    v, vband = th.held.virtual, th.virtual_band
    levels = th.held.levels
    text = levelling_text(th, cfg.controller.kind)
    sat = ", ".join(th.held.saturated or th.held.family_negative) or "none"
    target = "the level pose it holds" if levels else "the tilted equilibrium its clamped loops reach"
    src = ("static equilibrium of this configuration (procedures.equilibrium: nonlinear magnets, the "
           "controller's allocation and PD, the seeded sensor biases)")

    @htf.measures(
        htf.Measurement("levels_load").equals(True).doc(text),
        htf.Measurement("magnets_carry_load").doc(
            "recorded: a non-negative force distribution within the coil limit exists (any controller)"),
        htf.Measurement("saturating_magnets").doc(
            "magnets the levelling solution puts at 0 A / the driver limit (or below 0 N in the paper's family)"),
    )
    def allocation_check(test: Any) -> None:
        """Before the lift and the pose phase: can this controller level this load? (From the model.)"""
        test.measurements.levels_load = bool(levels)
        test.measurements.magnets_carry_load = bool(th.carriable)
        test.measurements.saturating_magnets = sat

    def tilt_measurements(prefix: str, doc: str) -> list[Any]:
        return [
            htf.Measurement(f"{prefix}pitch_mrad").with_units(units.MILLIRADIAN)
            .in_range(*_range(tilt[2], tband[2], 1e3)).doc(f"{doc}: predicted {tilt[2] * 1e3:+.5f} mrad, {src}"),
            htf.Measurement(f"{prefix}roll_mrad").with_units(units.MILLIRADIAN)
            .in_range(*_range(tilt[1], tband[1], 1e3)).doc(f"predicted {tilt[1] * 1e3:+.5f} mrad"),
        ]

    @htf.measures(
        *tilt_measurements("tilt_off_", "pose control off"),
        htf.Measurement("heave_off_um").with_units(units.Unit("µm"))
        .in_range(*_range(tilt[0], tband[0], 1e6)).doc(f"predicted {tilt[0] * 1e6:+.3f} um"),
    )
    @htf.plug(bench=BenchPlug, operator=OperatorPlug)
    def lift_tilted(test: Any, bench: BenchPlug, operator: OperatorPlug) -> None:
        if cfg.level == "hil":  # the emulator places the load itself; on real hardware a person does
            ld = cfg.load
            operator.confirm(f"Place the {ld.mass_kg:g} kg load at x = {ld.x_m:+.3f} m, y = {ld.y_m:+.3f} m on "
                             "the resting tray, then press Enter")
        bench.set_pose_control(False)
        bench.run_until(ec.lift_s)
        bench.mark("lift")
        bench.levitate()
        bench.run_until(ec.pose_on_s)
        tr = bench.trace
        w = analysis.window(tr, ec.pose_on_s - AVERAGE_S, ec.pose_on_s)
        test.measurements.tilt_off_pitch_mrad = float(np.mean(tr.pitch[w])) * 1e3
        test.measurements.tilt_off_roll_mrad = float(np.mean(tr.roll[w])) * 1e3
        test.measurements.heave_off_um = float(np.mean(tr.z[w])) * 1e6

    settle = htf.Measurement("settle_time_s").with_units(units.SECOND).doc(
        f"after pose control on, until heave, roll and pitch all stay within {SETTLE_FRACTION * 100:.0f} percent "
        f"of their initial distance from {target}, but never tighter than {SETTLE_FLOOR_UM:g} um / "
        f"{SETTLE_FLOOR_URAD:g} urad (single samples carry the hover noise, ~1 um / 2 urad rms)")
    settle_floor = np.array([SETTLE_FLOOR_UM * 1e-6, SETTLE_FLOOR_URAD * 1e-6, SETTLE_FLOOR_URAD * 1e-6])
    held_doc = f"predicted: {target}"

    @htf.measures(
        settle.in_range(maximum=SETTLE_LIMIT_S) if levels else settle,
        htf.Measurement("residual_heave_um").with_units(units.Unit("µm"))
        .in_range(*_range(held[0], hband[0], 1e6)).doc(f"{held_doc}, {held[0] * 1e6:+.3f} um"),
        htf.Measurement("residual_roll_mrad").with_units(units.MILLIRADIAN)
        .in_range(*_range(held[1], hband[1], 1e3)).doc(f"{held_doc}, {held[1] * 1e3:+.5f} mrad"),
        htf.Measurement("residual_pitch_mrad").with_units(units.MILLIRADIAN)
        .in_range(*_range(held[2], hband[2], 1e3)).doc(f"{held_doc}, {held[2] * 1e3:+.5f} mrad"),
        htf.Measurement("F_n").with_units(units.NEWTON).in_range(*_range(v[0], vband[0]))
        .doc(f"predicted {v[0]:.4f} N ({src})"),
        htf.Measurement("Fq_n").with_units(units.NEWTON).in_range(*_range(v[2], vband[2]))
        .doc(f"predicted {v[2]:+.4f} N"),
        htf.Measurement("alpha").in_range(*_range(v[1], vband[1])).doc(f"predicted {v[1]:+.6f}"),
    )
    @htf.plug(bench=BenchPlug)
    def pose_control_on(test: Any, bench: BenchPlug) -> None:
        tr0 = bench.trace
        w0 = analysis.window(tr0, ec.pose_on_s - AVERAGE_S, ec.pose_on_s)
        start = [float(np.mean(s[w0])) for s in (tr0.z, tr0.roll, tr0.pitch)]
        bench.set_pose_control(True)
        bench.run_until(ec.pose_off_s)
        tr = bench.trace
        signals = (tr.z, tr.roll, tr.pitch)
        test.measurements.settle_time_s = max(
            analysis.settle_time(tr.t, sig, float(held[j]), max(SETTLE_FRACTION * abs(start[j] - held[j]), hband[j],
                                                                        settle_floor[j]),
                                 ec.pose_on_s) for j, sig in enumerate(signals))
        w = analysis.window(tr, ec.pose_off_s - RESIDUAL_WINDOW_S, ec.pose_off_s)
        test.measurements.residual_heave_um = float(np.mean(tr.z[w])) * 1e6
        test.measurements.residual_roll_mrad = float(np.mean(tr.roll[w])) * 1e3
        test.measurements.residual_pitch_mrad = float(np.mean(tr.pitch[w])) * 1e3
        test.measurements.F_n = float(np.mean(tr.virt_f[w]))
        test.measurements.Fq_n = float(np.mean(tr.virt_fq[w]))
        test.measurements.alpha = float(np.mean(tr.virt_alpha[w]))

    @htf.measures(
        *tilt_measurements("returned_", "pose control off again: back to the first tilted state"),
        htf.Measurement("returned_heave_um").with_units(units.Unit("µm"))
        .in_range(*_range(tilt[0], tband[0], 1e6)).doc(f"predicted {tilt[0] * 1e6:+.3f} um"),
    )
    @htf.plug(bench=BenchPlug)
    def pose_control_off(test: Any, bench: BenchPlug) -> None:
        bench.set_pose_control(False)
        bench.run_until(ec.land_s)
        tr = bench.trace
        again = analysis.window(tr, ec.land_s - AVERAGE_S, ec.land_s)
        test.measurements.returned_pitch_mrad = float(np.mean(tr.pitch[again])) * 1e3
        test.measurements.returned_roll_mrad = float(np.mean(tr.roll[again])) * 1e3
        test.measurements.returned_heave_um = float(np.mean(tr.z[again])) * 1e6

    return [allocation_check, lift_tilted, pose_control_on, pose_control_off,
            make_land_phase(cfg, land_at_s=ec.land_s)]
