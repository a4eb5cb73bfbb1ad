"""bench.perf_codec: the codec benchmark runs and prints each per-period frame; a bad count is refused."""

from __future__ import annotations

import pytest

from bench import perf_codec


def test_it_prints_every_per_period_frame(capsys: pytest.CaptureFixture[str]) -> None:
    assert perf_codec.main(["--number", "20"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("frame") and "[us per call]" in lines[0]
    assert [line.split()[0] for line in lines[1:]] == list(perf_codec.frames())
    assert all(len(line.split()) == 7 and all(float(x) > 0 for x in line.split()[1:]) for line in lines[1:])


def test_a_count_below_one_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        perf_codec.main(["--number", "0"])
    assert exc.value.code == 2 and "--number 0: expected a positive count" in capsys.readouterr().err
