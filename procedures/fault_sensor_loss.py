"""fault-sensor-loss: three of the eight gap sensors under the tray are lost while hovering (the two at
the left ends and one at the right, paper magnets L#1, L#4, R#1).

Five valid readings remain: below the six the controller wants, but heave, roll and pitch stay observable,
so after the 20 ms grace it lands on the normal ramp with the reason latched (a controlled landing). The
physics of the choice: the end magnets (|dx| = 0.375 m) carry a quarter of the triangular share of the
inner ones, so the inner magnets can still hold the tray on the way down; losing three inner sensors
instead lets the gap error pass the 1.5 mm limit and the tray is dropped (the soak has both).

Known limit (open, issue 13): this holds without a load only. With a load (measured at mil: 8 kg at
(-0.4, 0.45), 12 kg at (-0.3, 0.3), 20 kg at (0, 0.3), 20 kg at (0.3, -0.3), 10 kg at (0.25, 0.25) m) the
three magnets go off at once, the five left carry the tilted tray, and its gap error passes the trip during
the landing: the tray is dropped and the run FAILs (landing speed, cause). The static equilibrium on the
five magnets alone does not predict it (0.94 mm for the 10 kg load): the transient of the switch-off does."""

from __future__ import annotations

from typing import Any

from bench.config import BenchConfig
from procedures import faults
from procedures.plug import BenchPlug

NAME = "fault-sensor-loss"
LOST = (0, 3, 10)
duration_s = faults.duration_s


def _inject(bench: BenchPlug) -> None:
    for ch in LOST:
        bench.inject("sensor-lost", ch)


def phases(cfg: BenchConfig) -> list[Any]:
    return faults.make_fault_phases(cfg, name=NAME, controlled=True, cause=("valid gap sensors",), inject=_inject)
