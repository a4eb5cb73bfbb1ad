"""Paper-style PNG figures of the EMS rig's runs (Seo Fig. 4.1-4.4) and the region-of-attraction sweep.

Bare matplotlib ``Figure`` objects on their own Agg canvas (no pyplot global state), laid out like the
tray's figures (:mod:`bench.figures`: an event strip on top, the layout frozen before the labels go in,
legends outside the data):

* ``<scenario>.png``: gap z [mm] (top) and the applied voltage [V] (bottom) against time, one line per
  design (the event strip only for the scenarios that have moments of their own: the mass step, the
  bump): colour and line style per design (``fl`` and ``fl-i`` solid and wide, ``linear`` and
  ``linear-i`` dashed on top of them, ``pid`` dash-dotted), so designs that coincide stay distinguishable;
  z0 and, when the magnet gets near them, the stops are labelled lines; a supply limit is drawn as
  labelled lines at +-V_s, and commands beyond the axis are named in a note;
* ``region_of_attraction.png``: for each supply (columns) and design (rows), which initial offsets were
  captured (filled circles, on a bar over the contiguous captured interval) and which were not (crosses);
  with a limited supply the largest offset it can hold at all is a labelled line.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from bench.config import BenchConfig
from bench.ems_bench import EmsTrace, ems_plant_params, with_supply
from bench.figures import DPI, EventStrip, decimate, freeze_layout, new_figure, new_time_figure, robust_limits

__all__ = ["DESIGN_STYLES", "Stops", "build_ems_figures", "build_roa_figure", "build_scenario_figure",
           "hold_limits_mm", "load_ems_run", "report_captions", "scenario_title", "write_ems_figures",
           "write_roa_figure", "write_scenario_figure"]

Sweeps = Mapping[tuple[str, str], tuple[Sequence[float], Sequence[bool]]]

DESIGN_STYLES: Mapping[str, dict[str, Any]] = {
    "fl": {"color": "C0", "linewidth": 2.6, "linestyle": "-", "zorder": 2},
    "linear": {"color": "C1", "linewidth": 1.3, "linestyle": (0, (5, 2.5)), "zorder": 3},
    "fl-i": {"color": "C2", "linewidth": 2.6, "linestyle": "-", "zorder": 2},
    "linear-i": {"color": "C3", "linewidth": 1.3, "linestyle": (0, (5, 2.5)), "zorder": 3},
    "pid": {"color": "C4", "linewidth": 1.4, "linestyle": (0, (6, 2, 1.5, 2)), "zorder": 3},
}
DESIGN_NAMES: Mapping[str, str] = {
    "fl": "fl: exact feedback linearisation",
    "linear": "linear: the same law linearised at z0",
    "fl-i": "fl-i: fl with integral action",
    "linear-i": "linear-i: linear with integral action",
    "pid": "pid: gap-only PID",
}
_FALLBACK = {"color": "0.3", "linewidth": 1.2, "linestyle": "-"}
_NOTE: dict[str, Any] = {"fontsize": 7.5, "color": "0.3"}


@dataclass(frozen=True)
class Stops:
    """Where the magnet's gap is bounded [m]: its set-point z0, the rail contact and the lower stop."""

    z0_m: float
    contact_m: float
    rest_m: float


def scenario_title(tag: str, *, z0_m: float, mass_kg: float, mass_after_kg: float, bump_mm: float) -> str:
    """A reader's title for a scenario tag: ``p0p2mm`` -> "released at z0 + 0.2 mm (29.23 mm)",
    ``m6mm_42v`` -> "released at z0 − 6 mm (23.03 mm), 42 V supply", ``mass`` -> "mass step 4.39 -> 6.43
    kg", ``bump`` -> "0.5 mm rail bump"; an unknown tag is returned as it is."""
    base, _, supply = tag.partition("_")
    m = re.fullmatch(r"(\d+)v", supply)
    suffix = f", {m.group(1)} V supply" if m else (f" ({supply})" if supply else "")
    off = re.fullmatch(r"([pm])(\d+(?:p\d+)?)mm", base)
    if off:
        mm = float(off.group(2).replace("p", "."))
        sign = 1.0 if off.group(1) == "p" else -1.0
        return (f"released at z0 {'+' if sign > 0 else '−'} {mm:g} mm "
                f"({z0_m * 1e3 + sign * mm:.2f} mm){suffix}")
    if base == "mass":
        return f"mass step {mass_kg:g} → {mass_after_kg:g} kg{suffix}"
    if base == "bump":
        return f"{bump_mm:g} mm rail bump{suffix}"
    return tag


