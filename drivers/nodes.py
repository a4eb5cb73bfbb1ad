"""Device models of the tray rig's CAN nodes, pure and stepped with explicit bench time.

The plant emulator hosts these (and so does the model-in-the-loop bench, so both apply the same
quantisation, limits and timing); a real bench has the real devices instead. Each node answers in the
typed values of :mod:`drivers.frames`, which the codec turns into frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from drivers.codec import CURRENT_LSB_A, GAP_LSB_M, X_LSB_M
from drivers.codec import quantize as quantize_scalar
from drivers.frames import (
    N_PER_SIDE,
    SYNC_MODULO,
    CoilCommand,
    CoilFault,
    CoilStatus,
    FrameChannel,
    GapSample,
    Heartbeat,
    NodeId,
    NodeState,
    PositionSample,
    SensorFault,
    Side,
)
from drivers.kernels import clip_setpoints

FloatArray = npt.NDArray[np.float64]

HEARTBEAT_PERIOD_S = 0.1
_NOT_WATCHDOG = ~CoilFault.WATCHDOG
_TRIPPED = int(CoilFault.TRIPPED)


def quantize(value: float | FloatArray, lsb: float) -> FloatArray:
    """Nearest multiple of lsb for arrays, bit-identical to :func:`drivers.codec.quantize` (tested)."""
    out: FloatArray = np.rint(np.asarray(value, dtype=float) / lsb) * lsb   # rint: np.round with 0 decimals
    return out


def counter_age(newer: int, older: int) -> int:
    """How many SYNC periods ``newer`` is after ``older`` on the 16-bit wrapping counter (-32768..32767)."""
    d = (newer - older) % SYNC_MODULO
    return d - SYNC_MODULO if d >= SYNC_MODULO // 2 else d


class HeartbeatClock:
    """Emits a heartbeat every HEARTBEAT_PERIOD_S of bench time with a wrapping 8-bit sequence."""

    def __init__(self, node: NodeId) -> None:
        self.node = node
        self._next_s = 0.0
        self._sequence = 0

    def due(self, t: float, state: NodeState, fault_bits: int) -> Heartbeat | None:
        if t + 1e-12 < self._next_s:
            return None
        self._next_s = t + HEARTBEAT_PERIOD_S
        hb = Heartbeat(self.node, state, int(fault_bits) & 0xFFFF, self._sequence)
        self._sequence = (self._sequence + 1) & 0xFF
        return hb


@dataclass(frozen=True)
class CoilDriverParams:
    """Limits and watchdog of one side's coil driver."""

    current_limit_a: float = 8.0
    # Fast on purpose: at 5 mm the tray with frozen currents is unstable with a time constant of ~11 ms
    # (magnet stiffness 8 x 2 K i^2 / g^3 = 0.47 MN/m on 60 kg); a slow ramp (the former 20 A/s) let a
    # tray that was moving up at the moment of silence run into the magnets (found by the soak).
    watchdog_timeout_s: float = 0.01
    watchdog_ramp_a_per_s: float = 400.0
    contactor_deviation_a: float = 0.5   # output this far from the set-point ...
    contactor_delay_s: float = 0.01      # ... this long: the supply contactor opens (latched TRIPPED)


