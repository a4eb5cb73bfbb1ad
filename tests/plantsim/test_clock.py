"""The real-time emulator's plant time and its overruns (plantsim/clock.py), fed explicit wall times."""

from __future__ import annotations

import pytest

from plantsim.clock import PlantClock

PERIOD = 1e-3


def _ticks(clock: PlantClock, walls: list[float]) -> list[float]:
    return [clock.plant_time(w)[0] for w in walls]


def test_without_overruns_plant_time_is_wall_time_since_the_start() -> None:
    clock = PlantClock(PERIOD, 3 * PERIOD, "pause")
    clock.start(100.0, 2.5)
    walls = [100.0 + k * 0.9e-3 for k in range(1, 50)]
    assert _ticks(clock, walls) == pytest.approx([2.5 + w - 100.0 for w in walls], abs=1e-12)
    assert clock.overruns == 0 and clock.paused_s == 0.0


def test_pause_drops_the_gap_beyond_one_period_and_counts_it() -> None:
    clock = PlantClock(PERIOD, 3 * PERIOD, "pause")
    clock.start(0.0, 0.0)
    clock.plant_time(1e-3)
    t, overrun = clock.plant_time(1e-3 + 0.087)     # the host stopped the emulator for 87 ms
    assert overrun is not None and overrun.gap_s == pytest.approx(0.087)
    assert overrun.paused_s == pytest.approx(0.086)
    assert t == pytest.approx(2e-3)                  # one period on, as a fixed-step simulator's late tick
    t2, again = clock.plant_time(1e-3 + 0.087 + 1e-3)
    assert again is None and t2 == pytest.approx(3e-3)
    assert clock.report() == {"policy": "pause", "overrun_s": 3e-3, "overruns": 1, "paused_s": 0.086,
                              "longest_gap_s": 0.087, "first": [{"t_s": 0.002, "gap_s": 0.087, "paused_s": 0.086}]}


def test_run_on_integrates_through_the_gap_but_still_counts_it() -> None:
    clock = PlantClock(PERIOD, 3 * PERIOD, "run-on")
    clock.start(0.0, 0.0)
    t, overrun = clock.plant_time(0.05)
    assert overrun is not None and overrun.paused_s == 0.0 and t == pytest.approx(0.05)
    assert clock.overruns == 1 and clock.longest_gap_s == pytest.approx(0.05)


def test_a_gap_at_the_threshold_is_not_an_overrun() -> None:
    clock = PlantClock(PERIOD, 3 * PERIOD, "pause")
    clock.start(0.0, 0.0)
    assert clock.plant_time(2.9e-3)[1] is None
    assert clock.plant_time(2.9e-3 + 3.1e-3)[1] is not None


@pytest.mark.parametrize(("period", "overrun", "policy", "match"), [
    (0.0, 3e-3, "pause", "period_s"), (1e-3, 1e-3, "pause", "overrun_s"), (1e-3, 3e-3, "skip", "policy 'skip'"),
])
def test_bad_parameters_are_named(period: float, overrun: float, policy: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        PlantClock(period, overrun, policy)  # type: ignore[arg-type]


def test_reading_before_the_start_is_refused() -> None:
    with pytest.raises(RuntimeError, match="before start"):
        PlantClock(PERIOD, 3 * PERIOD).plant_time(1.0)
