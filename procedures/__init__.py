"""Scripted procedures (OpenHTF tests) that reproduce the papers' scenarios, looked up by name."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

from bench.config import BenchConfig
from procedures import (
    eccentric_load,
    ems_compare,
    ems_initial_gap,
    ems_mass_step,
    ems_rail_bump,
    ems_release,
    fault_bus_silent,
    fault_coil_trip,
    fault_controller_crash,
    fault_injection,
    fault_sensor_loss,
    levitation,
    travel,
)


@dataclass(frozen=True)
class Procedure:
    """A named procedure: its phases for a config, its default config values, and the keys it reads."""

    name: str
    summary: str
    defaults: Mapping[str, Any]
    keys: tuple[str, ...]
    phases: Callable[[BenchConfig], list[Any]]
    duration_s: Callable[[BenchConfig], float]
    rig: str = "tray"
    summary_table: Callable[[Mapping[str, Any]], tuple[tuple[str, ...], list[tuple[str, ...]]] | None] | None = None
    """Measured values by name -> (header, rows) of the procedure's own summary (the console and the run
    report show it instead of, resp. above, every measurement), or None."""


def _from_module(module: Any) -> Procedure:
    return Procedure(name=module.NAME, summary=module.SUMMARY, defaults=MappingProxyType(dict(module.DEFAULTS)),
                     keys=tuple(module.KEYS), phases=module.phases, duration_s=module.duration_s,
                     rig=getattr(module, "RIG", "tray"), summary_table=getattr(module, "summary_table", None))


PROCEDURES: Mapping[str, Procedure] = MappingProxyType(
    {p.name: p for p in map(_from_module, (levitation, travel, eccentric_load, ems_initial_gap, ems_mass_step,
                                         ems_rail_bump, ems_compare, ems_release, fault_sensor_loss, fault_coil_trip,
                                         fault_controller_crash, fault_bus_silent, fault_injection))})


class UnknownProcedureError(KeyError):
    """The name is not a known procedure (the message lists the known ones)."""

    def __str__(self) -> str:
        return str(self.args[0])


def get_procedure(name: str) -> Procedure:
    try:
        return PROCEDURES[name]
    except KeyError:
        import difflib

        close = difflib.get_close_matches(name, list(PROCEDURES), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise UnknownProcedureError(
            f"unknown procedure {name!r}: expected one of {', '.join(PROCEDURES)}{hint}") from None