class CoilDriverNode:
    """Ten coil set-points of one side with a command watchdog, a current limit and fault bits.

    A command is accepted when its counter is newer than the last accepted one; it is clipped to
    [0, limit] (OVERCURRENT if it asked for more). Without a valid command for ``watchdog_timeout_s`` the
    set-points ramp to zero at ``watchdog_ramp_a_per_s`` (WATCHDOG), which lands the tray on its pads.
    A tripped driver outputs zero until reset. An output that does not follow its set-point (a stuck
    stage) cannot be switched off by the stage itself: the driver's independent supply contactor opens
    when the output deviates by more than ``contactor_deviation_a`` for ``contactor_delay_s`` (TRIPPED).
    """

    def __init__(self, side: Side, params: CoilDriverParams | None = None) -> None:
        self.side = side
        self.params = params or CoilDriverParams()
        self._setpoints = np.zeros(N_PER_SIDE)   # (updated in place: never handed out)
        self._last_counter: int | None = None
        self._last_command_s = 0.0
        self._armed = False
        self.fault = CoilFault.NONE
        self.state = NodeState.OPERATIONAL
        self.accepted = 0
        self.rejected_stale = 0
        self._stuck: FloatArray | None = None
        self._deviating_since: float | None = None
        self._heartbeat = HeartbeatClock(NodeId.COIL_LEFT if side is Side.LEFT else NodeId.COIL_RIGHT)
        self._channels = slice(0, N_PER_SIDE) if side is Side.LEFT else slice(N_PER_SIDE, 2 * N_PER_SIDE)

    @property
    def channels(self) -> slice:
        return self._channels

    def on_command(self, cmd: CoilCommand, t: float) -> None:
        """Take a command at bench time t [s]."""
        self.on_values(cmd.counter, cmd.enable, np.asarray(cmd.currents_a, dtype=float), t)

    def on_values(self, counter: int, enable: bool, currents_a: FloatArray, t: float) -> None:
        """:meth:`on_command` with the command's twenty set-points [A] already in a float array (so both
        drivers share one conversion): SYNC ``counter``, ``enable``, bench time t [s]."""
        if self._last_counter is not None and counter_age(counter, self._last_counter) <= 0:
            self.fault |= CoilFault.STALE_COMMAND
            self.rejected_stale += 1
            return
        start = self._channels.start
        if currents_a.shape[0] < start + N_PER_SIDE:
            raise ValueError(f"coil command with {currents_a.shape[0]} set-points: expected {2 * N_PER_SIDE}")
        limit = self.params.current_limit_a
        sp = self._setpoints
        # np.minimum(np.maximum(want, 0.0), limit) into the set-points, and max(want) (drivers/kernels.py)
        if clip_setpoints(np.ascontiguousarray(currents_a), start, limit, sp) > limit:
            self.fault |= CoilFault.OVERCURRENT
        if not enable:
            sp.fill(0.0)
        self._last_counter = counter
        self._last_command_s = t
        self._armed = True
        if self.fault:
            self.fault &= _NOT_WATCHDOG
        self.accepted += 1

    def trip(self) -> None:
        """Disable the output (latched): injected fault or an internal protection."""
        self.fault |= CoilFault.TRIPPED
        self.state = NodeState.FAULT

    def stick(self, currents_a: FloatArray | None) -> None:
        """Inject a stuck output (None releases it)."""
        self._stuck = None if currents_a is None else np.asarray(currents_a, dtype=float)
        self._deviating_since = None
        self.fault = self.fault | CoilFault.STUCK if currents_a is not None else self.fault & ~CoilFault.STUCK

    def reset(self) -> None:
        self.fault = CoilFault.NONE
        self.state = NodeState.OPERATIONAL
        self._setpoints = np.zeros(N_PER_SIDE)
        self._armed = False

    def setpoints(self, t: float) -> FloatArray:
        """Current set-points [A] the driver applies at bench time t (watchdog and trips included)."""
        out = np.empty(N_PER_SIDE)
        self.setpoints_into(t, out)
        return out

    def setpoints_into(self, t: float, out: FloatArray) -> None:
        """:meth:`setpoints` written into ``out`` (N_PER_SIDE floats [A]), allocating nothing."""
        if self.fault and int(self.fault) & _TRIPPED:
            out.fill(0.0)
            return
        late = t - self._last_command_s - self.params.watchdog_timeout_s
        if self._stuck is not None:
            wanted = self._setpoints if not (self._armed and late > 0) else np.zeros(N_PER_SIDE)
            if float(np.max(np.abs(self._stuck - wanted))) > self.params.contactor_deviation_a:
                if self._deviating_since is None:
                    self._deviating_since = t
                elif t - self._deviating_since >= self.params.contactor_delay_s:
                    self.trip()
                    out.fill(0.0)
                    return
            else:
                self._deviating_since = None
            out[:] = self._stuck
        elif self._armed and late > 0:
            self.fault |= CoilFault.WATCHDOG
            np.maximum(self._setpoints - self.params.watchdog_ramp_a_per_s * late, 0.0, out=out)
        else:
            out[:] = self._setpoints

    def status(self, measured_a: FloatArray) -> CoilStatus:
        return CoilStatus(self.side, tuple(float(x) for x in quantize(measured_a, CURRENT_LSB_A)), self.fault,
                          self._last_counter or 0)

    def heartbeat(self, t: float) -> Heartbeat | None:
        return self._heartbeat.due(t, self.state, int(self.fault))