def write_scenario_figure(path: Path, title: str, runs: Mapping[str, EmsTrace], stops: Stops, *,
                          supply_v: float | None = None, events: Sequence[tuple[float, str]] = ()) -> Path:
    """Write :func:`build_scenario_figure` to ``path`` (PNG) and return it."""
    fig = build_scenario_figure(title, runs, stops, supply_v=supply_v, events=events)
    fig.savefig(path, dpi=DPI)
    return path


def build_scenario_figure(title: str, runs: Mapping[str, EmsTrace], stops: Stops, *,
                          supply_v: float | None = None, events: Sequence[tuple[float, str]] = ()) -> Figure:
    """Gap and applied voltage of every design's run of one scenario (see the module docstring)."""
    fig, strip, (ax_z, ax_v) = new_time_figure(2, height_ratios=[1.3, 1.0], title=title, strip=bool(events))
    t_lo = min((float(tr.t[0]) for tr in runs.values() if tr.length), default=0.0)
    t_hi = max((float(tr.t[-1]) for tr in runs.values() if tr.length), default=1.0)
    window = (t_lo, t_hi if t_hi > t_lo else t_lo + 1.0)
    order = sorted(runs, key=lambda d: DESIGN_STYLES.get(d, _FALLBACK).get("zorder", 3))
    gaps, volts, cmd_out = [], [], []
    for design in order:
        tr = runs[design]
        style = {k: v for k, v in DESIGN_STYLES.get(design, _FALLBACK).items()}
        gap = np.where(np.isfinite(tr.gap), tr.gap, np.nan) * 1e3
        ax_z.plot(*decimate(tr.t, gap, span=window), **style)
        ax_v.plot(*decimate(tr.t, tr.voltage, span=window), **style)
        gaps.append(gap)
        volts.append(tr.voltage)
        cmd_out.append(tr.voltage_cmd)
    z_lim = robust_limits(gaps, floor=0.2)
    near = z_lim if z_lim is not None else (stops.z0_m * 1e3 - 1, stops.z0_m * 1e3 + 1)
    _level(ax_z, stops.z0_m * 1e3, f"z0 = {stops.z0_m * 1e3:.2f} mm", "k", below=False)
    if near[1] >= stops.rest_m * 1e3 - 0.5:
        _level(ax_z, stops.rest_m * 1e3, f"lower stop ({stops.rest_m * 1e3:.0f} mm)", "0.35", below=True)
        near = (near[0], max(near[1], stops.rest_m * 1e3 + 0.06 * (near[1] - near[0])))
    if near[0] <= stops.contact_m * 1e3 + 0.5:
        _level(ax_z, stops.contact_m * 1e3, f"rail contact ({stops.contact_m * 1e3:.0f} mm)", "0.35", below=False)
        near = (min(near[0], stops.contact_m * 1e3 - 0.06 * (near[1] - near[0])), near[1])
    ax_z.set_ylim(*near)
    ax_z.set_ylabel("gap z [mm]")
    v_lim = robust_limits(volts, floor=2.0)
    if supply_v is not None:
        for v in (supply_v, -supply_v):
            _level(ax_v, v, f"supply {'+' if v > 0 else '−'}{supply_v:g} V", "0.35", below=v > 0)
        v_lim = (min(v_lim[0] if v_lim else 0.0, -1.08 * supply_v), max(v_lim[1] if v_lim else 0.0, 1.08 * supply_v))
    if v_lim is not None:
        ax_v.set_ylim(*v_lim)
        cmd = np.concatenate([c[np.isfinite(c)] for c in cmd_out]) if cmd_out else np.empty(0)
        beyond = ([f"down to {cmd.min():.0f} V"] if cmd.size and cmd.min() < v_lim[0] else []) + \
                 ([f"up to {cmd.max():+.0f} V"] if cmd.size and cmd.max() > v_lim[1] else [])
        if beyond:
            ax_v.set_title(f"commanded beyond the axis (the supply clips them): {' and '.join(beyond)}",
                           loc="right", **_NOTE)
    ax_v.set_ylabel("applied voltage [V]")
    handles = [Line2D([], [], label=DESIGN_NAMES.get(d, d),
                      **{k: v for k, v in DESIGN_STYLES.get(d, _FALLBACK).items() if k != "zorder"})
               for d in runs]
    fig.legend(handles=handles, loc="outside lower center", ncol=3, fontsize=7.5, frameon=False, handlelength=3.0)
    ax_z.set_xlim(*window)
    for ax in (ax_z, ax_v):
        ax.grid(True, linewidth=0.4, alpha=0.6)
    ax_v.set_xlabel("time [s]")
    if strip is not None:
        strip.set_xlim(*window)
        EventStrip(fig, strip, [ax_z, ax_v]).draw(events, window)
    else:
        freeze_layout(fig)
    return fig


