"""The controller as a CAN node: typed samples in, a typed coil command out (no bus, no clock).

The process around it (or the model-in-the-loop bench) collects the samples of one SYNC period and calls
:meth:`ControllerNode.step`; a missing sample frame is passed as None and its channels read as invalid.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np

from controller.tray_controller import ControlOutput, TrayController
from drivers.codec import CURRENT_LSB_A
from drivers.frames import N_PER_SIDE, BenchCommand, CoilCommand, GapSample, PositionSample, Side
from drivers.nodes import counter_age, gaps_from_samples, quantize

_S = TypeVar("_S", GapSample, PositionSample)
MAX_HOLD_PERIODS = 2   # a missing sample frame is replaced by that node's last one, at most this old


class ControllerNode:
    """Adapts :class:`TrayController` to the frame values of the tray rig's CAN protocol."""

    def __init__(self, controller: TrayController) -> None:
        self.controller = controller
        self._last_x_m = 0.0
        self.missing_position = 0
        self.last_output: ControlOutput | None = None
        self.last_gaps = np.full(20, np.nan)
        self.held_frames = 0
        self._last_left: GapSample | None = None
        self._last_right: GapSample | None = None
        self._last_position: PositionSample | None = None

    def apply(self, command: BenchCommand, t: float) -> bool:
        """Carry out an operator request at bench time t [s]; False if it is not the controller's to do
        (RUN_UNTIL and STOP belong to the process). Raises TransitionError or ControllerError if refused."""
        ctrl = self.controller
        if command is BenchCommand.LEVITATE:
            ctrl.levitate(t)
        elif command is BenchCommand.LAND:
            ctrl.land(t)
        elif command is BenchCommand.POSE_ON:
            ctrl.set_pose_control(True)
        elif command is BenchCommand.POSE_OFF:
            ctrl.set_pose_control(False)
        else:
            return False
        return True

    def step(self, counter: int, t: float, left: GapSample | None, right: GapSample | None,
             position: PositionSample | None) -> CoilCommand:
        """One control period for the samples of SYNC ``counter`` taken at bench time t [s].

        A missing frame (dropped, late, corrupted) is replaced by that node's last one if it is at most
        MAX_HOLD_PERIODS old (counted in ``held_frames``); beyond that its channels read as invalid."""
        if left is None or right is None or position is None:
            left = left if left is not None else self._hold(counter, self._last_left)
            right = right if right is not None else self._hold(counter, self._last_right)
            position = position if position is not None else self._hold(counter, self._last_position)
        self._last_left = left if left is not None else self._last_left
        self._last_right = right if right is not None else self._last_right
        self._last_position = position if position is not None else self._last_position
        x_valid = position is not None and position.valid
        if position is not None and position.valid:
            self._last_x_m = position.x_m
        else:
            self.missing_position += 1  # hold the last position (the drive moves smoothly)
        if (left is not None and right is not None and left.side is Side.LEFT and right.side is Side.RIGHT
                and len(left.gaps_m) == N_PER_SIDE and len(right.gaps_m) == N_PER_SIDE):
            # both frames whole: as gaps_from_samples (None reads as NaN in a float array), in one call
            self.last_gaps = np.array(left.gaps_m + right.gaps_m, dtype=np.float64)
        else:
            self.last_gaps = gaps_from_samples(left, right)
        out = self.controller.step_values(t, self.last_gaps, self._last_x_m, x_valid)
        self.last_output = out
        currents = tuple(quantize(out.current_cmd_a, CURRENT_LSB_A).tolist())
        return CoilCommand(counter=counter, currents_a=currents, enable=max(currents) > 0)


    def _hold(self, counter: int, last: _S | None) -> _S | None:
        if last is not None and 0 < counter_age(counter, last.counter) <= MAX_HOLD_PERIODS:
            self.held_frames += 1
            return last
        return None
