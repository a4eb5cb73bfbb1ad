"""Every figure of every procedure, as a reader sees it, checked from matplotlib itself
(:func:`bench.figure_check.layout_problems`: each axes keeps a sane share of the figure, no text falls
outside the canvas, no two texts overlap).

Real runs, short schedules: the tray's procedures at ``mil`` (with and without a fault, both controllers
of the travel), one real ``sil`` run (its events carry the long "bench up: ..." label), the EMS rig's
ems-compare at ``mil`` (every design, every scenario, the region of attraction) and the longest of them as the ``sil``
level titles them (the EMS traces are bit-identical across levels, tests/procedures). Two mil runs are
drawn a second time with the sil run's events merged in, so the figures meet every kind of event label.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from bench.config import load_config
from bench.ems_figures import build_ems_figures, load_ems_run
from bench.figure_check import layout_problems
from bench.figures import build_figures
from bench.runner import RunResult, run_procedure
from procedures import get_procedure

# (the shortest schedule eccentric-load accepts: the loops converged 12 s after pose on, 5 s of residual before off)
ECCENTRIC_SHORT = ["eccentric.lift_s=0.5", "eccentric.pose_on_s=3.5", "eccentric.pose_off_s=20.5",
                   "eccentric.land_s=22", "eccentric.end_s=24.5"]
TRAY_RUNS = {
    "levitation-mil": ("levitation", ["level=mil", "levitation.hold_s=1"]),
    "travel-mil": ("travel", ["level=mil"]),
    "travel-pd-mil": ("travel", ["level=mil", "controller.kind=pd"]),
    "eccentric-load-mil": ("eccentric-load", ["level=mil", *ECCENTRIC_SHORT]),
    "fault-coil-trip-mil": ("fault-coil-trip", ["level=mil"]),
    "fault-sensor-loss-mil": ("fault-sensor-loss", ["level=mil"]),
    "fault-bus-silent-mil": ("fault-bus-silent", ["level=mil"]),
    "levitation-sil": ("levitation", ["levitation.hold_s=1"]),
}
EXPECTED_EXTRA = {"travel-mil": {"travel"}, "travel-pd-mil": {"travel"}, "eccentric-load-mil": {"virtual_inputs"}}
ALWAYS = {"pose", "lift_landing", "gaps", "currents", "forces"}


@pytest.fixture(scope="module")
def tray_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, RunResult]:
    tmp = tmp_path_factory.mktemp("layout")
    return {key: run_procedure(name, tmp / key, overrides=overrides, progress=False, figures=False)
            for key, (name, overrides) in TRAY_RUNS.items()}


def _figure_events(result: RunResult) -> list[tuple[float, str]]:
    return [e for e in result.events if not e[1].startswith(("L#", "R#"))]


def _check(figures: list, what: str) -> list[str]:
    problems = []
    for name, fig in figures:
        problems += [f"{what}/{name}: {p}" for p in layout_problems(fig)]
        fig.clear()
    return problems


@pytest.mark.parametrize("key", list(TRAY_RUNS))
def test_every_tray_figure_is_laid_out_soundly(tray_runs: dict[str, RunResult], key: str) -> None:
    result = tray_runs[key]
    assert result.trace is not None and result.trace.length > 100
    kind = (result.record.metadata["bench_config"]["controller"]["kind"] if result.record is not None else None)
    level = "sil" if key.endswith("-sil") else "mil"
    figures = list(build_figures(result.trace, title=f"{TRAY_RUNS[key][0]} ({level}, {kind})",
                                 events=_figure_events(result), controller_kind=kind))
    assert {n for n, _ in figures} == ALWAYS | EXPECTED_EXTRA.get(key, set())
    assert _check(figures, key) == []


@pytest.mark.parametrize("key", ["fault-coil-trip-mil", "eccentric-load-mil"])
def test_the_sil_runs_event_labels_do_not_break_the_mil_figures(tray_runs: dict[str, RunResult], key: str) -> None:
    """The long "bench up: CONTROLLER, GAP_LEFT, ..." label of the CAN levels, at t=0, on top of a run's own
    events (a FAULT label among them)."""
    sil_events = [e for e in _figure_events(tray_runs["levitation-sil"]) if e[1].startswith("bench up")]
    assert sil_events and len(sil_events[0][1]) > 60
    result = tray_runs[key]
    assert result.trace is not None
    figures = list(build_figures(result.trace, title=f"{key} with sil events",
                                 events=[*sil_events, *_figure_events(result)],
                                 controller_kind=result.record.metadata["bench_config"]["controller"]["kind"]
                                 if result.record is not None else None))
    assert _check(figures, key) == []


def test_every_ems_figure_is_laid_out_soundly(tmp_path: Path) -> None:
    overrides = ["ems.roa_step_mm=4", "ems.roa_run_s=0.3", "ems.run_s=0.6"]
    result = run_procedure("ems-compare", tmp_path / "ems", overrides=overrides, progress=False, figures=False)
    assert result.outcome in ("PASS", "FAIL")
    cfg = load_config(None, overrides, base=dict(get_procedure("ems-compare").defaults))
    runs, sweeps = load_ems_run(result.out_dir)
    assert set(runs) == {"p0p2mm", "p6mm", "m6mm", "p6mm_42v", "m6mm_42v", "mass", "mass_42v", "bump"}
    assert all(len(by_design) == 5 for by_design in runs.values()) and len(sweeps) == 10
    figures = build_ems_figures(cfg, runs, sweeps, title="ems-compare (mil)")
    assert [n for n, _ in figures] == [*runs, "region_of_attraction"]
    problems = _check(figures, "ems-mil")
    # the sil title is longer; the longest scenario title and the sweep at sil
    few = {"m6mm_42v": runs["m6mm_42v"], "mass_42v": runs["mass_42v"]}
    problems += _check(build_ems_figures(cfg, few, sweeps, title="ems-compare (sil)"), "ems-sil")
    assert problems == []