class GapSensorNode:
    """One side's ten gap sensors, answering each SYNC with readings quantised to the sensor LSB.

    Injected sensor faults (per channel 0-9 of the side): ``lost`` (no reading), ``stuck`` (frozen at a
    reading [m]), ``noise`` (extra rms [m], from the node's own seeded generator), ``bias`` (offset [m])."""

    def __init__(self, side: Side, seed: int = 0) -> None:
        self.side = side
        self.lost: set[int] = set()
        self.stuck: dict[int, float] = {}
        self.noise: dict[int, float] = {}
        self.bias: dict[int, float] = {}
        self.state = NodeState.OPERATIONAL
        self._rng = np.random.default_rng([seed, int(side), 0xFA])
        self._last: FloatArray = np.full(N_PER_SIDE, np.nan)
        self._heartbeat = HeartbeatClock(NodeId.GAP_LEFT if side is Side.LEFT else NodeId.GAP_RIGHT)

    def clear_faults(self) -> None:
        self.lost.clear()
        self.stuck.clear()
        self.noise.clear()
        self.bias.clear()

    def last_reading(self, k: int) -> float:
        """Channel k's last reading [m] (NaN before the first sample or with no target)."""
        return float(self._last[k])

    def sample(self, counter: int, readings_m: FloatArray, quantized_m: FloatArray | None = None) -> GapSample:
        """Package the side's readings [m] (NaN = no target) taken at SYNC ``counter``. ``quantized_m``, if
        given, is ``quantize(readings_m, GAP_LSB_M)`` already computed (the emulator's fused sampling); it
        is ignored while a stuck, noisy or biased channel changes the readings. The node keeps
        ``readings_m`` (or its faulted copy) as its last readings: the caller must not change it before the
        next sample."""
        if self.stuck or self.noise or self.bias:
            readings_m = np.array(readings_m, dtype=float)
            for k, rms in self.noise.items():
                readings_m[k] += rms * self._rng.standard_normal()
            for k, b in self.bias.items():
                readings_m[k] += b
            for k, v in self.stuck.items():
                readings_m[k] = v
            readings_m = np.clip(readings_m, 0.0, 0.1)   # what the sensor's range can report
            quantized_m = None
        self._last = readings_m
        values = (quantize(readings_m, GAP_LSB_M) if quantized_m is None else quantized_m).tolist()
        if self.lost:
            gaps = tuple(None if (v != v or k in self.lost) else v for k, v in enumerate(values))  # v != v: NaN
            return GapSample(self.side, counter % SYNC_MODULO, gaps, SensorFault.SENSOR_LOST)
        return GapSample(self.side, counter % SYNC_MODULO, tuple([None if v != v else v for v in values]))

    def heartbeat(self, t: float) -> Heartbeat | None:
        return self._heartbeat.due(t, self.state, int(SensorFault.SENSOR_LOST if self.lost else 0))


