"""The CAN hub's token file, read the one way the hub and its clients both need (stdlib only: the hub
process imports it before anything else)."""

from __future__ import annotations

import os
from pathlib import Path


class TokenFileError(ValueError):
    """What is wrong with a token file (the caller names the file and its role)."""


def read_token_file(path: str) -> str:
    """The token: the first line of ``path``, a file only its owner may read, of at least 16 URL-safe
    characters (TokenFileError naming what is wrong otherwise)."""
    try:
        mode = os.stat(path).st_mode
        token = Path(path).read_text().partition("\n")[0].strip()
    except OSError as exc:
        raise TokenFileError(f"cannot read it ({exc.strerror})") from None
    if mode & 0o077:
        raise TokenFileError(f"other users may read it (mode {mode & 0o777:04o}): expected 0600")
    if len(token) < 16 or not token.isprintable() or "/" in token or " " in token:
        raise TokenFileError("expected one line of at least 16 URL-safe characters")
    return token
