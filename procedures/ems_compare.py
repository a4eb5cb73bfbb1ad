"""EMS compare: every design side by side on the same scenarios (initial offsets, mass step, rail bump, each
also with a 42 V supply where the paper uses one), and the region of attraction of each design over
initial offsets (a model-in-the-loop sweep: it is physics, not a bus test), with the paper-style figures.

Per design and scenario the record holds settling time, peak deviation, steady error and peak voltage
with the physics limits of the single-scenario procedures.

Region of attraction, per design and supply: the boundary on each side of z0 of the contiguous interval
of captured initial offsets (the magnet released at rest at z0 + offset with the flux that held it
there). Captured (:func:`procedures.ems_common.roa_captured`): at the end of the ``ems.roa_run_s`` run the
magnet is within 0.5 mm of z0, still (spread under 0.1 mm over the last 0.1 s) and on neither stop (the
rail contact at ``gap_contact_m``, the lower stop at ``rest_depth_m``); touching a stop on the way is
allowed. The search walks outward from +-0.2 mm in ``ems.roa_step_mm`` steps over ``ems.roa_min_mm`` ..
``ems.roa_max_mm`` and, where the offsets are still captured at that range's edge, on to the physical
stop (so the configured range's edge is never reported as a boundary); the first offset not captured is
then bisected against the last captured one to ROA_RESOLUTION_MM (0.1 mm). Reported: the outermost
captured offset (the boundary lies within 0.1 mm beyond it), or the stop itself when every offset up to it
is captured (``*_at_stop``). Limits: the interval contains the small offsets (+-0.2 mm), and with a
limited supply it ends at or before the largest gap the supply can hold (nothing beyond it can be pulled
in).
"""

from __future__ import annotations

import io
import re
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import openhtf as htf
from openhtf.util import units

from bench.config import BenchConfig
from bench.ems_bench import check_ems_config, ems_plant_params, initial_gap_scenario, with_supply
from controller.ems import DESIGNS
from procedures import ems_initial_gap, ems_mass_step, ems_rail_bump
from procedures.ems_common import roa_captured
from procedures.ems_plug import EmsBenchPlug

NAME = "ems-compare"
SMALL_OFFSET_MM = 0.2
ROA_RESOLUTION_MM = 0.1


def physical_range_mm(cfg: BenchConfig) -> tuple[float, float]:
    """Initial offsets [mm] the rig can start from: the rail contact and the lower stop, relative to z0."""
    plant = ems_plant_params(cfg)
    return ((plant.gap_contact_m - plant.gap_nom_m) * 1e3, (plant.rest_depth_m - plant.gap_nom_m) * 1e3)


def roa_boundary(captured: Callable[[float], bool], sign: float, start_mm: float, edge_mm: float, stop_mm: float,
                 step_mm: float, resolution_mm: float = ROA_RESOLUTION_MM) -> tuple[float, bool, dict[float, bool]]:
    """The outermost captured offset [mm] on one side (sign +1: positive offsets) of the contiguous
    captured interval from ``start_mm``, by a walk in ``step_mm`` to ``edge_mm`` (and on to ``stop_mm``
    while still captured) and a bisection to ``resolution_mm``. Returns (boundary, reached the stop, every
    evaluated offset -> captured). NaN if ``start_mm`` itself is not captured."""
    seen: dict[float, bool] = {}

    def at(x: float) -> float:
        """Offsets on a 1 nm grid: what is evaluated, stored and returned is one and the same number (a
        walk of 18 steps of 0.1 from -0.2 gives -2.0000000000000013, evaluated as -2.0 but returned as
        itself: just outside a boundary at -2.0)."""
        return round(x, 6)

    def ok(x: float) -> bool:
        key = at(x)
        if key not in seen:
            seen[key] = captured(key)
        return seen[key]

    start_mm, edge_mm, stop_mm = at(start_mm), at(edge_mm), at(stop_mm)

    if not ok(start_mm):
        return float("nan"), False, seen
    inside, x = start_mm, start_mm
    limit = edge_mm
    while True:
        nxt = at(x + sign * step_mm)
        if sign * (nxt - limit) > 0:
            if limit == stop_mm:
                if sign * (x - stop_mm) < 0 and ok(stop_mm):
                    return stop_mm, True, seen
                outside = stop_mm if sign * (x - stop_mm) < 0 else None
                break
            nxt = limit
            if ok(nxt):
                inside, x, limit = nxt, nxt, stop_mm     # captured at the configured edge: go on to the stop
                continue
            outside = nxt
            break
        if ok(nxt):
            inside, x = nxt, nxt
            continue
        outside = nxt
        break
    if outside is None:
        return inside, False, seen
    while abs(outside - inside) > resolution_mm:
        mid = at(0.5 * (inside + outside))
        if ok(mid):
            inside = mid
        else:
            outside = mid
    return inside, False, seen


