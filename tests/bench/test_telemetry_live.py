"""Live telemetry of a running bench: an independent subscriber decodes it, and the recording holds it all.

The subscriber here is written from the README's "Telemetry" section alone: plain ``zenoh`` and ``struct``,
none of the bench's modules (the endpoint comes from ``DIR/telemetry.json``, as the README says).
"""

from __future__ import annotations

import json
import re
import struct
import subprocess
import sys
import textwrap
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from bench.config import load_config
from bench.recorder import documented_entities, read_recording_counts
from bench.runner import RunResult, run_procedure
from bench.trace_file import run_rows
from procedures.plug import BenchPlug

HOLD = ["levitation.hold_s=0.5", "telemetry.listen_port=0"]


class DocSubscriber:
    """README: connect in client mode to the endpoint, subscribe to maglev/<bench-id>/**; batches are
    '<4sHHI' (b'MGT1', n_cols, 0, n_rows) then n_rows*n_cols little-endian float64; JSON otherwise."""

    def __init__(self, endpoint: str, bench_id: str) -> None:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.batches: dict[str, list[tuple[int, list[float]]]] = {}
        self.json: dict[str, list[dict[str, Any]]] = {}
        self.lock = threading.Lock()
        self.prefix = f"maglev/{bench_id}/"
        self.sub = self.session.declare_subscriber(f"maglev/{bench_id}/**", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        topic = str(sample.key_expr)[len(self.prefix):]
        raw = sample.payload.to_bytes()
        with self.lock:
            if raw[:4] == b"MGT1":
                _magic, cols, _, rows = struct.unpack_from("<4sHHI", raw)
                values = list(struct.unpack_from(f"<{rows * cols}d", raw, 12))
                self.batches.setdefault(topic, []).append((cols, values))
            else:
                self.json.setdefault(topic, []).append(json.loads(raw))

    def matrix(self, topic: str) -> np.ndarray:
        parts = [np.array(v).reshape(-1, cols) for cols, v in self.batches.get(topic, [])]
        return np.concatenate(parts) if parts else np.zeros((0, 0))

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> tuple[RunResult, DocSubscriber]:
    subs: list[DocSubscriber] = []

    def attach(plug: BenchPlug) -> None:
        where = json.loads((plug.out_dir / "telemetry.json").read_text())
        subs.append(DocSubscriber(where["endpoint"], where["bench_id"]))

    out = tmp_path_factory.mktemp("live") / "run"
    try:
        result = run_procedure("levitation", out, overrides=["level=sil", *HOLD], progress=False, figures=False,
                               on_plug=attach)
    finally:
        for s in subs:
            s.close()
    assert len(subs) == 1
    return result, subs[0]


def test_an_independent_subscriber_receives_every_period(live: tuple[RunResult, DocSubscriber]) -> None:
    result, sub = live
    assert result.outcome == "PASS"
    plant = run_rows(result.out_dir, "plant")
    ctrl = run_rows(result.out_dir, "controller")
    gaps = sub.matrix("plant/gap")
    assert gaps.shape == (plant.shape[0], 21)
    np.testing.assert_array_equal(gaps[:, 0], plant["t"])
    np.testing.assert_array_equal(gaps[:, 1:], plant["gap"])
    pose = sub.matrix("plant/pose")
    np.testing.assert_array_equal(pose[:, 2], plant["pose"][:, 0])
    est = sub.matrix("controller/estimate")
    assert est.shape[0] == ctrl.shape[0]
    np.testing.assert_array_equal(est[:, 1], ctrl["estimate"][:, 0])
    cmd = sub.matrix("controller/command")
    np.testing.assert_array_equal(cmd[:, 1:], ctrl["current_cmd"])
    timing = sub.matrix("controller/timing")
    np.testing.assert_array_equal(timing[:, 2], ctrl["latency_s"])
    sensors = sub.matrix("sensors/gap")
    np.testing.assert_array_equal(sensors[:, 1:], ctrl["gap_meas"])   # what the nodes sent is what arrived
    state = sub.matrix("controller/state")
    assert {2} <= set(state[:, 1].astype(int))                        # LEVITATING seen live


def test_events_status_and_end_of_stream_arrive_as_json(live: tuple[RunResult, DocSubscriber]) -> None:
    _, sub = live
    texts = [e["text"] for e in sub.json.get("controller/events", [])]
    assert "state LEVITATING" in texts and "state IDLE" in texts
    bench_texts = [e["text"] for e in sub.json.get("bench/events", [])]
    # the procedure's commands, named as the plug's (README "Telemetry": every command says who sent it)
    plug = [t for t in bench_texts if t.startswith(("levitate (from plug", "land (from plug"))]
    assert len(plug) == 2 and all(re.fullmatch(r"\w+ \(from plug, session [0-9a-f]{8}\)", t) for t in plug), \
        bench_texts
    status = sub.json["nodes/status"]
    assert {"GAP_LEFT", "COIL_LEFT", "CONTROLLER"} <= set(status[-1]["nodes"])
    assert len(status[-1]["coil_current_a"]) == 20
    eos = {k: x["rows"] for k, v in sub.json.items() if k.endswith("/eos") for x in v}
    assert eos["plant/eos"]["plant/gap"] == sub.matrix("plant/gap").shape[0]
    assert eos["controller/eos"]["controller/command"] == sub.matrix("controller/command").shape[0]


def _implied(t: np.ndarray, rate_hz: float) -> int:
    """The samples telemetry.record_rate_hz implies for periods at times ``t``: one per 1/rate interval."""
    return int(np.unique(np.floor(t * rate_hz + 1e-6)).size)


def test_the_recording_holds_every_entity_at_its_rate(live: tuple[RunResult, DocSubscriber]) -> None:
    """Every entity, each with the samples telemetry.record_rate_hz implies (the first of each interval;
    the loop timing one per interval and batch at most, the state and the active set also every change);
    recording.json says the rate."""
    result, _ = live
    rrd = result.out_dir / "telemetry.rrd"
    counts = read_recording_counts(rrd)
    t = run_rows(result.out_dir, "plant")["t"]
    n = t.shape[0]
    rate = load_config().telemetry.record_rate_hz
    implied = _implied(t, rate)
    assert implied < n
    missing = set(documented_entities("sil")) - set(counts)
    assert not missing, f"entities missing from {rrd}: {sorted(missing)}"
    for path in documented_entities("sil"):
        if path.startswith(("controller/timing", "controller/state", "controller/active")):
            assert implied <= counts[path] <= 2 * implied, path
        elif path.startswith(("plant/", "sensors/", "controller/")):
            assert counts[path] == implied, path
    duration_s = n * 1e-3
    scene = round(duration_s * 50.0)                  # world/* decimated to telemetry.scene_rate_hz = 50
    assert abs(counts["world/tray"] - scene) <= 1 and abs(counts["world/magnets"] - scene) <= 1
    assert read_recording_counts(rrd, static=True)["world/track"] == 1
    where = json.loads((result.out_dir / "telemetry.json").read_text())
    assert where["recording"] == "telemetry.rrd"
    summary = json.loads((result.out_dir / "recording.json").read_text())
    assert summary["ok"] and summary["missing_eos"] == [] and summary["bad_payloads"] == 0
    assert summary["samples"]["plant/gap_mm"] == implied and summary["record_rate_hz"] == rate
    assert summary["compact_error"] is None          # (compacted after the run: bench.recorder.compact_recording)
    assert not (result.out_dir / "telemetry.rrd.compacting").exists()


def test_a_mil_run_records_the_same_entities_from_its_trace(tmp_path: Path) -> None:
    result = run_procedure("levitation", tmp_path / "mil", overrides=["level=mil", "levitation.hold_s=0.5"],
                           progress=False, figures=False)
    counts = read_recording_counts(result.out_dir / "telemetry.rrd")
    assert result.trace is not None
    assert not set(documented_entities("mil")) - set(counts)
    implied = _implied(result.trace.t, load_config().telemetry.record_rate_hz)
    assert counts["plant/gap_mm"] == counts["controller/command_a"] == implied < result.trace.length


def test_a_session_with_callbacks_closes_and_the_interpreter_exits() -> None:
    script = textwrap.dedent("""
        from bench.config import load_config
        from bench.telemetry import Telemetry, endpoint, free_port
        tc = load_config().telemetry
        ep = endpoint("127.0.0.1", free_port())
        bench = Telemetry(tc, "bench", ep, "bench")
        proc = Telemetry(tc, "process", ep, "plant")
        got = []
        bench.subscribe("**", got.append)
        bench.serve("bench/status", lambda t, p: (True, b"{}"), blocking=True)
        proc.put("plant/x", b"1")
        proc.close()
        bench.close()
        print("closed")
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=30)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "closed"


def test_a_run_without_the_plane_commands_the_bench_directly(tmp_path: Path) -> None:
    result = run_procedure("levitation", tmp_path / "off", progress=False, figures=False, overrides=[
        "level=sil", "bus.interface=virtual", "levitation.hold_s=0.5", "telemetry.enabled=false"])
    assert result.outcome == "PASS"
    assert not (result.out_dir / "telemetry.json").exists() and not (result.out_dir / "telemetry.rrd").exists()
