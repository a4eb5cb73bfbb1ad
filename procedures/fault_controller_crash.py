"""fault-controller-crash: the controller process is killed (SIGKILL) while hovering (level sil).

The supervisor notices the death within its polling period and aborts; the coil drivers' watchdogs
(20 ms without a command, then 20 A/s to zero) land the tray while the supervisor keeps the plant's
time going (in lockstep it becomes the SYNC master)."""

from __future__ import annotations

from typing import Any

from bench.config import BenchConfig
from procedures import faults
from procedures.plug import BenchPlug

NAME = "fault-controller-crash"
duration_s = faults.duration_s


def _inject(bench: BenchPlug) -> float:
    return bench.kill("controller")


def phases(cfg: BenchConfig) -> list[Any]:
    return faults.make_fault_phases(cfg, name=NAME, controlled=False, cause=("controller process",),
                                    inject=_inject, needs_processes=True)
