"""``maglev-bench compare``: runs of one procedure overlaid (travel: pd against proposed, the paper's Fig. 2),
their measurement differences on the console and in compare.html; bad input exits 2 and writes nothing."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from bench.cli import main
from bench.compare import CompareError, compare, load_run
from bench.runner import RunResult, run_procedure
from tests.browser_cdp import Browser, need_chromium


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, RunResult]:
    tmp = tmp_path_factory.mktemp("compare")
    return {
        "pd": run_procedure("travel", tmp / "pd", overrides=["level=mil", "controller.kind=pd"], progress=False,
                            figures=False),
        "proposed": run_procedure("travel", tmp / "proposed", overrides=["level=mil"], progress=False,
                                  figures=False),
        "levitation": run_procedure("levitation", tmp / "lev", overrides=["level=mil", "levitation.hold_s=0.5"],
                                    progress=False, figures=False),
    }


def _value(result: RunResult, name: str) -> float:
    return next(m.value for m in load_run(result.out_dir).measurements if m.name == name)


def test_travel_pd_against_proposed(runs: dict[str, RunResult], tmp_path: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    pd, prop = runs["pd"].out_dir, runs["proposed"].out_dir
    assert main(["compare", str(pd), str(prop), "--out", str(tmp_path / "cmp")]) == 0
    out = capsys.readouterr().out
    assert "[1] controller.kind=pd" in out and "[2] controller.kind=proposed" in out
    row = next(line for line in out.splitlines() if line.startswith("peak_heave_um "))
    a, b = _value(runs["pd"], "peak_heave_um"), _value(runs["proposed"], "peak_heave_um")
    assert a > 10 * b                                       # (a) pd is an order of magnitude worse
    assert f"{b - a:+.4g} µm ({(b - a) / abs(a):+.0%})" in row
    result_dir = tmp_path / "cmp"
    html_text = (result_dir / "compare.html").read_text()
    assert "peak_heave_um" in html_text and "controller.kind=pd" in html_text and "<script" not in html_text
    img = mpimg.imread(result_dir / "pose.png")
    assert img.shape[0] > 500 and float(np.ptp(img[..., :3])) > 0.5


def test_the_overlay_is_laid_out_soundly(runs: dict[str, RunResult], tmp_path: Path) -> None:
    from bench.compare import pose_overlay
    from bench.figure_check import layout_problems

    infos = [load_run(runs[k].out_dir) for k in ("pd", "proposed")]
    for i, r in enumerate(infos):
        r.label = f"run {i}"
    fig = pose_overlay(infos)
    assert fig is not None
    assert layout_problems(fig) == []
    heave = next(ax for ax in fig.axes if ax.get_ylabel().startswith("heave"))
    lo, hi = heave.get_ylim()
    assert lo < -250 and hi < 100                            # pd's ~ -298 um dip sets the scale


@pytest.mark.parametrize("case", ["different procedures", "not a run directory", "one run", "missing"])
def test_bad_input_exits_2_naming_the_problem_and_writes_nothing(
        runs: dict[str, RunResult], tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    args = {
        "different procedures": [runs["pd"].out_dir, runs["levitation"].out_dir],
        "not a run directory": [runs["pd"].out_dir, empty],
        "one run": [runs["pd"].out_dir],
        "missing": [runs["pd"].out_dir, tmp_path / "nowhere"],
    }[case]
    out = tmp_path / "cmp"
    assert main(["compare", *map(str, args), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    expected = {"different procedures": "different procedures", "not a run directory": "no record.json",
                "one run": "at least two", "missing": "not a directory"}[case]
    assert expected in err and "Traceback" not in err
    assert not out.exists()


def test_a_record_without_a_procedure_is_not_a_run(tmp_path: Path) -> None:
    (tmp_path / "record.json").write_text('{"metadata": {}}')
    with pytest.raises(CompareError, match="names no procedure"):
        load_run(tmp_path)
    (tmp_path / "record.json").write_text("{not json")
    with pytest.raises(CompareError, match="not a readable OpenHTF JSON record"):
        load_run(tmp_path)


def test_identical_configurations_are_told_apart_by_their_directories(runs: dict[str, RunResult],
                                                                      tmp_path: Path) -> None:
    c = compare([runs["pd"].out_dir, runs["pd"].out_dir], tmp_path / "same", figures=False)
    assert [r.label for r in c.runs] == [runs["pd"].out_dir.name] * 2
    assert all(row[-1] in ("same", "—") or row[-1].startswith("+0 ") for row in c.rows)


def test_compare_html_loads_in_a_real_browser(runs: dict[str, RunResult], tmp_path: Path) -> None:
    need_chromium()
    c = compare([runs["pd"].out_dir, runs["proposed"].out_dir], tmp_path / "cmp")
    shots = Path(os.environ.get("MAGLEV_SCREENSHOTS", tmp_path))
    with Browser.start() as browser:
        page = browser.open((c.out_dir / "compare.html").resolve().as_uri())
        n_rows = page.evaluate("document.querySelector('#differences-table').tBodies[0].rows.length")
        assert n_rows == len(c.rows) > 10
        sizes = page.evaluate("Promise.all([...document.images].map(i => i.decode().then(() => i.naturalWidth, "
                              "() => 0)))")
        assert sizes and all(w > 0 for w in sizes)
        page.screenshot(shots / "compare.png")


def test_ems_runs_are_overlaid_from_their_trace_parquet(tmp_path: Path) -> None:
    """The EMS rig's overlays (bench.compare.ems_figures) read each run's trace.parquet: one figure per
    scenario, a line per run and design, each line the run's gap."""
    from bench.ems_figures import load_ems_run

    dirs = [run_procedure("ems-initial-gap", tmp_path / d, overrides=["level=mil", "ems.run_s=0.3",
                                                                       f"ems.design={d}"],
                          progress=False, figures=False).out_dir for d in ("fl", "linear")]
    assert all((d / "trace.parquet").is_file() and not (d / "trace.npz").exists() for d in dirs)
    c = compare(dirs, tmp_path / "cmp")
    pngs = {p.name for p in c.files if p.suffix == ".png"}
    assert pngs == {"p0p2mm.png", "p6mm.png", "m6mm.png", "p6mm_42v.png", "m6mm_42v.png"}
    by_tag = load_ems_run(dirs[1])[0]
    assert set(by_tag["p6mm"]) == {"linear"} and by_tag["p6mm"]["linear"].length == 300
    img = mpimg.imread(tmp_path / "cmp" / "p6mm.png")
    assert img.shape[0] > 300 and float(np.ptp(img[..., :3])) > 0.5
