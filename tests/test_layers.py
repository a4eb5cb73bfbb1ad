"""The import layers of docs/architecture-layers.md: the contracts of [tool.importlinter] hold, every bench
module is in one of the bench's two layers, and the bench's child processes import the installed package
even from a working directory with a ``controller/`` (or ``bench/``) folder of its own."""

from __future__ import annotations

import json
import pkgutil
import subprocess
import sys
import tomllib
from pathlib import Path

import bench

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _contract(contract_id: str) -> dict:
    cfg = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["importlinter"]
    return next(c for c in cfg["contracts"] if c["id"] == contract_id)


def test_the_import_contracts_hold() -> None:
    out = subprocess.run([str(BIN / "lint-imports")], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert "0 broken" in out.stdout


def test_every_bench_module_is_in_one_of_the_bench_layers() -> None:
    """A layers contract checks only the modules it names: a new bench module must be put in the bench's
    application layer (above the procedures) or in its runtime (below them)."""
    layers = _contract("layers")["layers"]
    named = [{m.strip() for m in layer.replace("|", ":").split(":")} for layer in layers]
    app, runtime = named[0], named[2]
    assert not app & runtime, app & runtime
    modules = {m.name for m in pkgutil.iter_modules(bench.__path__, "bench.")}
    missing = sorted(modules - app - runtime)
    stale = sorted((app | runtime) - modules)
    assert not missing, f"bench modules in no layer of [tool.importlinter] 'layers': {missing}"
    assert not stale, f"layers name modules that do not exist: {stale}"


def test_a_sil_run_from_a_folder_with_its_own_controller_package_uses_the_installed_one(tmp_path: Path) -> None:
    """The processes start with the safe import path (``python -P``): a ``controller/``, ``plantsim/`` or
    ``bench/`` folder in the user's working directory does not shadow the installed packages."""
    work = tmp_path / "work"
    marker = tmp_path / "shadowed.txt"
    for name in ("controller", "plantsim", "bench"):
        (work / name).mkdir(parents=True)
        (work / name / "__init__.py").write_text(
            f"import os\nopen({str(marker)!r}, 'a').write(f'{name} in pid {{os.getpid()}}\\n')\n"
            f"raise ImportError('the {name}/ of the working directory was imported')\n")
    out = tmp_path / "run"
    res = subprocess.run([str(BIN / "maglev-bench"), "run", "levitation", "--out", str(out), "--quiet",
                          "--no-figures", "--set", "level=sil", "--set", "levitation.hold_s=0.5"],
                         cwd=work, capture_output=True, text=True, timeout=300)
    assert not marker.exists(), marker.read_text()
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    assert json.loads((out / "record.json").read_text())["outcome"] == "PASS"
