"""The tray plant emulator: physics plus the emulated CAN nodes, speaking only typed frame values.

It knows no controller: SYNC in, samples out; coil commands in, physics on. Two timings, one interface:

* lockstep (``on_sync`` then ``advance_period``): the plant advances exactly one period per SYNC and the
  command computed from sample n acts over [t_(n+d), t_(n+d+1)] (d = ``delay_samples``);
* real-time (``advance_to`` and ``apply_now``): the host integrates by the wall clock and applies each
  command when it arrives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from drivers.frames import (
    N_PER_SIDE,
    SYNC_MODULO,
    CoilCommand,
    CoilFault,
    DriveCommand,
    FaultInjection,
    FaultKind,
    FrameChannel,
    GapSample,
    Heartbeat,
    LoadCommand,
    PositionSample,
    Side,
)
from drivers.nodes import (
    CoilDriverNode,
    CoilDriverParams,
    FaultInsertion,
    GapSensorNode,
    TravelDriveNode,
    counter_age,
)
from plantsim import kernels
from plantsim.sensors import SensorBank, SensorParams
from plantsim.tray import TrayParams, TrayPlant, TrayState, min_jerk

FloatArray = npt.NDArray[np.float64]
MAX_PLANT_STEP_S = 0.5e-3


@dataclass(frozen=True)
class Move:
    """A minimum-jerk move of x_cg [m] from x0 to x1 starting at start_s over duration_s [s]."""

    start_s: float
    duration_s: float
    x0: float
    x1: float


class TravelProfile:
    """The prescribed x_cg trajectory: a sequence of minimum-jerk moves."""

    def __init__(self, x0: float = 0.0) -> None:
        self.moves: list[Move] = []
        self._x0 = x0

    def position(self, t: float) -> float:
        x = self._x0
        for mv in self.moves:
            if t < mv.start_s:
                break
            x = min_jerk(t, mv.start_s, mv.duration_s, mv.x0, mv.x1)
        return x

    def moving(self, t: float) -> bool:
        return any(mv.start_s <= t < mv.start_s + mv.duration_s for mv in self.moves)

    def add(self, start_s: float, duration_s: float, distance_m: float) -> Move:
        if self.moves and start_s < self.moves[-1].start_s + self.moves[-1].duration_s:
            raise ValueError(f"move at {start_s} s overlaps the previous one, which ends at "
                             f"{self.moves[-1].start_s + self.moves[-1].duration_s} s")
        x0 = self.moves[-1].x1 if self.moves else self._x0
        mv = Move(start_s, duration_s, x0, x0 + distance_m)
        self.moves.append(mv)
        return mv


@dataclass(frozen=True)
class EmulatorParams:
    plant: TrayParams
    sensors: SensorParams
    period_s: float
    delay_samples: int = 1
    coil: CoilDriverParams = field(default_factory=CoilDriverParams)


@dataclass(frozen=True)
class Truth:
    """What only the emulator knows, at one instant (SI)."""

    t: float
    x_cg: float
    pose: FloatArray
    gap: FloatArray
    currents: FloatArray
    setpoints: FloatArray
    forces: FloatArray


class TrayEmulator:
    """Physics and nodes. Bench time starts at 0 with the tray on its pads."""

    def __init__(self, params: EmulatorParams) -> None:
        self.params = params
        self.plant = TrayPlant(params.plant)
        self.sensors = SensorBank(params.sensors)
        self.coils = (CoilDriverNode(Side.LEFT, params.coil), CoilDriverNode(Side.RIGHT, params.coil))
        seed = params.sensors.seed
        self.gap_nodes = (GapSensorNode(Side.LEFT, seed), GapSensorNode(Side.RIGHT, seed))
        self.faults = FaultInsertion()
        self.drive = TravelDriveNode()
        self.profile = TravelProfile()
        self.state: TrayState = self.plant.landed_state()
        self.t = 0.0
        self._pending: dict[int, CoilCommand] = {}
        self._sync_counter: int | None = None
        self.last_forces = np.zeros(2 * N_PER_SIDE)
        self._mx = np.asarray(params.plant.magnet_x_m, dtype=float)
        self._my = np.asarray(params.plant.magnet_y_m, dtype=float)
        self.missing_commands = 0

    # --- node-level I/O (typed frames) ---------------------------------------------------------------
    def on_sync(self, counter: int) -> tuple[GapSample, GapSample, PositionSample]:
        """Sample every sensor at the current time for SYNC ``counter``."""
        self._sync_counter = counter
        x = self.profile.position(self.t)
        gap, covered = self._gaps(x)
        readings = self.sensors.sample_gaps(gap, covered)
        x_reading = self.sensors.sample_x(x)
        left = self.gap_nodes[0].sample(counter, readings[:N_PER_SIDE])
        right = self.gap_nodes[1].sample(counter, readings[N_PER_SIDE:])
        pos = self.drive.sample(counter, x_reading, self.profile.moving(self.t))
        return left, right, pos

    def _gaps(self, x_cg: float) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """True gaps under the magnets and which are covered, at the current state and x_cg."""
        gap, covered = np.empty(self._mx.shape[0]), np.empty(self._mx.shape[0], dtype=bool)
        pp = self.params.plant
        kernels.surface_gaps(np.ascontiguousarray(self.state.pose, dtype=float), self._mx, self._my, x_cg,
                             pp.gap_nom_m, pp.length_m / 2, gap, covered)
        return gap, covered

    def heartbeats(self) -> list[Heartbeat]:
        beats = [n.heartbeat(self.t) for n in (*self.coils, *self.gap_nodes, self.drive)]
        return [b for b in beats if b is not None]

    def queue_command(self, cmd: CoilCommand) -> None:
        """Lockstep: keep a command until its period comes (see :meth:`advance_period`)."""
        self._pending[cmd.counter % SYNC_MODULO] = cmd

    def command_ready(self) -> bool:
        """Lockstep: whether the command due in this period has arrived (always true before it exists)."""
        due = self._due_counter()
        return due is None or due in self._pending

    def _due_counter(self) -> int | None:
        """SYNC counter of the command that acts over the current period (None before the first one)."""
        if self._sync_counter is None:
            return None
        if round(self.t / self.params.period_s) < self.params.delay_samples:
            return None
        return (self._sync_counter - self.params.delay_samples) % SYNC_MODULO

    def apply_now(self, cmd: CoilCommand) -> None:
        """Real-time: hand a command to the coil drivers at the current time."""
        for coil in self.coils:
            coil.on_command(cmd, self.t)

    def advance_period(self) -> Truth:
        """Lockstep: apply the due command (if it came) and integrate one period; returns the truth at the
        start of the period (forces from the integrator's first stage, so they cost nothing extra)."""
        due = self._due_counter()
        if due is not None:
            cmd = self._pending.pop(due, None)
            if cmd is None:
                self.missing_commands += 1
            else:
                self.apply_now(cmd)
            for stale in [c for c in self._pending if counter_age(due, c) > 0]:
                del self._pending[stale]
        setpoints = self.setpoints()   # (once: they hold over the period)
        start = self._snapshot(setpoints)
        self._integrate(self.t + self.params.period_s, setpoints)
        return Truth(start.t, start.x_cg, start.pose, start.gap, start.currents, setpoints, self.last_forces)

    # --- physics ---------------------------------------------------------------------------------------
    def advance_to(self, t_end: float) -> None:
        """Integrate from the current time to t_end [s] with the coil drivers' set-points."""
        if t_end > self.t:
            self._integrate(t_end, self.setpoints())

    def _integrate(self, t_end: float, command: FloatArray) -> None:
        span = t_end - self.t
        if span <= 0:
            return
        n_sub = max(1, math.ceil(span / MAX_PLANT_STEP_S - 1e-9))
        h = span / n_sub
        state = self.state
        x0 = self.profile.position(self.t)
        for k in range(n_sub):
            x1 = self.profile.position(self.t + (k + 1) * h)
            state, forces = self.plant.step_with_forces(state, command, h, x0, x1)
            x0 = x1
            if k == 0:
                self.last_forces = forces
        self.state = state
        self.t = t_end

    def setpoints(self) -> FloatArray:
        return np.concatenate([c.setpoints(self.t) for c in self.coils])

    def truth(self) -> Truth:
        """What only the emulator knows, now (forces evaluated afresh)."""
        return replace(self._snapshot(self.setpoints()),
                       forces=self.plant.forces(self.state, self.profile.position(self.t)))

    def _snapshot(self, setpoints: FloatArray) -> Truth:
        x = self.profile.position(self.t)
        gap, covered = self._gaps(x)
        gap[~covered] = np.nan
        return Truth(self.t, x, self.state.pose.copy(), gap, self.state.currents.copy(), setpoints,
                     self.last_forces)

    # --- bench actuators -------------------------------------------------------------------------------
    def on_drive_command(self, cmd: DriveCommand, start_s: float) -> Move:
        return self.profile.add(start_s, cmd.duration_s, cmd.distance_m)

    def on_fault(self, fault: FaultInjection) -> None:
        """Fault insertion: what a fault-insertion unit would do to the real nodes (see FaultKind). Raises
        ValueError (naming the value and what was expected) for a channel or value out of range."""
        kind, ch, value = fault.kind, fault.channel, fault.value
        if kind in (FaultKind.SENSOR_LOST, FaultKind.SENSOR_STUCK, FaultKind.SENSOR_NOISY, FaultKind.SENSOR_BIAS):
            if not 0 <= ch < 2 * N_PER_SIDE:
                raise ValueError(f"{kind.name} channel {ch}: expected a gap sensor 0-{2 * N_PER_SIDE - 1}")
            node, k = self.gap_nodes[ch // N_PER_SIDE], ch % N_PER_SIDE
            if kind is FaultKind.SENSOR_LOST:
                node.lost.add(k)
            elif kind is FaultKind.SENSOR_STUCK:
                node.stuck[k] = node.last_reading(k)
            elif kind is FaultKind.SENSOR_NOISY:
                if value <= 0:
                    raise ValueError(f"SENSOR_NOISY value {value}: expected a noise rms of 1-32767 um")
                node.noise[k] = value * 1e-6
            else:
                node.bias[k] = value * 1e-6
        elif kind in (FaultKind.COIL_TRIP, FaultKind.COIL_STUCK):
            if ch not in (0, 1):
                raise ValueError(f"{kind.name} channel {ch}: expected 0 (left) or 1 (right)")
            coil = self.coils[ch]
            if kind is FaultKind.COIL_TRIP:
                coil.trip()
            else:
                coil.stick(coil.setpoints(self.t))
        elif kind is FaultKind.ENCODER_LOST:
            self.drive.lost = True
        elif kind in (FaultKind.FRAME_DROP, FaultKind.FRAME_DELAY, FaultKind.FRAME_CORRUPT):
            if ch not in tuple(FrameChannel):
                raise ValueError(f"{kind.name} channel {ch}: expected 0 (GAP_LEFT), 1 (GAP_RIGHT), 2 (POSITION) "
                                 f"or 3 (all sample frames)")
            if value <= 0:
                raise ValueError(f"{kind.name} value {value}: expected 1-32767 "
                                 f"{'periods' if kind is FaultKind.FRAME_DELAY else 'frames'}")
            table = {FaultKind.FRAME_DROP: self.faults.drop, FaultKind.FRAME_DELAY: self.faults.delay,
                     FaultKind.FRAME_CORRUPT: self.faults.corrupt}[kind]
            table[FrameChannel(ch)] = value
        elif kind is FaultKind.BUS_SILENT:
            if value <= 0:
                raise ValueError(f"BUS_SILENT value {value}: expected a duration of 1-32767 ms")
            self.faults.silent_until_s = self.t + value * 1e-3
        else:
            for node in self.gap_nodes:
                node.clear_faults()
            self.drive.lost = False
            self.faults.clear()
            for coil in self.coils:
                coil.stick(None)
                if coil.fault & CoilFault.TRIPPED:
                    coil.reset()

    def transmit(self, n: int, left: GapSample, right: GapSample,
                 pos: PositionSample) -> list[tuple[GapSample | PositionSample, bool]]:
        """The period's sample frames through the fault-insertion unit: what goes on the wire now, each
        with its ``corrupt`` flag."""
        out = self.faults.outgoing(n, self.t, [(FrameChannel.GAP_LEFT, left), (FrameChannel.GAP_RIGHT, right),
                                               (FrameChannel.POSITION, pos)])
        return out  # type: ignore[return-value]

    def hears(self) -> bool:
        """Whether the emulated nodes receive frames now (not during a bus-silent fault)."""
        return not self.faults.silent(self.t)

    def on_load_command(self, cmd: LoadCommand) -> None:
        """Place or remove the point load: the mass matrix and gravity change, the state carries over."""
        self.plant = TrayPlant(replace(self.params.plant, load_mass_kg=cmd.mass_kg, load_x_m=cmd.x_m,
                                       load_y_m=cmd.y_m))
