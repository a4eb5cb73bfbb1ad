"""Paper-style PNG figures of the EMS rig's runs (Seo Fig. 4.1-4.4) and the region-of-attraction sweep.

Bare matplotlib ``Figure`` objects on their own Agg canvas (no pyplot global state):

* ``<scenario>.png``: gap z [mm] (top) and commanded/applied voltage [V] (bottom) against time, one line
  per design, for each scenario run (initial offsets, mass step, rail bump; ``_42v`` with the 42 V supply);
* ``region_of_attraction.png``: for each design (rows) and supply (columns), which initial offsets were
  captured (filled) and which were not (open).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from bench.ems_bench import EmsTrace


def _save(fig: Figure, path: Path | IO[bytes]) -> None:
    FigureCanvasAgg(fig)
    fig.savefig(path if not isinstance(path, Path) else str(path), dpi=100, format="png")


def write_scenario_figure(path: Path, title: str, runs: Mapping[str, EmsTrace], z0_m: float) -> None:
    fig = Figure(figsize=(8, 6))
    ax_z, ax_v = fig.subplots(2, 1, sharex=True)
    for design, tr in runs.items():
        (line,) = ax_z.plot(tr.t, tr.gap * 1e3, label=design, lw=1.2)
        ax_v.plot(tr.t, tr.voltage, color=line.get_color(), lw=1.2, label=f"{design} applied")
        ax_v.plot(tr.t, tr.voltage_cmd, color=line.get_color(), lw=0.6, ls="--")
    ax_z.axhline(z0_m * 1e3, color="k", lw=0.5, ls=":")
    ax_z.set_ylabel("gap z [mm]")
    ax_z.legend(fontsize=8, ncol=3)
    ax_z.set_title(title)
    ax_v.set_ylabel("voltage [V] (dashed: command)")
    ax_v.set_xlabel("t [s]")
    for ax in (ax_z, ax_v):
        ax.grid(True, lw=0.3)
    fig.tight_layout()
    _save(fig, path)


def write_roa_figure(path: Path | IO[bytes], sweeps: Mapping[tuple[str, str], tuple[Sequence[float], Sequence[bool]]],
                     designs: Sequence[str], supplies: Sequence[str]) -> None:
    fig = Figure(figsize=(4 + 3 * len(supplies), 1 + 0.6 * len(designs)))
    axes = fig.subplots(1, len(supplies), squeeze=False)[0]
    for ax, supply in zip(axes, supplies, strict=True):
        for row, design in enumerate(designs):
            if (design, supply) not in sweeps:
                continue
            offsets, ok = sweeps[(design, supply)]
            off = np.asarray(offsets)
            good = np.asarray(ok, dtype=bool)
            ax.scatter(off[good], np.full(good.sum(), row), marker="o", color="tab:green", s=18)
            ax.scatter(off[~good], np.full((~good).sum(), row), marker="x", color="tab:red", s=18)
        ax.set_yticks(range(len(designs)), list(designs))
        ax.set_xlabel("initial offset z(0) - z0 [mm]")
        ax.set_title(f"region of attraction, supply {supply}")
        ax.grid(True, lw=0.3)
    fig.tight_layout()
    _save(fig, path)
