"""The telemetry plane's key expressions and payloads: pure (no Zenoh here; ``bench.telemetry`` carries them).

Keys are ``maglev/<bench-id>/<node>/<topic>``. Two payload kinds (README "Telemetry" documents both):

* **batch** (high-rate topics, one message per ``telemetry.batch_s``, default 50 ms): a 12-byte header
  ``struct "<4sHHI"`` = magic ``b"MGT1"``, ``n_cols`` (uint16), reserved (uint16, 0), ``n_rows`` (uint32),
  then ``n_rows * n_cols`` little-endian float64, row-major. Column 0 is always bench time ``t_s``; the
  columns of each topic are listed in :data:`BATCH_TOPICS` (units in the names; NaN = no value, booleans
  as 0/1, the controller state as its code in :class:`controller.statemachine.State`).
* **json** (events, status, commands): one UTF-8 JSON object.

The schema is also served live by the bench at ``maglev/<bench-id>/bench/schema`` (JSON).
"""

from __future__ import annotations

import json
import math
import re
import struct
from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

from bench.trace import N_MAGNETS, Trace

MAGIC = b"MGT1"
HEADER = struct.Struct("<4sHHI")
PREFIX = "maglev"
BENCH_ID_RE = re.compile(r"[A-Za-z0-9_-]{1,32}")

FloatMatrix = npt.NDArray[np.float64]


def _per_magnet(name: str) -> list[str]:
    """``gap_m`` -> ``gap_m[0]`` .. ``gap_m[19]`` (magnets 0-9 left side, 10-19 right side)."""
    return [f"{name}[{k}]" for k in range(N_MAGNETS)]


# node/topic -> column names (column 0 is t_s). Order is the wire order.
BATCH_TOPICS: Mapping[str, tuple[str, ...]] = {
    "plant/pose": ("t_s", "x_cg_m", "heave_m", "roll_rad", "pitch_rad"),
    "plant/gap": ("t_s", *_per_magnet("gap_m")),
    "plant/current": ("t_s", *_per_magnet("current_a")),
    "plant/force": ("t_s", *_per_magnet("force_n")),
    "sensors/gap": ("t_s", *_per_magnet("gap_m")),
    "sensors/position": ("t_s", "x_m"),
    "controller/estimate": ("t_s", "heave_m", "roll_rad", "pitch_rad", "heave_ref_m"),
    "controller/virtual": ("t_s", "force_n", "pitch_force_n", "roll_split"),
    "controller/command": ("t_s", *_per_magnet("current_a")),
    "controller/active": ("t_s", *_per_magnet("active")),
    "controller/state": ("t_s", "state"),
    "controller/timing": ("t_s", "period_s", "latency_s", "missing_samples", "cpu_decode_s", "cpu_control_s",
                          "cpu_send_s"),
}
# The EMS rig's (bench.ems_can; docs/telemetry.md "The EMS rig"): one magnet, so one column per signal.
EMS_BATCH_TOPICS: Mapping[str, tuple[str, ...]] = {
    "plant/magnet": ("t_s", "gap_m", "vel_m_s", "flux_wb", "current_a", "force_n", "voltage_v", "mass_kg",
                     "rail_m"),
    "controller/magnet": ("t_s", "gap_meas_m", "current_meas_a", "voltage_cmd_v", "u_m_s3", "y3_m_s2",
                          "vel_hat_m_s", "integral_m_s"),
    "controller/loop": ("t_s", "period_s", "latency_s", "missing_samples"),
}
# node/topic -> what the JSON object holds.
JSON_TOPICS: Mapping[str, str] = {
    "bench/events": '{"t_s": float, "source": "bench", "kind": "command|phase|fault|info", "text": str}',
    "controller/events": '{"t_s": float, "source": "controller", "kind": "state|switch|fault|request", '
                         '"text": str}',
    "nodes/status": '{"t_s": float, "nodes": {"<NODE>": {"state": str, "fault": int, "age_s": float}}, '
                    '"coil_current_a": [20 floats, measured, 10 Hz; NaN before the first status]}',
    "<node>/eos": '{"rows": {"<node/topic>": int}}: end of stream, sent once when a publisher closes',
}
# Which process publishes which batch topics (the bench's liveliness tokens use the same names).
PUBLISHERS: Mapping[str, tuple[str, ...]] = {
    "plant": ("plant/pose", "plant/gap", "plant/current", "plant/force", "sensors/gap", "sensors/position"),
    "controller": ("controller/estimate", "controller/virtual", "controller/command", "controller/active",
                   "controller/state", "controller/timing"),
}


