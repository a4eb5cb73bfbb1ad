"""The live view: blueprint units, the decimated live stream beside the full-rate file, the served viewer
in a real browser (headless Chromium over CDP), ``maglev-bench view`` and the viewer that outlives a run."""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.cli import main as cli_main
from bench.config import load_config
from bench.recorder import (
    ENTITIES,
    PLOT_VIEWS,
    SERIES,
    RerunRecording,
    ServedViewer,
    _decimate,
    _rerun_cli,
    analytics_off_env,
    read_recording_counts,
)
from bench.telemetry import free_port
from bench.telemetry_schema import BATCH_TOPICS
from tests.browser_cdp import Browser, chromium_path
from tests.perf_liveview import latest_bench_time, viewer_time_s

UNIT = re.compile(r"\[([^\]]+)\]")


def _listeners(ports: set[int]) -> set[tuple[str, int]]:
    out = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for row in Path(table).read_text().splitlines()[1:]:
            f = row.split()
            addr, port = f[1].split(":")
            if f[3] == "0A" and int(port, 16) in ports:
                out.add((addr, int(port, 16)))
    return out


def test_every_plot_has_one_unit_and_its_series_say_it() -> None:
    """Each plot's title names one unit, and every series of its entities is named with that unit (the
    legends said heave_m under "Heave [mm]", pitch_rad under "[mrad]"; ms and us shared an axis)."""
    shown = set()
    for title, paths, _ in PLOT_VIEWS:
        units = UNIT.findall(title)
        if title == "State":
            continue
        assert len(units) == 1, title
        for path in paths:
            shown.add(path)
            names, _ = SERIES[path]
            assert names and all(UNIT.findall(n) == units for n in names), (title, path, names)
    # every recorded scalar entity has named series, and the 20-magnet ones one name per magnet
    for ents in ENTITIES.values():
        for path, c0, c1, _ in ents:
            assert len(SERIES[path][0]) == c1 - c0, path


@settings(max_examples=40, deadline=None)
@given(rate=st.floats(1.0, 500.0), cuts=st.lists(st.integers(1, 1999), max_size=8, unique=True),
       start=st.integers(0, 5000))
def test_decimation_is_one_sample_per_interval_whatever_the_batches(rate: float, cuts: list[int],
                                                                    start: int) -> None:
    """The live stream's picks: at most one per 1/rate interval of bench time, the first of each, and the
    same however the rows arrive in batches."""
    from bench.recorder import _next_slot

    t = (start + np.arange(2000)) * 1e-3
    every = 1.0 / rate
    whole = _decimate(t, 0.0, every)
    picks, nxt, lo = [], 0.0, 0
    for hi in [*sorted(cuts), 2000]:
        p = _decimate(t[lo:hi], nxt, every) + lo
        if p.size:
            nxt = _next_slot(float(t[p[-1]]), every)
        picks.extend(p.tolist())
        lo = hi
    assert picks == whole.tolist()
    slots = np.floor(t[whole] / every + 1e-6)
    assert np.all(np.diff(slots) > 0)                         # at most one per interval
    assert len(whole) == len(np.unique(np.floor(t / every + 1e-6)))   # and one in each


def _batches(n: int, dt: float = 1e-3) -> dict[str, np.ndarray]:
    t = np.arange(n) * dt
    rng = np.random.default_rng(0)
    return {topic: np.column_stack([t, rng.normal(size=(n, len(cols) - 1)) * 1e-3])
            for topic, cols in BATCH_TOPICS.items()}


