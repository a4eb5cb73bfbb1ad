"""Figures drawn in worker processes (bench.figure_workers) are the figures drawn in the run's process."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from bench.figure_workers import FigureWorkers, load_trace
from bench.figures import write_figures
from bench.runner import _save_trace
from tests.bench.test_figures import synthetic_trace

EVENTS = [(0.5, "lift"), (1.5, "state LEVITATING"), (2.4, "land")]


def pixels(path: Path) -> np.ndarray:
    return np.asarray(Image.open(path))


def test_workers_draw_the_same_pixels_and_fall_back_on_a_stale_trace(tmp_path: Path) -> None:
    trace = synthetic_trace(3000)
    npz = tmp_path / "trace.npz"
    _save_trace(npz, trace)
    assert load_trace(npz).length == trace.length
    here = write_figures(trace, tmp_path / "here", title="t", events=EVENTS, controller_kind="pose")
    with FigureWorkers(2) as workers:
        there = workers.draw(npz, trace, tmp_path / "staging", title="t", events=EVENTS,
                             controller_kind="pose").write(tmp_path / "there")
        assert [p.name for p in there] == [p.name for p in here] and len(here) >= 6
        for a, b in zip(here, there, strict=True):
            assert np.array_equal(pixels(a), pixels(b)), a.name
        assert not (tmp_path / "staging").exists()
    # the file no longer holds the run's rows (a rewrite that failed): drawn from the run's own trace
    trace.length -= 100
    with FigureWorkers(1) as workers:
        stale = workers.draw(npz, trace, tmp_path / "staging2", title="t", events=EVENTS,
                             controller_kind="pose").write(tmp_path / "stale")
    assert [p.name for p in stale] == [p.name for p in here]
    whole = [p.name for p in here].index("lift_landing.png")            # (the figure of the whole run)
    short = write_figures(trace, tmp_path / "short", title="t", events=EVENTS, controller_kind="pose")
    assert np.array_equal(pixels(stale[whole]), pixels(short[whole]))
    assert not np.array_equal(pixels(stale[whole]), pixels(here[whole]))
