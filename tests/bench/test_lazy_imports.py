"""A command imports only what it needs: the procedures are registered by name and their modules (OpenHTF,
the compiled kernels, SciPy) are imported when a run asks for them."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from bench.config import load_config
from procedures import PROCEDURES, get_procedure

HEAVY = ("scipy", "numba", "openhtf", "matplotlib", "rerun", "zenoh", "can", "controller.kernels", "plantsim.kernels",
         "drivers.kernels")
"""Packages and modules ``list`` and ``config --dump`` have no use for."""


def imported_by(*argv: str) -> set[str]:
    """The modules a fresh interpreter holds after ``maglev-bench ARGV`` (its output discarded)."""
    code = ("import sys\nfrom bench.cli import main\ncode = main(sys.argv[1:])\nsys.stdout.flush()\n"
            "print('\\n'.join(sorted(sys.modules)), file=sys.stderr)\nsys.exit(code)")
    done = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=120,
                          check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    return set(done.stderr.split())


@pytest.mark.parametrize("argv", [("list",), ("config", "--dump", "eccentric-load")])
def test_describing_the_procedures_imports_none_of_them(argv: tuple[str, ...]) -> None:
    modules = imported_by(*argv)
    heavy = sorted(m for m in modules if any(m == h or m.startswith(h + ".") for h in HEAVY))
    assert not heavy, f"maglev-bench {' '.join(argv)} imported {heavy[:10]}"
    assert not sorted(m for m in modules if m.startswith("procedures.")), modules
    assert "procedures" in modules      # (it did look the procedures up)


def test_every_registered_module_is_the_procedure_of_its_name() -> None:
    for name, proc in PROCEDURES.items():
        module = proc.implementation()
        assert module.__name__ == proc.module
        assert name == module.NAME
        assert callable(module.phases) and callable(module.duration_s)


def test_a_procedure_answers_from_its_module_when_asked() -> None:
    proc = get_procedure("eccentric-load")
    cfg = load_config(base=dict(proc.defaults))
    assert proc.duration_s(cfg) == cfg.eccentric.end_s + 1.0
    assert proc.summary_table is None
    assert get_procedure("ems-compare").summary_table is get_procedure("ems-compare").implementation().summary_table


def test_cmd_help_still_lists_the_command_planes_verbs() -> None:
    done = subprocess.run([sys.executable, "-m", "bench.cli", "cmd", "--help"], capture_output=True, text=True,
                          timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    from bench.command_plane import COMMANDS

    for verb in ("status", "schema", *COMMANDS):
        assert f"  {verb}" in done.stdout, verb
    assert "verbs and their arguments" in done.stdout


def test_a_mil_run_draws_its_figures_and_recording_without_importing_matplotlib_or_rerun(tmp_path: Path) -> None:
    """``maglev-bench run`` at mil hands its figures and recording to its render workers (bench.render_pool),
    which import matplotlib and Rerun while the run goes on: the run's own process imports neither, and the
    figures and the recording are there (that the workers draw the same bytes as the run's own process is
    tests/bench/test_render_pool.py's)."""
    out = tmp_path / "run"
    modules = imported_by("run", "levitation", "--set", "level=mil", "--set", "levitation.hold_s=0.5",
                          "--out", str(out), "--quiet", "--render-workers", "2")
    drawn = sorted(m for m in modules if m.split(".")[0] in ("matplotlib", "rerun"))
    assert not drawn, drawn[:10]
    assert {p.name for p in (out / "figures").glob("*.png")} >= {"pose.png", "gaps.png", "currents.png"}
    assert (out / "telemetry.rrd").stat().st_size > 10_000
