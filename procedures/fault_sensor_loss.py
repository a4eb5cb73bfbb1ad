"""fault-sensor-loss: three of the left side's four gap sensors under the tray are lost while hovering.

Five valid readings remain (below the six the controller wants, but heave, roll and pitch stay
observable): the lost magnets keep working on the gaps the estimator predicts, and after the 20 ms
grace the controller lands on the normal ramp with the reason latched (a controlled landing)."""

from __future__ import annotations

from typing import Any

from bench.config import BenchConfig
from procedures import faults
from procedures.plug import BenchPlug

NAME = "fault-sensor-loss"
SUMMARY = "loss test: 3 of the 4 left gap sensors under the tray lost at 3 s -> controlled landing"
DEFAULTS: dict[str, Any] = {}
KEYS = ("controller.kind",)
LOST = (1, 2, 3)
duration_s = faults.duration_s


def _inject(bench: BenchPlug) -> None:
    for ch in LOST:
        bench.inject("sensor-lost", ch)


def phases(cfg: BenchConfig) -> list[Any]:
    return faults.make_fault_phases(cfg, name=NAME, controlled=True, cause=("valid gap sensors",), inject=_inject)
