"""Secret files read the one way every reader needs (stdlib only: the hub process imports it before anything
else): a file only its owner may read (:func:`read_private_file`: the Zenoh password and dictionary, the TLS
key, the hub token), and the CAN hub's token file (:func:`read_token_file`)."""

from __future__ import annotations

import os
from pathlib import Path


class PrivateFileError(ValueError):
    """What is wrong with a secret file (the caller names the file and its role)."""


TokenFileError = PrivateFileError
"""What is wrong with a token file (the name the hub and its clients catch)."""


def private_file_problem(path: str) -> str | None:
    """Why ``path`` is not a file only its owner may read, or None."""
    try:
        mode = os.stat(Path(path).expanduser()).st_mode
    except OSError as exc:
        return f"cannot read it ({exc.strerror})"
    if mode & 0o077:
        return (f"other users may read it (mode {mode & 0o777:04o}): expected a file only its owner can read "
                f"(chmod 600 {path})")
    return None


def read_private_file(path: str) -> str:
    """The text of ``path``, a file only its owner may read (PrivateFileError naming what is wrong)."""
    problem = private_file_problem(path)
    if problem is None:
        try:
            return Path(path).expanduser().read_text()
        except OSError as exc:
            problem = f"cannot read it ({exc.strerror})"
    raise PrivateFileError(problem)


def read_token_file(path: str) -> str:
    """The token: the first line of ``path``, a file only its owner may read, of at least 16 URL-safe
    characters (TokenFileError naming what is wrong otherwise)."""
    token = read_private_file(path).partition("\n")[0].strip()
    if len(token) < 16 or not token.isprintable() or "/" in token or " " in token:
        raise TokenFileError("expected one line of at least 16 URL-safe characters")
    return token