class PayloadError(ValueError):
    """A telemetry payload that does not follow the documented layout (the message says how)."""


def check_bench_id(bench_id: str) -> str:
    if BENCH_ID_RE.fullmatch(bench_id) is None:
        raise ValueError(f"bench id {bench_id!r}: expected 1-32 characters of A-Z a-z 0-9 _ -")
    return bench_id


def key(bench_id: str, node_topic: str) -> str:
    """``maglev/<bench-id>/<node>/<topic>``."""
    return f"{PREFIX}/{check_bench_id(bench_id)}/{node_topic}"


def split_key(key_expr: str) -> tuple[str, str]:
    """``maglev/<bench-id>/<node>/<topic>`` -> ``(bench_id, "node/topic")``."""
    parts = key_expr.split("/", 2)
    if len(parts) != 3 or parts[0] != PREFIX:
        raise PayloadError(f"key {key_expr!r}: expected {PREFIX}/<bench-id>/<node>/<topic>")
    return parts[1], parts[2]


def encode_batch(rows: FloatMatrix) -> bytes:
    """A (n_rows, n_cols) float matrix as a batch payload."""
    m = np.ascontiguousarray(rows, dtype="<f8")
    if m.ndim != 2:
        raise PayloadError(f"batch must be 2-D (rows, columns), got shape {m.shape}")
    return HEADER.pack(MAGIC, m.shape[1], 0, m.shape[0]) + m.tobytes()


def decode_batch(payload: bytes, n_cols: int | None = None) -> FloatMatrix:
    """A batch payload back to its (n_rows, n_cols) matrix; PayloadError if it is malformed."""
    if len(payload) < HEADER.size:
        raise PayloadError(f"batch payload of {len(payload)} bytes: shorter than the {HEADER.size}-byte header")
    magic, cols, _, rows = HEADER.unpack_from(payload)
    if magic != MAGIC:
        raise PayloadError(f"batch magic {magic!r}: expected {MAGIC!r}")
    if n_cols is not None and cols != n_cols:
        raise PayloadError(f"batch has {cols} columns: expected {n_cols}")
    expected = HEADER.size + 8 * rows * cols
    if len(payload) != expected:
        raise PayloadError(f"batch of {rows}x{cols} needs {expected} bytes, got {len(payload)}")
    return np.frombuffer(payload, dtype="<f8", offset=HEADER.size).reshape(rows, cols)


def encode_json(obj: Mapping[str, Any]) -> bytes:
    return json.dumps(obj, allow_nan=True, separators=(",", ":")).encode()