def _level(ax: Any, y: float, label: str, color: str, *, below: bool) -> None:
    """A labelled horizontal line: the label at the right end, above or below the line."""
    ax.axhline(y, color=color, linewidth=0.8, linestyle=":", zorder=1)
    ax.annotate(label, xy=(1.0, y), xycoords=("axes fraction", "data"), xytext=(-4, -3 if below else 3),
                textcoords="offset points", ha="right", va="top" if below else "bottom", fontsize=7.5,
                color=color, annotation_clip=False)


def write_roa_figure(path: Path | IO[bytes], sweeps: Mapping[tuple[str, str], tuple[Sequence[float], Sequence[bool]]],
                     designs: Sequence[str], supplies: Sequence[str], *,
                     hold_limit_mm: Mapping[str, float] | None = None, title: str = "region of attraction") -> None:
    """Write :func:`build_roa_figure` as a PNG to ``path`` (a file path or a binary stream)."""
    fig = build_roa_figure(sweeps, designs, supplies, hold_limit_mm=hold_limit_mm, title=title)
    fig.savefig(path if not isinstance(path, Path) else str(path), dpi=DPI, format="png")


def build_roa_figure(sweeps: Mapping[tuple[str, str], tuple[Sequence[float], Sequence[bool]]],
                     designs: Sequence[str], supplies: Sequence[str], *,
                     hold_limit_mm: Mapping[str, float] | None = None,
                     title: str = "region of attraction") -> Figure:
    """Captured (filled) and lost (crosses) initial offsets per design and supply; see the module doc."""
    fig = new_figure((3.2 + 3.4 * len(supplies), 1.9 + 0.42 * len(designs)))
    axes = fig.subplots(1, len(supplies), squeeze=False, sharey=True, sharex=True)[0]
    limits = dict(hold_limit_mm or {})
    all_offsets = [float(o) for offsets, _ in sweeps.values() for o in offsets]
    for ax, supply in zip(axes, supplies, strict=True):
        for row, design in enumerate(designs):
            if (design, supply) not in sweeps:
                continue
            offsets, ok = sweeps[(design, supply)]
            off = np.asarray(offsets, dtype=float)
            good = np.asarray(ok, dtype=bool)
            lo, hi = _captured_interval(off, good)
            if lo is not None and hi is not None:
                ax.barh(row, hi - lo, left=lo, height=0.5, color="tab:green", alpha=0.18, edgecolor="none")
            ax.scatter(off[good], np.full(good.sum(), row), marker="o", color="tab:green", s=16, zorder=3)
            ax.scatter(off[~good], np.full((~good).sum(), row), marker="x", color="tab:red", s=18, zorder=3)
        limit = limits.get(supply)
        if limit is not None and np.isfinite(limit):
            ax.axvline(limit, color="0.3", linewidth=0.9, linestyle=(0, (4, 2)), zorder=1)
            ax.annotate(f"holdable up to +{limit:.2f} mm", xy=(limit, -0.95), xycoords="data",
                        xytext=(-3, 0), textcoords="offset points", ha="right", va="center", fontsize=7,
                        color="0.3", bbox={"facecolor": "white", "edgecolor": "none", "pad": 1.0})
        ax.axvline(0.0, color="k", linewidth=0.6, linestyle=":", zorder=1)
        ax.set_yticks(range(len(designs)), list(designs))
        ax.set_ylim(len(designs) - 0.5, -1.3)             # (headroom above the first row for the note)
        if all_offsets:
            lo, hi = min(all_offsets), max(all_offsets)
            pad = 0.03 * (hi - lo) if hi > lo else 1.0
            ax.set_xlim(lo - pad, hi + pad)
        ax.set_xlabel("initial offset z(0) − z0 [mm]")
        ax.set_title(f"supply {_supply_name(supply)}", fontsize=10)
        ax.grid(True, axis="x", linewidth=0.4, alpha=0.6)
    handles = [
        Line2D([], [], marker="o", color="tab:green", linestyle="none", label="captured"),
        Line2D([], [], marker="x", color="tab:red", linestyle="none", label="not captured"),
        Line2D([], [], color="tab:green", alpha=0.35, linewidth=6, label="contiguous captured interval"),
    ]
    if limits:
        handles.append(Line2D([], [], color="0.3", linestyle=(0, (4, 2)), label="largest gap the supply can hold"))
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=7.5, frameon=False)
    fig.suptitle(title, fontsize=11)
    freeze_layout(fig)
    return fig


