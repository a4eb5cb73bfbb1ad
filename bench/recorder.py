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
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import rerun as rr
import rerun.blueprint as rrb

from bench.config import BenchConfig, TelemetryConfig, load_config
from bench.params import plant_params
from bench.records import write_cpu_report
from bench.startup import add_wait_go, wait_for_go
from bench.telemetry_schema import BATCH_TOPICS, PayloadError, decode_batch, decode_json, encode_json
from bench.trace import N_MAGNETS
from controller.statemachine import State

FLUSH_S = 0.25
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


def blueprint() -> rrb.Blueprint:
    """What operators look at: gaps, currents, forces, pose with estimates, virtual inputs, loop timing,
    and the tray over the magnet track in 3D."""
    def series(name: str, *paths: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(name=name, contents=list(paths))

    plots = rrb.Grid(
        series("Gaps [mm]", "plant/gap_mm", "sensors/gap_mm"),
        series("Coil currents [A]", "plant/current_a", "controller/command_a"),
        series("Magnet forces [N]", "plant/force_n"),
        series("Heave [mm] (truth, estimate, reference)", "plant/pose/heave_mm", "controller/estimate/heave_mm",
               "controller/estimate/heave_ref_mm"),
        series("Roll, pitch [mrad] (truth, estimate)", "plant/pose/roll_mrad", "plant/pose/pitch_mrad",
               "controller/estimate/roll_mrad", "controller/estimate/pitch_mrad"),
        series("Virtual inputs", "controller/virtual/force_n", "controller/virtual/pitch_force_n",
               "controller/virtual/roll_split"),
        series("Loop timing", "controller/timing/period_ms", "controller/timing/latency_ms",
               "controller/timing/cpu_us"),
        series("State", "controller/state"),
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial3DView(name=f"Tray over the track (vertical x{VERTICAL_EXAGGERATION:g})",
                                           origin="world"),
                         rrb.TextLogView(name="Events", origin="events"), row_shares=[3, 2]),
            plots, column_shares=[2, 3]),
        collapse_panels=True)