def decode_json(payload: bytes) -> dict[str, Any]:
    try:
        obj = json.loads(payload.decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PayloadError(f"JSON payload: {exc}") from None
    if not isinstance(obj, dict):
        raise PayloadError(f"JSON payload: expected an object, got {type(obj).__name__}")
    return obj


def schema_document() -> dict[str, Any]:
    """What ``maglev/<bench-id>/bench/schema`` serves."""
    return {"key": f"{PREFIX}/<bench-id>/<node>/<topic>",
            "batch": {"header": "struct <4sHHI: magic b'MGT1', n_cols, 0, n_rows; then float64 LE row-major",
                      "topics": {k: list(v) for k, v in BATCH_TOPICS.items()},
                      "ems_topics": {k: list(v) for k, v in EMS_BATCH_TOPICS.items()}},
            "json": dict(JSON_TOPICS)}


# --- per-period rows of the processes (bench.records) -> batch matrices -------------------------------

def _stack(*cols: npt.ArrayLike) -> FloatMatrix:
    return np.column_stack([np.asarray(c, dtype=np.float64) for c in cols])


def plant_batches(rows: npt.NDArray[np.void]) -> dict[str, FloatMatrix]:
    """The plant-emulator's rows (``bench.records.PLANT_ROW``) as its topics' matrices."""
    t = rows["t"]
    pose = rows["pose"]
    return {
        "plant/pose": _stack(t, rows["x_cg"], pose[:, 0], pose[:, 1], pose[:, 2]),
        "plant/gap": _stack(t, rows["gap"]),
        "plant/current": _stack(t, rows["current"]),
        "plant/force": _stack(t, rows["force"]),
        "sensors/gap": _stack(t, rows["gap_sample"]),
        "sensors/position": _stack(t, rows["x_sample"]),
    }


def controller_batches(rows: npt.NDArray[np.void]) -> dict[str, FloatMatrix]:
    """The controller's rows (``bench.records.CONTROLLER_ROW``) as its topics' matrices."""
    t = rows["t"]
    est = rows["estimate"]
    return {
        "controller/estimate": _stack(t, est[:, 0], est[:, 1], est[:, 2], rows["z_ref"]),
        "controller/virtual": _stack(t, rows["virtual"]),
        "controller/command": _stack(t, rows["current_cmd"]),
        "controller/active": _stack(t, rows["active"]),
        "controller/state": _stack(t, rows["state"]),
        "controller/timing": _stack(t, rows["period_s"], rows["latency_s"], rows["missing"], rows["cpu_s"]),
    }


def ems_plant_batches(rows: npt.NDArray[np.void]) -> dict[str, FloatMatrix]:
    """The EMS emulator's rows (``bench.ems_records.EMS_PLANT_ROW``) as its topic's matrix."""
    return {"plant/magnet": _stack(*(rows[n] for n in ("t", "gap", "vel", "flux", "current", "force", "voltage",
                                                       "mass", "rail")))}


def ems_controller_batches(rows: npt.NDArray[np.void]) -> dict[str, FloatMatrix]:
    """The EMS controller loop's rows (``bench.ems_records.EMS_CONTROLLER_ROW``) as its topics' matrices."""
    t = rows["t"]
    return {
        "controller/magnet": _stack(t, *(rows[n] for n in ("gap_meas", "current_meas", "voltage_cmd", "u", "y3",
                                                            "vel_hat", "integral"))),
        "controller/loop": _stack(t, rows["period_s"], rows["latency_s"], rows["missing"]),
    }


def trace_batches(trace: Trace) -> dict[str, FloatMatrix]:
    """A model-in-the-loop run's trace as the same topics (no sensors/position or timing at ``mil``:
    there is no position node and no loop)."""
    tr = trace.view()
    t = tr.t
    return {
        "plant/pose": _stack(t, tr.x_cg, tr.z, tr.roll, tr.pitch),
        "plant/gap": _stack(t, tr.gap),
        "plant/current": _stack(t, tr.current),
        "plant/force": _stack(t, tr.force),
        "sensors/gap": _stack(t, tr.gap_meas),
        "controller/estimate": _stack(t, tr.z_hat, tr.roll_hat, tr.pitch_hat, tr.z_ref),
        "controller/virtual": _stack(t, tr.virt_f, tr.virt_fq, tr.virt_alpha),
        "controller/command": _stack(t, tr.current_cmd),
        "controller/active": _stack(t, tr.active),
        "controller/state": _stack(t, tr.state),
    }


def event(t_s: float, source: str, kind: str, text: str) -> dict[str, Any]:
    return {"t_s": round(t_s, 6) if math.isfinite(t_s) else None, "source": source, "kind": kind, "text": text}