def _supply_name(supply: str) -> str:
    m = re.fullmatch(r"(\d+(?:\.\d+)?)V", supply)
    return f"{m.group(1)} V" if m else supply


def _captured_interval(off: np.ndarray, good: np.ndarray) -> tuple[float | None, float | None]:
    """The contiguous run of captured offsets around the smallest |offset| (as ems-compare measures it)."""
    if off.size == 0:
        return None, None
    order = np.argsort(off)
    off, good = off[order], good[order]
    i0 = int(np.argmin(np.abs(off)))
    if not good[i0]:
        return None, None
    lo = hi = i0
    while lo > 0 and good[lo - 1]:
        lo -= 1
    while hi < off.size - 1 and good[hi + 1]:
        hi += 1
    return float(off[lo]), float(off[hi])


# ------------------------------------------------------------------------------------- a run's figures


def build_ems_figures(cfg: BenchConfig, runs: Mapping[str, Mapping[str, EmsTrace]], sweeps: Sweeps, *,
                      title: str) -> list[tuple[str, Figure]]:
    """Every figure of an EMS run: one per scenario tag (``runs``: tag -> design -> trace), then the region of
    attraction when there was a sweep. Names are the file stems."""
    plant, e = ems_plant_params(cfg), cfg.ems
    stops = Stops(z0_m=plant.gap_nom_m, contact_m=plant.gap_contact_m, rest_m=plant.rest_depth_m)
    out = []
    for tag, by_design in runs.items():
        human = scenario_title(tag, z0_m=plant.gap_nom_m, mass_kg=plant.mass_kg, mass_after_kg=e.mass_after_kg,
                               bump_mm=e.bump_mm)
        out.append((tag, build_scenario_figure(f"{title}: {human}", by_design, stops,
                                               supply_v=tag_supply_v(cfg, tag), events=tag_events(cfg, tag))))
    if sweeps:
        designs = list(dict.fromkeys(d for d, _ in sweeps))
        supplies = list(dict.fromkeys(s for _, s in sweeps))
        out.append(("region_of_attraction", build_roa_figure(
            sweeps, designs, supplies, hold_limit_mm=hold_limits_mm(cfg, supplies),
            title=f"{title}: region of attraction over the initial offset")))
    return out


