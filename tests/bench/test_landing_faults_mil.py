"""A commanded landing with a single sensor fault (issue 12): while the loop holds, ``land`` lands the tray
under control (every pad corner at <= 20 mm/s at touch-down) from hover, from travel and after a load
was placed, whatever the load, and never passes through FAULT on the way. At MIL (the pure step path:
the same controller kernels, device models and fault-insertion unit as the emulator process).

The class is covered channel by channel: each of the 20 gap sensors is lost in one (state, load) cell,
the channels rotating over the 9 cells (3 states x 3 loads) so that every cell gets at least two, a
left and a right one; the issue's own sequence is a case of its own. (A whole cross product would take
minutes; the faults of one side's sensors differ only by their position along the tray, which the
rotation spreads over every cell.)

The loads: none, the issue's 10 kg at (0.25, 0.25) m, and the configured maximum, 30 kg: at a corner on
the hovering tray; at the middle of an edge when travelling (30 kg at a corner cannot travel at the
issue's pace: its far corner closes to the 2 mm floor at the magnet switchings, with or without a
fault) and when placed at run time (placed at once at a corner it swings the far corner to 0.9 mm of the
magnet faces, which the floor rightly trips); 20 kg off-centre after a placement."""

from __future__ import annotations

import time

import numpy as np
import pytest

from bench.config import load_config
from bench.mil import MilBench
from controller.statemachine import State
from drivers.frames import FaultInjection, FaultKind, LoadCommand
from procedures.common import LANDED_TOLERANCE_M, corner_heights, pad_floor_z, touchdown_speed

LIMIT_MM_S = 20.0                 # issue 12: a landing under control
Load = tuple[float, float, float]   # kg, x [m], y [m]
CELLS: tuple[tuple[str, Load], ...] = (
    ("hover", (0.0, 0.0, 0.0)), ("hover", (10.0, 0.25, 0.25)), ("hover", (30.0, -0.5, 0.5)),
    ("travel", (0.0, 0.0, 0.0)), ("travel", (10.0, 0.25, 0.25)), ("travel", (30.0, 0.0, 0.5)),
    ("after-load", (10.0, 0.25, 0.25)), ("after-load", (30.0, 0.0, 0.5)), ("after-load", (20.0, -0.25, -0.25)),
)
N_SENSORS = 20


def _land_with_lost_sensor(state: str, load: Load, channel: int,
                           kind: FaultKind = FaultKind.SENSOR_LOST) -> tuple[MilBench, float]:
    """Lift; in ``state`` lose gap sensor ``channel``; 0.3 s later land; run until the tray is down (IDLE)
    or 2.5 s. ``hover`` and ``travel`` carry ``load`` from the start (configured), ``after-load`` has it
    placed on the hovering tray (the controller is not told); ``travel``: the issue's 0.5 m move in
    6.43 s from 1.6 s, the sensor lost at 3.6 s (x = 0.09 m, 0.13 m/s) and the landing begun while it
    moves. Returns the bench and the landing's time."""
    mass, x, y = load
    configured = [f"load.mass_kg={mass}", f"load.x_m={x}", f"load.y_m={y}"] if state != "after-load" else []
    bench = MilBench(load_config(overrides=["level=mil", *configured]), capacity_s=8.0)
    bench.levitate()
    bench.run_until(1.6 if state == "travel" else 1.7)
    if state == "travel":
        bench.move(0.5, 6.43, start_s=1.6)
        bench.run_until(3.6)
    elif state == "after-load":
        bench.emulator.on_load_command(LoadCommand(mass, x, y))
        bench.run_until(2.3)
    bench.emulator.on_fault(FaultInjection(kind, channel, 0))
    bench.run_until(bench.now + 0.3)
    assert bench.controller.state in (State.LEVITATING, State.TRAVELLING), bench.events[-3:]
    bench.land()
    t_land = bench.now
    while bench.controller.state is not State.IDLE and bench.now < t_land + 2.5:
        bench.step()
    return bench, t_land


def _assert_landed_under_control(bench: MilBench, t_land: float, what: str) -> float:
    tr = bench.trace.view()
    after = tr.t >= t_land
    states = set(tr.state[after].tolist())
    assert int(State.FAULT) not in states, (what, bench.events[-4:])
    assert bench.controller.state is State.IDLE, (what, bench.events[-4:])
    corners = corner_heights(tr, bench.cfg)[-1]
    np.testing.assert_allclose(corners, pad_floor_z(bench.cfg), atol=LANDED_TOLERANCE_M, err_msg=what)
    speed = touchdown_speed(tr, bench.cfg, after) * 1e3
    assert 0.0 < speed <= LIMIT_MM_S, (what, speed)
    return speed