def roa_grid_mm(cfg: BenchConfig) -> list[float]:
    e = cfg.ems
    grid = np.arange(e.roa_min_mm, e.roa_max_mm + 1e-9, e.roa_step_mm)
    return sorted({round(float(x), 6) for x in grid} | {-SMALL_OFFSET_MM, SMALL_OFFSET_MM})


def supplies(cfg: BenchConfig) -> list[tuple[str, BenchConfig]]:
    base = "unlimited" if not cfg.ems.supply_limited else f"{cfg.ems.supply_v:g}V"
    out = [(base, cfg)]
    if base != "42V":
        out.append(("42V", with_supply(cfg, True, 42.0)))
    return out


def duration_s(cfg: BenchConfig) -> float:
    """Bench time of every run: the scenarios of every design, then the region-of-attraction sweep."""
    n = len(DESIGNS)
    scenarios = n * (ems_initial_gap.duration_s(cfg) + ems_mass_step.duration_s(cfg) + ems_rail_bump.duration_s(cfg))
    return scenarios + n * len(supplies(cfg)) * len(roa_grid_mm(cfg)) * cfg.ems.roa_run_s


def captured_interval(offsets: list[float], ok: list[bool]) -> tuple[float, float]:
    """The contiguous run of captured offsets that contains the smallest |offset| (nan, nan if none)."""
    i0 = int(np.argmin(np.abs(offsets)))
    if not ok[i0]:
        return float("nan"), float("nan")
    lo = hi = i0
    while lo > 0 and ok[lo - 1]:
        lo -= 1
    while hi < len(ok) - 1 and ok[hi + 1]:
        hi += 1
    return offsets[lo], offsets[hi]


def make_roa_phase(cfg: BenchConfig) -> Any:
    plant = ems_plant_params(cfg)
    ms = []
    criterion = (f"captured: released at rest at z0 + offset, after ems.roa_run_s = {cfg.ems.roa_run_s:g} s within "
                 "0.5 mm of z0, still (spread < 0.1 mm over the last 0.1 s) and in contact with neither stop "
                 f"(gap > the rail contact {plant.gap_contact_m * 1e3:g} mm and gap + rail < the lower stop "
                 f"{plant.rest_depth_m * 1e3:g} mm over that last 0.1 s); touching a stop on the way is allowed")
    for name, c in supplies(cfg):
        hold_mm = (ems_plant_params(c).max_hold_gap_m() - plant.gap_nom_m) * 1e3
        for d in DESIGNS:
            p = f"roa_{d.replace('-', '_')}_{name}"
            ms.append(htf.Measurement(f"{p}_lo_mm").with_units(units.MILLIMETRE)
                      .in_range(maximum=-SMALL_OFFSET_MM).doc(
                          f"most negative captured offset (contiguous from -{SMALL_OFFSET_MM} mm, bisected to "
                          f"{ROA_RESOLUTION_MM} mm, walked on to the physical stop past ems.roa_min_mm); "
                          + criterion))
            hi = htf.Measurement(f"{p}_hi_mm").with_units(units.MILLIMETRE)
            hi = hi.in_range(SMALL_OFFSET_MM, round(hold_mm, 4) if np.isfinite(hold_mm) else None)
            hold_doc = f"; the supply cannot hold beyond +{hold_mm:.2f} mm" if np.isfinite(hold_mm) else ""
            ms.append(hi.doc("most positive captured offset (contiguous, bisected, walked on to the physical stop "
                             f"past ems.roa_max_mm){hold_doc}; {criterion}"))
            for side in ("lo", "hi"):
                ms.append(htf.Measurement(f"{p}_{side}_at_stop").doc(
                    "recorded: every offset up to the physical stop is captured (the boundary is the stop)"))

    @htf.measures(*ms)
    @htf.plug(bench=EmsBenchPlug)
    def region_of_attraction(test: Any, bench: EmsBenchPlug) -> None:
        e = cfg.ems
        stop_lo, stop_hi = physical_range_mm(cfg)
        for name, c in supplies(cfg):
            for d in DESIGNS:
                def captured(off_mm: float, d: str = d, c: BenchConfig = c, name: str = name) -> bool:
                    tr = bench.simulate_mil(d, initial_gap_scenario(c, off_mm * 1e-3, c.ems.roa_run_s), cfg=c,  # type: ignore[arg-type]
                                            label=f"region of attraction {d} {name}")
                    return roa_captured(c, tr)

                p = f"roa_{d.replace('-', '_')}_{name}"
                seen: dict[float, bool] = {}
                for side, sign, edge, stop in (("lo", -1.0, max(e.roa_min_mm, stop_lo), stop_lo),
                                               ("hi", 1.0, min(e.roa_max_mm, stop_hi), stop_hi)):
                    bound, at_stop, pts = roa_boundary(captured, sign, sign * SMALL_OFFSET_MM, edge, stop,
                                                       e.roa_step_mm)
                    seen.update(pts)
                    setattr(test.measurements, f"{p}_{side}_mm", round(bound, 4))
                    setattr(test.measurements, f"{p}_{side}_at_stop", at_stop)
                grid = sorted(seen)
                bench.sweeps[(d, name)] = (grid, [seen[x] for x in grid])
        from bench.ems_figures import write_roa_figure

        buf = io.BytesIO()
        names = [n for n, _ in supplies(cfg)]
        write_roa_figure(buf, bench.sweeps, list(DESIGNS), names, hold_limit_mm=bench.hold_limits_mm(names),
                         title="region of attraction over the initial offset")
        test.attach("region_of_attraction.png", buf.getvalue(), "image/png")

    return region_of_attraction


