"""Telemetry payloads and keys: the documented layout, round trips, and malformed input refused cleanly."""

from __future__ import annotations

import contextlib
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.records import CONTROLLER_ROW, PLANT_ROW
from bench.telemetry_schema import (
    BATCH_TOPICS,
    PUBLISHERS,
    PayloadError,
    controller_batches,
    decode_batch,
    decode_json,
    encode_batch,
    key,
    plant_batches,
    schema_document,
    split_key,
    trace_batches,
)
from bench.trace import Trace


def test_batch_layout_is_the_documented_one() -> None:
    """12-byte header <4sHHI (magic, n_cols, 0, n_rows), then float64 little-endian row-major."""
    m = np.arange(6, dtype=float).reshape(2, 3) + 0.5
    raw = encode_batch(m)
    assert raw[:12] == struct.pack("<4sHHI", b"MGT1", 3, 0, 2)
    assert struct.unpack("<6d", raw[12:]) == (0.5, 1.5, 2.5, 3.5, 4.5, 5.5)
    np.testing.assert_array_equal(decode_batch(raw, 3), m)


@pytest.mark.parametrize(("payload", "message"), [
    (b"", "shorter than the 12-byte header"),
    (b"XXXX" + bytes(8), "magic"),
    (struct.pack("<4sHHI", b"MGT1", 3, 0, 2) + bytes(8), "needs 60 bytes, got 20"),
])
def test_malformed_batches_are_refused_with_the_reason(payload: bytes, message: str) -> None:
    with pytest.raises(PayloadError, match=message):
        decode_batch(payload)


def test_column_count_is_checked_against_the_topic() -> None:
    raw = encode_batch(np.zeros((1, 4)))
    with pytest.raises(PayloadError, match="4 columns: expected 21"):
        decode_batch(raw, len(BATCH_TOPICS["plant/gap"]))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_never_raise_anything_but_payload_error(payload: bytes) -> None:
    for decode in (decode_batch, decode_json):
        with contextlib.suppress(PayloadError):
            decode(payload)


def test_rows_map_onto_every_documented_column() -> None:
    plant = np.zeros(3, dtype=PLANT_ROW)
    plant["t"] = [0.0, 0.001, 0.002]
    plant["pose"][:, 0] = [1e-6, 2e-6, 3e-6]
    plant["gap_sample"][:, 4] = 5e-3
    ctrl = np.zeros(3, dtype=CONTROLLER_ROW)
    ctrl["t"] = plant["t"]
    ctrl["cpu_s"][:, 2] = 7e-5
    batches = {**plant_batches(plant), **controller_batches(ctrl)}
    published = {t for topics in PUBLISHERS.values() for t in topics}
    assert set(batches) == published == set(BATCH_TOPICS)
    for topic, m in batches.items():
        assert m.shape == (3, len(BATCH_TOPICS[topic])), topic
        np.testing.assert_array_equal(m[:, 0], plant["t"], err_msg=topic)
    assert batches["plant/pose"][2, BATCH_TOPICS["plant/pose"].index("heave_m")] == 3e-6
    assert batches["sensors/gap"][0, BATCH_TOPICS["sensors/gap"].index("gap_m[4]")] == 5e-3
    assert batches["controller/timing"][1, BATCH_TOPICS["controller/timing"].index("cpu_send_s")] == 7e-5


def test_a_mil_trace_maps_onto_the_same_topics() -> None:
    tr = Trace.allocate(4)
    tr.length = 4
    tr.t[:] = np.arange(4) * 1e-3
    batches = trace_batches(tr)
    for topic, m in batches.items():
        assert m.shape == (4, len(BATCH_TOPICS[topic])), topic
    assert set(BATCH_TOPICS) - set(batches) == {"sensors/position", "controller/timing"}


def test_keys() -> None:
    assert key("lab-2", "plant/gap") == "maglev/lab-2/plant/gap"
    assert split_key("maglev/lab-2/plant/gap") == ("lab-2", "plant/gap")
    with pytest.raises(ValueError, match="bench id 'a/b'"):
        key("a/b", "plant/gap")
    with pytest.raises(PayloadError, match="expected maglev/<bench-id>/<node>/<topic>"):
        split_key("other/x")


def test_schema_document_lists_every_topic() -> None:
    doc = schema_document()
    assert doc["batch"]["topics"] == {k: list(v) for k, v in BATCH_TOPICS.items()}
    assert "bench/events" in doc["json"]
