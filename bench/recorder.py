"""The one module that knows Rerun: the run's recording (``DIR/telemetry.rrd``), the live viewer, the blueprint.

The recorder is its own process (``python -m bench.recorder``, started by the orchestrator): it subscribes
to every topic of the bench (``maglev/<bench-id>/**``), keeps what arrives in per-topic buffers, and every
``FLUSH_S`` sends them to Rerun as columns (``send_columns``), so a 1 kHz run is recorded whole without a
log call per sample, and nothing of it runs inside a control loop. At ``mil`` the runner writes the same
recording from the run's trace (:func:`write_trace_recording`).

Entity paths mirror the nodes (README "Telemetry" lists them with units); the 3D scene (``world/...``) is
decimated to ``telemetry.scene_rate_hz`` (50 Hz by default) and drawn with the vertical axis exaggerated
``VERTICAL_EXAGGERATION`` times (a 5 mm gap under a 1 m tray is invisible at true scale).
Rerun's analytics are off: the recorder and any viewer it starts run with their own XDG config whose
``rerun/analytics.json`` disables them (the user's own Rerun settings are not touched).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import queue
import shutil
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import rerun as rr
import rerun.blueprint as rrb

from bench.config import BenchConfig, TelemetryConfig, load_config
from bench.errors import ViewerError
from bench.params import plant_params
from bench.records import write_cpu_report
from bench.startup import add_wait_go, wait_for_go
from bench.stop_signal import StopFlag, StopSignal, stop_on
from bench.telemetry_schema import (
    BATCH_TOPICS,
    EMS_BATCH_TOPICS,
    PayloadError,
    decode_batch,
    decode_json,
    encode_json,
)
from bench.trace import N_MAGNETS
from controller.statemachine import State

FLUSH_S = 0.25
FILE_CHUNK_S = 2.0
LIVE_FLUSH_S = 2.0
LIVE_WINDOW_S = 30.0      # the live viewer's plots: the last 30 s of bench time
TIMELINE = "bench_time"
VERTICAL_EXAGGERATION = 20.0
APPLICATION_ID = "maglev-bench"
ANALYTICS_CONFIG_DIR = Path.home() / ".cache" / "maglev-bench" / "xdg-config"
FloatMatrix = npt.NDArray[np.float64]

MAGNET_NAMES = [f"{'L' if k < 10 else 'R'}#{k % 10 + 1}" for k in range(N_MAGNETS)]
TIMING_NAMES = ["decode", "control", "encode+send"]


def _mm(x: FloatMatrix) -> FloatMatrix:
    return x * 1e3


def _ident(x: FloatMatrix) -> FloatMatrix:
    return x


# topic -> [(entity path, first column, last column (exclusive), scale)]. The README lists these paths.
ENTITIES: Mapping[str, Sequence[tuple[str, int, int, float]]] = {
    "plant/pose": [("plant/pose/x_cg_m", 1, 2, 1.0), ("plant/pose/heave_mm", 2, 3, 1e3),
                   ("plant/pose/roll_mrad", 3, 4, 1e3), ("plant/pose/pitch_mrad", 4, 5, 1e3)],
    "plant/gap": [("plant/gap_mm", 1, 21, 1e3)],
    "plant/current": [("plant/current_a", 1, 21, 1.0)],
    "plant/force": [("plant/force_n", 1, 21, 1.0)],
    "sensors/gap": [("sensors/gap_mm", 1, 21, 1e3)],
    "sensors/position": [("sensors/position_m", 1, 2, 1.0)],
    "controller/estimate": [("controller/estimate/heave_mm", 1, 2, 1e3),
                            ("controller/estimate/roll_mrad", 2, 3, 1e3),
                            ("controller/estimate/pitch_mrad", 3, 4, 1e3),
                            ("controller/estimate/heave_ref_mm", 4, 5, 1e3)],
    "controller/virtual": [("controller/virtual/force_n", 1, 2, 1.0),
                           ("controller/virtual/pitch_force_n", 2, 3, 1.0),
                           ("controller/virtual/roll_split", 3, 4, 1.0)],
    "controller/command": [("controller/command_a", 1, 21, 1.0)],
    "controller/active": [("controller/active", 1, 21, 1.0)],
    "controller/state": [("controller/state", 1, 2, 1.0)],
    "controller/timing": [("controller/timing/period_ms", 1, 2, 1e3), ("controller/timing/latency_ms", 2, 3, 1e3),
                          ("controller/timing/missing_samples", 3, 4, 1.0),
                          ("controller/timing/cpu_us", 4, 7, 1e6)],
}
STATUS_ENTITIES = ("nodes/coil_current_a",)


def documented_entities(level: str) -> list[str]:
    """The entity paths with samples over time that every recording of this level holds (``mil`` has no
    loop timing, position node or node status). ``world/track`` is static; ``events/plant`` appears when
    the plant has something to say (a move, a load, an injected fault)."""
    paths = [p for topic, ents in ENTITIES.items() for p, *_ in ents
             if level != "mil" or topic not in ("controller/timing", "sensors/position")]
    paths += ["world/magnets", "world/tray", "events/bench", "events/controller"]
    return paths if level == "mil" else [*paths, *STATUS_ENTITIES]


def analytics_off_env() -> dict[str, str]:
    """The environment for a Rerun process with analytics disabled, without touching the user's config."""
    cfg_dir = ANALYTICS_CONFIG_DIR / "rerun"
    cfg_dir.mkdir(parents=True, exist_ok=True)
    cfg_file = cfg_dir / "analytics.json"
    if not cfg_file.exists():
        data_dir = ANALYTICS_CONFIG_DIR.parent / "rerun-analytics-data"
        cfg_file.write_text(json.dumps({"analytics_enabled": False, "analytics_id": uuid.uuid4().hex,
                                        "metadata": {}, "config_file_path": str(cfg_file),
                                        "data_dir_path": str(data_dir)}))
    return {**os.environ, "XDG_CONFIG_HOME": str(ANALYTICS_CONFIG_DIR)}


def _side_colors() -> list[list[int]]:
    """One colour per magnet: the left side in blues, the right side in oranges, darker to lighter along
    the track (so a side and a position can be told apart in a 20-series plot)."""
    out = []
    for k in range(N_MAGNETS):
        f = (k % 10) / 9.0
        out.append([int(30 + 90 * f), int(90 + 110 * f), int(200 + 55 * f)] if k < 10 else
                   [int(200 + 55 * f), int(90 + 110 * f), int(20 + 60 * f)])
    return out