class RerunRecording:
    """One run's Rerun recording: the file sink always, plus an optional live viewer."""

    def __init__(self, path: Path, cfg: BenchConfig, *, recording_id: str, viewer: str = "none",
                 viewer_url: str = "", viewer_port: int = 9876, web_viewer_port: int = 9090) -> None:
        self.path = path
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        sinks: list[Any] = [rr.FileSink(str(path))]
        self.viewer: subprocess.Popen[bytes] | None = None
        self.viewer_url: str | None = None
        if viewer in ("spawn", "serve"):
            # The viewer binary, bound to loopback, with analytics off; "serve" hosts gRPC and the web
            # viewer (http://127.0.0.1:9090) headless, "spawn" opens the native window (needs a display).
            argv = [_rerun_cli(), "--bind", "127.0.0.1", "--port", str(viewer_port), "--hide-welcome-screen"]
            if viewer == "serve":
                argv += ["--serve-web", "--web-viewer-port", str(web_viewer_port), "--server-memory-limit", "25%"]
            self.viewer = subprocess.Popen(argv, env=analytics_off_env(), stdin=subprocess.DEVNULL,
                                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            self.viewer_url = f"rerun+http://127.0.0.1:{viewer_port}/proxy"
            _wait_port("127.0.0.1", viewer_port, 15.0)
            sinks.append(rr.GrpcSink(self.viewer_url))
        elif viewer == "connect":
            if not viewer_url:
                raise ValueError("viewer 'connect' needs telemetry.viewer_url, e.g. rerun+http://127.0.0.1:9876/proxy")
            self.viewer_url = viewer_url
            sinks.append(rr.GrpcSink(viewer_url))
        elif viewer != "none":
            raise ValueError(f"viewer {viewer!r}: expected one of 'none', 'spawn', 'serve', 'connect'")
        self.rec.set_sinks(*sinks)
        self.samples: dict[str, int] = {}
        self._scene_every_s = 1.0 / cfg.telemetry.scene_rate_hz
        self._scene_next_s = 0.0
        self._pose_pending: list[FloatMatrix] = []
        self._current_pending: list[FloatMatrix] = []
        self._static(cfg)
        self.rec.send_blueprint(blueprint())

    def _static(self, cfg: BenchConfig) -> None:
        p = plant_params(cfg)
        self._gap_nom_m = p.gap_nom_m
        rec = self.rec
        centers = np.column_stack([p.magnet_x_m, p.magnet_y_m, np.zeros(N_MAGNETS)])
        rec.log("world/track", rr.Boxes3D(centers=centers, half_sizes=[[0.06, 0.04, 0.02]] * N_MAGNETS,
                                          labels=MAGNET_NAMES, colors=[[90, 90, 90]] * N_MAGNETS,
                                          fill_mode="majorwireframe"), static=True)
        rec.log("world/magnets", rr.Boxes3D(centers=centers, half_sizes=[[0.05, 0.03, 0.015]] * N_MAGNETS,
                                            fill_mode="solid"), static=True)
        rec.log("world/tray", rr.Boxes3D(centers=[[0.0, 0.0, 0.0]],
                                         half_sizes=[[p.length_m / 2, p.width_m / 2, 0.004 * VERTICAL_EXAGGERATION]],
                                         colors=[[60, 130, 200]], fill_mode="solid"), static=True)
        for topic, ents in ENTITIES.items():
            for path, c0, c1, _ in ents:
                if c1 - c0 == N_MAGNETS:
                    rec.log(path, rr.SeriesLines(names=MAGNET_NAMES), static=True)
                elif path.endswith("cpu_us"):
                    rec.log(path, rr.SeriesLines(names=TIMING_NAMES), static=True)
                else:
                    rec.log(path, rr.SeriesLines(names=[BATCH_TOPICS[topic][c0]]), static=True)
        rec.log("controller/state", rr.SeriesLines(names=[" ".join(f"{s.value}={s.name}" for s in State)]),
                static=True)

    # --- data --------------------------------------------------------------------------------------------
    def batch(self, topic: str, m: FloatMatrix) -> None:
        """One topic's matrix (column 0 = t_s) as columns of its entities."""
        ents = ENTITIES.get(topic)
        if ents is None or m.shape[0] == 0:
            return
        t = rr.TimeColumn(TIMELINE, duration=m[:, 0])
        for path, c0, c1, scale in ents:
            values = m[:, c0:c1] * scale if scale != 1.0 else m[:, c0:c1]
            if c1 - c0 == 1:
                values = values[:, 0]
            self.rec.send_columns(path, indexes=[t], columns=rr.Scalars.columns(scalars=values))
            self.samples[path] = self.samples.get(path, 0) + m.shape[0]
        if topic == "plant/pose":
            self._pose_pending.append(m)
        elif topic == "plant/current":
            self._current_pending.append(m)
        self._scene()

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
        self._scene_next_s = float(pose[pick[-1], 0]) + self._scene_every_s
        t = rr.TimeColumn(TIMELINE, duration=pose[pick, 0])
        x, heave, roll, pitch = pose[pick, 1], pose[pick, 2], pose[pick, 3], pose[pick, 4]
        ex = VERTICAL_EXAGGERATION
        # The tray hangs under the magnets: its top at -(gap) below the magnet faces, exaggerated.
        translation = np.column_stack([np.nan_to_num(x), np.zeros_like(x),
                                       -(self._gap_nom_m - np.nan_to_num(heave)) * ex])
        quats = _quaternions(np.nan_to_num(roll) * ex, np.nan_to_num(pitch) * ex)
        self.rec.send_columns("world/tray", indexes=[t],
                              columns=rr.Transform3D.columns(translation=translation, quaternion=quats))
        colors = _current_colors(cur[pick, 1:])
        self.rec.send_columns("world/magnets", indexes=[t],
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
        self.rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=[float(e["t_s"]) for e in rows])],
                              columns=rr.TextLog.columns(text=[f"[{e.get('kind', '')}] {e.get('text', '')}"
                                                               for e in rows], level=levels))
        self.samples[path] = self.samples.get(path, 0) + len(rows)

    def node_status(self, items: Sequence[Mapping[str, Any]]) -> None:
        rows = [e for e in items if isinstance(e.get("t_s"), int | float)]
        if not rows:
            return
        cur = np.array([[math.nan if v is None else float(v) for v in e.get("coil_current_a", [])] or
                        [math.nan] * N_MAGNETS for e in rows], dtype=float)
        if cur.shape[1] != N_MAGNETS:
            return
        self.rec.send_columns("nodes/coil_current_a",
                              indexes=[rr.TimeColumn(TIMELINE, duration=[float(e["t_s"]) for e in rows])],
                              columns=rr.Scalars.columns(scalars=cur))
        self.samples["nodes/coil_current_a"] = self.samples.get("nodes/coil_current_a", 0) + len(rows)

    def close(self, keep_viewer: bool = False) -> None:
        """Flush and close the file (and the viewer this recording started for ``serve``; a spawned native
        window stays open for the operator unless ``keep_viewer`` is False and it was started here)."""
        with contextlib.suppress(Exception):
            self.rec.flush()
        with contextlib.suppress(Exception):
            self.rec.disconnect()
        if self.viewer is not None and not keep_viewer:
            self.viewer.terminate()
            try:
                self.viewer.wait(5.0)
            except subprocess.TimeoutExpired:
                self.viewer.kill()
                self.viewer.wait(5.0)
            self.viewer = None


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


