"""What ems-compare shows the operator: progress that keeps moving through the region-of-attraction sweep,
and the design table (not its 250 measurements) on the console."""

from __future__ import annotations

import io
import itertools

import pytest

from bench.cli import Paint, print_measurements
from bench.config import load_config
from bench.runner import Progress, RunResult, run_procedure
from procedures import ems_compare, ems_initial_gap, ems_mass_step, ems_rail_bump, get_procedure

SHORT = ["ems.roa_step_mm=6", "ems.roa_run_s=0.2", "ems.run_s=0.5"]


class Recorder(Progress):
    """The progress display, keeping every report instead of drawing it."""

    def __init__(self) -> None:
        super().__init__("ems-compare", 0.0, stream=io.StringIO())
        self.calls: list[tuple[float, str]] = []

    def __call__(self, now_s: float, state: str) -> None:
        self.calls.append((now_s, state))


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[RunResult, Recorder]:
    rec = Recorder()
    result = run_procedure("ems-compare", tmp_path_factory.mktemp("ems") / "run", overrides=SHORT, figures=False,
                           display=rec)
    assert result.outcome in ("PASS", "FAIL")
    return result, rec


def test_progress_moves_through_the_sweep_and_ends_at_the_procedures_duration(run: tuple[RunResult, Recorder]
                                                                               ) -> None:
    """(It stopped at the last scenario: the sweep reported nothing, and its time was not in the total.)"""
    _, rec = run
    cfg = load_config(None, SHORT, base=dict(get_procedure("ems-compare").defaults))
    sweep = [c for c in rec.calls if c[1].startswith("region of attraction")]
    # every design and supply's search reports (a walk + bisection: how many runs is known only after it)
    labels = {f"region of attraction {d} {name}" for d in ems_compare.DESIGNS for name, _ in ems_compare.supplies(cfg)}
    assert {c[1] for c in sweep} == labels
    assert all(b[0] > a[0] for a, b in itertools.pairwise(rec.calls))
    # the progress ends at the bench time of every run: the scenarios, then each search's runs
    n = len(ems_compare.DESIGNS)
    scenarios = n * sum(m.duration_s(cfg) for m in (ems_initial_gap, ems_mass_step, ems_rail_bump))
    runs = len({(c[1], c[0]) for c in sweep})
    assert rec.calls[-1][0] == pytest.approx(scenarios + runs * cfg.ems.roa_run_s, abs=cfg.ems.roa_run_s)


def test_the_console_prints_the_design_table(run: tuple[RunResult, Recorder],
                                             capsys: pytest.CaptureFixture[str]) -> None:
    result, _ = run
    assert result.record is not None
    print_measurements("ems-compare", result.record, Paint(False))
    out = capsys.readouterr().out
    lines = out.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.startswith("design "))
    assert "0.2 mm settle" in lines[head] and "region of attraction 42 V" in lines[head]
    body = lines[head + 2: head + 7]
    assert [ln.split()[0] for ln in body] == ["fl", "linear", "fl-i", "linear-i", "pid"]
    n = sum(len(ph.measurements) for ph in result.record.phases)
    assert n > 200 and f"{n} measurements, " in out and len(lines) < 40   # not a row per measurement


def test_the_design_table_from_values() -> None:
    values = ems_compare.summary_table({"fl_p0p2mm_settle_time_s": 0.098, "roa_fl_42V_lo_mm": -11.0,
                                        "roa_fl_42V_hi_mm": 5.0, "roa_fl_unlimited_lo_mm": float("nan"),
                                        "roa_fl_unlimited_hi_mm": float("nan")})
    assert values is not None
    header, rows = values
    assert header[-2:] == ("region of attraction unlimited", "region of attraction 42 V")
    assert rows == [("fl", "0.098 s", "—", "—", "— / —", "none captured", "-11 .. +5 mm")]
    assert ems_compare.summary_table({"teardown": "x"}) is None
