"""Scripted procedures (OpenHTF tests) that reproduce the papers' scenarios, looked up by name.

Every procedure is declared here by name with what describing it takes (its summary, default values and
the keys it reads) and the module that builds its phases; that module (with OpenHTF, the controller's
compiled kernels, SciPy) is imported only when a run asks for its phases, its duration or its summary
table, so ``maglev-bench list`` or ``config --dump`` import none of them (python-can's backends by name).

Other packages add procedures through the entry-point group :data:`ENTRY_POINT_GROUP`
(``maglev_bench.procedures``): each entry point names a :class:`Procedure` object (``name =
"package.module:OBJECT"``, the entry point's name equal to the procedure's), in a module light enough to
import for ``maglev-bench list`` (its ``module`` field names the one with the phases). They are listed after
the shipped ones, run, are judged and recorded as they are (docs/procedures.md, "Procedures of your own").
"""

from __future__ import annotations

import importlib
import importlib.metadata as md
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType, ModuleType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from bench.config import BenchConfig

SummaryTable = Callable[[Mapping[str, Any]], "tuple[tuple[str, ...], list[tuple[str, ...]]] | None"]


@dataclass(frozen=True)
class Procedure:
    """A named procedure: its summary, its default config values, the keys it reads, its rig, and the
    module (imported on first use) whose ``phases(cfg)``, ``duration_s(cfg)`` and optional
    ``summary_table(values)`` it offers."""

    name: str
    module: str
    summary: str
    keys: tuple[str, ...]
    defaults: Mapping[str, Any] = field(default_factory=dict)
    rig: str = "tray"
    source: Mapping[str, Any] = field(default_factory=lambda: {"plugin": False})
    """Where the procedure comes from, as the record names it: ``{"plugin": False}`` for the shipped ones;
    for an entry point its ``entry_point`` (``group:name = value``), ``distribution`` and ``version``."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "defaults", MappingProxyType(dict(self.defaults)))
        object.__setattr__(self, "source", MappingProxyType(dict(self.source)))

    def implementation(self) -> ModuleType:
        """The procedure's module (imported now if it was not yet)."""
        return importlib.import_module(self.module)

    def phases(self, cfg: BenchConfig) -> list[Any]:
        """The OpenHTF phases of a run with ``cfg`` (ProcedureError when the configuration does not fit)."""
        result: list[Any] = self.implementation().phases(cfg)
        return result

    def duration_s(self, cfg: BenchConfig) -> float:
        """Bench time the run with ``cfg`` takes [s]."""
        return float(self.implementation().duration_s(cfg))

    @property
    def summary_table(self) -> SummaryTable | None:
        """Measured values by name -> (header, rows) of the procedure's own summary (the console and the run
        report show it instead of, resp. above, every measurement), or None."""
        table: SummaryTable | None = getattr(self.implementation(), "summary_table", None)
        return table


PROCEDURES: Mapping[str, Procedure] = MappingProxyType({p.name: p for p in (
    Procedure(
        name="levitation", module="procedures.levitation",
        summary="S1: lift 10 mm -> 5 mm on a 1.5 s cosine ramp, hover, land",
        keys=("levitation.lift_s", "levitation.hold_s", "levitation.settle_band_um", "controller.kind",
              "controller.lift_duration_s"),
    ),
    Procedure(
        name="travel", module="procedures.travel",
        summary="S2: 0.5 m minimum-jerk move (3.09 s + 6.43 s), two actuator switchings",
        keys=("travel.distance_m", "travel.start_s", "travel.duration_s", "travel.lift_s", "travel.settle_after_s",
              "travel.pose_control", "travel.max_speed_m_s", "travel.max_accel_m_s2", "controller.kind",
              "load.mass_kg", "load.x_m", "load.y_m"),
    ),
    Procedure(
        name="eccentric-load", module="procedures.eccentric_load",
        summary="S3: 10 kg at (+0.25, +0.25) m; pose control off (tilted), on at 9 s (levels), off at 38 s",
        defaults={"controller.kind": "pose", "load.mass_kg": 10.0, "load.x_m": 0.25, "load.y_m": 0.25},
        keys=("load.mass_kg", "load.x_m", "load.y_m", "eccentric.lift_s", "eccentric.pose_on_s",
              "eccentric.pose_off_s", "eccentric.land_s", "eccentric.end_s", "controller.kind", "sensors.seed"),
    ),
    Procedure(
        name="ems-initial-gap", module="procedures.ems_initial_gap",
        summary="EMS: released at z0 + 0.2 mm, +6 mm, -6 mm (and +-6 mm with a 42 V supply)",
        defaults={"rig": "ems"},
        keys=("ems.design", "ems.supply_limited", "ems.supply_v", "ems.run_s", "ems.settle_band_um",
              "ems.pole_radius_rad_per_s"),
        rig="ems",
    ),
    Procedure(
        name="ems-mass-step", module="procedures.ems_mass_step",
        summary="EMS: mass 4.39 -> 6.43 kg; offset kept (non-integral) or removed (integral); again at 42 V",
        defaults={"rig": "ems"},
        keys=("ems.design", "ems.mass_kg", "ems.mass_after_kg", "ems.mass_step_s", "ems.supply_limited",
              "ems.run_s"),
        rig="ems",
    ),
    Procedure(
        name="ems-rail-bump", module="procedures.ems_rail_bump",
        summary="EMS: 0.5 mm rail bump between 0.20 s and 0.24 s",
        defaults={"rig": "ems"},
        keys=("ems.design", "ems.bump_mm", "ems.bump_start_s", "ems.bump_end_s", "ems.supply_limited", "ems.run_s"),
        rig="ems",
    ),
    Procedure(
        name="ems-compare", module="procedures.ems_compare",
        summary="EMS: all designs side by side (offsets, mass step, rail bump, 42 V) + region of attraction",
        defaults={"rig": "ems", "level": "mil"},
        keys=("ems.supply_v", "ems.pole_radius_rad_per_s", "ems.roa_min_mm", "ems.roa_max_mm", "ems.roa_step_mm",
              "ems.roa_run_s", "ems.run_s"),
        rig="ems",
    ),
    Procedure(
        name="ems-release", module="procedures.ems_release",
        summary="EMS: released at z0 + ems.release_offset_mm (design, supply), and that design's region of attraction",
        defaults={"rig": "ems", "level": "mil"},
        keys=("ems.release_offset_mm", "ems.design", "ems.supply_limited", "ems.supply_v",
              "ems.pole_radius_rad_per_s", "ems.roa_min_mm", "ems.roa_max_mm", "ems.roa_step_mm", "ems.roa_run_s"),
        rig="ems",
    ),
    Procedure(
        name="fault-sensor-loss", module="procedures.fault_sensor_loss",
        summary="loss test: 3 of the 8 gap sensors under the tray lost at 3 s -> controlled landing",
        keys=("controller.kind",),
    ),
    Procedure(
        name="fault-coil-trip", module="procedures.fault_coil_trip",
        summary="loss test: the left coil driver trips at 3 s -> the controller drops the tray onto its pads",
        keys=("controller.kind",),
    ),
    Procedure(
        name="fault-controller-crash", module="procedures.fault_controller_crash",
        summary="loss test: the controller process is killed at 3 s (sil) -> watchdog landing",
        keys=("controller.kind",),
    ),
    Procedure(
        name="fault-bus-silent", module="procedures.fault_bus_silent",
        summary="loss test: the nodes go silent for 100 ms at 3 s -> no samples, the controller drops the tray",
        defaults={"bus.step_timeout_s": 0.05},
        keys=("controller.kind", "bus.step_timeout_s"),
    ),
    Procedure(
        name="fault-injection", module="procedures.fault_injection",
        summary="any fault (fault.kind/channel/value) at fault.at_s into hover, travel or landing; safety invariants",
        defaults={"bus.step_timeout_s": 0.05},
        keys=("fault.kind", "fault.channel", "fault.value", "fault.state", "fault.at_s", "fault.hold_s",
              "fault.observe_s", "travel.distance_m", "travel.duration_s", "load.mass_kg", "load.x_m", "load.y_m",
              "controller.kind"),
    ),
)})


