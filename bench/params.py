"""From the operator's configuration to the cores' parameters (the one place that maps the two)."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from bench.config import BenchConfig
from plantsim.tray import TrayParams

if TYPE_CHECKING:
    # Imported where used: the plant emulator and the recorder need no controller (its compiled kernels
    # take a second to load), the controller no emulator.
    from controller.stability import LoopSpec, PlantModel
    from controller.tray_controller import ControllerParams, TripEnvelope
    from drivers.transport import BusConfig
    from plantsim.emulator import EmulatorParams
    from plantsim.sensors import SensorParams


def plant_params(cfg: BenchConfig) -> TrayParams:
    return TrayParams(mass_kg=cfg.tray.mass_kg, k_mag=cfg.tray.k_mag_n_m2_per_a2,
                      current_max_a=cfg.tray.current_max_a, coil_bandwidth_hz=cfg.tray.coil_bandwidth_hz,
                      load_mass_kg=cfg.load.mass_kg, load_x_m=cfg.load.x_m, load_y_m=cfg.load.y_m)


def controller_params(cfg: BenchConfig, plant: TrayParams, *, checks: bool = True) -> ControllerParams:
    """The controller's parameters; with ``checks`` (default) also its instability trip's envelope and the
    stability check's verdict (``lift_refusal``) from the model of the configured loop (see below)."""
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
    params = ControllerParams(
        kind=c.kind, dt=1.0 / cfg.control.rate_hz, model=model, delay_samples=cfg.control.delay_samples,
        pd=PdGains(c.kp_a_per_m, c.kd_a_s_per_m, c.derivative_cutoff_hz),
        pose=PoseGains(c.ki_heave_n_per_m_s, c.ki_roll_per_rad_s, c.ki_pitch_n_per_rad_s, c.alpha_max,
                       c.fq_max_fraction),
        ki_local_a_per_m_s=c.ki_local_a_per_m_s,
        edge=EdgeRule(length_m=plant.length_m, hysteresis_m=c.edge_hysteresis_m),
        kalman=KalmanTuning(cfg.estimator.r_um * 1e-6, cfg.estimator.observer_hz),
        supervisor=SupervisorParams(gap_nom_m=plant.gap_nom_m, ramp_s=c.lift_duration_s),
        qp_headroom_a=c.qp_headroom_a,
        pose_release_s=c.pose_release_s,
    )
    if not checks:
        return params
    return replace(params, trip=trip_envelope(cfg, params),
                   lift_refusal=None if cfg.control.allow_unstable else lift_refusal(cfg, params))


# --- the loop's model: the stability check before energising, the instability trip's envelope ------------
def plant_model(cfg: BenchConfig, load: tuple[float, float, float] | None = None) -> PlantModel:
    """The plant as ``controller.stability`` linearises it: the configured tray with ``load`` (mass [kg],
    x [m], y [m]; default the configured one)."""
    from controller.stability import PlantModel

    plant = plant_params(cfg)
    m, x, y = (cfg.load.mass_kg, cfg.load.x_m, cfg.load.y_m) if load is None else load
    return PlantModel(mass_kg=plant.mass_kg, ixx_kg_m2=plant.ixx, iyy_kg_m2=plant.iyy, k_mag=plant.k_mag,
                      gap_nom_m=plant.gap_nom_m, coil_bandwidth_hz=plant.coil_bandwidth_hz,
                      current_max_a=plant.current_max_a, length_m=plant.length_m, magnet_x_m=plant.magnet_x_m,
                      magnet_y_m=plant.magnet_y_m, load_mass_kg=m, load_x_m=x, load_y_m=y)


def loop_spec(cfg: BenchConfig, params: ControllerParams | None = None,
              load: tuple[float, float, float] | None = None) -> LoopSpec:
    """The configured loop about hover at x_cg = 0 (where every procedure lifts)."""
    from controller.laws import model_kind
    from controller.stability import LoopSpec

    if params is None:
        params = controller_params(cfg, plant_params(cfg), checks=False)
    # a plugin law (controller.laws) is modelled as the shipped kind it names (its model_kind, default pd)
    return LoopSpec(controller=replace(params, kind=model_kind(params.kind)), plant=plant_model(cfg, load))


