"""Where numba keeps the compiled kernels: a user cache directory, not inside the installed package.

numba's default is a ``__pycache__`` next to each source file, which for an installed bench is inside
site-packages (read-only for a user, shared between users, lost on reinstall). ``NUMBA_CACHE_DIR`` moves it;
it must be set before numba is imported. :func:`use_user_cache` sets it (unless the environment already
does) to ``$XDG_CACHE_HOME/maglev-bench/numba`` (``~/.cache/maglev-bench/numba``); the bench's processes
inherit it. numba mirrors each source file's path below that directory, so two checkouts never share an
entry.
"""

from __future__ import annotations

import os
from pathlib import Path


def user_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/maglev-bench`` (default ``~/.cache/maglev-bench``)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "maglev-bench"


def use_user_cache() -> str:
    """Set ``NUMBA_CACHE_DIR`` for this process and its children unless it is set; returns the directory."""
    return os.environ.setdefault("NUMBA_CACHE_DIR", str(user_cache_dir() / "numba"))
