"""A package of the tests' data made importable, and its entry points visible, without pip: its directory and
a site directory holding its ``.dist-info`` (METADATA, top_level.txt, entry_points.txt from its
pyproject.toml) go on sys.path and on PYTHONPATH, which the bench's child processes inherit."""

from __future__ import annotations

import os
import sys
import tomllib
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

import pytest


def project_of(package_dir: Path) -> dict[str, object]:
    """The ``[project]`` table of the package's pyproject.toml."""
    return dict(tomllib.loads((package_dir / "pyproject.toml").read_text())["project"])


@contextmanager
def plugin_on_path(package_dir: Path, site: Path, *,
                   entry_points: Mapping[str, Mapping[str, str]] | None = None) -> Iterator[Path]:
    """The package under ``package_dir`` importable and its distribution visible (here and in children)
    while the context lasts; ``entry_points`` (group -> name -> value) instead of its pyproject's."""
    project = project_of(package_dir)
    name, version = str(project["name"]), str(project["version"])
    eps = entry_points if entry_points is not None else project.get("entry-points", {})
    assert isinstance(eps, Mapping)
    top = sorted(p.name for p in package_dir.iterdir() if (p / "__init__.py").is_file())
    info = site / f"{name.replace('-', '_')}-{version}.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")
    (info / "top_level.txt").write_text("".join(f"{t}\n" for t in top))
    (info / "entry_points.txt").write_text("".join(
        f"[{group}]\n" + "".join(f"{k} = {v}\n" for k, v in group_eps.items()) for group, group_eps in eps.items()))
    paths = [str(package_dir), str(site)]
    mp = pytest.MonkeyPatch()
    for p in reversed(paths):
        mp.syspath_prepend(p)
    mp.setenv("PYTHONPATH", os.pathsep.join([*paths, *filter(None, [os.environ.get("PYTHONPATH")])]))
    try:
        yield site
    finally:
        mp.undo()
        for module in [m for m in sys.modules if m.split(".")[0] in top]:
            sys.modules.pop(module, None)