def lift_refusal(cfg: BenchConfig, params: ControllerParams | None = None,
                 load: tuple[float, float, float] | None = None) -> str | None:
    """Why the configured loop must not be energised (with ``load``: mass [kg], x [m], y [m] on the tray,
    default the configured one), or None: the sampled-data closed loop about hover is unstable (spectral
    radius >= 1; with the lowest control rate that would be stable), or there is no hover point."""
    from controller.stability import StabilityError, radius_of, stabilising_rate_hz

    spec = loop_spec(cfg, params, load)
    try:
        rho = radius_of(spec)
    except StabilityError as exc:
        return f"stability check before energising: {exc}"
    if rho < 1.0:
        return None
    ctl = cfg.control
    why = (f"control.rate_hz = {ctl.rate_hz:g} with {ctl.delay_samples} sample{'s' if ctl.delay_samples != 1 else ''} "
           f"of delay: closed-loop spectral radius {rho:.3f} > 1")
    rate = stabilising_rate_hz(spec)
    hints = [f"stable from about {rate:.0f} Hz" if rate is not None else "no control rate up to 20 kHz is stable"]
    if ctl.delay_samples > 0:
        from dataclasses import replace as _replace

        zero = _replace(spec, controller=_replace(spec.controller, delay_samples=0))
        if radius_of(zero) < 1.0:
            hints.append("or with control.delay_samples = 0")
    return (f"refusing to lift: {why}; {', '.join(hints)} (set control.allow_unstable = true to lift anyway)")


def bus_config(cfg: BenchConfig, **overrides: Any) -> BusConfig:
    """The transport of ``bus.*`` as ``drivers.transport`` opens it (the hub's token file; for the
    python-can interfaces the bitrates, FD and timing)."""
    from drivers.transport import BusConfig

    b = cfg.bus
    return BusConfig(**{"interface": b.interface, "channel": b.channel, "token_file": b.hub_token_file, "fd": b.fd,
                        "bitrate": b.bitrate, "data_bitrate": b.data_bitrate, "timing": b.timing, **overrides})


def hub_server(cfg: BenchConfig) -> str:
    """The embedded hub's server ``bus.hub_server`` names (``auto``: ``hosted`` at sil, where the plant
    emulator runs, ``fast`` otherwise)."""
    server = cfg.bus.hub_server
    if server == "auto":
        return "hosted" if cfg.level == "sil" else "fast"
    return server


#: The landing ramp's drop detection at the least [m/s]: two measured gaps opening faster than this are a
#: fall, not a landing. Measured at MIL (default noise): a controlled landing opens a gap at 5.5 mm/s bare,
#: 14 mm/s at most with 30 kg at (0.3, 0.3) m; a driver side tripping 1.15 s into the 1.5 s ramp (0.48 mm
#: above the pads) opens its gaps at 20, 40, 56, 75, 95 mm/s in the five periods before its touch-down.
DROP_SPEED_FLOOR_M_S = 0.04
#: Standard deviations of the PD's filtered derivative that sensor noise alone puts on a gap's speed.
DROP_SPEED_NOISE_SIGMAS = 6.0


def drop_speed(cfg: BenchConfig) -> float:
    """The landing ramp's drop speed [m/s]: ``DROP_SPEED_FLOOR_M_S``, or ``DROP_SPEED_NOISE_SIGMAS`` times
    the noise of the PD's filtered derivative where the gap sensors are noisier. The filter
    d_k = (1 - beta) d_k-1 + beta (n_k - n_k-1) / dt driven by white noise n of rms s has the impulse
    response beta / dt (1, -beta, -beta (1 - beta), ...), whose squares sum to 2 / (2 - beta): rms
    (s / dt) beta sqrt(2 / (2 - beta)), exactly (1.5 mm/s at 2 um, 1 kHz and 150 Hz; 73 mm/s at 100 um)."""
    dt = 1.0 / cfg.control.rate_hz
    beta = -math.expm1(-2 * math.pi * cfg.controller.derivative_cutoff_hz * dt)
    sigma = cfg.sensors.noise_um * 1e-6 / dt * beta * math.sqrt(2 / (2 - beta))
    return max(DROP_SPEED_FLOOR_M_S, DROP_SPEED_NOISE_SIGMAS * sigma)


