"""The rigs the bench drives, looked up by name: what differs between the tray (Ahn) and the EMS magnet (Seo),
and what a third rig from another package declares (docs/architecture.md, "Adding a rig").

A :class:`Rig` is a frozen description: plain data (its name, levels, which of the tray's bench phases its
runs get) and *hooks* named as ``"package.module:function"`` strings, imported only when a run, a report or
a comparison calls them, so ``maglev-bench list`` and ``config --dump`` import none of OpenHTF, SciPy,
matplotlib or python-can (python-can's interfaces by name). A description rather than a Protocol class: a
rig is one value the registry holds and the CLI lists, its hooks live in the layers that may import what
they need (the plug in ``procedures``, the captions in the bench runtime, the comparison's overlays beside
``bench.compare``), and each is called only by the layer that needs it.

Other packages add rigs through the entry-point group :data:`ENTRY_POINT_GROUP` (``maglev_bench.rigs``):
each entry point names a :class:`Rig` object (``name = "package.module:OBJECT"``, the entry point's name
equal to the rig's), in a module light enough to import for ``maglev-bench list``.
"""

from __future__ import annotations

import difflib
import importlib
import importlib.metadata as md
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from bench.plugins import entry_points, load_plugin, where

LEVELS = ("mil", "sil", "hil")
"""Every level the bench knows (``bench.config.Level``)."""


@dataclass(frozen=True)
class Rig:
    """A rig: what the bench's code asks of it, by name. Hooks are ``"package.module:function"`` strings."""

    name: str
    summary: str
    title: str = ""
    """How messages name it ("the EMS rig"); default: its name."""
    levels: tuple[str, ...] = ("mil",)
    """The levels it runs at (a run at another is refused before anything is written)."""
    plug: str = ""
    """``make_plug(cfg, *, capacity_s, out_dir, progress, on_create) -> type[procedures.rig_plug.RigPlug]``:
    the concrete OpenHTF plug class of a run (``capacity_s``: bench time the run takes + 1 s [s]). What the
    run leaves in its directory is the plug's (``save_timeline``, ``finish_records``, ``render_jobs``: see
    :mod:`procedures.rig_plug`); the runner asks it of every rig's plug alike."""
    clocks: tuple[str, ...] = ("lockstep", "realtime")
    """The ``bus.clock`` values its CAN levels run with (another is refused before anything is written)."""
    stability_phase: bool = False
    """Runs start with the tray's model-based stability check (``procedures.common.make_stability_phase``),
    after the lift refusal of ``bench.params.lift_refusal``."""
    safe_end: bool = False
    """Runs end with the tray's ``safe_end`` tear-down (a levitated tray lands; measurement ``teardown``)."""
    loop_timing: bool = False
    """Runs at the CAN levels end with the tray's loop-timing phase (``make_loop_timing_phase``)."""
    keep_bytes: str | None = None
    """``(cfg) -> int``: the free space [bytes] a run at a CAN level keeps besides its own estimate (the
    supervisor's low water); None: 0."""
    run_bytes: str | None = None
    """``(*, level, rate_hz, duration_s, figures, telemetry_record) -> bench.records.SpaceEstimate``: what a
    run writes; None: ``bench.records.plain_run_bytes`` with :attr:`trace_bytes_per_period`."""
    trace_bytes_per_period: int = 200
    """The trace's bytes per control period for the plain estimate (no :attr:`run_bytes`)."""
    trace_columns: str | None = None
    """``(run_dir: Path) -> list[(name, unit, meaning, values)]``: the run's trace as ``maglev-bench export``'s
    columns (names with units), from its trace.parquet or an older run's trace.npz (None: no export)."""
    controller_key: str | None = None
    """The configuration key naming the controller under test, shown in the report's subtitle (None: none)."""
    captions: str | None = None
    """``(bench_config: Mapping) -> dict[str, str]``: the run report's figure captions by PNG stem."""
    compare_figures: str | None = None
    """``(runs: Sequence[bench.compare.RunInfo], out: Path) -> list[Path]``: the overlays ``maglev-bench
    compare`` draws for runs of this rig (None: none)."""
    external_dut: bool = False
    """An external controller (``dut.kind = 'external'``, docs/dut.md) may take part."""
    telemetry: str = "bench.recorder:tray_layout"
    """``() -> bench.recorder.RecorderLayout``: what the recorder process makes of the rig's telemetry topics
    at the CAN levels (their entity paths, series names with units, the blueprint); default: the tray's."""
    dbc: str = ""
    """The CAN database its nodes speak (a path in the repository or the rig's package), for the listing."""
    source: Mapping[str, Any] = field(default_factory=lambda: {"plugin": False})
    """Where the rig comes from: ``{"plugin": False}`` for the shipped ones; for an entry point its
    ``entry_point`` (``group:name = value``), ``distribution`` and ``version``."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "source", MappingProxyType(dict(self.source)))
        object.__setattr__(self, "levels", tuple(self.levels))
        object.__setattr__(self, "clocks", tuple(self.clocks))

    @property
    def label(self) -> str:
        """How messages name it: its title, else its name."""
        return self.title or self.name

    def make_plug(self, cfg: Any, *, capacity_s: float, out_dir: Any, progress: Any = None,
                  on_create: Callable[[Any], None] | None = None) -> Any:
        """The run's plug class (:attr:`plug`)."""
        if not self.plug:
            raise RigError(f"rig {self.name!r} names no plug (Rig.plug = 'package.module:make_plug')")
        make = hook(self.plug)
        return make(cfg, capacity_s=capacity_s, out_dir=out_dir, progress=progress, on_create=on_create)

    def level_problem(self, level: str) -> str | None:
        """Why the rig cannot run at ``level`` (None: it can)."""
        if level in self.levels:
            return None
        names = [repr(v) for v in self.levels]
        listed = names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]
        return f"the {self.label} rig runs at level{'s' if len(names) > 1 else ''} {listed}, not {level!r}"

    def clock_problem(self, level: str, clock: str) -> str | None:
        """Why the rig cannot run at ``level`` with ``bus.clock = clock`` (None: it can; mil has no clock)."""
        if level == "mil" or clock in self.clocks:
            return None
        return (f"bus.clock = {clock!r}: the {self.label} rig's CAN levels run with bus.clock = "
                + " or ".join(repr(c) for c in self.clocks))