_ROA_KEY = re.compile(r"roa_[a-z_]+?_((?:unlimited|[\d.]+V))_lo_mm")


def summary_table(values: Mapping[str, Any]) -> tuple[tuple[str, ...], list[tuple[str, ...]]] | None:
    """The design table (as the README's): per design the 0.2 mm and +6 mm settling times, the mass step's
    steady error, the bump's peak and settling time, and the captured interval of the region of attraction
    for each supply; "—" where the record has no value."""
    found = {m.group(1) for k in values if (m := _ROA_KEY.fullmatch(k))}
    supplies = sorted(found, key=lambda s: (s != "unlimited", s))
    header = ("design", "0.2 mm settle", "+6 mm settle", "mass step steady error", "bump peak / settle",
              *(f"region of attraction {s.replace('V', ' V')}" for s in supplies))
    rows = []
    for d in DESIGNS:
        p = d.replace("-", "_")
        if not any(k.startswith((f"{p}_", f"roa_{p}_")) for k in values):
            continue
        roa = []
        for s in supplies:
            lo, hi = values.get(f"roa_{p}_{s}_lo_mm"), values.get(f"roa_{p}_{s}_hi_mm")
            roa.append("none captured" if _nan(lo) or _nan(hi) else
                       "—" if lo is None or hi is None else f"{lo:+g} .. {hi:+g} mm")
        v = {k.removeprefix(f"{p}_"): x for k, x in values.items() if k.startswith(f"{p}_")}
        bump = f"{_q(v.get('bump_peak_deviation_mm'), 'mm')} / {_q(v.get('bump_settle_time_s'), 's')}"
        rows.append((d, _q(v.get("p0p2mm_settle_time_s"), "s"), _q(v.get("p6mm_settle_time_s"), "s"),
                     _q(v.get("mass_steady_error_mm"), "mm"), bump, *roa))
    return (header, rows) if rows else None


def _nan(v: Any) -> bool:
    """NaN, also as the record keeps it once written (OpenHTF stores a NaN measurement as the string 'nan')."""
    return (isinstance(v, float) and v != v) or (isinstance(v, str) and v.strip().lower() == "nan")


def _q(v: Any, unit: str) -> str:
    if not isinstance(v, int | float) or isinstance(v, bool):
        return "—"
    return f"{0.0 if abs(v) < 5e-4 else v:.3f} {unit}"


def phases(cfg: BenchConfig) -> list[Any]:
    check_ems_config(cfg)
    return [ems_initial_gap.make_phase(cfg, DESIGNS), ems_mass_step.make_phase(cfg, DESIGNS),
            ems_rail_bump.make_phase(cfg, DESIGNS), make_roa_phase(cfg)]
