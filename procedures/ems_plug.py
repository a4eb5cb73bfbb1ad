"""The EMS rig as an OpenHTF plug: run one (design, scenario) at the configured level, keep every run for
the record (``trace.parquet``: every case, bench.ems_records; figures).

``mil`` steps the cores in-process; ``sil`` runs each scenario as a lockstep CAN session (emulator and
controller as processes over one embedded hub kept for the whole procedure, or threads over ``virtual``).
Both give bit-identical traces. The region-of-attraction sweep is physics, not a bus test: it always runs
at ``mil`` (:meth:`EmsBenchPlug.simulate_mil`).
"""

from __future__ import annotations

import abc
import errno
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bench.config import BenchConfig
from bench.ems_bench import simulate_mil
from bench.ems_can import EmsCanSession
from bench.ems_records import EMS_CONTROLLER_ROW, EmsCase, EmsTrace
from bench.params import hub_server
from bench.rendering import Saver
from controller.ems import DesignKind
from drivers.hub import CanHub
from plantsim.ems import EmsScenario
from procedures.rig_plug import ProgressFn, RigPlug


class EmsBenchPlug(RigPlug, abc.ABC):
    """What an EMS procedure may ask of the bench: runs of a design in a scenario (the level's :meth:`_simulate`)."""

    auto_placeholder = True
    out_dir: Path
    on_create: Callable[[Any], None] | None = None

    def __init__(self) -> None:
        super().__init__()
        self.runs: dict[str, tuple[str, str, EmsTrace]] = {}     # label -> (design, scenario tag, trace)
        self._cases: list[EmsCase] = []       # every kept run in the order it ran (a label run again too)
        self.sweeps: dict[tuple[str, str], tuple[list[float], list[bool]]] = {}
        self._events: list[tuple[float, str]] = []
        self._bench_s = 0.0
        if type(self).on_create is not None:
            type(self).on_create(self)  # type: ignore[misc]

    @property
    def events(self) -> list[tuple[float, str]]:
        return list(self._events)

    def mark(self, label: str) -> None:
        self._events.append((round(self._bench_s, 6), label))

    @abc.abstractmethod
    def _simulate(self, cfg: BenchConfig, design: DesignKind, scenario: EmsScenario, label: str) -> EmsTrace:
        """One run at this plug's level."""

    def simulate(self, design: DesignKind, scenario: EmsScenario, tag: str, *, cfg: BenchConfig | None = None
                 ) -> EmsTrace:
        """Run ``scenario`` with ``design`` at the configured level; kept under ``design/tag``."""
        label = f"{design}/{tag}"
        tr = self._simulate(cfg or self.config, design, scenario, label)
        self.runs[label] = (design, tag, tr)
        self._cases.append(EmsCase(label, design, tag, tr))
        self._bench_s += scenario.duration_s
        self._events.append((round(self._bench_s, 6), f"ran {label}"))
        if self.progress is not None:
            self.progress(self._bench_s, label)
        return tr

    def simulate_mil(self, design: DesignKind, scenario: EmsScenario, *, cfg: BenchConfig | None = None,
                     label: str = "") -> EmsTrace:
        """One run at ``mil`` whatever the level (the region-of-attraction sweep); not kept, but counted in
        the progress (``label`` names it there)."""
        tr = simulate_mil(cfg or self.config, design, scenario)
        self._bench_s += scenario.duration_s
        if self.progress is not None:
            self.progress(self._bench_s, label or design)
        return tr

    # --- what the runner writes -------------------------------------------------------------------------
    def cases(self) -> list[EmsCase]:
        """The run's cases for its trace.parquet, in the order they ran (at mil the kept runs' traces)."""
        return [EmsCase(c.label, c.design, c.tag, c.trace.view()) for c in self._cases]

    def save_timeline(self, out: Path, test: Any, save: Saver) -> None:
        """``events.json``, ``roa.json`` and at mil ``trace.parquet`` of every case (bench.ems_records); at sil
        the sessions' journals are the record until :meth:`finish_records` folds them in."""
        from bench.records import atomic_write_json
        from bench.trace_file import TRACE_FILE

        sweeps = {f"{d}/{s}": {"offsets_mm": o, "captured": c} for (d, s), (o, c) in self.sweeps.items()}
        save(out / "events.json", lambda: atomic_write_json(
            out / "events.json", [{"t_s": t, "event": e} for t, e in self._events], reserve=True))
        save(out / "roa.json", lambda: atomic_write_json(out / "roa.json", sweeps, reserve=True))
        test.attach("events.json", json.dumps(self._events), "application/json")
        if self.config.level == "mil":
            save(out / TRACE_FILE, lambda: self._write_trace(out, remove=False))

    def _write_trace(self, out: Path, *, remove: bool) -> None:
        """``trace.parquet`` of :meth:`cases` (at sil each session journal it reproduces removed, with
        ``remove``); any failure an OSError for the runner's ``save`` (the journals stay)."""
        from bench.ems_records import finalize_ems_records
        from bench.trace_file import trace_meta

        try:
            finalize_ems_records(out, self.cases(), meta=trace_meta(self.config), remove=remove)
        except (ValueError, TypeError, AssertionError) as exc:      # (pyarrow's ArrowInvalid is a ValueError)
            raise OSError(errno.EIO, f"{type(exc).__name__}: {exc}; the journals stay") from exc

    def write_figures(self, fig_dir: Path, title: str) -> list[Path]:
        from bench.ems_figures import write_ems_figures

        by_tag: dict[str, dict[str, EmsTrace]] = {}
        for design, tag, tr in self.runs.values():
            by_tag.setdefault(tag, {})[design] = tr
        return write_ems_figures(fig_dir, self.config, by_tag, self.sweeps, title=title)

    def hold_limits_mm(self, supplies: list[str]) -> dict[str, float]:
        from bench.ems_figures import hold_limits_mm

        return hold_limits_mm(self.config, supplies)