ENTRY_POINT_GROUP = "maglev_bench.procedures"
"""The entry-point group through which other packages add procedures."""


class UnknownProcedureError(KeyError):
    """The name is not a known procedure (the message lists the known ones)."""

    def __str__(self) -> str:
        return str(self.args[0])


class PluginProcedureError(UnknownProcedureError):
    """An entry point of :data:`ENTRY_POINT_GROUP` that does not give a usable procedure (the message names
    the entry point, what it gave and what was expected)."""


def _entry_points() -> dict[str, md.EntryPoint]:
    from bench.plugins import entry_points

    return entry_points(ENTRY_POINT_GROUP)


def _load_entry_point(ep: md.EntryPoint) -> Procedure:
    """The :class:`Procedure` an entry point names, checked: its name, its rig, its keys (configuration keys
    of :mod:`bench.config`), and a module that provides ``phases`` and ``duration_s``."""
    from bench.plugins import load_plugin, where

    obj, source = load_plugin(ep, ENTRY_POINT_GROUP, shipped=PROCEDURES, expected=Procedure,
                              what="a procedures.Procedure", error=PluginProcedureError)
    at = where(ep, ENTRY_POINT_GROUP)
    from bench.config_doc import leaf_of
    from bench.rigs import rig_problem

    wrong_rig = rig_problem(obj.rig)
    if wrong_rig is not None:
        raise PluginProcedureError(f"{at}: rig = {obj.rig!r}: {wrong_rig}")
    for key in (*obj.keys, *obj.defaults):
        try:
            leaf_of(key)
        except KeyError:
            raise PluginProcedureError(f"{at}: {key!r} is not a configuration key (see `maglev-bench list "
                                       "--all-keys`)") from None
    return Procedure(name=obj.name, module=obj.module, summary=obj.summary, keys=obj.keys,
                     defaults=dict(obj.defaults), rig=obj.rig, source=source)


def known_procedures() -> tuple[Mapping[str, Procedure], list[str]]:
    """(every procedure by name: the shipped ones, then those of the entry points, the problems of the
    entry points that do not give a usable procedure, one message each)."""
    found: dict[str, Procedure] = dict(PROCEDURES)
    problems: list[str] = []
    for name, ep in sorted(_entry_points().items()):
        try:
            found[name] = _load_entry_point(ep)
        except PluginProcedureError as exc:
            problems.append(str(exc))
    return MappingProxyType(found), problems


def procedure_names() -> list[str]:
    """The names of the shipped procedures, then those the entry points add."""
    return [*PROCEDURES, *sorted(n for n in _entry_points() if n not in PROCEDURES)]


def get_procedure(name: str) -> Procedure:
    """The procedure of that name: a shipped one, or one an entry point of :data:`ENTRY_POINT_GROUP` adds
    (UnknownProcedureError listing the known names; PluginProcedureError for a broken entry point)."""
    if name in PROCEDURES:
        return PROCEDURES[name]
    eps = _entry_points()
    if name in eps:
        return _load_entry_point(eps[name])
    import difflib

    known = procedure_names()
    close = difflib.get_close_matches(name, known, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise UnknownProcedureError(f"unknown procedure {name!r}: expected one of {', '.join(known)}{hint}") from None