#: trip_envelope's results by what they depend on (the load is not among them: the envelope is about hover
#: without one): a campaign plans hundreds of runs that differ only in their load or seed, and a process
#: that runs many procedures builds the same controller each time. Every key is frozen (hashable) data.
_TRIP_CACHE: dict[tuple[object, ...], TripEnvelope] = {}
_TRIP_CACHE_MAX = 256


def trip_envelope(cfg: BenchConfig, params: ControllerParams | None = None) -> TripEnvelope:
    """The instability trip's envelope from the model (``controller.stability.error_envelope``): the pose
    errors a load up to ``controller.trip_load_kg`` anywhere on the tray and the ramps cause about hover,
    the worst over the tray's positions along one magnet pitch, times ``controller.trip_margin``, plus
    what the gap sensors' bias bound and noise put on the plane
    through the readings (heave b, roll b / (W/2), pitch b sum|dx| / sum dx^2 for four magnets per side,
    with b = bias bound + 5 rms of noise); the gap floor ``controller.trip_min_gap_m`` with the reaction
    time (delay_samples + 1) periods + the coil's time constant."""
    if params is None:
        params = controller_params(cfg, plant_params(cfg), checks=False)
    key = (params, cfg.tray, cfg.control, cfg.controller, cfg.sensors.bias_um, cfg.sensors.noise_um)
    env = _TRIP_CACHE.get(key)
    if env is None:
        if len(_TRIP_CACHE) >= _TRIP_CACHE_MAX:
            _TRIP_CACHE.clear()
        env = _TRIP_CACHE[key] = _trip_envelope(cfg, params)
    return env


def _trip_envelope(cfg: BenchConfig, params: ControllerParams) -> TripEnvelope:
    """trip_envelope, computed (it reads of ``cfg`` only what its cache key holds)."""
    from controller.stability import StabilityError, error_envelope
    from controller.tray_controller import TripEnvelope

    c = cfg.controller
    spec = loop_spec(cfg, params, load=(0.0, 0.0, 0.0))
    plant = spec.plant
    reaction = (cfg.control.delay_samples + 1) / cfg.control.rate_hz + 1 / (2 * np.pi * cfg.tray.coil_bandwidth_hz)
    try:
        # over one magnet pitch of travel (the active set repeats every pitch): centred, a quarter pitch
        # off, and at a switching (the fewest magnets: three a side)
        pitch = float(np.min(np.diff(np.unique(plant.magnet_x_m))))
        env = np.max([error_envelope(replace(spec, x_cg_m=x), load_mass_kg=c.trip_load_kg,
                                     gap_ref_m=plant.gap_nom_m, ramp_s=c.lift_duration_s)
                      for x in (0.0, pitch / 4, pitch / 2)], axis=0)
    except StabilityError:          # (no hover point even without a load: the lift is refused anyway)
        return TripEnvelope(min_gap_m=c.trip_min_gap_m, reaction_s=reaction, drop_speed_m_s=drop_speed(cfg),
                            load_mass_kg=c.trip_load_kg)
    b = (cfg.sensors.bias_um + 5 * cfg.sensors.noise_um) * 1e-6
    dx = np.array([-0.375, -0.125, 0.125, 0.375]) * plant.length_m
    sensor = np.array([b, b / max(abs(y) for y in plant.magnet_y_m), b * np.sum(np.abs(dx)) / np.sum(dx**2)])
    heave, roll, pitch = (env * c.trip_margin + sensor).tolist()
    return TripEnvelope(heave_m=heave, roll_rad=roll, pitch_rad=pitch, min_gap_m=c.trip_min_gap_m,
                        reaction_s=reaction, drop_speed_m_s=drop_speed(cfg), load_mass_kg=c.trip_load_kg)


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
