"""What the bench's entry-point groups share (rigs: ``maglev_bench.rigs``, procedures:
``maglev_bench.procedures``): the entry points of a group, and one loaded and checked the same way for each
(a name that is not a shipped one's, an object of the expected type under the entry point's own name), with
where it came from (``source``: group, entry point, distribution and version) for the record."""

from __future__ import annotations

import importlib.metadata as md
from collections.abc import Collection
from typing import Any, TypeVar

T = TypeVar("T")


def entry_points(group: str) -> dict[str, md.EntryPoint]:
    """The installed entry points of ``group`` by name."""
    return {ep.name: ep for ep in md.entry_points(group=group)}


def where(ep: md.EntryPoint, group: str) -> str:
    """How a message names an entry point: ``entry point 'x' = 'pkg.mod:obj' of group 'g'``."""
    return f"entry point {ep.name!r} = {ep.value!r} of group {group!r}"


def load_plugin(ep: md.EntryPoint, group: str, *, shipped: Collection[str], expected: type[T], what: str,
                error: type[Exception]) -> tuple[T, dict[str, Any]]:
    """The object ``ep`` names, checked (``error`` naming the entry point, what it gave and what was
    expected: ``what``, e.g. "a bench.rigs.Rig"; ``expected``'s instances have a ``name``), and its source."""
    at = where(ep, group)
    kind = what.split(".")[-1].lower()
    if ep.name in shipped:
        raise error(f"{at}: the name {ep.name!r} is a shipped {kind}'s; expected another name")
    try:
        obj = ep.load()
    except Exception as exc:  # (any import error of the user's package is reported, not raised as is)
        raise error(f"{at}: cannot load it ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, expected):
        raise error(f"{at}: it gives {obj!r:.60} ({type(obj).__name__}), expected {what}")
    name = getattr(obj, "name", None)
    if name != ep.name:
        raise error(f"{at}: the {kind} is named {name!r}; expected the entry point's name {ep.name!r}")
    dist = ep.dist
    source = {"plugin": True, "entry_point": f"{group}:{ep.name} = {ep.value}",
              "distribution": dist.name if dist is not None else None,
              "version": dist.version if dist is not None else None}
    return obj, source