# entity path -> (series names, line width); the names say what each line is and its unit. Paths with 20
# series name the magnets; the blueprint hides those legends (hovering a line names it).
SERIES: Mapping[str, tuple[tuple[str, ...], float]] = {
    "plant/pose/x_cg_m": (("x truth [m]",), 1.5),
    "plant/pose/heave_mm": (("heave truth [mm]",), 1.5),
    "plant/pose/roll_mrad": (("roll truth [mrad]",), 1.5),
    "plant/pose/pitch_mrad": (("pitch truth [mrad]",), 1.5),
    "plant/gap_mm": (tuple(f"{m} true gap [mm]" for m in MAGNET_NAMES), 1.5),
    "plant/current_a": (tuple(f"{m} current [A]" for m in MAGNET_NAMES), 1.5),
    "plant/force_n": (tuple(f"{m} force [N]" for m in MAGNET_NAMES), 1.5),
    "sensors/gap_mm": (tuple(f"{m} sensor gap [mm]" for m in MAGNET_NAMES), 0.75),
    "sensors/position_m": (("x encoder [m]",), 1.0),
    "controller/estimate/heave_mm": (("heave estimate [mm]",), 1.0),
    "controller/estimate/roll_mrad": (("roll estimate [mrad]",), 1.0),
    "controller/estimate/pitch_mrad": (("pitch estimate [mrad]",), 1.0),
    "controller/estimate/heave_ref_mm": (("heave reference [mm]",), 1.0),
    "controller/virtual/force_n": (("F, total lift [N]",), 1.5),
    "controller/virtual/pitch_force_n": (("F_q, pitch pair [N]",), 1.5),
    "controller/virtual/roll_split": (("alpha, roll split [1]",), 1.5),
    "controller/command_a": (tuple(f"{m} set-point [A]" for m in MAGNET_NAMES), 0.75),
    "controller/active": (tuple(f"{m} active [0/1]" for m in MAGNET_NAMES), 1.0),
    "controller/timing/period_ms": (("loop period [ms]",), 1.0),
    "controller/timing/latency_ms": (("SYNC-to-command latency [ms]",), 1.0),
    "controller/timing/missing_samples": (("samples missing at the deadline [count]",), 1.0),
    "controller/timing/cpu_us": (tuple(f"{n} [us]" for n in TIMING_NAMES), 1.0),
    "controller/state": ((" ".join(f"{s.value}={s.name}" for s in State),), 1.5),
    "nodes/coil_current_a": (tuple(f"{m} measured by its driver [A]" for m in MAGNET_NAMES), 1.0),
}

# The plots of the blueprint: (title with the unit of its y axis, entity paths, legend corner or None for
# no legend). Every series name of a plot's entities (SERIES) carries that unit (tested).
PLOT_VIEWS: Sequence[tuple[str, tuple[str, ...], str | None]] = (
    ("Gaps [mm] (true, sensor)", ("plant/gap_mm", "sensors/gap_mm"), None),
    ("Currents [A] (actual, set-point)", ("plant/current_a", "controller/command_a"), None),
    ("Magnet forces [N]", ("plant/force_n",), None),
    ("Heave [mm]", ("plant/pose/heave_mm", "controller/estimate/heave_mm", "controller/estimate/heave_ref_mm"),
     "LeftBottom"),
    ("Roll, pitch [mrad]", ("plant/pose/roll_mrad", "plant/pose/pitch_mrad", "controller/estimate/roll_mrad",
                            "controller/estimate/pitch_mrad"), "LeftTop"),
    ("Virtual forces [N]: F (total lift), F_q (pitch pair)",
     ("controller/virtual/force_n", "controller/virtual/pitch_force_n"), None),
    ("Roll split alpha [1]", ("controller/virtual/roll_split",), None),
    ("Loop period, latency [ms]", ("controller/timing/period_ms", "controller/timing/latency_ms"), "LeftTop"),
    ("Controller CPU per stage [us]", ("controller/timing/cpu_us",), "LeftTop"),
    ("State", ("controller/state",), "RightTop"),
)

# The camera of the 3D view: in front of the track and above it, looking at the middle of the tray's
# travel (x = 0.25 m: the tray spans -0.5..0.5 m at the start and 0..1 m after the 0.5 m move), so the
# tray sits in the middle of the view and the magnets' labels read left to right.
EYE_POSITION_M = (0.25, -2.3, 1.25)
EYE_TARGET_M = (0.25, 0.0, -0.12)


def blueprint(window_s: float | None = None, absent: Collection[str] = ()) -> rrb.Blueprint:
    """What operators look at: the tray over the track in 3D (left); gaps, currents, forces, heave, roll
    and pitch with estimates, the virtual inputs, the loop's timing and the state (right); the event log
    across the bottom. Each plot has one unit on its y axis; the 20-magnet plots hide their legends (a legend of 20
    or 40 names covers half the plot), the others keep theirs in the corner their data leave free.
    ``window_s`` (the live viewer's): the plots show the last ``window_s`` of bench time before the cursor,
    so a long session does not redraw its whole history every frame; the recording's shows the whole run.
    ``absent``: entity paths the recording will not hold (at ``mil`` the loop's timing: there is no loop);
    a plot of only those is left out rather than drawn empty."""
    hidden = rrb.PlotLegend(visible=False)
    window = None if window_s is None else rrb.VisibleTimeRange(
        TIMELINE, start=rrb.TimeRangeBoundary.cursor_relative(seconds=-window_s),
        end=rrb.TimeRangeBoundary.cursor_relative())

    def series(name: str, *paths: str, legend: rrb.PlotLegend | None = None) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(name=name, contents=list(paths), plot_legend=legend, time_ranges=window)

    def view(title: str, paths: Sequence[str], corner: str | None) -> rrb.TimeSeriesView:
        legend = hidden if corner is None else rrb.PlotLegend(getattr(rrb.Corner2D, corner))
        return series(title, *paths, legend=legend)

    views = {i: view(*v) for i, v in enumerate(PLOT_VIEWS) if not set(v[1]) <= set(absent)}

    def cell(*which: int) -> rrb.TimeSeriesView | rrb.Vertical | None:
        kept = [views[i] for i in which if i in views]
        return None if not kept else kept[0] if len(kept) == 1 else rrb.Vertical(*kept)

    # (grid cells: the two virtual-input plots share one, the two timing plots another)
    cells = [cell(0), cell(1), cell(2), cell(3), cell(4), cell(5, 6), cell(7, 8), cell(9)]
    plots = rrb.Grid(*(c for c in cells if c is not None), grid_columns=3)
    scene = rrb.Spatial3DView(
        name=f"Tray over the track (vertical x{VERTICAL_EXAGGERATION:g})", origin="world",
        eye_controls=rrb.EyeControls3D(position=EYE_POSITION_M, look_target=EYE_TARGET_M, eye_up=(0.0, 0.0, 1.0)),
        # No ground grid: the track's magnets are the reference the eye needs, and the grid's shader is
        # the costliest thing in the viewer without a GPU (tests/perf_liveview.py: the web viewer on
        # SwiftShader drew 0.8 frames/s of this view with it, 30 without, and fell a minute behind).
        line_grid=rrb.LineGrid3D(visible=False))
    events = rrb.TextLogView(name="Events", origin="events",
                             columns=rrb.TextLogColumns(timeline_columns=[TIMELINE],
                                                        text_log_columns=["loglevel", "body"]))
    # The event log spans the window's width at the bottom: its rows are long ("bench up: CONTROLLER, ...").
    return rrb.Blueprint(
        rrb.Vertical(rrb.Horizontal(scene, plots, column_shares=[2, 3]), events, row_shares=[4, 1]),
        collapse_panels=True)


