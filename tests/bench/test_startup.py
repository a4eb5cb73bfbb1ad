"""bench.startup: a bench process started with ``--wait-go`` imports, then waits for the orchestrator's go."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.parametrize("module", ["bench.hosts.controller_process", "bench.hosts.plant_process", "bench.recorder"])
def test_end_of_input_before_the_go_ends_the_process_without_doing_anything(module: str, tmp_path: Path) -> None:
    # The configuration does not exist yet (the orchestrator writes it before the go): never read.
    proc = subprocess.run([sys.executable, "-m", module, "--config", str(tmp_path / "config.json"), "--out",
                           str(tmp_path), "--wait-go"], stdin=subprocess.DEVNULL, capture_output=True, timeout=60)
    assert proc.returncode == 1, proc.stderr.decode(errors="replace")[-2000:]
    assert list(tmp_path.iterdir()) == []