def test_the_live_viewer_gets_the_decimated_stream_and_the_file_every_period(tmp_path: Path) -> None:
    """Through a served viewer, read back by a gRPC client of it (the viewer binary's --save): the live
    stream carries telemetry.viewer_rate_hz samples a second, telemetry.rrd every period (record_rate_hz at
    the control rate)."""
    n, rate = 2000, 50.0
    cfg = load_config(overrides=[f"telemetry.viewer_rate_hz={rate}", "telemetry.record_rate_hz=1000"])
    saved = tmp_path / "live.rrd"
    with ServedViewer(free_port(), free_port()) as viewer:
        saver = subprocess.Popen([_rerun_cli(), "--bind", "127.0.0.1", "--port", str(free_port()), "--save",
                                  str(saved), viewer.grpc_url], env=analytics_off_env(),
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            rec = RerunRecording(tmp_path / "t.rrd", cfg, recording_id="live", viewer="connect",
                                 viewer_url=viewer.grpc_url)
            for chunk in np.array_split(np.arange(n), 8):
                for topic, m in _batches(n).items():
                    rec.batch(topic, m[chunk])
            rec.close()
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and not (saved.exists() and (latest_bench_time(saved) or 0) >= 1.98):
                time.sleep(0.3)
            time.sleep(0.5)
        finally:
            saver.terminate()
            saver.wait(10)
    full = read_recording_counts(tmp_path / "t.rrd")
    live = read_recording_counts(saved)
    for ents in ENTITIES.values():
        for path, *_ in ents:
            assert full[path] == n, path
            assert live[path] == int(n * 1e-3 * rate), (path, live.get(path))   # 2 s at 50 Hz
    assert live["world/tray"] == full["world/tray"] == 100          # the scene at its own 50 Hz in both


def _recording(path: Path, n: int = 1500) -> None:
    rec = RerunRecording(path, load_config(), recording_id="browser-test", full_rate=True)     # (every period)
    for topic, m in _batches(n).items():
        rec.batch(topic, m)
    rec.events("bench", [{"t_s": 0.5, "kind": "info", "text": "bench up: CONTROLLER, GAP_LEFT, GAP_RIGHT, "
                                                             "COIL_LEFT, COIL_RIGHT, TRAVEL_DRIVE"}])
    rec.events("controller", [{"t_s": 1.0, "kind": "fault", "text": "a fault for the event log"}])
    rec.close()


@pytest.mark.skipif(chromium_path() is None, reason="needs Debian's chromium (apt-get install -y chromium; "
                                                    ".ci/run installs it)")
def test_the_served_viewer_loads_in_a_browser_and_shows_the_recording(tmp_path: Path) -> None:
    """The web viewer of `maglev-bench view`, opened in headless Chromium: the app starts, ingests the
    recording (its time cursor reaches the end), holds every entity (what the viewer itself saves of its
    recording), lays out the blueprint's views, and draws a non-blank page."""
    rrd = tmp_path / "telemetry.rrd"
    _recording(rrd)
    with ServedViewer(free_port(), free_port(), [rrd]) as viewer, \
            Browser.start(timeout_s=60, width=1600, height=1000, webgl=True) as browser:
        assert viewer.web_url is not None
        b = browser.open(viewer.web_url, width=1600, height=1000, timeout_s=60)
        b.wait_for("!!window._handle && !!document.querySelector('canvas')", 180)
        b.wait_for("(() => { const s = window._handle.viewer_state(); return s && s.length > 0; })()", 120)
        deadline = time.monotonic() + 180
        vt = None
        while time.monotonic() < deadline:
            vt = viewer_time_s(bytes(b.evaluate("Array.from(window._handle.viewer_state())")))
            if vt is not None and vt >= 1.49:
                break
            time.sleep(0.5)
        assert vt is not None and vt >= 1.49, vt
        state = bytes(b.evaluate("Array.from(window._handle.viewer_state())"))
        for title, *_ in PLOT_VIEWS:
            assert title.encode() in state, title
        assert b"Tray over the track" in state and b"Events" in state
        saved = tmp_path / "from-browser.rrd"
        paths = [path for ents in ENTITIES.values() for path, *_ in ents]
        wanted = {**{p: 1500 for p in paths}, "events/bench": 1, "events/controller": 1}
        # (the time cursor follows the first entity to arrive: the others, the event log among them, may
        # still be on their way; what the viewer holds is read back until every entity is whole, or the
        # deadline says it never will be)
        deadline = time.monotonic() + 120
        while True:
            saved.write_bytes(bytes(b.evaluate("Array.from(window._handle.save_recording())", timeout_s=120)))
            counts = read_recording_counts(saved)
            if all(counts.get(p) == n for p, n in wanted.items()) or time.monotonic() > deadline:
                break
            time.sleep(2.0)
        time.sleep(2.0)                                    # (let it draw a few frames after ingesting)
        shot = b.screenshot(tmp_path / "viewer.png", full_page=False)
    for ents in ENTITIES.values():
        for path, *_ in ents:
            assert counts.get(path) == 1500, path
    assert counts.get("events/bench") == counts.get("events/controller") == 1, counts
    import matplotlib.image as mpimg

    img = mpimg.imread(shot)[..., :3]
    assert img.shape[0] > 500 and img.shape[1] > 1000
    colours = np.unique((img.reshape(-1, 3) * 255).astype(np.uint8), axis=0)
    assert len(colours) > 200, len(colours)                # plots, text, the 3D scene: not a blank page
    import shutil

    keep = Path("/tmp/maglev-liveview-screenshots")
    keep.mkdir(exist_ok=True)
    shutil.copy(shot, keep / "served-viewer.png")          # (to look at)


def test_view_serves_a_recorded_run_on_loopback_and_refuses_bad_input(tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["view", str(tmp_path / "nope")]) == 2
    assert "not a run directory or an .rrd file" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert cli_main(["view", str(tmp_path / "empty")]) == 2
    assert "no telemetry.rrd" in capsys.readouterr().err
    assert cli_main(["view", str(tmp_path / "empty"), "--port", "70000"]) == 2
    assert "expected a TCP port" in capsys.readouterr().err
    run = tmp_path / "run"
    run.mkdir()
    _recording(run / "telemetry.rrd", n=100)
    grpc, web = free_port(), free_port()
    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "view", str(run), "--port", str(grpc),
                             "--web-port", str(web), "--duration", "20"], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        head = [proc.stdout.readline() for _ in range(3)]
        assert f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy" in "".join(head), head
        listeners = _listeners({grpc, web})
        assert {p for _, p in listeners} == {grpc, web}
        assert {a for a, _ in listeners} == {"0100007F"}, listeners       # 127.0.0.1 only
        # a second one on the same ports: a clear refusal
        assert cli_main(["view", str(run), "--port", str(grpc), "--web-port", str(free_port())]) == 2
        assert f"port {grpc} on 127.0.0.1 is in use" in capsys.readouterr().err
    finally:
        proc.send_signal(2)           # Ctrl-C
        proc.wait(30)
    assert proc.returncode == 0
    assert not _listeners({grpc, web})


