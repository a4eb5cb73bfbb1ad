"""Typed values of the tray rig's CAN frames (the DBC ``drivers/tray.dbc`` is the wire truth).

Each dataclass is what a codec decodes a frame to and encodes from; SI units unless the name says
otherwise. Every per-period frame carries the 16-bit SYNC counter it answers, so late or missing frames
are detected. Node ids: 1 controller, 2 left gap-sensor node, 3 right gap-sensor node, 4 left coil
driver, 5 right coil driver, 6 travel drive with position encoder, 7 load actuator (emulator only).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum, IntFlag

N_PER_SIDE = 10
SYNC_MODULO = 1 << 16


class NodeId(IntEnum):
    CONTROLLER = 1
    GAP_LEFT = 2
    GAP_RIGHT = 3
    COIL_LEFT = 4
    COIL_RIGHT = 5
    TRAVEL_DRIVE = 6
    LOAD_ACTUATOR = 7


class NodeState(IntEnum):
    """Lifecycle state a node reports in its heartbeat (after ros2_control / CANopen NMT)."""

    BOOT = 0
    PRE_OPERATIONAL = 1
    OPERATIONAL = 2
    FAULT = 3
    STOPPED = 4


class CoilFault(IntFlag):
    NONE = 0
    WATCHDOG = 1          # no valid command within the timeout: ramping to zero
    OVERCURRENT = 2       # a command above the driver's limit was clipped
    STALE_COMMAND = 4     # a command with an old SYNC counter was ignored
    TRIPPED = 8           # driver output disabled (latched until reset)
    STUCK = 16            # output not following the command (injected)


class SensorFault(IntFlag):
    NONE = 0
    NO_SYNC = 1           # no SYNC within the expected period
    SENSOR_LOST = 2       # a channel reports no reading (not just "no target")


class Side(IntEnum):
    LEFT = 0
    RIGHT = 1


class BenchCommand(IntEnum):
    """Supervisor -> controller requests (frame BENCH_CMD)."""

    NOP = 0
    LEVITATE = 1
    LAND = 2
    POSE_ON = 3
    POSE_OFF = 4
    RUN_UNTIL = 5         # lockstep: issue SYNC until the counter reaches ``argument``
    STOP = 6              # de-energise and stop issuing SYNC


@dataclass(frozen=True)
class Sync:
    """Controller -> all, once per control period."""

    counter: int
    period_us: int


@dataclass(frozen=True)
class GapSample:
    """Gap-sensor node -> controller: the ten gaps of one side sampled at SYNC ``counter``.

    ``gaps_m[k]`` is None where sensor k has no target (uncovered) or is invalid.
    """

    side: Side
    counter: int
    gaps_m: tuple[float | None, ...]
    fault: SensorFault = SensorFault.NONE


@dataclass(frozen=True)
class PositionSample:
    """Travel drive -> controller: x_cg at SYNC ``counter`` and whether a move is in progress."""

    counter: int
    x_m: float
    moving: bool = False
    valid: bool = True


@dataclass(frozen=True)
class CoilCommand:
    """Controller -> both coil drivers: twenty current set-points computed from samples of ``counter``."""

    counter: int
    currents_a: tuple[float, ...]
    enable: bool = True


@dataclass(frozen=True)
class Heartbeat:
    """Every node, at a low rate (10 Hz): its state, fault bits and a wrapping 8-bit sequence number."""

    node: NodeId
    state: NodeState
    fault_bits: int
    sequence: int


@dataclass(frozen=True)
class CoilStatus:
    """Coil driver -> all, low rate: measured currents of its side and its fault bits."""

    side: Side
    currents_a: tuple[float, ...]
    fault: CoilFault
    last_counter: int


@dataclass(frozen=True)
class DriveCommand:
    """Supervisor -> travel drive: a minimum-jerk move by ``distance_m`` over ``duration_s``, starting at
    SYNC ``start_counter``."""

    distance_m: float
    duration_s: float
    start_counter: int


@dataclass(frozen=True)
class LoadCommand:
    """Supervisor -> load actuator (emulator): place a point load at (x, y) on the tray (mass 0 removes it)."""

    mass_kg: float
    x_m: float
    y_m: float


class FaultKind(IntEnum):
    """Fault insertion in the emulated nodes (frame FAULT_CMD)."""

    CLEAR = 0             # every injected fault removed; tripped drivers reset
    SENSOR_LOST = 1       # gap sensor ``channel`` (0-19) reports no reading
    COIL_TRIP = 2         # coil driver ``channel`` (0 left, 1 right) disables its output (latched)
    COIL_STUCK = 3        # coil driver ``channel`` holds its present set-points whatever it is told
    ENCODER_LOST = 4      # the travel drive's position reading is invalid
    SENSOR_STUCK = 5      # gap sensor ``channel`` freezes at its present reading
    SENSOR_NOISY = 6      # gap sensor ``channel`` gets ``value`` um rms of extra noise
    SENSOR_BIAS = 7       # gap sensor ``channel`` reads ``value`` um (signed) too far
    FRAME_DROP = 8        # the next ``value`` sample frames of ``channel`` (FrameChannel) are not sent
    FRAME_DELAY = 9       # sample frames of ``channel`` go out ``value`` periods late (until CLEAR)
    FRAME_CORRUPT = 10    # the next ``value`` sample frames of ``channel`` go out with a wrong length
    BUS_SILENT = 11       # the emulated nodes neither send nor receive for ``value`` ms of bench time


class FrameChannel(IntEnum):
    """Which sample frames a frame-level fault acts on (FAULT_CMD ``channel`` for FRAME_* kinds)."""

    GAP_LEFT = 0
    GAP_RIGHT = 1
    POSITION = 2
    ALL = 3


SENSOR_FAULTS = frozenset({FaultKind.SENSOR_LOST, FaultKind.SENSOR_STUCK, FaultKind.SENSOR_NOISY,
                           FaultKind.SENSOR_BIAS})
FRAME_FAULTS = frozenset({FaultKind.FRAME_DROP, FaultKind.FRAME_DELAY, FaultKind.FRAME_CORRUPT})
FAULT_VALUE_MAX = 32767


@dataclass(frozen=True)
class FaultInjection:
    """Supervisor -> emulated nodes: inject (or clear) one fault; ``value`` is the fault's argument in
    the unit of its kind (um, periods or ms, see FaultKind; 0 where it takes none)."""

    kind: FaultKind
    channel: int = 0
    value: int = 0


@dataclass(frozen=True)
class BenchRequest:
    """Supervisor -> controller: a :class:`BenchCommand` with an integer argument and a request id."""

    command: BenchCommand
    argument: int
    request_id: int


@dataclass(frozen=True)
class ControllerStatus:
    """Controller -> supervisor, after every request and at 10 Hz: state, fault code and the last SYNC."""

    state: int
    fault_code: int
    counter: int
    request_id: int
    deadline_misses: int
