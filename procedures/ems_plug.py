"""The EMS rig as an OpenHTF plug: run one (design, scenario) at the configured level, keep every run for
the record (``trace.npz``, figures).

``mil`` steps the cores in-process; ``sil`` runs each scenario as a lockstep CAN session (emulator and
controller as processes over one embedded hub kept for the whole procedure, or threads over ``virtual``).
Both give bit-identical traces. The region-of-attraction sweep is physics, not a bus test: it always runs
at ``mil`` (:meth:`EmsBenchPlug.simulate_mil`).
"""

from __future__ import annotations

import abc
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bench.config import BenchConfig
from bench.ems_bench import EmsTrace, simulate_mil
from bench.ems_can import EMS_CONTROLLER_ROW, EmsCanSession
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
    def save_timeline(self, out: Path, test: Any, save: Saver) -> None:
        save(out / "trace.npz", lambda: self._write_timeline(out, test))

    def _write_timeline(self, out: Path, test: Any) -> None:
        arrays: dict[str, Any] = {}
        for label, (_, _, tr) in self.runs.items():
            for name, arr in tr.arrays().items():
                arrays[f"{label.replace('/', '__')}__{name}"] = arr
        from bench.records import atomic_write, atomic_write_json

        sweeps = {f"{d}/{s}": {"offsets_mm": o, "captured": c} for (d, s), (o, c) in self.sweeps.items()}
        atomic_write_json(out / "events.json", [{"t_s": t, "event": e} for t, e in self._events], reserve=True)
        atomic_write_json(out / "roa.json", sweeps, reserve=True)
        atomic_write(out / "trace.npz", lambda f: np.savez_compressed(f, **arrays))
        test.attach("events.json", json.dumps(self._events), "application/json")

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
        super().__init__()

    @property
    def write_errors(self) -> list[str]:
        return list(self._write_errors)

    def _simulate(self, cfg: BenchConfig, design: DesignKind, scenario: EmsScenario, label: str) -> EmsTrace:
        d = self.out_dir / "sessions" / f"{len(self.runs):02d}-{label.replace('/', '-')}"
        session = EmsCanSession(cfg, design, scenario, d, hub=self._hub)
        try:
            with session:
                trace = session.run()
        finally:
            self._write_errors += [f"sessions/{d.name}: {e}" for e in session.write_errors]
        self._controller_rows.append(session.controller_rows)
        return trace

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