# --- the EMS rig (bench.ems_can): one magnet under a rail ----------------------------------------------
EMS_ENTITIES: Mapping[str, Sequence[tuple[str, int, int, float]]] = {
    "plant/magnet": [("plant/gap_mm", 1, 2, 1e3), ("plant/vel_mm_s", 2, 3, 1e3), ("plant/flux_mwb", 3, 4, 1e3),
                     ("plant/current_a", 4, 5, 1.0), ("plant/force_n", 5, 6, 1.0), ("plant/voltage_v", 6, 7, 1.0),
                     ("plant/mass_kg", 7, 8, 1.0), ("plant/rail_mm", 8, 9, 1e3)],
    "controller/magnet": [("controller/gap_meas_mm", 1, 2, 1e3), ("controller/current_meas_a", 2, 3, 1.0),
                          ("controller/voltage_cmd_v", 3, 4, 1.0), ("controller/u_m_s3", 4, 5, 1.0),
                          ("controller/y3_m_s2", 5, 6, 1.0), ("controller/vel_hat_mm_s", 6, 7, 1e3),
                          ("controller/integral_mm_s", 7, 8, 1e3)],
    "controller/loop": [("controller/timing/period_ms", 1, 2, 1e3), ("controller/timing/latency_ms", 2, 3, 1e3),
                        ("controller/timing/missing_samples", 3, 4, 1.0)],
}
EMS_SERIES: Mapping[str, tuple[tuple[str, ...], float]] = {
    "plant/gap_mm": (("true gap [mm]",), 1.5),
    "plant/vel_mm_s": (("true velocity [mm/s]",), 1.5),
    "plant/flux_mwb": (("flux [mWb]",), 1.5),
    "plant/current_a": (("true current [A]",), 1.5),
    "plant/force_n": (("magnet force [N]",), 1.5),
    "plant/voltage_v": (("applied voltage [V]",), 1.5),
    "plant/mass_kg": (("suspended mass [kg]",), 1.5),
    "plant/rail_mm": (("rail position [mm]",), 1.5),
    "controller/gap_meas_mm": (("measured gap [mm]",), 1.0),
    "controller/current_meas_a": (("measured current [A]",), 1.0),
    "controller/voltage_cmd_v": (("voltage command [V]",), 1.0),
    "controller/u_m_s3": (("chain input u [m/s^3]",), 1.0),
    "controller/y3_m_s2": (("acceleration estimate y3 [m/s^2]",), 1.0),
    "controller/vel_hat_mm_s": (("velocity estimate [mm/s]",), 1.0),
    "controller/integral_mm_s": (("integral state [mm/s]",), 1.0),
    "controller/timing/period_ms": (("loop period [ms]",), 1.0),
    "controller/timing/latency_ms": (("SYNC-to-command latency [ms]",), 1.0),
    "controller/timing/missing_samples": (("sample missing at the deadline [count]",), 1.0),
}
EMS_PLOT_VIEWS: Sequence[tuple[str, tuple[str, ...], str | None]] = (
    ("Gap [mm] (true, measured)", ("plant/gap_mm", "controller/gap_meas_mm"), "RightTop"),
    ("Current [A] (true, measured)", ("plant/current_a", "controller/current_meas_a"), "RightTop"),
    ("Voltage [V] (commanded, applied)", ("controller/voltage_cmd_v", "plant/voltage_v"), "RightTop"),
    ("Velocity [mm/s] (true, estimate)", ("plant/vel_mm_s", "controller/vel_hat_mm_s"), "RightTop"),
    ("Magnet force [N]", ("plant/force_n",), "RightTop"),
    ("Flux [mWb]", ("plant/flux_mwb",), "RightTop"),
    ("Suspended mass [kg]", ("plant/mass_kg",), "RightTop"),
    ("Rail position [mm]", ("plant/rail_mm",), "RightTop"),
    ("Loop period, latency [ms]", ("controller/timing/period_ms", "controller/timing/latency_ms"), "LeftTop"),
)


def ems_blueprint(window_s: float | None = None, absent: Collection[str] = ()) -> rrb.Blueprint:
    """The EMS rig's view: gap, current, voltage, velocity, force, flux, the load and the rail, and the
    loop's timing, one unit per plot (``window_s`` as in :func:`blueprint`)."""
    window = None if window_s is None else rrb.VisibleTimeRange(
        TIMELINE, start=rrb.TimeRangeBoundary.cursor_relative(seconds=-window_s),
        end=rrb.TimeRangeBoundary.cursor_relative())
    views = [rrb.TimeSeriesView(name=title, contents=list(paths), time_ranges=window,
                                plot_legend=rrb.PlotLegend(getattr(rrb.Corner2D, corner or "RightTop")))
             for title, paths, corner in EMS_PLOT_VIEWS if not set(paths) <= set(absent)]
    return rrb.Blueprint(rrb.Grid(*views, grid_columns=3), collapse_panels=True)