def test_a_served_viewer_keeps_serving_after_the_run(tmp_path: Path) -> None:
    """`run --viewer serve --viewer-linger S`: after the run's result, the viewer still answers for S
    seconds (a late browser finds it), then stops by itself (mil: it serves the finished recording)."""
    grpc, web = free_port(), free_port()
    argv = [sys.executable, "-m", "bench.cli", "run", "levitation", "--out", str(tmp_path / "r"), "--quiet",
            "--no-figures", "--set", "level=mil", "--set", "levitation.hold_s=0.5", "--viewer", "serve",
            "--viewer-linger", "6", "--set", f"telemetry.viewer_port={grpc}",
            "--set", f"telemetry.web_viewer_port={web}"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    lines = []
    for text in proc.stdout:
        lines.append(text)
        if "keeps serving" in text:
            break
    assert any(t.startswith("levitation: PASS") for t in lines), lines
    assert "for 6 s" in lines[-1] and f"127.0.0.1:{web}" in lines[-1], lines[-1]
    t_after = time.monotonic()
    assert {p for _, p in _listeners({grpc, web})} == {grpc, web}      # the run is over, the viewer is not
    rest = proc.stdout.read()
    proc.wait(30)
    assert proc.returncode == 0 and "viewer stopped" in rest
    assert time.monotonic() - t_after >= 4.0
    assert not _listeners({grpc, web})


@pytest.mark.parametrize("layout", ["tray", "ems"])
def test_no_two_lines_of_a_plot_share_a_colour(layout: str) -> None:
    """Rerun colours a series by its path when told nothing: the EMS loop plot drew its period and its
    latency in the same magenta. Every one-series path gets a colour, distinct within each plot."""
    from bench.recorder import ems_layout, series_colours, tray_layout

    lay = {"tray": tray_layout, "ems": ems_layout}[layout]()
    colours = series_colours(lay)
    assert lay.views
    for title, paths, _ in lay.views:
        single = [p for p in paths if len(lay.series[p][0]) == 1]
        assert all(p in colours for p in single), title
        assert len({colours[p] for p in single}) == len(single), (title, {p: colours[p] for p in single})
