"""Tests for bench.figures on synthetic traces: which figures, valid data only, decimation, event labels."""

from __future__ import annotations

from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.figure_check import EVENT_STRIP_GID, layout_problems
from bench.figures import COLUMNS, build_figures, decimate, merge_events, place_labels, write_figures
from bench.trace import N_MAGNETS, Trace
from controller.statemachine import State

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
ALWAYS = ["pose", "lift_landing", "gaps", "currents", "forces"]


def synthetic_trace(n: int = 3000, *, travel: bool = True, fault_at: float | None = None) -> Trace:
    """A run with the real shapes: on the pads, a lift ramp, a hover with a few um of noise, a landing;
    optionally a move of 0.5 m and a FAULT (loop off, the estimate diverging to 1e12 as the real one did)."""
    tr = Trace.allocate(n + 500)
    dt = 1e-3 * (45_000 / n if n < 45_000 else 1.0)
    t = np.arange(n) * dt
    span = t[-1]
    lift0, lift1, land0, land1 = 0.1 * span, 0.2 * span, 0.8 * span, 0.9 * span
    ramp = np.clip((t - lift0) / (lift1 - lift0), 0, 1) - np.clip((t - land0) / (land1 - land0), 0, 1)
    z_ref = -5e-3 * (1 - ramp)
    rng = np.random.default_rng(1)
    tr.t[:n] = t
    tr.z_ref[:n] = z_ref
    tr.z[:n] = z_ref + 3e-6 * rng.standard_normal(n)
    tr.z_hat[:n] = tr.z[:n] + 1e-6 * rng.standard_normal(n)
    tr.roll[:n] = 2e-6 * rng.standard_normal(n)
    tr.roll_hat[:n] = tr.roll[:n] * 1.1
    tr.pitch[:n] = 1e-6 * rng.standard_normal(n)
    tr.pitch_hat[:n] = tr.pitch[:n]
    state = np.full(n, int(State.IDLE))
    state[(t >= lift0) & (t < lift1)] = int(State.LIFTING)
    state[(t >= lift1) & (t < land0)] = int(State.LEVITATING)
    state[(t >= land0) & (t < land1)] = int(State.LANDING)
    x = np.zeros(n)
    if travel:
        move = (t >= 0.3 * span) & (t < 0.6 * span)
        state[move] = int(State.TRAVELLING)
        s = np.clip((t - 0.3 * span) / (0.3 * span), 0, 1)
        x = 0.5 * (10 * s**3 - 15 * s**4 + 6 * s**5)
    tr.x_cg[:n] = x
    k = np.arange(N_MAGNETS)
    tr.gap[:n] = 5e-3 - tr.z[:n, None] + 1e-5 * np.sin(k[None, :])
    tr.gap_meas[:n] = tr.gap[:n] + 2e-6
    tr.current[:n] = np.where(state[:, None] != int(State.IDLE), 2.1 + 0.1 * np.sin(k[None, :]), 0.0)
    tr.current_cmd[:n] = tr.current[:n]
    tr.force[:n] = 73.5 * (tr.current[:n] / 2.1) ** 2
    active = np.zeros((n, N_MAGNETS), dtype=bool)
    active[:, [0, 1, 2, 3, 10, 11, 12, 13]] = True
    if travel:
        half = t >= 0.45 * span
        active[half, 0] = active[half, 10] = False
        active[half, 4] = active[half, 14] = True
    tr.active[:n] = active
    tr.virt_f[:n] = 147.0
    tr.virt_fq[:n] = 0.0
    tr.virt_alpha[:n] = 0.0
    if fault_at is not None:
        after = t >= fault_at * span
        state[after] = int(State.FAULT)
        tr.z[:n][after] = -5e-3
        tr.z_hat[:n][after] = np.geomspace(1e-3, 1e12, after.sum())       # the diverging filter
        tr.roll_hat[:n][after] = -np.geomspace(1e-3, 1e16, after.sum())
        tr.current[:n][after] = 0.0
    tr.state[:n] = state.astype(np.int8)
    tr.length = n
    return tr


def _assert_png(path: Path) -> None:
    assert path.is_file()
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    assert img.shape[0] >= 300 and img.shape[1] >= 400
    assert float(np.ptp(img[..., :3])) > 0.5  # not a blank canvas