def _cell(channel: int) -> tuple[str, Load]:
    return CELLS[channel % len(CELLS)]


def test_the_rotation_covers_every_cell_with_a_left_and_a_right_channel() -> None:
    sides: dict[tuple[str, Load], set[int]] = {}
    for ch in range(N_SENSORS):
        sides.setdefault(_cell(ch), set()).add(ch // 10)
    assert len(sides) == len(CELLS) == 9 and all(s == {0, 1} for s in sides.values())


@pytest.mark.parametrize("channel", range(N_SENSORS))
def test_land_with_any_lost_sensor_in_any_state_and_load(channel: int) -> None:
    state, load = _cell(channel)
    t0 = time.perf_counter()
    bench, t_land = _land_with_lost_sensor(state, load, channel)
    speed = _assert_landed_under_control(bench, t_land, f"channel {channel}, {state}, load {load}")
    print(f"channel {channel:2d} {state:10s} load {load}: {speed:.1f} mm/s ({time.perf_counter() - t0:.1f} s)")


@pytest.mark.parametrize("kind", [FaultKind.SENSOR_STUCK, FaultKind.SENSOR_NOISY])
def test_land_with_a_stuck_or_noisy_sensor(kind: FaultKind) -> None:
    """The other single-sensor faults, in the issue's cell (after the 10 kg load); noisy at 300 um rms."""
    mass, x, y = CELLS[6][1]
    bench = MilBench(load_config(overrides=["level=mil"]), capacity_s=8.0)
    bench.levitate()
    bench.run_until(1.7)
    bench.emulator.on_load_command(LoadCommand(mass, x, y))
    bench.run_until(2.3)
    bench.emulator.on_fault(FaultInjection(kind, 3, 300 if kind is FaultKind.SENSOR_NOISY else 0))
    bench.run_until(2.6)
    bench.land()
    t_land = bench.now
    bench.run_until(t_land + 2.2)
    _assert_landed_under_control(bench, t_land, kind.name)


def test_the_issue_sequence_lands() -> None:
    """Issue 12: hover, a 0.5 m move, 10 kg at (0.25, 0.25) m, sensor 3 lost at 17 s, land at 20 s (it
    dropped the tray 0.9 s into the landing: 'gap error +1.50 mm at left magnet #6')."""
    bench = MilBench(load_config(overrides=["level=mil"]), capacity_s=24.0)
    bench.levitate()
    bench.run_until(5.0)
    bench.move(0.5, 6.43)
    bench.run_until(14.0)
    bench.emulator.on_load_command(LoadCommand(10.0, 0.25, 0.25))
    bench.run_until(17.0)
    bench.emulator.on_fault(FaultInjection(FaultKind.SENSOR_LOST, 3, 0))
    bench.run_until(20.0)
    bench.land()
    bench.run_until(22.5)
    speed = _assert_landed_under_control(bench, 20.0, "issue sequence")
    print(f"issue sequence: {speed:.1f} mm/s")


@pytest.mark.parametrize(("side", "name"), [(0, "left"), (1, "right")])
@pytest.mark.parametrize("into_s", [0.0, 0.3, 1.0])
def test_a_drop_on_the_landing_ramp_is_a_fault_not_a_landing(side: int, name: str, into_s: float) -> None:
    """A coil driver tripping during the landing drops its side (one side alone cannot hold the roll
    moment) at ~350 mm/s: on the ramp a tray resting on its pads is explained in position, so the trip
    judges the speed: FAULT ('dropping') within 20 ms, never IDLE as if it had landed. (It used to land
    'under control' by the state machine, and ``cmd land`` replied 'landed'.)"""
    bench = MilBench(load_config(overrides=["level=mil"]), capacity_s=5.0)
    bench.levitate()
    bench.run_until(1.7)
    bench.land()
    bench.run_until(1.7 + into_s)
    t_trip = bench.now
    bench.emulator.on_fault(FaultInjection(FaultKind.COIL_TRIP, side, 0))
    bench.run_until(t_trip + 0.1)
    fault = next(((t, e) for t, e in bench.events if e.startswith("state FAULT")), None)
    assert fault is not None, bench.events[-3:]
    assert 0.0 <= fault[0] - t_trip < 0.02 and f"dropping: the gaps at {name} magnet" in fault[1], fault
