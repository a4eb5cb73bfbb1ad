"""Fixtures of the bench's tests: a small disk that fills (a tmpfs of a chosen size)."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Callable[[int], Path]]:
    """``small_disk(size_bytes)``: an empty directory on a tmpfs of that size (mounted for the test, as root;
    the test is skipped where mounting is not permitted), unmounted in the fixture's finally."""
    mounted: list[Path] = []

    def make(size_bytes: int) -> Path:
        if shutil.which("mount") is None or os.geteuid() != 0:
            pytest.skip("mounting a tmpfs needs root and mount(8)")
        where = tmp_path / f"disk{len(mounted)}"
        where.mkdir()
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_bytes},mode=0755", "tmpfs", str(where)],
                           capture_output=True, text=True, timeout=10, check=False)
        if r.returncode != 0:
            pytest.skip(f"mount -t tmpfs is not permitted here: {r.stderr.strip()}")
        mounted.append(where)
        return where

    try:
        yield make
    finally:
        for where in mounted:
            r = subprocess.run(["umount", str(where)], capture_output=True, text=True, timeout=10, check=False)
            if r.returncode != 0:      # (something still has a file open there: detach it)
                with contextlib.suppress(subprocess.SubprocessError):
                    subprocess.run(["umount", "-l", str(where)], capture_output=True, timeout=10, check=False)
