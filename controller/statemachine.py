"""The lifecycle of a levitation: idle -> lifting -> levitating (-> travelling) -> landing -> idle.

Any state may go to ``FAULT``, which de-energises the coils (the tray drops onto its pads, which is the
only safe action for a loop that has gone unstable) and then settles to ``IDLE`` with the fault latched.
A fault the loop can still ride out (too few gap sensors for the pose loops but enough for the estimator,
the position encoder lost) takes the *controlled* path instead: :meth:`Supervisor.fault_land` latches
the reason and lands on the normal cosine ramp (``fault -> landing``).
The supervisor also generates the gap reference: cosine ramps for lift and landing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum


class State(IntEnum):
    IDLE = 0
    LIFTING = 1
    LEVITATING = 2
    TRAVELLING = 3
    LANDING = 4
    FAULT = 5


LEVITATED = frozenset({State.LIFTING, State.LEVITATING, State.TRAVELLING, State.LANDING})


class TransitionError(RuntimeError):
    """A command that the current state does not accept, e.g. a move while idle."""


def cosine_ramp(t: float, t0: float, duration: float, start: float, end: float) -> float:
    """Smooth ramp start -> end over [t0, t0 + duration] with zero slope at both ends."""
    if t <= t0:
        return start
    if t >= t0 + duration:
        return end
    s = (t - t0) / duration
    return start + (end - start) * 0.5 * (1 - math.cos(math.pi * s))


@dataclass(frozen=True)
class SupervisorParams:
    """Gap targets [m] and ramp timings [s]."""

    gap_nom_m: float = 5e-3
    land_target_gap_m: float = 10.3e-3
    ramp_s: float = 1.5
    coil_off_ramp_s: float = 0.2
    fault_settle_s: float = 0.5


class Supervisor:
    """Owns the state and the gap reference; stepped by the controller with explicit time."""

    def __init__(self, params: SupervisorParams) -> None:
        self.params = params
        self.state = State.IDLE
        self.since_s = 0.0
        self.fault_reason: str | None = None
        self._ramp_from_m = params.land_target_gap_m
        self._travel_until_s = 0.0

    def _enter(self, state: State, t: float) -> None:
        self.state = state
        self.since_s = t

    def levitate(self, t: float, current_gap_m: float) -> None:
        if self.state is not State.IDLE:
            raise TransitionError(f"levitate needs state IDLE, the tray is {self.state.name}")
        self.fault_reason = None
        self._ramp_from_m = current_gap_m
        self._enter(State.LIFTING, t)

    def land(self, t: float) -> None:
        if self.state not in (State.LEVITATING, State.TRAVELLING, State.LIFTING):
            raise TransitionError(f"land needs the tray levitated, it is {self.state.name}")
        self._ramp_from_m = self.gap_reference(t)
        self._enter(State.LANDING, t)

    def travel(self, t: float, until_s: float) -> None:
        if self.state not in (State.LEVITATING, State.TRAVELLING):
            raise TransitionError(f"move needs state LEVITATING, the tray is {self.state.name}")
        self._travel_until_s = until_s
        self._enter(State.TRAVELLING, t)

    def fault(self, t: float, reason: str) -> None:
        if self.state is State.FAULT:
            return
        self.fault_reason = reason
        self._enter(State.FAULT, t)

    def fault_land(self, t: float, reason: str) -> None:
        """A fault that still lets the loop hold the tray: latch the reason and land on the ramp."""
        if self.state in (State.FAULT, State.IDLE):
            return
        if self.fault_reason is None:
            self.fault_reason = reason
        if self.state is State.LANDING:
            return
        self._ramp_from_m = self.gap_reference(t)
        self._enter(State.LANDING, t)

    def gap_reference(self, t: float) -> float:
        """Gap reference [m] for the state at time t."""
        p = self.params
        if self.state is State.LIFTING:
            return cosine_ramp(t, self.since_s, p.ramp_s, self._ramp_from_m, p.gap_nom_m)
        if self.state is State.LANDING:
            return cosine_ramp(t, self.since_s, p.ramp_s, self._ramp_from_m, p.land_target_gap_m)
        if self.state in (State.LEVITATING, State.TRAVELLING):
            return p.gap_nom_m
        return p.land_target_gap_m

    def coil_scale(self, t: float) -> float:
        """Factor on every coil command: 1 while levitated, ramping to 0 at the end of a landing."""
        if self.state is State.LANDING:
            t_off = self.since_s + self.params.ramp_s
            return 1.0 - min(1.0, max(0.0, (t - t_off) / self.params.coil_off_ramp_s))
        return 1.0 if self.state in LEVITATED else 0.0

    def advance(self, t: float) -> None:
        """Time-driven transitions: end of lift, end of travel, end of landing, fault settled."""
        p = self.params
        lift_done = self.state is State.LIFTING and t >= self.since_s + p.ramp_s
        travel_done = self.state is State.TRAVELLING and t >= self._travel_until_s
        if lift_done or travel_done:
            self._enter(State.LEVITATING, t)
        elif self.state is State.LANDING and t >= self.since_s + p.ramp_s + p.coil_off_ramp_s:
            self._enter(State.IDLE, t)
        elif self.state is State.FAULT and t >= self.since_s + p.fault_settle_s:
            self.state = State.IDLE  # fault_reason stays latched until the next levitate