@dataclass(frozen=True)
class RecorderLayout:
    """What the recorder makes of one rig's telemetry: its batch topics (topic -> columns, for decoding),
    their entity paths (topic -> [(path, first column, last column (exclusive), scale)]), the series names
    (with units) of each path, the blueprint (``(window_s, absent)`` -> blueprint: ``absent`` the entity paths
    the recording will not hold, whose plots it leaves out), whether it draws the tray's 3D scene,
    and the topic whose rows count the periods recorded (the recorder's CPU report). A rig names its layout
    with ``bench.rigs.Rig.telemetry`` (a hook ``() -> RecorderLayout``)."""

    topics: Mapping[str, tuple[str, ...]]
    entities: Mapping[str, Sequence[tuple[str, int, int, float]]]
    series: Mapping[str, tuple[tuple[str, ...], float]]
    blueprint: Callable[[float | None, Collection[str]], rrb.Blueprint]
    scene: bool
    period_topic: str
    views: Sequence[tuple[str, tuple[str, ...], str | None]] = ()
    """The blueprint's plots (title, paths, legend corner): the series of one plot get distinct colours."""


TRAY_LAYOUT = RecorderLayout(topics=BATCH_TOPICS, entities=ENTITIES, series=SERIES, blueprint=blueprint,
                             scene=True, period_topic="controller/command", views=PLOT_VIEWS)
EMS_LAYOUT = RecorderLayout(topics=EMS_BATCH_TOPICS, entities=EMS_ENTITIES, series=EMS_SERIES,
                            blueprint=ems_blueprint, scene=False, period_topic="controller/magnet",
                            views=EMS_PLOT_VIEWS)

# matplotlib's first five: truth blue, the controller's view orange, as the PNG figures draw them
SERIES_PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189))


def series_colours(layout: RecorderLayout) -> dict[str, tuple[int, int, int]]:
    """A colour for each one-series path: within every plot its series in palette order (a path in two plots
    keeps its first), so no two lines of a plot share a colour (Rerun's own pick by path can)."""
    out: dict[str, tuple[int, int, int]] = {}
    for _, paths, _ in layout.views:
        single = [p for p in paths if len(layout.series.get(p, ((), 0.0))[0]) == 1]
        taken = {out[p] for p in single if p in out}
        free = [c for c in SERIES_PALETTE if c not in taken]
        for p in single:
            if p not in out:
                out[p] = free.pop(0) if free else SERIES_PALETTE[len(out) % len(SERIES_PALETTE)]
    return out


def tray_layout() -> RecorderLayout:
    """The tray rig's layout (its ``telemetry`` hook)."""
    return TRAY_LAYOUT


def ems_layout() -> RecorderLayout:
    """The EMS rig's layout (its ``telemetry`` hook)."""
    return EMS_LAYOUT


def layout_of(cfg: BenchConfig) -> RecorderLayout:
    """The layout the configuration's rig names (``bench.rigs.Rig.telemetry``)."""
    from bench.rigs import get_rig, hook

    # (no isinstance check: run as ``python -m bench.recorder`` this module is ``__main__``, the hook's is
    # ``bench.recorder``, and their classes differ)
    layout: RecorderLayout = hook(get_rig(cfg.rig).telemetry)()
    return layout


#: Topics telemetry.record_rate_hz decimates keeping every peak: the loop's timing (an overrun is one period;
#: each recorded sample is the maximum over its interval).
PEAK_TOPICS = frozenset({"controller/timing", "controller/loop"})
#: Step signals: every change is kept (with the row before it), whatever the rate.
STEP_TOPICS = frozenset({"controller/state", "controller/active"})


