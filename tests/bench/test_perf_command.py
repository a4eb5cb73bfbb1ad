"""``maglev-bench perf``'s whole-command figures: the command a user runs, in a fresh process (no timed
assertions: a benchmark prints figures, the tests check what they are made of)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bench.perf import CommandMeasured, _table, run_command
from bench.trace_file import load_trace


def test_the_whole_command_is_timed_with_the_bench_time_of_its_trace(tmp_path: Path) -> None:
    wall, cpu, bench_s = run_command("levitation", tmp_path / "run", figures=True, sets=["levitation.hold_s=0.5"])
    assert bench_s == float(np.nanmax(load_trace(tmp_path / "run").t)) > 0
    assert sorted(p.name for p in (tmp_path / "run" / "figures").iterdir())[:2] == ["currents.png", "forces.png"]
    assert wall > 0 and cpu > 0
    record = json.loads((tmp_path / "run" / "record.json").read_text())
    # the command's wall time holds its own run's (its start-up and tail around it)
    assert wall > (record["end_time_millis"] - record["start_time_millis"]) / 1e3
    with pytest.raises(RuntimeError, match="exit 2"):
        run_command("no-such-procedure", tmp_path / "bad", figures=False)


def test_the_figures_share_and_the_json_tables() -> None:
    c = CommandMeasured(bench_s=46.0, with_figures_s=[9.0, 8.0, 12.0], no_figures_s=[6.0, 7.0, 5.5],
                        with_figures_cpu_s=[8.0, 8.0, 8.0], no_figures_cpu_s=[5.0, 5.0, 5.0])
    assert c.figures_share_s == pytest.approx(9.0 - 6.0)
    report: dict[str, object] = {}
    text = _table(report, "whole_command", [("eccentric-load", "46.0")], ("procedure", "bench s"))
    assert "eccentric-load" in text and report["whole_command"] == [{"procedure": "eccentric-load", "bench s": "46.0"}]
