"""The plant time of a real-time emulator, and its overruns.

A real-time plant emulator follows the wall clock: plant time t = wall - t0. When the emulator itself does
not run for a while (the host did not schedule it: on a virtual machine whole vCPUs stop for tens of ms),
there is no physics for that interval. Fixed-step real-time simulators (dSPACE, Speedgoat/Simulink
Real-Time, NI VeriStand) count such an *overrun* and, by default, do not make up the lost wall time: the
model advances one step for the late tick and its time slips behind the wall clock. ``pause`` does that
here (the plant time waits: the gap beyond one period is dropped and counted); ``run-on`` integrates
through the gap with the coil drivers' held set-points, as if a real plant had gone on without the
emulator. Either way every overrun is counted, so a run says whether its real-time premise held.

Pure: fed explicit wall-clock readings [s]; no clock of its own.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

OverrunPolicy = Literal["pause", "run-on"]
OVERRUN_POLICIES: tuple[OverrunPolicy, ...] = ("pause", "run-on")
FIRST_KEPT = 1000   # overruns kept one by one in the report (all are counted)


@dataclass(frozen=True)
class Overrun:
    """One overrun: the emulator did not run for ``gap_s`` [s] of wall time, up to plant time ``t_s``;
    ``paused_s`` of it was dropped from the plant time (0 with ``run-on``)."""

    t_s: float
    gap_s: float
    paused_s: float


class PlantClock:
    """Plant time [s] from wall-clock readings [s], with the overrun policy.

    ``start(wall, plant_t)`` anchors plant time to the wall clock; then every reading of the emulator's
    loop goes through :meth:`plant_time`. A gap of more than ``overrun_s`` since the previous reading is an
    overrun (the loop reads the clock at least once per period when it runs)."""

    def __init__(self, period_s: float, overrun_s: float, policy: OverrunPolicy = "pause") -> None:
        if not period_s > 0:
            raise ValueError(f"period_s={period_s!r}: expected > 0 s")
        if not overrun_s > period_s:
            raise ValueError(f"overrun_s={overrun_s!r}: expected more than one period ({period_s} s)")
        if policy not in OVERRUN_POLICIES:
            raise ValueError(f"overrun policy {policy!r}: expected one of {OVERRUN_POLICIES}")
        self.period_s = period_s
        self.overrun_s = overrun_s
        self.policy: OverrunPolicy = policy
        self._t0_wall: float | None = None
        self._last_wall = 0.0
        self.overruns = 0
        self.paused_s = 0.0
        self.longest_gap_s = 0.0
        self.first: list[Overrun] = []     # the first FIRST_KEPT overruns, for the record

    @property
    def started(self) -> bool:
        return self._t0_wall is not None

    def start(self, wall_s: float, plant_t_s: float) -> None:
        """Anchor: plant time ``plant_t_s`` is now, at wall-clock reading ``wall_s``."""
        self._t0_wall = wall_s - plant_t_s
        self._last_wall = wall_s

    def plant_time(self, wall_s: float) -> tuple[float, Overrun | None]:
        """Plant time at the wall-clock reading ``wall_s`` (not earlier than the previous reading), and the
        overrun that ended at this reading, if any."""
        if self._t0_wall is None:
            raise RuntimeError("PlantClock.plant_time before start()")
        gap = wall_s - self._last_wall
        self._last_wall = max(self._last_wall, wall_s)
        overrun = None
        if gap > self.overrun_s:
            self.overruns += 1
            self.longest_gap_s = max(self.longest_gap_s, gap)
            paused = gap - self.period_s if self.policy == "pause" else 0.0
            self._t0_wall += paused
            self.paused_s += paused
            overrun = Overrun(wall_s - self._t0_wall, gap, paused)
            if len(self.first) < FIRST_KEPT:
                self.first.append(overrun)
        return wall_s - self._t0_wall, overrun

    def report(self) -> dict[str, object]:
        """What the record keeps (``DIR/plant_overruns.json``): the counts, and the first overruns with
        the plant time each ended at."""
        return {"policy": self.policy, "overrun_s": self.overrun_s, "overruns": self.overruns,
                "paused_s": round(self.paused_s, 6), "longest_gap_s": round(self.longest_gap_s, 6),
                "first": [{"t_s": round(o.t_s, 6), "gap_s": round(o.gap_s, 6), "paused_s": round(o.paused_s, 6)}
                          for o in self.first]}
