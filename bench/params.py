"""From the operator's configuration to the cores' parameters (the one place that maps the two)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from bench.config import BenchConfig
from plantsim.tray import TrayParams

if TYPE_CHECKING:
    # Imported where used: the plant emulator and the recorder need no controller (its compiled kernels
    # take a second to load), the controller no emulator.
    from controller.tray_controller import ControllerParams
    from plantsim.emulator import EmulatorParams
    from plantsim.sensors import SensorParams


def plant_params(cfg: BenchConfig) -> TrayParams:
    return TrayParams(mass_kg=cfg.tray.mass_kg, k_mag=cfg.tray.k_mag_n_m2_per_a2,
                      current_max_a=cfg.tray.current_max_a, coil_bandwidth_hz=cfg.tray.coil_bandwidth_hz,
                      load_mass_kg=cfg.load.mass_kg, load_x_m=cfg.load.x_m, load_y_m=cfg.load.y_m)


def controller_params(cfg: BenchConfig, plant: TrayParams) -> ControllerParams:
    from controller.active_set import EdgeRule
    from controller.kalman import KalmanTuning
    from controller.pd import PdGains
    from controller.pose import PoseGains
    from controller.statemachine import SupervisorParams
    from controller.tray_controller import ControllerParams, TrayModel

    c = cfg.controller
    model = TrayModel(mass_kg=cfg.tray.mass_kg, length_m=plant.length_m, width_m=plant.width_m,
                      k_mag=cfg.tray.k_mag_n_m2_per_a2, gap_nom_m=plant.gap_nom_m,
                      gap_landed_m=plant.gap_landed_m, current_max_a=cfg.tray.current_max_a,
                      magnet_x_m=plant.magnet_x_m, magnet_y_m=plant.magnet_y_m)
    return ControllerParams(
        kind=c.kind, dt=1.0 / cfg.control.rate_hz, model=model, delay_samples=cfg.control.delay_samples,
        pd=PdGains(c.kp_a_per_m, c.kd_a_s_per_m, c.derivative_cutoff_hz),
        pose=PoseGains(c.ki_heave_n_per_m_s, c.ki_roll_per_rad_s, c.ki_pitch_n_per_rad_s, c.alpha_max,
                       c.fq_max_fraction),
        ki_local_a_per_m_s=c.ki_local_a_per_m_s,
        edge=EdgeRule(length_m=plant.length_m, hysteresis_m=c.edge_hysteresis_m),
        kalman=KalmanTuning(cfg.estimator.r_um * 1e-6, cfg.estimator.observer_hz),
        supervisor=SupervisorParams(gap_nom_m=plant.gap_nom_m, ramp_s=c.lift_duration_s),
        fault_gap_error_m=c.fault_gap_error_m, qp_headroom_a=c.qp_headroom_a,
    )


def emulator_params(cfg: BenchConfig) -> EmulatorParams:
    from drivers.nodes import CoilDriverParams
    from plantsim.emulator import EmulatorParams

    return EmulatorParams(plant=plant_params(cfg), sensors=sensor_params(cfg), period_s=1.0 / cfg.control.rate_hz,
                          delay_samples=cfg.control.delay_samples,
                          coil=CoilDriverParams(current_limit_a=cfg.tray.current_max_a))


def sensor_params(cfg: BenchConfig) -> SensorParams:
    from plantsim.sensors import SensorParams

    s = cfg.sensors
    return SensorParams(gap_noise_m=s.noise_um * 1e-6, gap_bias_bound_m=s.bias_um * 1e-6,
                        x_noise_m=s.x_noise_mm * 1e-3, seed=s.seed)
