"""plantsim.ems_emulator: the EMS emulator's real-time half (advance_to, apply_now, on_sync_realtime) against
its lockstep half, which the MIL = SIL tests pin bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.ems_codec import DriverFault, VoltageCommand
from plantsim.ems import EmsParams, EmsScenario
from plantsim.ems_emulator import EmsEmulator, EmsEmulatorParams

PERIOD_S = 1e-3


def _emulator(**kw: object) -> EmsEmulator:
    scenario = EmsScenario(**{"offset_m": 2e-3, "duration_s": 1.0, **kw})    # type: ignore[arg-type]
    return EmsEmulator(EmsEmulatorParams(plant=EmsParams(), scenario=scenario, period_s=PERIOD_S,
                                         delay_samples=0, watchdog_periods=5))


def _state(emu: EmsEmulator) -> np.ndarray:
    s = emu.state
    return np.array([s.depth_m, s.vel_m_s, s.flux_wb])


def _emulator_with(substeps: int) -> EmsEmulator:
    return EmsEmulator(EmsEmulatorParams(plant=EmsParams(), scenario=EmsScenario(offset_m=2e-3, duration_s=1.0),
                                         period_s=PERIOD_S, delay_samples=0, watchdog_periods=5, substeps=substeps))


def _lockstep(voltage: float, periods: int, substeps: int = 4) -> EmsEmulator:
    emu = _emulator_with(substeps)
    for k in range(periods):
        emu.queue_command(VoltageCommand(k, voltage, enable=True))
        emu.on_sync(k)
        emu.advance_period()
    return emu


@settings(max_examples=25, deadline=None)
@given(voltage=st.floats(-20.0, 60.0), periods=st.integers(1, 40))
def test_advance_to_whole_periods_is_the_lockstep_period(voltage: float, periods: int) -> None:
    """The same voltage over the same whole periods: advance_to lands where advance_period lands, to
    rounding (its substeps' times are summed rather than multiplied: 1e-12 relative)."""
    lock, real = _lockstep(voltage, periods), _emulator()
    for k in range(periods):
        real.apply_now(VoltageCommand(k, voltage, enable=True))
        real.advance_to((k + 1) * PERIOD_S)
    assert real.t == pytest.approx(lock.t, abs=1e-12)
    np.testing.assert_allclose(_state(real), _state(lock), rtol=1e-12, atol=1e-18)
    assert real.voltage_out == lock.voltage_out == voltage


@settings(max_examples=25, deadline=None)
@given(voltage=st.floats(-20.0, 60.0), periods=st.integers(1, 40), split=st.floats(0.05, 0.95))
def test_advance_to_in_uneven_pieces_stays_within_the_integrator_s_own_error(voltage: float, periods: int,
                                                                             split: float) -> None:
    """Periods cut in two uneven pieces (as frames arrive in real time) take other RK4 steps: the result
    differs from lockstep's by truncation error, which is bounded by lockstep's own (its 4-substep result
    against 8 substeps, the Richardson estimate; twice that, plus rounding)."""
    lock, fine, real = _lockstep(voltage, periods), _lockstep(voltage, periods, substeps=8), _emulator()
    for k in range(periods):
        real.apply_now(VoltageCommand(k, voltage, enable=True))
        real.advance_to((k + split) * PERIOD_S)
        real.advance_to((k + 1) * PERIOD_S)
    own_error = np.abs(_state(lock) - _state(fine))
    assert np.all(np.abs(_state(real) - _state(lock)) <= 2 * own_error + 1e-12 * np.abs(_state(lock)) + 1e-18)


def test_advance_to_never_goes_back() -> None:
    emu = _emulator()
    emu.advance_to(3e-3)
    before = _state(emu)
    emu.advance_to(1e-3)
    assert emu.t == pytest.approx(3e-3) and np.array_equal(_state(emu), before)


def test_the_watchdog_counts_sync_periods_without_a_command() -> None:
    """No command owed before the first SYNC; then each SYNC period without one is missing, and after
    watchdog_periods of them the driver's output is off with the WATCHDOG bit; a command brings it back."""
    emu = _emulator()
    held = emu.voltage_out
    assert held > 0
    emu.on_sync_realtime(0)
    emu.apply_now(VoltageCommand(0, 30.0, enable=True))
    for n in range(1, 5):                 # four periods without a command: counted, output held
        emu.on_sync_realtime(n)
    assert emu.missing_commands == 3 and emu.voltage_out == 30.0 and not emu.fault_bits & DriverFault.WATCHDOG
    emu.on_sync_realtime(5)
    emu.on_sync_realtime(6)
    assert emu.missing_commands == 5 and emu.voltage_out == 0.0 and emu.fault_bits & DriverFault.WATCHDOG
    emu.apply_now(VoltageCommand(6, 25.0, enable=True))
    assert emu.voltage_out == 25.0 and not emu.fault_bits & DriverFault.WATCHDOG
    emu.on_sync_realtime(7)
    assert emu.missing_commands == 5
    emu.apply_now(VoltageCommand(7, 25.0, enable=False))
    assert emu.voltage_out == 0.0


def test_truth_is_the_state_now() -> None:
    emu = _emulator()
    emu.advance_to(2.5e-3)
    tr = emu.truth()
    assert tr.t == emu.t and tr.gap_m == emu.gap() and math.isclose(tr.current_a, emu.current())
