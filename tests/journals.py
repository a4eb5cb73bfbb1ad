"""Test helper: a journal (``plant.bin``, ``ems_controller.bin``, ...) written as a process writes it, row by
row through :class:`bench.records.RowWriter` in its batches."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bench.records import RowWriter


def write_journal(path: Path, rows: np.ndarray, batch: int = 64) -> None:
    """``rows`` (a structured array of the journal's dtype) to ``path``, one put per row."""
    writer = RowWriter(path, rows.dtype, batch=batch)
    for r in rows:
        writer.put(tuple(r[name] for name in rows.dtype.names))
    writer.close()