class RerunRecording:
    """One run's Rerun recording: the file sink (every sample), plus an optional live viewer.

    The live viewer gets its own stream of the same recording (same application and recording id: the
    viewer shows one recording) with the scalars decimated to ``telemetry.viewer_rate_hz`` (the first
    sample of each 1/rate interval of bench time) and the 3D scene, events and node status as recorded:
    a viewer that ingests every 1 kHz period of 170 series falls minutes behind (see
    ``tests/perf_liveview.py``), one that gets 50 of them a second keeps up. ``telemetry.rrd`` keeps the
    scalars at ``telemetry.record_rate_hz`` (100 Hz by default, on the same grid of bench time; every period
    when it is at or above the control rate, or with ``full_rate``): trace.parquet is the run's full-rate
    copy of them. The loop's timing keeps each interval's peak (:data:`PEAK_TOPICS`), the state and the
    active set every change (:data:`STEP_TOPICS`); the events, the nodes' status and the scene are recorded
    whole. ``layout``: the rig's topics, entities and blueprint (default:
    the tray's)."""

    def __init__(self, path: Path, cfg: BenchConfig, *, recording_id: str, viewer: str = "none",
                 viewer_url: str = "", viewer_port: int = 9876, web_viewer_port: int = 9090,
                 layout: RecorderLayout | None = None, full_rate: bool = False,
                 absent: Collection[str] = ()) -> None:
        self.path = path
        rate = cfg.telemetry.record_rate_hz
        #: scalar samples per second in the file (None: every period)
        self.record_rate_hz: float | None = None if full_rate or rate >= cfg.control.rate_hz else rate
        self._record_every_s = None if self.record_rate_hz is None else 1.0 / self.record_rate_hz
        self._record_next_s: dict[str, float] = {}
        self._file_pending: dict[str, list[FloatMatrix]] = {}
        self._last_step: dict[str, FloatMatrix] = {}
        #: bench time [s] of a topic's rows held before they go to the file as one chunk (a killed
        #: recorder's file lacks at most that much; trace.parquet, or the journals, have it)
        self.file_chunk_s = FILE_CHUNK_S
        #: why the file was left as written, not compacted (None: compacted, or not asked to be)
        self.compact_error: str | None = None
        self.layout = layout if layout is not None else TRAY_LAYOUT
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        self.rec.set_sinks(rr.FileSink(str(path)))
        self.live: rr.RecordingStream | None = None
        self.viewer: ServedViewer | None = None
        self.viewer_url: str | None = None
        if viewer in ("spawn", "serve"):
            # The viewer binary, bound to loopback, with analytics off; "serve" hosts gRPC and the web
            # viewer (http://127.0.0.1:9090) headless, "spawn" opens the native window (needs a display).
            self.viewer = ServedViewer(viewer_port, web_viewer_port if viewer == "serve" else None,
                                       die_with_parent=False)
            self.viewer_url = self.viewer.grpc_url
        elif viewer == "connect":
            if not viewer_url:
                raise ValueError("viewer 'connect' needs telemetry.viewer_url, e.g. rerun+http://127.0.0.1:9876/proxy")
            self.viewer_url = viewer_url
        elif viewer != "none":
            raise ValueError(f"viewer {viewer!r}: expected one of 'none', 'spawn', 'serve', 'connect'")
        if self.viewer_url is not None:
            self.live = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
            self.live.set_sinks(rr.GrpcSink(self.viewer_url))
        self.samples: dict[str, int] = {}
        self.live_samples: dict[str, int] = {}
        self._scene_every_s = 1.0 / cfg.telemetry.scene_rate_hz
        self._scene_next_s = 0.0
        self._live_every_s = 1.0 / cfg.telemetry.viewer_rate_hz
        self._live_next_s: dict[str, float] = {}
        self._pose_pending: list[FloatMatrix] = []
        self._current_pending: list[FloatMatrix] = []
        self._static(self.rec, cfg)
        self.rec.send_blueprint(self.layout.blueprint(None, absent))
        if self.live is not None:
            self._static(self.live, cfg)
            self.live.send_blueprint(self.layout.blueprint(LIVE_WINDOW_S, absent))

    def _decimated(self, topic: str, m: FloatMatrix, every_s: float) -> FloatMatrix:
        """The rows of a batch the file keeps at ``record_rate_hz``: the first of each interval (as the live
        viewer's); for :data:`PEAK_TOPICS` each interval's maximum of every column (at the time of its first
        row: an overrun or a late command still shows); for :data:`STEP_TOPICS` also every change and the
        row before it (the steps drawn where they happened)."""
        if topic in PEAK_TOPICS:
            slot = np.floor(m[:, 0] / every_s + 1e-6)
            starts = np.flatnonzero(np.concatenate([[True], slot[1:] != slot[:-1]]))
            peaks = np.fmax.reduceat(m, starts, axis=0)       # (NaN only where the interval has no value)
            peaks[:, 0] = m[starts, 0]
            return peaks
        pick = _decimate(m[:, 0], self._record_next_s.get(topic, 0.0), every_s)
        if pick.size:
            self._record_next_s[topic] = _next_slot(float(m[pick[-1], 0]), every_s)
        if topic in STEP_TOPICS:
            prev = self._last_step.get(topic)
            values = m[:, 1:]
            before = np.vstack([values[:1] if prev is None else prev[None, :], values[:-1]])
            changed = np.flatnonzero(np.any((values != before) & ~(np.isnan(values) & np.isnan(before)), axis=1))
            pick = np.union1d(pick, np.union1d(changed, changed[changed > 0] - 1)).astype(np.intp)
            self._last_step[topic] = values[-1].copy()
        return m[pick]

    def _flush_file(self, topic: str) -> None:
        """The rows of ``topic`` held for the file, sent as one chunk per entity (Rerun's per-chunk overhead,
        about a kilobyte, is what a 100 Hz recording would otherwise be made of)."""
        pending = self._file_pending.pop(topic, [])
        if pending:
            self._send_scalars(self.rec, self.layout.entities[topic], np.concatenate(pending), self.samples)

    def flush_file(self) -> None:
        """Everything held for the file, sent (at the end, or before a reader needs it)."""
        for topic in list(self._file_pending):
            self._flush_file(topic)

    def _streams(self) -> list[rr.RecordingStream]:
        return [self.rec] if self.live is None else [self.rec, self.live]

    def _static(self, rec: rr.RecordingStream, cfg: BenchConfig) -> None:
        if self.layout.scene:
            self._world(rec, cfg)
        colors = _side_colors()
        singles = series_colours(self.layout)
        for path, (names, width) in self.layout.series.items():
            if len(names) == N_MAGNETS:
                rec.log(path, rr.SeriesLines(names=list(names), colors=colors, widths=[width] * N_MAGNETS),
                        static=True)
            elif path in singles:
                rec.log(path, rr.SeriesLines(names=list(names), colors=[list(singles[path])], widths=[width]),
                        static=True)
            else:
                rec.log(path, rr.SeriesLines(names=list(names), widths=[width] * len(names)), static=True)

    def _world(self, rec: rr.RecordingStream, cfg: BenchConfig) -> None:
        """The tray's static 3D scene: the track's magnets and the tray."""
        p = plant_params(cfg)
        self._gap_nom_m = p.gap_nom_m
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        centers = np.column_stack([p.magnet_x_m, p.magnet_y_m, np.zeros(N_MAGNETS)])
        rec.log("world/track", rr.Boxes3D(centers=centers, half_sizes=[[0.06, 0.04, 0.02]] * N_MAGNETS,
                                          labels=MAGNET_NAMES, colors=[[90, 90, 90]] * N_MAGNETS,
                                          fill_mode="majorwireframe"), static=True)
        rec.log("world/magnets", rr.Boxes3D(centers=centers, half_sizes=[[0.05, 0.03, 0.015]] * N_MAGNETS,
                                            fill_mode="solid"), static=True)
        rec.log("world/tray", rr.Boxes3D(centers=[[0.0, 0.0, 0.0]],
                                         half_sizes=[[p.length_m / 2, p.width_m / 2, 0.004 * VERTICAL_EXAGGERATION]],
                                         colors=[[60, 130, 200]], fill_mode="solid"), static=True)

    # --- data --------------------------------------------------------------------------------------------
    def batch(self, topic: str, m: FloatMatrix) -> None:
        """One topic's matrix (column 0 = t_s) as columns of its entities: every row to the file, the rows
        at ``viewer_rate_hz`` to the live viewer."""
        ents = self.layout.entities.get(topic)
        if ents is None or m.shape[0] == 0:
            return
        m_file = m if self._record_every_s is None else self._decimated(topic, m, self._record_every_s)
        if m_file.shape[0]:
            pending = self._file_pending.setdefault(topic, [])
            pending.append(m_file)
            if float(m_file[-1, 0]) - float(pending[0][0, 0]) >= self.file_chunk_s:
                self._flush_file(topic)
        if self.live is not None:
            pick = _decimate(m[:, 0], self._live_next_s.get(topic, 0.0), self._live_every_s)
            if pick.size:
                self._live_next_s[topic] = _next_slot(float(m[pick[-1], 0]), self._live_every_s)
                self._send_scalars(self.live, ents, m[pick], self.live_samples)
        if not self.layout.scene:
            return
        if topic == "plant/pose":
            self._pose_pending.append(m)
        elif topic == "plant/current":
            self._current_pending.append(m)
        self._scene()

    @staticmethod
    def _send_scalars(rec: rr.RecordingStream, ents: Sequence[tuple[str, int, int, float]], m: FloatMatrix,
                      counts: dict[str, int]) -> None:
        t = rr.TimeColumn(TIMELINE, duration=m[:, 0])
        for path, c0, c1, scale in ents:
            values = m[:, c0:c1] * scale if scale != 1.0 else m[:, c0:c1]
            if c1 - c0 == 1:
                values = values[:, 0]
            rec.send_columns(path, indexes=[t], columns=rr.Scalars.columns(scalars=values))
            counts[path] = counts.get(path, 0) + m.shape[0]

    def _scene(self) -> None:
        """The 3D view at ``scene_rate_hz``: the tray's pose and the magnets coloured by current."""
        if not self._pose_pending or not self._current_pending:
            return
        pose = np.concatenate(self._pose_pending)
        cur = np.concatenate(self._current_pending)
        n = min(pose.shape[0], cur.shape[0])
        if n == 0:
            return
        self._pose_pending = [pose[n:]] if pose.shape[0] > n else []
        self._current_pending = [cur[n:]] if cur.shape[0] > n else []
        pose, cur = pose[:n], cur[:n]
        pick = _decimate(pose[:, 0], self._scene_next_s, self._scene_every_s)
        if pick.size == 0:
            return
        self._scene_next_s = _next_slot(float(pose[pick[-1], 0]), self._scene_every_s)
        t = rr.TimeColumn(TIMELINE, duration=pose[pick, 0])
        x, heave, roll, pitch = pose[pick, 1], pose[pick, 2], pose[pick, 3], pose[pick, 4]
        ex = VERTICAL_EXAGGERATION
        # The tray hangs under the magnets: its top at -(gap) below the magnet faces, exaggerated.
        translation = np.column_stack([np.nan_to_num(x), np.zeros_like(x),
                                       -(self._gap_nom_m - np.nan_to_num(heave)) * ex])
        quats = _quaternions(np.nan_to_num(roll) * ex, np.nan_to_num(pitch) * ex)
        colors = _current_colors(cur[pick, 1:])
        for rec in self._streams():
            rec.send_columns("world/tray", indexes=[t],
                             columns=rr.Transform3D.columns(translation=translation, quaternion=quats))
            rec.send_columns("world/magnets", indexes=[t],
                             columns=rr.Boxes3D.columns(colors=colors.reshape(-1, 4)).partition(
                                 [N_MAGNETS] * pick.size))
        for path in ("world/tray", "world/magnets"):
            self.samples[path] = self.samples.get(path, 0) + int(pick.size)

    def events(self, source: str, items: Iterable[Mapping[str, Any]]) -> None:
        rows = [e for e in items if isinstance(e.get("t_s"), int | float)]
        if not rows:
            return
        path = f"events/{source}"
        levels = ["ERROR" if e.get("kind") == "fault" else "INFO" for e in rows]
        texts = [f"{source} [{e.get('kind', '')}] {e.get('text', '')}" for e in rows]
        for rec in self._streams():
            rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=[float(e["t_s"]) for e in rows])],
                             columns=rr.TextLog.columns(text=texts, level=levels))
        self.samples[path] = self.samples.get(path, 0) + len(rows)

    def node_status(self, items: Sequence[Mapping[str, Any]]) -> None:
        rows = [e for e in items if isinstance(e.get("t_s"), int | float)]
        if not rows:
            return
        cur = np.array([[math.nan if v is None else float(v) for v in e.get("coil_current_a", [])] or
                        [math.nan] * N_MAGNETS for e in rows], dtype=float)
        if cur.shape[1] != N_MAGNETS:
            return
        for rec in self._streams():
            rec.send_columns("nodes/coil_current_a",
                             indexes=[rr.TimeColumn(TIMELINE, duration=[float(e["t_s"]) for e in rows])],
                             columns=rr.Scalars.columns(scalars=cur))
        self.samples["nodes/coil_current_a"] = self.samples.get("nodes/coil_current_a", 0) + len(rows)

    def close(self, keep_viewer: bool = False, compact: bool = True) -> None:
        """Flush and close the file and the live stream (and the viewer this recording started for
        ``serve``; a spawned native window stays open for the operator with ``keep_viewer``); with
        ``compact``, the file's chunks merged afterwards (:func:`compact_recording`; its error, if any, in
        :attr:`compact_error`)."""
        with contextlib.suppress(Exception):
            self.flush_file()
        with contextlib.suppress(Exception):
            self.rec.flush()
        with contextlib.suppress(Exception):
            self.rec.disconnect()
        if compact and self.path.exists():
            self.compact_error = compact_recording(self.path)
        if self.live is not None:
            with contextlib.suppress(Exception):
                self.live.flush(timeout_sec=LIVE_FLUSH_S)     # (a viewer that went away must not hold us)
            with contextlib.suppress(Exception):
                self.live.disconnect()
        if self.viewer is not None and not keep_viewer:
            self.viewer.stop()
            self.viewer = None


