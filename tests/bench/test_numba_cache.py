"""The compiled kernels' cache lives in the user's cache directory (bench.numba_cache), not in the package."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from bench.numba_cache import use_user_cache, user_cache_dir


def test_the_cache_dir_follows_xdg_and_an_explicit_setting_wins(monkeypatch: pytest.MonkeyPatch,
                                                                tmp_path: Path) -> None:
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert user_cache_dir() == tmp_path / "xdg" / "maglev-bench"
    assert use_user_cache() == str(tmp_path / "xdg" / "maglev-bench" / "numba") == os.environ["NUMBA_CACHE_DIR"]
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))
    assert use_user_cache() == str(tmp_path / "mine")


def test_numba_writes_its_cache_there_and_not_beside_the_source(tmp_path: Path) -> None:
    """A cached njit function in a throwaway module, compiled in a fresh process after use_user_cache:
    its index lands below $XDG_CACHE_HOME/maglev-bench/numba, no __pycache__ entry beside the module."""
    src = tmp_path / "src"
    src.mkdir()
    (src / "kern.py").write_text(textwrap.dedent("""
        from numba import njit

        @njit(cache=True)
        def twice(x):
            return 2 * x
    """))
    code = ("import sys; from bench.numba_cache import use_user_cache; use_user_cache(); "
            f"sys.path.insert(0, {str(src)!r}); import kern; assert kern.twice(21) == 42")
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    cached = list((tmp_path / "xdg" / "maglev-bench" / "numba").rglob("kern.twice-*.nbi"))
    assert cached, sorted(p.name for p in (tmp_path / "xdg").rglob("*"))
    assert not list(src.rglob("*.nbi"))
