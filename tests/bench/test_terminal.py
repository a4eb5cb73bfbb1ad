"""What the terminal shows of a run: progress by wall time, FAIL in red on a terminal only, the whole
command's wall time at the end."""

from __future__ import annotations

import io
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench.cli import Paint
from bench.runner import Progress, format_table


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.xdist_group("realtime")   # (wall-clock verdicts: tests/conftest.py REALTIME)
def test_progress_in_a_log_is_a_line_per_wall_second_however_slowly_bench_time_moves() -> None:
    """(It was a line per max(5 s, total / 5) of *bench* time: at 0.75x real time, every 13 s.)"""
    clock, out = Clock(), io.StringIO()
    p = Progress("eccentric-load", 46.0, stream=out, clock=clock)
    for i in range(1, 41):                     # 0.25 s of wall time and 0.1 s of bench time per report
        clock.now = 0.25 * i
        p(0.1 * i, "LEVITATING")
    lines = out.getvalue().splitlines()
    assert 9 <= len(lines) <= 11               # 10 s of wall time: a line a second
    assert lines[0].startswith("[eccentric-load] 0.1/46.0 s bench, LEVITATING")
    clock.now += 0.01
    p(4.1, "LANDING")                          # a state change shows at once
    assert out.getvalue().splitlines()[-1].startswith("[eccentric-load] 4.1/46.0 s bench, LANDING")


@pytest.mark.xdist_group("realtime")   # (wall-clock verdicts: tests/conftest.py REALTIME)
def test_progress_on_a_terminal_redraws_one_line_in_place() -> None:
    clock, out = Clock(), Tty()
    p = Progress("travel", 13.0, stream=out, clock=clock)
    for i in range(1, 21):
        clock.now = 0.1 * i
        p(0.5 * i, "TRAVELLING")
    p.note("figures ...")
    p.done()
    text = out.getvalue()
    assert "\n" not in text[:-1] and text.endswith("\n")
    redraws = text.count("\r")
    assert 8 <= redraws <= 12                  # at most every 0.2 s of 2 s of wall time, plus the note
    assert "[travel] figures ..." in text


def test_fail_is_red_on_a_terminal_and_plain_elsewhere(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NO_COLOR", raising=False)
    monkeypatch.setenv("TERM", "xterm-256color")
    table = format_table([("land", "landed", "False", "x == True", "FAIL"), ("land", "min_gap_mm", "4.8 mm",
                          "1.0 <= x", "PASS")], ("phase", "measurement", "value", "limits", "outcome"))
    tty = Paint.for_stream(Tty())
    painted = tty.table(table, 4)
    assert f"{Paint.RED}FAIL{Paint.RESET}" in painted and f"{Paint.GREEN}PASS{Paint.RESET}" in painted
    assert re.sub(r"\033\[[0-9;]*m", "", painted) == table          # the same table without the colours
    assert "\033[" not in tty.table(table, 4).split("\n")[0]        # not the header
    assert Paint.for_stream(io.StringIO()).table(table, 4) == table  # not a terminal: plain
    monkeypatch.setenv("NO_COLOR", "1")
    assert Paint.for_stream(Tty()).outcome("FAIL") == "FAIL"


@pytest.mark.xdist_group("realtime")   # (wall-clock verdicts: tests/conftest.py REALTIME)
def test_the_wall_time_printed_at_the_end_is_the_whole_commands(tmp_path: Path) -> None:
    """(It was the procedure's alone: fault-coil-trip at mil printed 0.9 s and took 15.2 s.)"""
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "run", "levitation", "--set", "level=mil",
                             "--set", "levitation.hold_s=0.5", "--out", str(tmp_path / "run"), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert proc.stdout is not None
    last, seen_at = "", 0.0
    for line in proc.stdout:
        if line.strip():
            last, seen_at = line.strip(), time.monotonic() - t0
    assert proc.wait(timeout=300) == 0
    m = re.search(r"; ([\d.]+) s wall: procedure ([\d.]+) s, figures and report ([\d.]+) s\)$", last)
    assert m, last
    wall, procedure, figures = (float(g) for g in m.groups())
    assert figures > 0.0 and (tmp_path / "run" / "figures" / "pose.png").is_file()
    assert wall >= procedure + figures
    assert 0.8 * seen_at <= wall <= seen_at + 0.5     # from the process's start to the line itself
