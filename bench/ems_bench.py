"""The EMS rig's bench: configuration -> cores, the model-in-the-loop run of one scenario (its trace,
:class:`~bench.ems_records.EmsTrace`, lives with the rig's records).

Per control period n (t_n = n dt), exactly as the CAN bench's lockstep: the emulated sensor node samples
gap and current at t_n (quantised as on the wire), the controller node computes the voltage command, the
emulator integrates [t_n, t_n+1] with the command computed ``delay_samples`` periods earlier, and trace row
n records the truth at t_n with the controller's outputs for sample n.
"""

from __future__ import annotations

import math
from dataclasses import replace

from bench.config import BenchConfig, ConfigError
from bench.ems_records import EmsTrace  # (re-exported: its home before bench.ems_records)
from controller.ems import (
    INTEGRAL_DESIGNS,
    ChainGains,
    DesignKind,
    EmsController,
    EmsControllerParams,
    EmsModel,
    GainError,
    chain_gains,
    pid_gains,
)
from controller.ems_node import EmsControllerNode
from drivers.frames import SYNC_MODULO
from plantsim.ems import EmsParams, EmsScenario
from plantsim.ems_emulator import EmsEmulator, EmsEmulatorParams


# --- configuration -> cores ------------------------------------------------------------------------------
def ems_plant_params(cfg: BenchConfig) -> EmsParams:
    e = cfg.ems
    return EmsParams(mass_kg=e.mass_kg, resistance_ohm=e.resistance_ohm, inductance_nom_h=e.inductance_nom_h,
                     current_nom_a=e.current_nom_a, supply_v=e.supply_v if e.supply_limited else None)


def ems_model(plant: EmsParams) -> EmsModel:
    return EmsModel(mass_kg=plant.mass_kg, k=plant.k, resistance_ohm=plant.resistance_ohm,
                    gap_nom_m=plant.gap_nom_m, current_nom_a=plant.current_nom_a, g_m_s2=plant.g_m_s2)


def ems_controller_params(cfg: BenchConfig, design: DesignKind | None = None) -> EmsControllerParams:
    """The controller of ``design`` (default ``ems.design``); bad gains raise :class:`ConfigError` naming the
    keys and values (the stability check kP, kA > 0, kA kV > kP runs here, at configuration time)."""
    e = cfg.ems
    kind: DesignKind = design if design is not None else e.design
    plant = ems_plant_params(cfg)
    integral = kind in INTEGRAL_DESIGNS
    try:
        if e.gains == "explicit":
            chain = ChainGains(kp=e.explicit_kp, kv=e.explicit_kv, ka=e.explicit_ka,
                               ki=e.explicit_ki if integral else 0.0)
        else:
            chain = chain_gains(e.pole_radius_rad_per_s, integral)
        return EmsControllerParams(design=kind, dt=1.0 / cfg.control.rate_hz, model=ems_model(plant), chain=chain,
                                   pid=pid_gains(ems_model(plant)), observer_rad_s=e.observer_rad_per_s,
                                   supply_v=plant.supply_v)
    except GainError as exc:
        raise ConfigError(f"ems.explicit_kp/kv/ka/ki (design {kind!r}, ems.gains={e.gains!r}): {exc}") from exc


def check_ems_config(cfg: BenchConfig) -> None:
    """Every design's gains and the scenario schedule, before anything runs (ConfigError)."""
    from controller.ems import DESIGNS

    for d in DESIGNS:
        ems_controller_params(cfg, d)  # type: ignore[arg-type]
    e = cfg.ems
    if not e.bump_start_s < e.bump_end_s:
        raise ConfigError(f"ems.bump_start_s={e.bump_start_s} must come before ems.bump_end_s={e.bump_end_s}")
    if not e.roa_min_mm < e.roa_max_mm:
        raise ConfigError(f"ems.roa_min_mm={e.roa_min_mm} must be below ems.roa_max_mm={e.roa_max_mm}")


def ems_emulator_params(cfg: BenchConfig, scenario: EmsScenario) -> EmsEmulatorParams:
    e = cfg.ems
    return EmsEmulatorParams(plant=ems_plant_params(cfg), scenario=scenario, period_s=1.0 / cfg.control.rate_hz,
                             delay_samples=cfg.control.delay_samples, gap_noise_m=e.gap_noise_um * 1e-6,
                             current_noise_a=e.current_noise_ma * 1e-3, seed=cfg.sensors.seed)


# --- the trace (bench.ems_records.EmsTrace) ------------------------------------------------------------
def record_controller(tr: EmsTrace, n: int, node: EmsControllerNode, voltage_cmd: float) -> None:
    out, s = node.last_output, node.last_sample
    assert out is not None
    tr.gap_meas[n] = s.gap_m if s is not None else math.nan
    tr.current_meas[n] = s.current_a if s is not None else math.nan
    tr.missing[n] = 0.0 if s is not None else 1.0
    tr.voltage_cmd[n], tr.u[n], tr.y3[n] = voltage_cmd, out.u, out.y3_m_s2
    tr.vel_hat[n], tr.integral[n] = out.y2_m_s, out.integral_m_s


# --- scenarios from the configuration --------------------------------------------------------------------
def initial_gap_scenario(cfg: BenchConfig, offset_m: float, run_s: float | None = None) -> EmsScenario:
    return EmsScenario(offset_m=offset_m, duration_s=cfg.ems.run_s if run_s is None else run_s)


def mass_step_scenario(cfg: BenchConfig) -> EmsScenario:
    e = cfg.ems
    return EmsScenario(mass_after_kg=e.mass_after_kg, mass_step_s=e.mass_step_s,
                       duration_s=max(e.run_s, e.mass_step_s + 0.5))


def rail_bump_scenario(cfg: BenchConfig) -> EmsScenario:
    e = cfg.ems
    return EmsScenario(bump_m=e.bump_mm * 1e-3, bump_start_s=e.bump_start_s, bump_end_s=e.bump_end_s,
                       duration_s=max(e.run_s, e.bump_end_s + 0.3))


# --- model in the loop -----------------------------------------------------------------------------------
def simulate_mil(cfg: BenchConfig, design: DesignKind, scenario: EmsScenario) -> EmsTrace:
    """One scenario with one design, in-process, as fast as the CPU allows."""
    dt = 1.0 / cfg.control.rate_hz
    emu = EmsEmulator(ems_emulator_params(cfg, scenario))
    node = EmsControllerNode(EmsController(ems_controller_params(cfg, design)))
    n_end = round(scenario.duration_s / dt)
    tr = EmsTrace.allocate(max(2, n_end))
    for n in range(n_end):
        counter = n % SYNC_MODULO
        sample = emu.on_sync(counter)
        cmd = node.step(counter, sample)
        emu.queue_command(cmd)
        truth = emu.advance_period()
        tr.record_truth(n, truth)
        record_controller(tr, n, node, cmd.voltage_v)
        tr.length = n + 1
    return tr


def with_supply(cfg: BenchConfig, limited: bool, supply_v: float | None = None) -> BenchConfig:
    """``cfg`` with the supply limit switched on or off (and its value, if given)."""
    ems = replace(cfg.ems, supply_limited=limited,
                  supply_v=cfg.ems.supply_v if supply_v is None else supply_v)
    return replace(cfg, ems=ems)
