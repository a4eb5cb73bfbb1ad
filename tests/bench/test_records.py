"""Incremental per-period rows: written in batches, read back whole or the last one alone; whole files
written atomically; the run directory claimed atomically; a full disk loses whole rows only."""

from __future__ import annotations

import contextlib
import errno
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench.framelog import FRAME_RECORD
from bench.records import (
    BLF_BYTES_PER_PERIOD,
    CONTROLLER_ROW,
    PARQUET_BYTES_PER_PERIOD,
    PERIODIC_FRAME_BYTES,
    PLANT_ROW,
    RESERVE_NAME,
    RRD_FIXED_BYTES_PER_PERIOD,
    RRD_STATIC_BYTES,
    RowWriter,
    atomic_write,
    estimate_run_bytes,
    free_bytes,
    make_reserve,
    merge_trace,
    read_last_row,
    read_owner,
    read_rows,
    rrd_bytes_per_period,
    trace_row_bytes,
)
from bench.trace import Trace


def test_rows_round_trip_and_a_torn_row_is_ignored(tmp_path: Path) -> None:
    path = tmp_path / "plant.bin"
    writer = RowWriter(path, PLANT_ROW, batch=4)
    for n in range(10):
        r = writer.row()
        r["n"], r["t"] = n, n * 1e-3
    assert read_rows(path, PLANT_ROW).shape[0] == 8        # two full batches flushed, two rows pending
    writer.close()
    rows = read_rows(path, PLANT_ROW)
    assert rows["n"].tolist() == list(range(10))
    with path.open("ab") as f:                              # a crash mid-write leaves a partial row
        f.write(b"\x00" * (PLANT_ROW.itemsize // 2))
    assert read_rows(path, PLANT_ROW).shape[0] == 10
    last = read_last_row(path, PLANT_ROW)
    assert last is not None and int(last["n"]) == 9
    assert read_last_row(tmp_path / "missing.bin", PLANT_ROW) is None


def test_a_row_put_whole_is_the_row_filled_field_by_field(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    rows = np.zeros(7, dtype=CONTROLLER_ROW)
    for name in CONTROLLER_ROW.names:
        rows[name] = rng.normal(size=rows[name].shape) * 50 if rows[name].dtype.kind == "f" else \
            rng.integers(0, 2 if rows[name].dtype.kind == "b" else 100, size=rows[name].shape)
    by_field, whole = RowWriter(tmp_path / "a.bin", CONTROLLER_ROW, batch=3), \
        RowWriter(tmp_path / "b.bin", CONTROLLER_ROW, batch=3)
    for row in rows:
        r = by_field.row()
        for name in CONTROLLER_ROW.names:
            r[name] = row[name]
        whole.put(tuple(row[name] for name in CONTROLLER_ROW.names))
    by_field.close()
    whole.close()
    assert (tmp_path / "a.bin").read_bytes() == (tmp_path / "b.bin").read_bytes() == rows.tobytes()


def test_merge_matches_periods_and_falls_back_to_the_controller_view() -> None:
    plant = np.zeros(5, dtype=PLANT_ROW)
    ctrl = np.zeros(4, dtype=CONTROLLER_ROW)
    plant["n"] = [0, 1, 2, 3, 4]
    plant["pose"][:, 0] = [10, 11, 12, 13, 14]
    ctrl["n"] = [1, 2, 3, 5]
    ctrl["estimate"][:, 0] = [-1, -2, -3, -5]
    merged = merge_trace(plant, ctrl)
    assert merged.length == 3
    assert merged.z[:3].tolist() == [11, 12, 13] and merged.z_hat[:3].tolist() == [-1, -2, -3]
    alone = merge_trace(np.zeros(0, dtype=PLANT_ROW), ctrl)   # hil: no emulator
    assert alone.length == 4 and alone.z[:4].tolist() == [-1, -2, -3, -5]
    assert np.all(np.isnan(alone.force[:4]))


# --- nothing lost: full disks, atomic files, the run directory's claim --------------------------------

def test_a_full_disk_loses_whole_rows_only_and_the_writer_goes_on(small_disk: Callable[[int], Path]) -> None:
    """ENOSPC mid-block: the file is cut back to its last whole row (later rows stay aligned), the rows are
    counted as lost, the writer never raises; once there is room again the next rows are written."""
    disk = small_disk(1 << 20)
    filler = disk / "filler"
    filler.write_bytes(b"\0" * ((1 << 20) - 64 * 1024))       # leave about 64 kB
    writer = RowWriter(disk / "plant.bin", PLANT_ROW, batch=50)
    n = 0
    while writer.lost_rows == 0:
        for _ in range(50):
            r = writer.row()
            r["n"] = n
            n += 1
        writer.flush()
        assert n < 100_000
    size = (disk / "plant.bin").stat().st_size
    assert size % PLANT_ROW.itemsize == 0 and size > 0
    written = read_rows(disk / "plant.bin", PLANT_ROW)["n"]
    assert (written == np.arange(written.shape[0])).all()    # what is there is whole and in order
    filler.unlink()                                           # room again
    first_after = n
    for _ in range(50):
        r = writer.row()
        r["n"] = n
        n += 1
    writer.close()
    rows = read_rows(disk / "plant.bin", PLANT_ROW)["n"]
    assert rows[-50:].tolist() == list(range(first_after, first_after + 50))
    assert writer.lost_rows >= 50 and "No space left" in (writer.report().get("plant_error") or "")


def test_an_atomic_write_leaves_the_old_file_or_the_new_one(small_disk: Callable[[int], Path]) -> None:
    """A write that fails (a full disk, an error inside the writer) leaves the previous file whole and no
    temporary file; with the reserve, ENOSPC releases it and the small final record still fits."""
    disk = small_disk(1 << 20)
    target = disk / "record.json"
    atomic_write(target, b"old")

    def boom(f: Any) -> None:
        f.write(b"half")
        raise OSError(5, "Input/output error")

    with pytest.raises(OSError):
        atomic_write(target, boom)
    assert target.read_bytes() == b"old" and sorted(p.name for p in disk.iterdir()) == ["record.json"]
    assert make_reserve(disk, 256 * 1024)
    (disk / "filler").write_bytes(b"\0" * ((1 << 20) - 256 * 1024 - 8192))
    with contextlib.suppress(OSError), (disk / "filler").open("ab") as f:        # the rest, to the last byte
        while True:
            f.write(b"\0" * 4096)
            f.flush()
    with pytest.raises(OSError) as no_room:
        atomic_write(target, b"x" * 100_000)           # no reserve: refused, old file intact
    assert no_room.value.errno == errno.ENOSPC and target.read_bytes() == b"old"
    atomic_write(target, b"new" * 30_000, reserve=True)  # from the reserve
    assert target.read_bytes() == b"new" * 30_000
    # The reserve is taken again from what is left, so a big writer after this cannot eat the next record's room.
    assert 0 < (disk / RESERVE_NAME).stat().st_size < 256 * 1024
    assert (free_bytes(disk) or 0) < 8192
    assert not [p for p in disk.iterdir() if p.name.startswith(".record.json.tmp")]


_CLAIMER = """
import json, os, sys, time
from pathlib import Path
from bench.records import claim_run_dir
base, go, n = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
while not go.exists():
    time.sleep(0.0005)
mine = []
for _ in range(n):
    d = claim_run_dir(base)
    (d / "record.json").write_text(json.dumps({"pid": os.getpid()}))
    mine.append(str(d))
print(json.dumps(mine))
"""


def test_runs_started_together_claim_distinct_directories(tmp_path: Path) -> None:
    """Real concurrent processes claiming the same --out over and over: every claim is a directory of its
    own (an empty directory that exists is taken once, then -2, -3, ...), owned by its claimer."""
    import json
    import subprocess
    import sys

    base, go = tmp_path / "X", tmp_path / "go"
    base.mkdir()                                  # an empty directory: taken, as before, by one of them
    procs = [subprocess.Popen([sys.executable, "-c", _CLAIMER, str(base), str(go), "15"], stdout=subprocess.PIPE,
                              text=True) for _ in range(6)]
    time.sleep(1.5)                               # every interpreter started, waiting
    go.touch()
    claims = []
    for p in procs:
        out, _ = p.communicate(timeout=120)
        assert p.returncode == 0
        claims += [(Path(d), p.pid) for d in json.loads(out)]
    dirs = [d for d, _ in claims]
    assert len(set(dirs)) == len(dirs) == 90, sorted(map(str, dirs))
    assert base in dirs
    for d, pid in claims:
        assert json.loads((d / "record.json").read_text())["pid"] == pid
        assert read_owner(d)["pid"] == pid


def test_two_cli_runs_with_the_same_out_keep_both_records(tmp_path: Path) -> None:
    """Two `maglev-bench run` started together with the same --out: both records, in two directories."""
    import json
    import subprocess
    import sys

    out = tmp_path / "X"
    procs = [subprocess.Popen([sys.executable, "-m", "bench.cli", "run", "levitation", "--out", str(out), "--quiet",
                               "--no-figures", "--set", "level=mil", "--set", "telemetry.record=false",
                               "--set", f"sensors.seed={seed}"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for seed in (1, 2)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    dirs = sorted(tmp_path.iterdir())
    assert [d.name for d in dirs] == ["X", "X-2"]
    seeds = sorted(json.loads((d / "record.json").read_text())["metadata"]["bench_config"]["sensors"]["seed"]
                   for d in dirs)
    assert seeds == [1, 2]


def test_the_estimate_is_what_a_run_writes_per_artefact() -> None:
    """The free-space estimate: rows by their dtype, the trace by its row, candump text by frame lengths."""
    est = estimate_run_bytes(level="sil", rig="tray", rate_hz=1000.0, duration_s=10.0, figures=True,
                             telemetry_record=True)
    periods = 10_001
    assert est.periods == periods
    assert est.artefacts["plant.bin"] == periods * PLANT_ROW.itemsize
    assert est.artefacts["controller.bin"] == periods * CONTROLLER_ROW.itemsize
    assert est.artefacts["frames.bin"] == periods * FRAME_RECORD.size * 5
    tr = Trace.allocate(3)
    assert trace_row_bytes() == sum(v.nbytes for v in vars(tr).values() if isinstance(v, np.ndarray)) // 3
    # at the end all exist at once: the journals and frames.bin with trace.parquet and the CAN log made of them
    assert est.artefacts["trace.parquet"] == periods * PARQUET_BYTES_PER_PERIOD["sil"] + 10_000
    assert est.artefacts["can.blf"] == periods * BLF_BYTES_PER_PERIOD
    assert "can.log" not in est.artefacts
    # the recording at telemetry.record_rate_hz (100 Hz: a tenth of the scalars' full-rate bytes)
    full = rrd_bytes_per_period("sil", 1000.0, None)
    assert est.artefacts["telemetry.rrd"] == int(periods * rrd_bytes_per_period("sil", 1000.0, 100.0)) \
        + RRD_STATIC_BYTES
    assert rrd_bytes_per_period("sil", 1000.0, 100.0) == pytest.approx(
        RRD_FIXED_BYTES_PER_PERIOD + 0.1 * (full - RRD_FIXED_BYTES_PER_PERIOD))
    every = estimate_run_bytes(level="sil", rig="tray", rate_hz=1000.0, duration_s=10.0, figures=True,
                               telemetry_record=True, record_rate_hz=5000.0, can_log="candump")
    assert every.artefacts["telemetry.rrd"] == periods * full + RRD_STATIC_BYTES and "can.blf" not in every.artefacts
    assert every.artefacts["can.log"] > est.artefacts["can.blf"]
    mil = estimate_run_bytes(level="mil", rig="tray", rate_hz=1000.0, duration_s=10.0, figures=False,
                             telemetry_record=False)
    assert set(mil.artefacts) == {"trace.parquet", "small files + reserve"}
    from drivers.codec import TrayCodec
    from drivers.frames import CoilCommand, GapSample, PositionSample, Side, Sync

    codec = TrayCodec()
    lengths = tuple(len(codec.encode(v).data) for v in (Sync(0, 1000), GapSample(Side.LEFT, 0, (0.005,) * 10),
                                                         GapSample(Side.RIGHT, 0, (0.005,) * 10),
                                                         PositionSample(0, 0.0, True), CoilCommand(0, (0.0,) * 20)))
    assert lengths == PERIODIC_FRAME_BYTES