def test_write_figures_writes_the_figures_of_a_run_that_travels(tmp_path: Path) -> None:
    paths = write_figures(synthetic_trace(), tmp_path / "figs", title="synthetic",
                          events=[(4.5, "lift"), (20.0, "move +0.500 m"), (99.0, "outside the span")],
                          controller_kind="proposed")
    assert [p.stem for p in paths] == [*ALWAYS, "travel"]
    for p in paths:
        _assert_png(p)


def test_travel_only_when_the_tray_travels_virtual_inputs_only_for_the_pose_controller(tmp_path: Path) -> None:
    tr = synthetic_trace(travel=False)
    for kind, expected in (("proposed", ALWAYS), ("pd", ALWAYS), ("pose", [*ALWAYS, "virtual_inputs"])):
        assert [n for n, _ in build_figures(tr, title="x", controller_kind=kind, only={"nothing"})] == []
        names = [n for n, _ in build_figures(tr, title="x", controller_kind=kind, only={"travel", "virtual_inputs"})]
        assert names == [n for n in expected if n in ("travel", "virtual_inputs")]


def test_virtual_inputs_are_not_drawn_while_on_the_pads() -> None:
    tr = synthetic_trace(travel=False).view()
    figs = dict(build_figures(tr, title="x", controller_kind="pose", only={"virtual_inputs"}))
    ax_f = next(ax for ax in figs["virtual_inputs"].axes if ax.get_ylabel() == "F [N]")
    x, y = (np.concatenate([ln.get_xdata() for ln in ax_f.get_lines() if len(ln.get_xdata()) > 2]),
            np.concatenate([ln.get_ydata() for ln in ax_f.get_lines() if len(ln.get_xdata()) > 2]))
    on_pads = (x < tr.t[tr.state == int(State.LIFTING)][0]) | (x > tr.t[tr.state == int(State.LANDING)][-1] + 0.01)
    assert on_pads.any() and np.isnan(y[on_pads]).all()


def _data_lines(ax: object) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(np.asarray(ln.get_xdata(), float), np.asarray(ln.get_ydata(), float))
            for ln in ax.get_lines() if len(ln.get_xdata()) > 2]  # type: ignore[attr-defined]


def test_pose_draws_the_deviation_while_levitating_in_um() -> None:
    tr = synthetic_trace(travel=False).view()
    fig = dict(build_figures(tr, title="x", only={"pose"}))["pose"]
    heave = next(ax for ax in fig.axes if ax.get_ylabel().startswith("heave"))
    lo, hi = heave.get_ylim()
    assert -30 < lo < 0 < hi < 30                       # a few um, not the 5000 um of the lift
    t_lev = tr.t[tr.state == int(State.LEVITATING)]
    x0, x1 = heave.get_xlim()
    dt = float(tr.t[1] - tr.t[0])
    assert x0 == pytest.approx(t_lev[0]) and x1 == pytest.approx(t_lev[-1] + 1.5 * dt)   # (+ the change)


def test_after_a_fault_the_axes_never_scale_to_the_diverged_estimate() -> None:
    """The estimate diverges to 1e12 after a FAULT (the loop is off): every axes keeps a physical scale."""
    tr = synthetic_trace(travel=False, fault_at=0.5)
    for name, fig in build_figures(tr, title="fault"):
        for ax in fig.axes:
            if ax.get_gid() == EVENT_STRIP_GID:
                continue
            lo, hi = ax.get_ylim()
            assert np.isfinite([lo, hi]).all()
            assert max(abs(lo), abs(hi)) < 1e4, (name, ax.get_ylabel(), lo, hi)
            for _, y in _data_lines(ax):
                finite = y[np.isfinite(y)]
                assert finite.size == 0 or np.abs(finite).max() < 1e4, (name, ax.get_ylabel())
        assert layout_problems(fig) == [], name