class MilEmsPlug(EmsBenchPlug):
    def _simulate(self, cfg: BenchConfig, design: DesignKind, scenario: EmsScenario, label: str) -> EmsTrace:
        return simulate_mil(cfg, design, scenario)


class SilEmsPlug(EmsBenchPlug):
    """Each run is a lockstep CAN session in ``DIR/sessions/<n>-<design>-<tag>/``. The hub: hosted by each
    session's emulator (``bus.hub_server = auto | hosted``: it costs no process), else one hub process for
    all (``fast``, ``can-remote``)."""

    def __init__(self) -> None:
        self._hub: CanHub | None = None
        if (self.config.bus.interface == "remote" and not self.config.bus.channel
                and hub_server(self.config) != "hosted"):
            self._hub = CanHub(log_path=self.out_dir / "hub.log", server=hub_server(self.config)).start()
        self._controller_rows: list[np.ndarray] = []     # every session's EMS_CONTROLLER_ROW rows
        self._write_errors: list[str] = []               # every session's, named by its directory
        self._sessions: list[tuple[str, str, str, Path, bool]] = []   # (label, design, tag, directory, finished)
        super().__init__()

    @property
    def write_errors(self) -> list[str]:
        return list(self._write_errors)

    def _simulate(self, cfg: BenchConfig, design: DesignKind, scenario: EmsScenario, label: str) -> EmsTrace:
        d = self.out_dir / "sessions" / f"{len(self._sessions):02d}-{label.replace('/', '-')}"
        self._sessions.append((label, design, label.partition("/")[2], d, False))
        session = EmsCanSession(cfg, design, scenario, d, hub=self._hub, label=label)
        try:
            with session:
                trace = session.run()
        finally:
            self._write_errors += [f"sessions/{d.name}: {e}" for e in session.write_errors]
        self._sessions[-1] = (*self._sessions[-1][:4], True)
        self._controller_rows.append(session.controller_rows)
        return trace

    def cases(self) -> list[EmsCase]:
        """Every session's case from its journals, in the order they ran; one that did not finish (its
        phase failed) too, marked so, as far as it got."""
        from bench.ems_records import session_case

        return [session_case(self.out_dir, d, label=label, design=design, tag=tag, complete=done)
                for label, design, tag, d, done in self._sessions if d.is_dir()]

    def finish_records(self, out: Path, save: Saver, *, remove_journals: bool) -> None:
        """The sessions have stopped: their journals into ``trace.parquet``, each removed once the file read
        back reproduces it byte for byte (``remove_journals``: no write failed so far, a session's neither)."""
        from bench.trace_file import TRACE_FILE

        remove = remove_journals and not self._write_errors
        save(out / TRACE_FILE, lambda: self._write_trace(out, remove=remove))

    def loop_stats(self) -> dict[str, float]:
        """The controller loop's period and latency over every session of the run (each session's first
        period has no period: NaN, left out of the percentiles)."""
        from procedures.analysis import loop_statistics

        rows = np.concatenate(self._controller_rows) if self._controller_rows else np.zeros(0, EMS_CONTROLLER_ROW)
        return loop_statistics(rows["period_s"], rows["latency_s"], rows["missing"])

    def tearDown(self) -> None:
        if self._hub is not None:
            self._hub.stop()
            self._hub = None


def make_ems_plug(cfg: BenchConfig, *, out_dir: Path, progress: ProgressFn | None = None,
                  on_create: Callable[[Any], None] | None = None, capacity_s: float = 0.0) -> type[EmsBenchPlug]:
    """The EMS rig's plug class at the configured level (its ``plug`` hook, bench.rigs; ``capacity_s`` is
    unused: each run keeps its own trace)."""
    common = {"config": cfg, "out_dir": out_dir, "progress": staticmethod(progress) if progress else None,
              "on_create": staticmethod(on_create) if on_create else None}
    if cfg.level == "mil":
        return type("MilEmsPlug", (MilEmsPlug,), common)
    if cfg.level == "sil":
        return type("SilEmsPlug", (SilEmsPlug,), common)
    raise ValueError(f"the EMS rig runs at levels 'mil' and 'sil', not {cfg.level!r}")