def _wait_port(host: str, port: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=0.2):
            return
        time.sleep(0.1)
    raise RuntimeError(f"the Rerun viewer did not listen on {host}:{port} within {timeout_s:.0f} s")


def _decimate(t: FloatMatrix, next_s: float, every_s: float) -> npt.NDArray[np.intp]:
    """Indices of the first sample at or after next_s, next_s + every_s, ... (t increasing)."""
    picks: list[int] = []
    for i, ti in enumerate(t):
        if ti >= next_s - 1e-9:
            picks.append(i)
            next_s = ti + every_s
    return np.asarray(picks, dtype=np.intp)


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
                          events: Sequence[tuple[float, str]], recording_id: str) -> dict[str, int]:
    """``mil``: the run's trace as the same recording (no processes, so no live plane); returns the sample
    count per entity."""
    rec = RerunRecording(path, cfg, recording_id=recording_id)
    try:
        for topic, m in batches.items():
            rec.batch(topic, m)
        rec.events("bench", [{"t_s": t, "kind": "fault" if "FAULT" in e else "info", "text": e}
                             for t, e in events if not e.startswith(("L#", "R#"))])
        rec.events("controller", [{"t_s": t, "kind": "switch", "text": e} for t, e in events
                                  if e.startswith(("L#", "R#"))] or [{"t_s": 0.0, "kind": "info", "text": "start"}])
    finally:
        rec.close()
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
    """Subscribes to the bench's topics and writes them to a :class:`RerunRecording` in batches."""

    def __init__(self, cfg: BenchConfig, out_dir: Path, bench_endpoint: str) -> None:
        from bench.telemetry import Telemetry

        tc: TelemetryConfig = cfg.telemetry
        self.cfg = cfg
        self.recording = RerunRecording(out_dir / "telemetry.rrd", cfg, recording_id=out_dir.name,
                                        viewer=tc.viewer, viewer_url=tc.viewer_url, viewer_port=tc.viewer_port,
                                        web_viewer_port=tc.web_viewer_port)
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
        return True, encode_json({"ok": True, "samples": self.recording.samples, "missing_eos": missing,
                                  "bad_payloads": self.bad_payloads, "path": str(self.recording.path)})

    def run(self, stop: threading.Event) -> None:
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
                if topic in BATCH_TOPICS:
                    batches.setdefault(topic, []).append(decode_batch(payload, len(BATCH_TOPICS[topic])))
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
            if topic == "controller/command":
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
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    recorder = Recorder(cfg, args.out, endpoint(tc.listen_host, tc.listen_port))
    with contextlib.suppress(KeyboardInterrupt):
        recorder.run(stop)
    write_cpu_report(args.out, "recorder", recorder.periods_recorded, recorder.cpu_at_first_batch)
    return 0


if __name__ == "__main__":
    sys.exit(main())