COMPACT_MAX_BYTES = 32 * 2**20
"""Larger recordings (a run of more than about five minutes at 100 Hz) are left as written: the optimizer
holds the whole file in memory (60 MB of RSS for the 4.6 MB of a 45 s run, 0.11 s), and the recorder's
finish waits for it (``COMPACT_TIMEOUT_S``, within the bench's ``bench.recording.RECORDER_FINISH_S``);
``rerun rrd optimize IN -o OUT`` compacts one by hand."""
COMPACT_TIMEOUT_S = 8.0


def compact_recording(path: Path, timeout_s: float = COMPACT_TIMEOUT_S,
                      max_bytes: int = COMPACT_MAX_BYTES) -> str | None:
    """Merge the chunks of a finished .rrd in place with Rerun's own optimizer (``rerun rrd optimize``,
    which keeps its blueprint and every row); returns None, or why the file was left as it was.

    The recorder writes the file in chunks of ``FILE_CHUNK_S`` per entity (what a killed recorder can lose)
    and the 3D scene as it arrives: about 960 chunks for a 45 s run, which the web viewer without a GPU drew
    at 0.9 frames/s, the compacted file (about 100 chunks, and a fifth smaller) at 16 (tests/perf_liveview.py's
    notes in docs/performance.md). Written to ``NAME.compacting`` beside it, fsynced, then renamed over it:
    a failure (a full disk, a killed process) leaves the written file whole and no partial one."""
    tmp = path.with_name(path.name + ".compacting")
    try:
        size, free = path.stat().st_size, shutil.disk_usage(path.parent).free
        if size > max_bytes:
            return f"{size} bytes, more than the {max_bytes} compacted after a run: left as written"
        if free < 2 * size:      # (the copy must not take the space the run's other records need)
            return f"{free} bytes free, fewer than twice the recording's {size}: left as written"
        done = subprocess.run([_rerun_cli(), "rrd", "optimize", "-o", str(tmp), str(path)], env=analytics_off_env(),
                              stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              timeout=timeout_s, check=False)
        if done.returncode != 0 or not tmp.exists() or tmp.stat().st_size == 0:
            tail = done.stderr.decode(errors="replace").strip().splitlines()[-1:] or [""]
            return f"rerun rrd optimize exited {done.returncode}: {tail[0][:300]}"
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
        return None
    except (OSError, subprocess.SubprocessError) as exc:
        return f"{type(exc).__name__}: {exc}"
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def _rerun_cli() -> str:
    """The viewer binary itself (not the ``rerun`` wrapper script, whose child would outlive a terminate)."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).with_name("rerun")
        if exe.exists():
            return str(exe)
    except ImportError:
        pass
    return "rerun"


def _wait_port(host: str, port: int, timeout_s: float, proc: subprocess.Popen[bytes] | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=0.2):
            return
        if proc is not None and proc.poll() is not None:
            raise ViewerError(f"the Rerun viewer exited with code {proc.returncode} before it listened on "
                              f"{host}:{port} (is the port in use?)")
        time.sleep(0.1)
    raise ViewerError(f"the Rerun viewer did not listen on {host}:{port} within {timeout_s:.0f} s")


class ServedViewer:
    """The Rerun viewer binary as a child process on 127.0.0.1: a gRPC proxy on ``grpc_port`` (what SDKs
    connect to and viewers read from), with ``web_port`` also the web viewer over HTTP; without it the
    native window (needs a display). ``paths``: recordings it loads and serves (``maglev-bench view``).
    It holds what it received in memory (``--server-memory-limit``) for viewers that connect late.

    ``die_with_parent``: SIGTERM when the thread that started it ends (PR_SET_PDEATHSIG), and in a process
    group of its own, so a Ctrl-C at the terminal reaches the command, which stops it by its PID."""

    def __init__(self, grpc_port: int, web_port: int | None, paths: Sequence[Path] = (), *,
                 die_with_parent: bool = True, memory_limit: str = "25%", start_timeout_s: float = 30.0) -> None:
        from drivers.hub import die_with_parent_preexec

        for port in (grpc_port, web_port):
            if port is not None and not _port_free("127.0.0.1", port):
                raise ViewerError(f"port {port} on 127.0.0.1 is in use (another viewer?): choose another one")
        argv = [_rerun_cli(), "--bind", "127.0.0.1", "--port", str(grpc_port), "--hide-welcome-screen"]
        if web_port is not None:
            argv += ["--serve-web", "--web-viewer-port", str(web_port), "--server-memory-limit", memory_limit]
        argv += [str(p) for p in paths]
        self.grpc_port, self.web_port = grpc_port, web_port
        self.proc: subprocess.Popen[bytes] | None = subprocess.Popen(
            argv, env=analytics_off_env(), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL, preexec_fn=die_with_parent_preexec(os.getpid()) if die_with_parent else None)
        try:
            _wait_port("127.0.0.1", grpc_port, start_timeout_s, self.proc)
            if web_port is not None:
                _wait_port("127.0.0.1", web_port, start_timeout_s, self.proc)
        except BaseException:
            self.stop()
            raise

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://127.0.0.1:{self.grpc_port}/proxy"

    @property
    def web_url(self) -> str | None:
        """The web viewer's page, opened on this viewer's gRPC stream."""
        if self.web_port is None:
            return None
        return (f"http://127.0.0.1:{self.web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{self.grpc_port}"
                f"%2Fproxy")

    def __enter__(self) -> ServedViewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def wait(self, timeout_s: float | None) -> bool:
        """Until the viewer exits or ``timeout_s`` (None: for ever) passes; True if it exited."""
        if self.proc is None:
            return True
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return False
        return True

    def stop(self) -> None:
        """SIGTERM by its PID, SIGKILL after 5 s, reaped."""
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        self.proc = None


def _port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _next_slot(t_s: float, every_s: float) -> float:
    """The start of the decimation interval after the one ``t_s`` is in (intervals k * every_s)."""
    return (math.floor(t_s / every_s + 1e-6) + 1) * every_s


def _decimate(t: FloatMatrix, next_s: float, every_s: float) -> npt.NDArray[np.intp]:
    """Indices of the first sample at or after ``next_s`` in each interval [k every_s, (k+1) every_s)
    (``t`` increasing): at most one sample per interval, on a fixed grid of bench time, so batches
    arriving in any split give the same picks."""
    t = np.asarray(t, dtype=float)
    ok = t >= next_s - 1e-9
    if not ok.any():
        return np.zeros(0, dtype=np.intp)
    slot = np.floor(t / every_s + 1e-6)
    idx = np.flatnonzero(ok)
    first = np.concatenate([[True], slot[idx][1:] != slot[idx][:-1]])
    return idx[first].astype(np.intp)


def _quaternions(roll: FloatMatrix, pitch: FloatMatrix) -> FloatMatrix:
    """xyzw quaternions of a roll about x then a pitch about y."""
    cr, sr, cp, sp = np.cos(roll / 2), np.sin(roll / 2), np.cos(pitch / 2), np.sin(pitch / 2)
    return np.column_stack([sr * cp, cr * sp, -sr * sp, cr * cp])


def _current_colors(current_a: FloatMatrix, max_a: float = 8.0) -> npt.NDArray[np.uint8]:
    """Grey at 0 A through orange to red at ``max_a`` (NaN: dark)."""
    frac = np.clip(np.nan_to_num(current_a, nan=0.0) / max_a, 0.0, 1.0)
    rgba = np.empty((*current_a.shape, 4), dtype=np.uint8)
    rgba[..., 0] = (80 + 175 * frac).astype(np.uint8)
    rgba[..., 1] = (80 + 80 * frac - 140 * frac ** 2).clip(0, 255).astype(np.uint8)
    rgba[..., 2] = (80 * (1 - frac)).astype(np.uint8)
    rgba[..., 3] = 255
    return rgba


def write_trace_recording(path: Path, cfg: BenchConfig, batches: Mapping[str, FloatMatrix],
                          events: Sequence[tuple[float, str]], recording_id: str,
                          full_rate: bool = False) -> dict[str, int]:
    """``mil``: the run's trace as the same recording (no processes, so no live plane; the scalars at
    ``telemetry.record_rate_hz``, or every period with ``full_rate``: ``maglev-bench export --format rrd``);
    returns the sample count per entity."""
    absent = {p for topic, ents in TRAY_LAYOUT.entities.items() if topic not in batches for p, *_ in ents}
    rec = RerunRecording(path, cfg, recording_id=recording_id, full_rate=full_rate, absent=absent)
    rec.file_chunk_s = math.inf      # (the whole trace at once: one chunk per entity, nothing to compact)
    try:
        for topic, m in batches.items():
            rec.batch(topic, m)
        rec.events("bench", [{"t_s": t, "kind": "fault" if "FAULT" in e else "info", "text": e}
                             for t, e in events if not e.startswith(("L#", "R#"))])
        rec.events("controller", [{"t_s": t, "kind": "switch", "text": e} for t, e in events
                                  if e.startswith(("L#", "R#"))] or [{"t_s": 0.0, "kind": "info", "text": "start"}])
    finally:
        rec.close(compact=False)
    return dict(rec.samples)


def read_recording_counts(path: Path, *, static: bool = False) -> dict[str, int]:
    """Rows per entity path of an .rrd (temporal data, or with ``static`` the static data), read with
    Rerun's own reader."""
    from rerun.chunk import RrdReader

    counts: dict[str, int] = {}
    for chunk in RrdReader(str(path)).stream():
        if chunk.is_static != static:
            continue
        name = chunk.entity_path.lstrip("/")
        counts[name] = counts.get(name, 0) + chunk.num_rows
    return counts