def write_ems_figures(fig_dir: Path, cfg: BenchConfig, runs: Mapping[str, Mapping[str, EmsTrace]], sweeps: Sweeps,
                      *, title: str) -> list[Path]:
    """:func:`build_ems_figures` as PNGs in ``fig_dir`` (created); their paths."""
    fig_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, fig in build_ems_figures(cfg, runs, sweeps, title=title):
        path = fig_dir / f"{name}.png"
        fig.savefig(path, dpi=DPI)
        fig.clear()
        paths.append(path)
    return paths


def load_ems_run(run_dir: Path) -> tuple[dict[str, dict[str, EmsTrace]], dict[tuple[str, str], tuple[list[float],
                                                                                                    list[bool]]]]:
    """An EMS run directory's traces (tag -> design -> trace: its finished cases, from ``trace.parquet`` or an
    older run's ``trace.npz``, bench.ems_records.load_ems_cases) and sweeps (``roa.json``)."""
    import json

    from bench.ems_records import load_ems_cases

    runs: dict[str, dict[str, EmsTrace]] = {}
    for case in load_ems_cases(Path(run_dir)):
        if case.complete:
            runs.setdefault(case.tag, {})[case.design] = case.trace
    sweeps: dict[tuple[str, str], tuple[list[float], list[bool]]] = {}
    roa = Path(run_dir) / "roa.json"
    if roa.is_file():
        for key, v in json.loads(roa.read_text()).items():
            design, supply = key.split("/")
            sweeps[(design, supply)] = (list(v["offsets_mm"]), list(v["captured"]))
    return runs, sweeps


def tag_supply_v(cfg: BenchConfig, tag: str) -> float | None:
    """The supply limit a scenario tag ran with (``..._42v``: 42 V), else the configured one [V]."""
    _, _, suffix = tag.partition("_")
    if suffix.endswith("v") and suffix[:-1].isdigit():
        return float(suffix[:-1])
    return cfg.ems.supply_v if cfg.ems.supply_limited else None


def tag_events(cfg: BenchConfig, tag: str) -> list[tuple[float, str]]:
    """The scenario's own moments (the mass step, the bump) as figure events."""
    e, base = cfg.ems, tag.partition("_")[0]
    if base == "mass":
        return [(e.mass_step_s, f"mass {ems_plant_params(cfg).mass_kg:g} → {e.mass_after_kg:g} kg")]
    if base == "bump":
        return [(e.bump_start_s, f"rail bump {e.bump_mm:+g} mm"), (e.bump_end_s, "bump ends")]
    return []


def hold_limits_mm(cfg: BenchConfig, supplies: Sequence[str]) -> dict[str, float]:
    """Per supply name (``42V``), the largest offset from z0 it can hold at all [mm]."""
    z0 = ems_plant_params(cfg).gap_nom_m
    out = {}
    for name in supplies:
        if name.endswith("V"):
            c = with_supply(cfg, True, float(name[:-1]))
            out[name] = (ems_plant_params(c).max_hold_gap_m() - z0) * 1e3
    return out


def report_captions(cfg: Mapping[str, Any]) -> dict[str, str]:
    """The EMS run report's figure captions by PNG stem (the EMS rig's ``captions`` hook, bench.rigs), from
    the record's configuration (none when it no longer loads)."""
    from bench.config import ConfigError, load_config

    try:
        c = load_config(base=cfg)
    except ConfigError:
        return {}
    plant = ems_plant_params(c)
    tags = ("p0p2mm", "p6mm", "m6mm", "p6mm_42v", "m6mm_42v", "mass", "mass_42v", "bump")
    out = {t: scenario_title(t, z0_m=plant.gap_nom_m, mass_kg=plant.mass_kg, mass_after_kg=c.ems.mass_after_kg,
                             bump_mm=c.ems.bump_mm) for t in tags}
    out["region_of_attraction"] = "Region of attraction: the initial offsets each design captures, per supply"
    return out
