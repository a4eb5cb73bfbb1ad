"""The toy rig's bench: one mass m on a spring k with damping c, a PD force with the spring fed forward,
u = -kp (x - x_ref) - kd v + k x_ref, integrated (semi-implicit Euler) at control.rate_hz, in process
(level ``mil`` only). SI units."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bench.config import BenchConfig
from bench.records import atomic_write, atomic_write_json
from bench.rendering import Saver
from procedures.rig_plug import ProgressFn, RigPlug

MASS_KG, SPRING_N_M, DAMPING_N_S_M = 1.0, 100.0, 0.5
KP_N_M, KD_N_S_M = 300.0, 40.0


class ToyPlug(RigPlug):
    """The mass on a spring: ``step(x_ref_m, duration_s)`` runs it; ``t``, ``x`` the trace [s, m]."""

    auto_placeholder = True         # (the phases name ToyPlug; OpenHTF substitutes the run's class)
    on_create: Callable[[Any], None] | None = None

    def __init__(self) -> None:
        super().__init__()
        self.t: list[float] = [0.0]
        self.x: list[float] = [0.0]
        self._v = 0.0
        self._events: list[tuple[float, str]] = []
        if type(self).on_create is not None:
            type(self).on_create(self)  # type: ignore[misc]

    @property
    def events(self) -> list[tuple[float, str]]:
        return list(self._events)

    def mark(self, label: str) -> None:
        self._events.append((round(self.t[-1], 6), label))

    def step(self, x_ref_m: float, duration_s: float) -> None:
        """Hold the set point ``x_ref_m`` [m] for ``duration_s`` [s] of bench time."""
        dt = 1.0 / self.config.control.rate_hz
        x, v, t = self.x[-1], self._v, self.t[-1]
        for _ in range(round(duration_s / dt)):
            u = -KP_N_M * (x - x_ref_m) - KD_N_S_M * v + SPRING_N_M * x_ref_m    # (the spring fed forward)
            v += dt * (u - SPRING_N_M * x - DAMPING_N_S_M * v) / MASS_KG
            x += dt * v
            t += dt
            self.t.append(t)
            self.x.append(x)
        self._v = v
        if self.progress is not None:
            self.progress(t, "running")

    # --- what the runner writes -------------------------------------------------------------------------
    def save_timeline(self, out: Path, test: Any, save: Saver) -> None:
        save(out / "trace.npz", lambda: self._write(out, test))

    def _write(self, out: Path, test: Any) -> None:
        atomic_write_json(out / "events.json", [{"t_s": t, "event": e} for t, e in self._events], reserve=True)
        atomic_write(out / "trace.npz", lambda f: np.savez_compressed(f, t=np.array(self.t), x=np.array(self.x)))
        test.attach("events.json", json.dumps(self._events), "application/json")

    def write_figures(self, fig_dir: Path, title: str) -> list[Path]:
        return []


def make_plug(cfg: BenchConfig, *, capacity_s: float, out_dir: Path, progress: ProgressFn | None = None,
              on_create: Callable[[Any], None] | None = None) -> type[ToyPlug]:
    if cfg.level != "mil":
        raise ValueError(f"the toy rig runs at level 'mil', not {cfg.level!r}")
    return type("MilToyPlug", (ToyPlug,), {"config": cfg, "progress": staticmethod(progress) if progress else None,
                                           "on_create": staticmethod(on_create) if on_create else None})