# --- the recorder process ----------------------------------------------------------------------------

class Recorder:
    """Subscribes to the bench's topics and writes them to a :class:`RerunRecording` in batches (the
    topics and entities of the configuration's rig: :func:`layout_of`)."""

    def __init__(self, cfg: BenchConfig, out_dir: Path, bench_endpoint: str) -> None:
        from bench.telemetry import Telemetry

        tc: TelemetryConfig = cfg.telemetry
        self.cfg = cfg
        self.layout = layout_of(cfg)
        self.recording = RerunRecording(out_dir / "telemetry.rrd", cfg, recording_id=out_dir.name,
                                        viewer=tc.viewer, viewer_url=tc.viewer_url, viewer_port=tc.viewer_port,
                                        web_viewer_port=tc.web_viewer_port, layout=self.layout)
        self._inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        self.eos: dict[str, dict[str, int]] = {}
        self.received: dict[str, int] = {}
        self.bad_payloads = 0
        self.periods_recorded = 0
        self.cpu_at_first_batch: float | None = None
        self._finish = threading.Event()
        self._finished = threading.Event()
        self.telemetry = Telemetry(tc, "process", bench_endpoint, "recorder", announce=False)
        self.telemetry.subscribe("**", lambda s: self._inbox.put((s.node_topic, s.payload)))
        self.telemetry.serve("recorder/finish", self._on_finish, blocking=True)
        self.telemetry.announce()     # alive only once it listens: the bench starts the others after this

    def _on_finish(self, _topic: str, payload: bytes) -> tuple[bool, bytes]:
        """Finish the recording once every named publisher's end of stream is in (or ``wait_s`` passed);
        replies with the sample count per entity."""
        args = decode_json(payload) if payload else {}
        publishers = [str(p) for p in args.get("publishers", [])]
        deadline = time.monotonic() + float(args.get("wait_s", 3.0))
        while time.monotonic() < deadline and not all(p in self.eos for p in publishers):
            time.sleep(0.02)
        missing = [p for p in publishers if p not in self.eos]
        self._finish.set()
        self._finished.wait(10.0)
        return True, encode_json({"ok": True, "samples": self.recording.samples,
                                  "compact_error": self.recording.compact_error,
                                  "record_rate_hz": self.recording.record_rate_hz, "missing_eos": missing,
                                  "bad_payloads": self.bad_payloads, "path": str(self.recording.path)})

    def run(self, stop: StopFlag) -> None:
        try:
            while not (stop.is_set() or self._finish.is_set()):
                self._finish.wait(FLUSH_S)      # (a finish request ends the wait at once)
                self._drain()
            self._drain()
        finally:
            self.recording.close(keep_viewer=self.cfg.telemetry.viewer == "spawn")
            self._finished.set()
            time.sleep(0.1)       # let the finish reply go out before the session closes
            self.telemetry.close()

    def _drain(self) -> None:
        batches: dict[str, list[FloatMatrix]] = {}
        events: dict[str, list[dict[str, Any]]] = {}
        status: list[dict[str, Any]] = []
        while True:
            try:
                topic, payload = self._inbox.get_nowait()
            except queue.Empty:
                break
            self.received[topic] = self.received.get(topic, 0) + 1
            try:
                if topic in self.layout.topics:
                    batches.setdefault(topic, []).append(decode_batch(payload, len(self.layout.topics[topic])))
                elif topic.endswith("/events"):
                    events.setdefault(topic.split("/", 1)[0], []).append(decode_json(payload))
                elif topic == "nodes/status":
                    status.append(decode_json(payload))
                elif topic.endswith("/eos"):
                    self.eos[topic.split("/", 1)[0]] = decode_json(payload).get("rows", {})
            except PayloadError:
                self.bad_payloads += 1
        for topic, ms in batches.items():
            m = np.concatenate(ms)
            self.recording.batch(topic, m)
            if topic == self.layout.period_topic:
                if self.cpu_at_first_batch is None:
                    self.cpu_at_first_batch = time.process_time()
                self.periods_recorded += m.shape[0]
        for source, items in events.items():
            self.recording.events(source, items)
        self.recording.node_status(status)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.recorder",
                                 description="Record a running bench's telemetry to DIR/telemetry.rrd")
    ap.add_argument("--config", required=True, type=Path, help="run configuration (JSON written by the bench)")
    ap.add_argument("--out", required=True, type=Path, help="run directory")
    add_wait_go(ap)
    args = ap.parse_args(argv)
    from bench.telemetry import endpoint

    if not wait_for_go(args):
        return 1
    cfg = load_config(base=json.loads(args.config.read_text()))
    tc = cfg.telemetry
    stop = StopSignal()
    stop_on(stop)
    recorder = Recorder(cfg, args.out, endpoint(tc.listen_host, tc.listen_port))
    with contextlib.suppress(KeyboardInterrupt):
        recorder.run(stop)
    write_cpu_report(args.out, "recorder", recorder.periods_recorded, recorder.cpu_at_first_batch)
    return 0


if __name__ == "__main__":
    sys.exit(main())
