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

from drivers.codec import GAP_LSB_M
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
        """x_cg [m] at bench time t [s]: the last move begun by t decides (moves do not overlap)."""
        last = None
        for mv in self.moves:
            if t < mv.start_s:
                break
            last = mv
        return self._x0 if last is None else min_jerk(t, last.start_s, last.duration_s, last.x0, last.x1)

    def positions_into(self, t: float, h: float, out: FloatArray) -> None:
        """x_cg [m] at t, t + h, t + 2 h, ... (len(out) instants; t [s], h [s]), each as :meth:`position`."""
        if not self.moves:
            out.fill(self._x0)
            return
        position = self.position
        out[0] = position(t)
        for k in range(1, out.shape[0]):
            out[k] = position(t + k * h)

    def moving(self, t: float) -> bool:
        """Whether a move is in progress at bench time t [s]."""
        return bool(self.moves) and any(mv.start_s <= t < mv.start_s + mv.duration_s for mv in self.moves)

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
        self.t = 0.0
        self._pending: dict[int, tuple[CoilCommand, FloatArray]] = {}   # (with its set-points as floats)
        self._sync_counter: int | None = None
        self._mx = np.asarray(params.plant.magnet_x_m, dtype=float)
        self._my = np.asarray(params.plant.magnet_y_m, dtype=float)
        self.missing_commands = 0
        n = self._mx.shape[0]
        # The physics state lives in one array the fused kernels update in place (plantsim/kernels.py,
        # layout S_*); :attr:`state` hands out copies.
        self._st = np.zeros(kernels.S_CUR + n)
        self._pose = self._st[kernels.S_POSE:kernels.S_POSE + 3]
        self._rate = self._st[kernels.S_RATE:kernels.S_RATE + 3]
        self._cur = self._st[kernels.S_CUR:]
        self.state = self.plant.landed_state()
        # The period kernel's work array (kernels.work_size): the coil drivers' set-points [A] over the
        # last integration, the magnet forces [N] at its start, and the truth at the start of the last
        # period (advance / advance_period): gaps [m] (NaN where uncovered), pose (z [m], p, q [rad]),
        # currents [A]; with start_t [s] and start_x_cg [m].
        self._work = np.zeros(kernels.work_size(n))
        self._command = self._work[:n]
        self._forces = self._work[n:2 * n]
        self._command_sides = (self._command[:N_PER_SIDE], self._command[N_PER_SIDE:])
        self.start_gap: FloatArray = self._work[2 * n:3 * n]
        self.start_gap.fill(np.nan)
        self.start_pose: FloatArray = self._work[3 * n:3 * n + 3]
        self.start_currents: FloatArray = self._work[3 * n + 3:4 * n + 3]
        self._xs = np.empty(3)               # x_cg [m] at the RK4 step boundaries of a period
        self.start_t = math.nan
        self.start_x_cg = math.nan
        # Sensor sampling (fused, kernels.sample_sensors): constants, and readings | quantised readings.
        sp = params.sensors
        self._sensor_consts = np.array([sp.gap_noise_m, sp.x_noise_m, GAP_LSB_M])
        self._samples = np.empty(2 * n)
        self._readings = (self._samples[:N_PER_SIDE], self._samples[N_PER_SIDE:n])
        self._quantized = (self._samples[n:n + N_PER_SIDE], self._samples[n + N_PER_SIDE:])

    # --- node-level I/O (typed frames) ---------------------------------------------------------------
    def on_sync(self, counter: int) -> tuple[GapSample, GapSample, PositionSample]:
        """Sample every sensor at the current time for SYNC ``counter`` (one fused kernel for the surface
        gaps, coverage, noise, bias and quantisation; the nodes add their faults and package the frames)."""
        self._sync_counter = counter
        t = self.t
        x = self.profile.position(t)
        block, at = self.sensors.take_normals(self._mx.shape[0] + 1)
        x_reading = kernels.sample_sensors(self.plant.pack, self._st, x, self.sensors.gap_bias_m,
                                           self._sensor_consts, block, at, self._samples)
        readings, quantized = self._readings, self._quantized
        left = self.gap_nodes[0].sample(counter, readings[0], quantized[0])
        right = self.gap_nodes[1].sample(counter, readings[1], quantized[1])
        pos = self.drive.sample(counter, x_reading, self.profile.moving(t))
        return left, right, pos

    def _gaps(self, x_cg: float) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """True gaps under the magnets and which are covered, at the current state and x_cg."""
        gap, covered = np.empty(self._mx.shape[0]), np.empty(self._mx.shape[0], dtype=bool)
        pp = self.params.plant
        kernels.surface_gaps(self._pose.copy(), self._mx, self._my, x_cg, pp.gap_nom_m, pp.length_m / 2, gap,
                             covered)
        return gap, covered

    @property
    def state(self) -> TrayState:
        """The plant state now (a copy: assign a TrayState to change it)."""
        return TrayState(self._pose.copy(), self._rate.copy(), self._cur.copy())

    @state.setter
    def state(self, value: TrayState) -> None:
        self._pose[:] = value.pose
        self._rate[:] = value.rate
        self._cur[:] = value.currents

    @property
    def last_forces(self) -> FloatArray:
        """Magnet forces [N] at the start of the last integration (a copy)."""
        return self._forces.copy()

    def heartbeats(self) -> list[Heartbeat]:
        beats = [n.heartbeat(self.t) for n in (*self.coils, *self.gap_nodes, self.drive)]
        return [b for b in beats if b is not None]

    def queue_command(self, cmd: CoilCommand) -> FloatArray:
        """Lockstep: keep a command until its period comes (see :meth:`advance_period`). Returns its twenty
        set-points [A] as a float array (the one the drivers will get; do not change it)."""
        values = np.asarray(cmd.currents_a, dtype=float)
        self._pending[cmd.counter % SYNC_MODULO] = (cmd, values)
        return values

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

    def apply_now(self, cmd: CoilCommand, values: FloatArray | None = None) -> None:
        """Real-time: hand a command to the coil drivers at the current time (``values``: its set-points
        [A] as floats, if already converted)."""
        if values is None:
            values = np.asarray(cmd.currents_a, dtype=float)   # (one conversion for both drivers)
        for coil in self.coils:
            coil.on_values(cmd.counter, cmd.enable, values, self.t)

    def advance_period(self) -> Truth:
        """Lockstep: apply the due command (if it came) and integrate one period; returns the truth at the
        start of the period (forces from the integrator's first stage, so they cost nothing extra)."""
        self.advance()
        return Truth(self.start_t, self.start_x_cg, self.start_pose.copy(), self.start_gap.copy(),
                     self.start_currents.copy(), self._command.copy(), self._forces.copy())

    def advance(self) -> None:
        """:meth:`advance_period` without building the Truth: it is left in ``start_t``, ``start_x_cg``,
        ``start_pose``, ``start_gap``, ``start_currents`` and :meth:`period_setpoints` /
        :meth:`period_forces` (arrays overwritten by the next period: copy what you keep)."""
        due = self._due_counter()
        if due is not None:
            queued = self._pending.pop(due, None)
            if queued is None:
                self.missing_commands += 1
            else:
                self.apply_now(*queued)
            if self._pending:   # (0 < (due - c) mod 2^16 < 2^15: counter_age(due, c) > 0, inlined)
                for stale in [c for c in self._pending if 0 < (due - c) % SYNC_MODULO < SYNC_MODULO // 2]:
                    del self._pending[stale]
        self._fill_setpoints()   # (once: they hold over the period)
        self._integrate(self.t + self.params.period_s, snapshot=True)

    def period_setpoints(self) -> FloatArray:
        """The set-points [A] of the last integration (the buffer itself: read it, do not keep it)."""
        return self._command

    def period_forces(self) -> FloatArray:
        """The magnet forces [N] at the start of the last integration (the buffer itself)."""
        return self._forces

    # --- physics ---------------------------------------------------------------------------------------
    def advance_to(self, t_end: float) -> None:
        """Integrate from the current time to t_end [s] with the coil drivers' set-points."""
        if t_end > self.t:
            self._fill_setpoints()
            self._integrate(t_end, snapshot=False)

    def _integrate(self, t_end: float, snapshot: bool) -> None:
        """Integrate to t_end [s] with the set-points in ``_command``, in RK4 steps of at most
        MAX_PLANT_STEP_S (one kernel call); with ``snapshot`` the truth at the start is kept."""
        span = t_end - self.t
        if span <= 0:
            return
        n_sub = max(1, math.ceil(span / MAX_PLANT_STEP_S - 1e-9))
        h = span / n_sub
        xs = self._xs if self._xs.shape[0] == n_sub + 1 else np.empty(n_sub + 1)
        self._xs = xs
        t = self.t
        self.profile.positions_into(t, h, xs)
        kernels.advance_period(self.plant.pack, self._st, self._work, xs, h, snapshot)
        if snapshot:
            self.start_t, self.start_x_cg = t, float(xs[0])
        self.t = t_end

    def _fill_setpoints(self) -> None:
        left, right = self._command_sides
        self.coils[0].setpoints_into(self.t, left)
        self.coils[1].setpoints_into(self.t, right)

    def setpoints(self) -> FloatArray:
        """The coil drivers' set-points [A] now (a new array)."""
        return np.concatenate([c.setpoints(self.t) for c in self.coils])

    def truth(self) -> Truth:
        """What only the emulator knows, now (forces evaluated afresh)."""
        x = self.profile.position(self.t)
        gap, covered = self._gaps(x)
        gap[~covered] = np.nan
        state = self.state
        return Truth(self.t, x, state.pose, gap, state.currents, self.setpoints(), self.plant.forces(state, x))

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