def test_an_estimate_that_leaves_the_truth_while_the_loop_is_on_is_masked_and_named() -> None:
    tr = synthetic_trace(travel=False)
    lev = np.flatnonzero(tr.state[: tr.length] == int(State.LEVITATING))
    tr.pitch_hat[lev[len(lev) // 2]:lev[-1]] = 0.03         # 30 mrad: inside the envelope, far off the truth
    fig = dict(build_figures(tr, title="x", only={"pose"}))["pose"]
    pitch = next(ax for ax in fig.axes if ax.get_ylabel().startswith("pitch"))
    assert abs(pitch.get_ylim()[1]) < 1.0                  # mrad of noise, not 30
    assert "masked from" in pitch.get_title(loc="right")


def test_all_nan_signals_do_not_crash(tmp_path: Path) -> None:
    tr = Trace.allocate(10)
    tr.t[:3] = [0.0, 0.001, 0.002]
    tr.length = 3
    paths = write_figures(tr, tmp_path, title="empty")
    assert [p.stem for p in paths] == ALWAYS
    for p in paths:
        _assert_png(p)


@pytest.mark.parametrize("n", [0, 1])
def test_short_trace_raises(tmp_path: Path, n: int) -> None:
    tr = synthetic_trace(50)
    tr.length = n
    with pytest.raises(ValueError, match=rf"trace has {n} rows; need at least 2 to plot"):
        write_figures(tr, tmp_path / "x", title="short")
    assert not (tmp_path / "x").exists()


def test_decimate_to_pixel_columns_keeps_spikes_and_order() -> None:
    n = 45_000
    t = np.arange(n) * 1e-3
    y = np.zeros((n, 2))
    y[12_345, 0] = 7.0
    y[30_001, 1] = -3.0
    y[100:200, 1] = np.nan
    y[40_000:41_000, :] = np.nan                         # a whole gap: several all-NaN columns
    xs, ys = decimate(t, y)
    assert xs.shape == ys.shape
    assert ys.shape[0] <= 2 * COLUMNS                    # a min/max pair per pixel column at most
    assert np.nanmax(ys[:, 0]) == 7.0 and xs[np.nanargmax(ys[:, 0]), 0] == t[12_345]
    assert np.nanmin(ys[:, 1]) == -3.0 and xs[np.nanargmin(ys[:, 1]), 1] == t[30_001]
    assert np.all(np.diff(xs[:, 0]) >= 0)
    gap = (xs[:, 0] > 40.05) & (xs[:, 0] < 40.95)
    assert gap.any() and np.isnan(ys[gap]).all()         # the line breaks where there is no data
    x1, y1 = decimate(t[:100], y[:100, 0])
    assert y1.shape == (100,) and x1.shape == (100,)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 100.0), st.integers(1, 60)), min_size=1, max_size=14))
def test_event_labels_never_overlap_and_no_line_runs_through_a_label(events: list[tuple[float, int]]) -> None:
    """Whatever the events, the placement keeps labels apart, inside the strip, and off every event line."""
    x0, x1, pad, gap = 100.0, 1000.0, 6.0, 6.0
    events = sorted(events)
    pxs = [x0 + (x1 - x0) * t / 100.0 for t, _ in events]
    variants = [[("a" * n, 6.0 * n), ("a" * min(n, 8) + "…", 6.0 * min(n, 8) + 6.0)] for _, n in events]
    placed = place_labels(pxs, variants, (x0, x1), pad=pad, gap=gap, rows=3)
    assert len(placed) == len(events)
    ok = [(px, p) for px, p in zip(pxs, placed, strict=True) if p is not None]
    for px, p in ok:
        assert x0 <= p.a and p.b <= x1
        assert (p.a >= px) if p.side > 0 else (p.b <= px)             # beside its own line
    for i, (px, p) in enumerate(ok):
        for qx, q in ok[i + 1:]:
            if p.row == q.row:
                assert p.b + gap <= q.a or q.b + gap <= p.a            # apart in one row
            if q.row >= p.row:
                assert not p.a - gap <= qx <= p.b + gap                # q's line passes p's row
            if p.row >= q.row:
                assert not q.a - gap <= px <= q.b + gap
    # every event that fits alone somewhere is labelled when the strip is otherwise empty
    alone = place_labels(pxs[:1], variants[:1], (x0, x1), pad=pad, gap=gap, rows=3)
    assert alone[0] is not None or variants[0][-1][1] + pad > (x1 - x0)


def test_events_at_one_time_share_a_label_and_labels_are_tidied() -> None:
    merged = merge_events([(1.0, "lift"), (1.0, "levitate"), (1.0, "state LIFTING"), (2.5, "state LEVITATING"),
                           (0.0, "bench up: CONTROLLER, GAP_LEFT, GAP_RIGHT, COIL_LEFT, COIL_RIGHT"),
                           (9.0, "outside")], (0.0, 5.0), 0.01)
    assert merged == [(0.0, "bench up"), (1.0, "lift · levitate · LIFTING"), (2.5, "LEVITATING")]