class TravelDriveNode:
    """The travel drive's position encoder: x_cg quantised to its LSB, flagged while a move runs."""

    def __init__(self) -> None:
        self.state = NodeState.OPERATIONAL
        self.lost = False
        self._heartbeat = HeartbeatClock(NodeId.TRAVEL_DRIVE)

    def sample(self, counter: int, x_reading_m: float, moving: bool) -> PositionSample:
        return PositionSample(counter % SYNC_MODULO, quantize_scalar(x_reading_m, X_LSB_M), moving,
                              valid=not self.lost)

    def heartbeat(self, t: float) -> Heartbeat | None:
        return self._heartbeat.due(t, self.state, int(self.lost))


def gaps_from_samples(left: GapSample | None, right: GapSample | None) -> FloatArray:
    """The 20 readings [m] a controller sees (NaN where invalid or the frame is missing)."""
    nan = math.nan
    if (left is not None and right is not None and left.side is Side.LEFT and right.side is Side.RIGHT
            and len(left.gaps_m) == N_PER_SIDE and len(right.gaps_m) == N_PER_SIDE):
        # (the usual case, in one conversion: the same floats)
        return np.array([nan if g is None else g for g in left.gaps_m + right.gaps_m], dtype=float)
    out = np.full(2 * N_PER_SIDE, np.nan)
    for sample in (left, right):
        if sample is None:
            continue
        base = 0 if sample.side is Side.LEFT else N_PER_SIDE
        out[base:base + len(sample.gaps_m)] = [nan if g is None else g for g in sample.gaps_m]
    return out


class FaultInsertion:
    """The fault-insertion unit on the emulated nodes' transmit path: drops, delays or corrupts sample
    frames and silences the nodes (pure: stepped with the period index n and bench time t [s]).

    ``outgoing`` takes the period's sample frames tagged with their :class:`FrameChannel` and returns what
    goes on the wire now, each with a ``corrupt`` flag (the host sends it with a wrong length). Counts of
    what it did are kept for the record."""

    def __init__(self) -> None:
        self.drop: dict[FrameChannel, int] = {}
        self.corrupt: dict[FrameChannel, int] = {}
        self.delay: dict[FrameChannel, int] = {}
        self.silent_until_s = -1.0
        self._held: list[tuple[int, object]] = []
        self.dropped = 0
        self.delayed = 0
        self.corrupted = 0
        self.silenced = 0

    def clear(self) -> None:
        self.drop.clear()
        self.corrupt.clear()
        self.delay.clear()
        self.silent_until_s = -1.0
        self._held.clear()

    def silent(self, t: float) -> bool:
        return t < self.silent_until_s

    @property
    def active(self) -> bool:
        return bool(self.drop or self.corrupt or self.delay or self._held) or self.silent_until_s >= 0

    @staticmethod
    def _take(counts: dict[FrameChannel, int], ch: FrameChannel) -> bool:
        for key in (ch, FrameChannel.ALL):
            left = counts.get(key, 0)
            if left > 0:
                if left == 1:
                    del counts[key]
                else:
                    counts[key] = left - 1
                return True
        return False

    def outgoing(self, n: int, t: float, frames: list[tuple[FrameChannel, object]]) -> list[tuple[object, bool]]:
        if not self.active:
            return [(v, False) for _, v in frames]
        if self.silent(t):
            self.silenced += len(frames)
            return []
        out: list[tuple[object, bool]] = [(v, False) for due, v in self._held if due <= n]
        self._held = [(due, v) for due, v in self._held if due > n]
        for ch, v in frames:
            if self._take(self.drop, ch):
                self.dropped += 1
            elif self._take(self.corrupt, ch):
                self.corrupted += 1
                out.append((v, True))
            elif (d := self.delay.get(ch, self.delay.get(FrameChannel.ALL, 0))) > 0:
                self.delayed += 1
                self._held.append((n + d, v))
            else:
                out.append((v, False))
        return out

    def counts(self) -> dict[str, int]:
        return {"dropped": self.dropped, "delayed": self.delayed, "corrupted": self.corrupted,
                "silenced": self.silenced}
