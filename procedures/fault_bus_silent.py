"""fault-bus-silent: the emulated nodes go silent (send nothing, hear nothing) for 100 ms while hovering.

The controller sees no samples: after two held periods and the 20 ms grace it has none valid and drops
the coils; the drivers, hearing no command, ramp down on their watchdogs as well. Control is lost, so the
limit is the drop's. (In lockstep every silent period costs the controller ``bus.step_timeout_s`` of wall
time waiting for samples, so this procedure sets it to 50 ms.)"""

from __future__ import annotations

from typing import Any

from bench.config import BenchConfig
from procedures import faults
from procedures.plug import BenchPlug

NAME = "fault-bus-silent"
SILENT_MS = 100
duration_s = faults.duration_s


def _inject(bench: BenchPlug) -> None:
    bench.inject("bus-silent", value=SILENT_MS)


def phases(cfg: BenchConfig) -> list[Any]:
    return faults.make_fault_phases(cfg, name=NAME, controlled=False, cause=("valid gap sensors",), inject=_inject)
