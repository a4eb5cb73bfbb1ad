"""fault-coil-trip: the left coil driver trips (output off, latched) while hovering.

Half the magnets under the tray lose their current: the right side alone cannot carry the tray's roll
moment (its magnets sit at y = -W/2), so no controller can hold the pose; the gap error passes the
1.5 mm instability limit within tens of ms and the controller drops the tray (coils off). The limit on
landing speed is the drop's (free fall from the hover gap)."""

from __future__ import annotations

from typing import Any

from bench.config import BenchConfig
from procedures import faults
from procedures.plug import BenchPlug

NAME = "fault-coil-trip"
duration_s = faults.duration_s


def _inject(bench: BenchPlug) -> None:
    bench.inject("coil-trip", 0)


def phases(cfg: BenchConfig) -> list[Any]:
    return faults.make_fault_phases(cfg, name=NAME, controlled=False, cause=("gap error", "valid gap sensors"),
                                    inject=_inject)
