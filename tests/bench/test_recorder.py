"""The Rerun side: recordings read back with Rerun's reader, the served viewer on loopback, analytics off."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from bench.config import load_config
from bench.recorder import (
    ENTITIES,
    RerunRecording,
    _decimate,
    _quaternions,
    _rerun_cli,
    analytics_off_env,
    compact_recording,
    read_recording_counts,
)
from bench.telemetry import free_port
from bench.telemetry_schema import BATCH_TOPICS


def _tcp_listeners() -> set[tuple[str, int]]:
    """(address hex, port) of every listening TCP socket on this host's namespace."""
    out = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A":
                addr, port = f[1].split(":")
                out.add((addr, int(port, 16)))
    return out


def test_batches_become_entities_with_every_sample(tmp_path: Path) -> None:
    cfg = load_config(overrides=["telemetry.record_rate_hz=1000"])      # (at the control rate: every period)
    path = tmp_path / "t.rrd"
    rec = RerunRecording(path, cfg, recording_id="test")
    n = 250
    t = np.arange(n) * 1e-3
    for topic, cols in BATCH_TOPICS.items():
        m = np.column_stack([t, np.random.default_rng(0).normal(size=(n, len(cols) - 1))])
        for chunk in np.array_split(m, 7):          # as it arrives: in batches
            rec.batch(topic, chunk)
    rec.events("bench", [{"t_s": 0.1, "kind": "command", "text": "levitate"}])
    rec.close()
    counts = read_recording_counts(path)
    for ents in ENTITIES.values():
        for entity, *_ in ents:
            assert counts[entity] == n, entity
    assert counts["events/bench"] == 1
    assert counts["world/tray"] == counts["world/magnets"] == 13      # 0.25 s at 50 Hz, from t = 0
    assert rec.samples["plant/gap_mm"] == n


def test_the_file_keeps_the_record_rate_with_every_peak_and_every_step(tmp_path: Path) -> None:
    """telemetry.record_rate_hz = 100 at 1 kHz: the first sample of each 10 ms of bench time (as the
    count the rate implies, whatever the batches), the loop timing as each interval's maxima (a one-period
    overrun is in the file), the state and the active set with every change."""
    cfg = load_config(overrides=["telemetry.record_rate_hz=100"])
    path = tmp_path / "t.rrd"
    rec = RerunRecording(path, cfg, recording_id="test")
    assert rec.record_rate_hz == 100.0
    n = 1000
    t = np.arange(n) * 1e-3
    rng = np.random.default_rng(1)
    period = np.full(n, 1e-3)
    period[437] = 9e-3                              # one overrun, inside an interval (not its first period)
    state = np.where(t < 0.3333, 1.0, 2.0)          # a transition inside an interval
    data = {topic: np.column_stack([t, rng.normal(size=(n, len(cols) - 1))]) for topic, cols in BATCH_TOPICS.items()}
    data["controller/timing"][:, 1] = period
    data["controller/state"][:, 1] = state
    data["controller/active"][:, 1:] = 1.0
    for topic, m in data.items():
        for chunk in np.array_split(m, 7):
            rec.batch(topic, chunk)
    rec.close()
    counts = read_recording_counts(path)
    implied = int(np.unique(np.floor(t / 0.01 + 1e-6)).size)        # 100 intervals
    assert implied == 100
    for topic, ents in ENTITIES.items():
        for entity, *_ in ents:
            if topic == "controller/timing":      # (a batch that splits an interval gives it two samples)
                assert implied <= counts[entity] <= implied + 7, entity
            elif topic == "controller/state":
                assert counts[entity] == implied + 2, entity     # the change and the period before it
            else:
                assert counts[entity] == implied, entity
    assert rec.samples["plant/gap_mm"] == implied
    from rerun.chunk import RrdReader

    values = [v for ch in RrdReader(str(path)).stream()
              if ch.entity_path.lstrip("/") == "controller/timing/period_ms" and not ch.is_static
              for row in ch.to_record_batch().column("Scalars:scalars").to_pylist() for v in row]
    assert max(values) == pytest.approx(9.0) and min(values) == pytest.approx(1.0)     # the overrun, in ms