class RigError(KeyError):
    """An unknown rig (the message lists the known ones), a broken entry point, or a hook that cannot be loaded."""

    def __str__(self) -> str:
        return str(self.args[0])


def hook(target: str) -> Callable[..., Any]:
    """The function ``"package.module:function"`` names (imported now; RigError when it cannot be)."""
    module, _, attr = target.partition(":")
    try:
        fn = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError, ValueError) as exc:
        raise RigError(f"rig hook {target!r}: cannot load it ({type(exc).__name__}: {exc})") from None
    if not callable(fn):
        raise RigError(f"rig hook {target!r}: {fn!r:.60} is not callable")
    return fn


RIGS: Mapping[str, Rig] = MappingProxyType({r.name: r for r in (
    Rig(
        name="tray", title="tray", levels=LEVELS, dbc="drivers/tray.dbc",
        summary=("Ahn's over-actuated tray: 60 kg, 1 m x 1 m, over 20 fixed magnets in two rows of 10 (8 under it "
                 "at a time), a gap sensor at each magnet, a position encoder (procedures levitation, travel, ...)"),
        plug="procedures.plug:make_tray_plug", stability_phase=True, safe_end=True, loop_timing=True,
        keep_bytes="bench.orchestrator:low_water_bytes", run_bytes="bench.records:tray_run_bytes",
        controller_key="controller.kind", compare_figures="bench.compare:tray_figures", external_dut=True,
        trace_columns="bench.export:tray_columns",
    ),
    Rig(
        name="ems", title="EMS", levels=("mil", "sil"), dbc="drivers/ems.dbc",
        summary="Seo's single EMS magnet under a rail (the ems-* procedures select it themselves)",
        plug="procedures.ems_plug:make_ems_plug", run_bytes="bench.ems_records:ems_run_bytes", loop_timing=True,
        captions="bench.ems_figures:report_captions", compare_figures="bench.compare:ems_figures",
        telemetry="bench.recorder:ems_layout", trace_columns="bench.ems_records:export_columns",
    ),
)})
"""The shipped rigs by name."""

ENTRY_POINT_GROUP = "maglev_bench.rigs"
"""The entry-point group through which other packages add rigs."""


def _entry_points() -> dict[str, md.EntryPoint]:
    return entry_points(ENTRY_POINT_GROUP)


def _load_entry_point(ep: md.EntryPoint) -> Rig:
    """The :class:`Rig` an entry point names, checked: its name, its levels, that it names a plug."""
    obj, source = load_plugin(ep, ENTRY_POINT_GROUP, shipped=RIGS, expected=Rig, what="a bench.rigs.Rig",
                              error=RigError)
    at = where(ep, ENTRY_POINT_GROUP)
    bad = [level for level in obj.levels if level not in LEVELS]
    if not obj.levels or bad:
        raise RigError(f"{at}: levels = {obj.levels!r}; expected some of {', '.join(map(repr, LEVELS))}")
    if ":" not in obj.plug:
        raise RigError(f"{at}: plug = {obj.plug!r}; expected 'package.module:make_plug'")
    from dataclasses import replace

    return replace(obj, source=source)


def rig_names() -> list[str]:
    """The names of the shipped rigs, then those the entry points add."""
    return [*RIGS, *sorted(n for n in _entry_points() if n not in RIGS)]


def known_rigs() -> tuple[Mapping[str, Rig], list[str]]:
    """(every rig by name: the shipped ones, then those of the entry points; the problems of the entry points
    that do not give a usable rig, one message each)."""
    found: dict[str, Rig] = dict(RIGS)
    problems: list[str] = []
    for name, ep in sorted(_entry_points().items()):
        try:
            found[name] = _load_entry_point(ep)
        except RigError as exc:
            problems.append(str(exc))
    return MappingProxyType(found), problems


def get_rig(name: str) -> Rig:
    """The rig of that name: a shipped one, or one an entry point of :data:`ENTRY_POINT_GROUP` adds
    (RigError listing the known names, with a did-you-mean; RigError for a broken entry point)."""
    if name in RIGS:
        return RIGS[name]
    eps = _entry_points()
    if name in eps:
        return _load_entry_point(eps[name])
    raise RigError(unknown_rig_message(name))


def unknown_rig_message(name: str) -> str:
    """``unknown rig 'x': expected one of 'tray', 'ems'[, ...]; did you mean ...?``"""
    known = rig_names()
    close = difflib.get_close_matches(name, known, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return f"unknown rig {name!r}: expected one of {', '.join(map(repr, known))}{hint}"


def rig_problem(name: str) -> str | None:
    """What is wrong with ``rig = name`` (None: a known rig; the configuration's check)."""
    try:
        get_rig(name)
    except RigError as exc:
        return str(exc)
    return None
