"""The EMS plant emulator: the magnet's physics plus its emulated sensor and driver nodes, speaking only the
typed frame values of ``drivers/ems.dbc``.

Lockstep timing, as the tray rig's: ``on_sync(counter)`` samples the gap and current at t_n; the command
computed from sample n acts over [t_(n+d), t_(n+d+1)] (d = ``delay_samples``); ``advance_period`` applies
the due command and integrates one period with RK4 substeps. Before the first command is due the driver
holds the voltage that keeps the initial flux (the magnet was hovering there when the run began). A driver
whose commands stop coming for ``watchdog_periods`` periods switches its output off (0 V: the flux decays
through the coil resistance and the magnet drops onto its lower stop).

Real time (``bus.clock = "realtime"``), as the tray's emulator: the physics follows the plant clock
(:meth:`EmsEmulator.advance_to`, the driver's voltage held between commands), a command acts from the moment
it arrives (:meth:`EmsEmulator.apply_now`), and the watchdog counts the SYNC periods in which none came
(:meth:`EmsEmulator.on_sync_realtime`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.codec import quantize
from drivers.ems_codec import CURRENT_LSB_A, GAP_LSB_M, DriverFault, EmsSample, VoltageCommand
from drivers.frames import SYNC_MODULO
from drivers.nodes import counter_age
from plantsim.ems import EmsParams, EmsPlant, EmsScenario, EmsState, applied_voltage

GAP_RANGE_M = (0.0, 0.1048575)
CURRENT_RANGE_A = (-32.768, 32.767)


@dataclass(frozen=True)
class EmsEmulatorParams:
    plant: EmsParams
    scenario: EmsScenario
    period_s: float
    delay_samples: int = 1
    substeps: int = 4
    gap_noise_m: float = 0.0
    current_noise_a: float = 0.0
    seed: int = 1
    watchdog_periods: int = 20


@dataclass(frozen=True)
class EmsTruth:
    """What only the emulator knows at the start of a period, and the voltage applied over it (SI)."""

    t: float
    gap_m: float
    vel_m_s: float
    flux_wb: float
    current_a: float
    force_n: float
    voltage_v: float
    mass_kg: float
    rail_m: float


class EmsEmulator:
    """Physics and nodes. Bench time starts at 0 with the magnet at rest at the scenario's initial gap."""

    def __init__(self, params: EmsEmulatorParams) -> None:
        self.params = params
        self.plant = EmsPlant(params.plant)
        sc = params.scenario
        self.state: EmsState = self.plant.equilibrium(sc.offset_m)
        self.t = 0.0
        self.n = 0
        self._rng = np.random.default_rng(params.seed)
        self._pending: dict[int, VoltageCommand] = {}
        self._sync_counter: int | None = None
        # the voltage that holds the initial flux at the initial gap
        self.voltage_out = params.plant.resistance_ohm * self.plant.current(self.state, sc.rail(0.0))
        self.missing_commands = 0
        self._commands_since_sync = 0       # (real time: commands since the last SYNC)
        self._silent_periods = 0
        self.fault_bits = 0

    def gap(self) -> float:
        return self.state.depth_m - self.params.scenario.rail(self.t)

    def current(self) -> float:
        return self.plant.current(self.state, self.params.scenario.rail(self.t))

    # --- node-level I/O (typed frames) ---------------------------------------------------------------
    def on_sync(self, counter: int) -> EmsSample:
        """Sample gap and current at the current time for SYNC ``counter`` (quantised as on the wire)."""
        self._sync_counter = counter % SYNC_MODULO
        p = self.params
        gap, cur = self.gap(), self.current()
        if p.gap_noise_m:
            gap += float(self._rng.standard_normal()) * p.gap_noise_m
        if p.current_noise_a:
            cur += float(self._rng.standard_normal()) * p.current_noise_a
        gap = min(GAP_RANGE_M[1], max(GAP_RANGE_M[0], gap))
        cur = min(CURRENT_RANGE_A[1], max(CURRENT_RANGE_A[0], cur))
        return EmsSample(counter % SYNC_MODULO, quantize(gap, GAP_LSB_M), quantize(cur, CURRENT_LSB_A))

    def queue_command(self, cmd: VoltageCommand) -> None:
        self._pending[cmd.counter % SYNC_MODULO] = cmd

    def _due_counter(self) -> int | None:
        if self._sync_counter is None or self.n < self.params.delay_samples:
            return None
        return (self._sync_counter - self.params.delay_samples) % SYNC_MODULO

    def command_ready(self) -> bool:
        due = self._due_counter()
        return due is None or due in self._pending

    def advance_period(self) -> EmsTruth:
        """Apply the due command (if it came) and integrate one period; the truth at the period's start."""
        p = self.params
        due = self._due_counter()
        if due is not None:
            cmd = self._pending.pop(due, None)
            if cmd is None:
                self.missing_commands += 1
                self._silent_periods += 1
                if self._silent_periods >= p.watchdog_periods:
                    self.voltage_out = 0.0
                    self.fault_bits |= DriverFault.WATCHDOG
            else:
                self._silent_periods = 0
                self.fault_bits &= ~DriverFault.WATCHDOG
                self.voltage_out = cmd.voltage_v if cmd.enable else 0.0
            for stale in [c for c in self._pending if counter_age(due, c) > 0]:
                del self._pending[stale]
        v = applied_voltage(p.plant, self.voltage_out)
        sc, t0 = p.scenario, self.t
        rail0 = sc.rail(t0)
        mass0 = sc.mass(p.plant, t0)
        cur0 = self.plant.current(self.state, rail0)
        truth = EmsTruth(t0, self.state.depth_m - rail0, self.state.vel_m_s, self.state.flux_wb, cur0,
                         self.plant.force(self.state), v, mass0, rail0)
        self._note_driver(v, cur0)
        h = p.period_s / p.substeps
        state = self.state
        for k in range(p.substeps):
            ta = t0 + k * h
            state = self.plant.step(state, v, h, mass_kg=sc.mass(p.plant, ta), rail0_m=sc.rail(ta),
                                    rail1_m=sc.rail(ta + h))
        self.state = state
        self.n += 1
        self.t = self.n * p.period_s
        return truth

    def _note_driver(self, v: float, current_a: float) -> None:
        """The driver's status bits for the voltage ``v`` it applies now [V] at ``current_a`` [A]."""
        self.fault_bits = (self.fault_bits & DriverFault.WATCHDOG) | (
            DriverFault.SATURATED if v != self.voltage_out else 0) | (
            DriverFault.REVERSE_BLOCKED if current_a <= 0.0 and v < 0.0 else 0)

    # --- real time --------------------------------------------------------------------------------------
    def truth(self) -> EmsTruth:
        """What only the emulator knows now (bench time :attr:`t`), with the voltage applied from now."""
        p, sc = self.params, self.params.scenario
        rail = sc.rail(self.t)
        cur = self.plant.current(self.state, rail)
        return EmsTruth(self.t, self.state.depth_m - rail, self.state.vel_m_s, self.state.flux_wb, cur,
                        self.plant.force(self.state), applied_voltage(p.plant, self.voltage_out),
                        sc.mass(p.plant, self.t), rail)

    def on_sync_realtime(self, counter: int) -> EmsSample:
        """Real time: the sample at the SYNC's arrival (:meth:`on_sync`; the physics brought up to now first
        by the caller), and the watchdog: a period since the previous SYNC without a command is a missing
        one (no command is owed before the first SYNC)."""
        if self._sync_counter is not None and not self._commands_since_sync:
            self.missing_commands += 1
            self._silent_periods += 1
            if self._silent_periods >= self.params.watchdog_periods:
                self.voltage_out = 0.0
                self.fault_bits |= DriverFault.WATCHDOG
        self._commands_since_sync = 0
        self.n += 1
        return self.on_sync(counter)

    def apply_now(self, cmd: VoltageCommand) -> None:
        """Real time: the driver applies a command when it arrives (the physics brought up to now first)."""
        self._commands_since_sync += 1
        self._silent_periods = 0
        self.fault_bits &= ~DriverFault.WATCHDOG
        self.voltage_out = cmd.voltage_v if cmd.enable else 0.0

    def advance_to(self, t_end: float) -> None:
        """Real time: integrate from :attr:`t` to ``t_end`` [s] with the driver's voltage held, in steps of
        at most ``period_s / substeps`` (the last one shorter); nothing when ``t_end`` is not ahead."""
        p = self.params
        sc, h_max = p.scenario, p.period_s / p.substeps
        v = applied_voltage(p.plant, self.voltage_out)
        self._note_driver(v, self.plant.current(self.state, sc.rail(self.t)))
        state, t = self.state, self.t
        while t_end - t > 1e-12:
            h = min(h_max, t_end - t)
            state = self.plant.step(state, v, h, mass_kg=sc.mass(p.plant, t), rail0_m=sc.rail(t),
                                    rail1_m=sc.rail(t + h))
            t += h
        self.state, self.t = state, max(self.t, t)