def test_decimation_and_attitude_helpers() -> None:
    t = np.arange(100) * 1e-3
    picks = _decimate(t, 0.0, 0.02)
    np.testing.assert_array_equal(picks, np.arange(0, 100, 20))
    q = _quaternions(np.array([0.0, np.pi]), np.array([0.0, 0.0]))
    np.testing.assert_allclose(q, [[0, 0, 0, 1], [1, 0, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(_quaternions(np.array([0.3]), np.array([-0.2])), axis=1), 1.0)


def test_the_served_viewer_listens_on_loopback_only_and_ends_with_the_recording(tmp_path: Path) -> None:
    grpc, web = free_port(), free_port()
    rec = RerunRecording(tmp_path / "t.rrd", load_config(), recording_id="serve", viewer="serve",
                         viewer_port=grpc, web_viewer_port=web)
    try:
        listeners = {(a, p) for a, p in _tcp_listeners() if p in (grpc, web)}
        assert {p for _, p in listeners} == {grpc, web}
        assert {a for a, _ in listeners} == {"0100007F"}, listeners       # 127.0.0.1, nothing else
        assert rec.viewer_url == f"rerun+http://127.0.0.1:{grpc}/proxy"
    finally:
        rec.close()
    assert not {p for _, p in _tcp_listeners()} & {grpc, web}


def test_connect_needs_a_url(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"viewer 'connect' needs telemetry\.viewer_url"):
        RerunRecording(tmp_path / "t.rrd", load_config(), recording_id="c", viewer="connect")


def test_rerun_runs_with_analytics_disabled() -> None:
    env = analytics_off_env()
    config = Path(env["XDG_CONFIG_HOME"]) / "rerun" / "analytics.json"
    assert json.loads(config.read_text())["analytics_enabled"] is False
    shown = subprocess.run([_rerun_cli(), "analytics", "config"], env=env, capture_output=True, text=True,
                           timeout=60)
    assert shown.returncode == 0, shown.stderr
    assert '"analytics_enabled": false' in shown.stdout.replace("\n", "").replace("  ", " ") or \
        json.loads(shown.stdout[shown.stdout.index("{"):])["analytics_enabled"] is False


def _chunks(path: Path) -> tuple[dict[str, list[tuple[int, str, str]]], int, int]:
    """An .rrd's scalars per temporal entity (in time order), its recording chunks and its blueprint chunks."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    import pyarrow as pa

    rows: dict[str, list[tuple[int, str, str]]] = {}
    n_chunks = 0
    for ch in reader.stream():
        n_chunks += 1
        batch = ch.to_record_batch()
        if ch.is_static or "bench_time" not in batch.schema.names:
            continue
        t = batch.column("bench_time").cast(pa.int64()).to_pylist()       # [ns]
        for name in batch.schema.names:
            if name not in ("bench_time", "rerun.controls.RowId"):
                values = map(repr, batch.column(name).to_pylist())
                rows.setdefault(ch.entity_path, []).extend(zip(t, [name] * len(t), values, strict=True))
    blueprint = sum(1 for _ in reader.stream(store=reader.blueprints()[0]))
    return {k: sorted(v) for k, v in rows.items()}, n_chunks, blueprint


def test_a_finished_recording_is_compacted_in_place_with_every_row_and_its_blueprint(tmp_path: Path) -> None:
    """The recorder's file (chunks of FILE_CHUNK_S per entity, the scene per batch) merged by Rerun's own
    optimizer: far fewer chunks, the same rows with the same values, the blueprint kept, no file left beside."""
    cfg = load_config()
    path = tmp_path / "t.rrd"
    rec = RerunRecording(path, cfg, recording_id="test")
    n = 12000                                     # 12 s at 1 kHz, in the processes' 50-row batches
    t = np.arange(n) * 1e-3
    rng = np.random.default_rng(2)
    data = {topic: np.column_stack([t, rng.normal(size=(n, len(cols) - 1))]) for topic, cols in BATCH_TOPICS.items()}
    for i in range(0, n, 50):
        for topic, m in data.items():
            rec.batch(topic, m[i:i + 50])
    rec.close(compact=False)
    written = tmp_path / "written.rrd"
    written.write_bytes(path.read_bytes())
    assert compact_recording(path) is None
    before, after = _chunks(written), _chunks(path)
    assert before[0] == after[0]                  # every row of every entity, values and times
    assert read_recording_counts(written, static=True) == read_recording_counts(path, static=True)
    assert after[1] * 5 <= before[1], (before[1], after[1])
    assert after[2] == before[2] > 0              # the blueprint
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.rrd", "written.rrd"]


def test_a_recording_that_cannot_be_compacted_is_left_as_written(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """A file the optimizer refuses, or too little free space for the copy: the file is byte for byte
    what was written, the reason is returned, and no partial copy stays."""
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(b"not a recording" * 100)
    why = compact_recording(bad)
    assert why is not None and "rerun rrd optimize exited" in why
    assert bad.read_bytes() == b"not a recording" * 100
    cfg = load_config()
    good = tmp_path / "good.rrd"
    rec = RerunRecording(good, cfg, recording_id="test")
    rec.batch("plant/pose", np.column_stack([np.arange(100) * 1e-3, np.zeros((100, 7))]))
    rec.close(compact=False)
    written = good.read_bytes()
    import shutil
    from types import SimpleNamespace

    monkeypatch.setattr(shutil, "disk_usage", lambda _p: SimpleNamespace(total=10**9, used=10**9 - 100, free=100))
    assert "more than the 100 compacted" in str(compact_recording(good, max_bytes=100))
    assert good.read_bytes() == written
    why = compact_recording(good)
    assert why is not None and "fewer than twice" in why
    assert good.read_bytes() == written
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.rrd", "good.rrd"]


def _blueprint_texts(path: Path) -> set[str]:
    """Every string in an .rrd's blueprint store (the views' names among them)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    out: set[str] = set()

    def walk(v: object) -> None:
        if isinstance(v, str):
            out.add(v)
        elif isinstance(v, list | tuple):
            for x in v:
                walk(x)
        elif isinstance(v, dict):
            for x in v.values():
                walk(x)

    import pyarrow as pa

    for ch in reader.stream(store=reader.blueprints()[0]):
        for column in ch.to_record_batch().columns:
            if not pa.types.is_temporal(column.type):
                walk(column.to_pylist())
    return out


def test_a_plot_of_signals_the_recording_never_gets_is_left_out(tmp_path: Path) -> None:
    """At mil there is no loop: the recording's blueprint has no timing plots (they would be drawn empty),
    while a recording that gets the loop's timing keeps them; the other plots stay in both."""
    from bench.recorder import PLOT_VIEWS, write_trace_recording

    cfg = load_config()
    n = 200
    t = np.arange(n) * 1e-3
    batches = {topic: np.column_stack([t, np.zeros((n, len(cols) - 1))]) for topic, cols in BATCH_TOPICS.items()}
    timing = {title for title, paths, _ in PLOT_VIEWS if all(p.startswith("controller/timing/") for p in paths)}
    assert len(timing) == 2
    others = {title for title, *_ in PLOT_VIEWS} - timing
    write_trace_recording(tmp_path / "loop.rrd", cfg, batches, [], recording_id="test")
    write_trace_recording(tmp_path / "mil.rrd", cfg, {k: v for k, v in batches.items() if k != "controller/timing"},
                          [], recording_id="test")
    with_loop, without = _blueprint_texts(tmp_path / "loop.rrd"), _blueprint_texts(tmp_path / "mil.rrd")
    assert timing <= with_loop and others <= with_loop
    assert not timing & without and others <= without
