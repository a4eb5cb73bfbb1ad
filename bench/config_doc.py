"""The configuration explained to people: ``maglev-bench config --dump [PROCEDURE]`` and ``list --all-keys``.

Both are derived from the dataclasses' schema (:mod:`bench.config`), so they cannot drift from what
:func:`bench.config.load_config` accepts: :func:`dump_toml` writes every key with its type, range, default
and meaning as TOML comments above ``key = value`` (a procedure's own defaults applied), and the text loads
back to the same configuration; :func:`describe_text` lists every key grouped by table, with human type
names (``number in [0, 100000] A/m``, ``one of: pd, proposed``) wrapped to a width.
"""

from __future__ import annotations

import json
import math
import re
import textwrap
from collections.abc import Mapping
from dataclasses import fields, is_dataclass
from typing import Any, get_type_hints

from bench.config import BenchConfig, _fmt_num, _Leaf, _leaves, _schema, config_to_dict, flatten, load_config

_CHAR_CLASS = re.compile(r"\[([^\]]+)\]\{(\d+),(\d+)\}")


def _chars_text(cls: str) -> str:
    """``A-Za-z0-9_-`` -> ``A-Z a-z 0-9 _ -`` (ranges and single characters, spaced)."""
    parts, i = [], 0
    while i < len(cls):
        if i + 2 < len(cls) and cls[i + 1] == "-":
            parts.append(cls[i:i + 3])
            i += 3
        else:
            parts.append(cls[i].replace("\\", ""))
            i += 1
    return " ".join(p for p in parts if p)


def _alternatives(pattern: str) -> list[str]:
    """The top-level ``|`` alternatives of a regular expression (not those inside () or [])."""
    out, depth, cls, cur = [], 0, False, ""
    i = 0
    while i < len(pattern):
        c = pattern[i]
        if c == "\\" and i + 1 < len(pattern):
            cur += pattern[i:i + 2]
            i += 2
            continue
        if cls:
            cls = c != "]"
        elif c == "[":
            cls = True
        elif c == "(":
            depth += 1
        elif c == ")":
            depth -= 1
        elif c == "|" and depth == 0:
            out.append(cur)
            cur = ""
            i += 1
            continue
        cur += c
        i += 1
    return [*out, cur]


def pattern_text(pattern: str) -> str:
    """A regular expression of the schema in words where its alternatives are of the simple forms the
    schema uses (empty; a literal such as ``127\\.0\\.0\\.1``; ``[chars]{m,n}``: m to n of those
    characters); any other alternative is shown as it is."""
    words = []
    for alt in _alternatives(pattern):
        m = _CHAR_CLASS.fullmatch(alt)
        if alt == "":
            words.append("empty")
        elif m is not None:
            words.append(f"{m.group(2)}-{m.group(3)} characters of {_chars_text(m.group(1))}")
        elif re.fullmatch(r"(?:[A-Za-z0-9:_-]|\\\.)+", alt):
            words.append(alt.replace("\\.", "."))
        else:
            words.append(f"text matching {alt}")
    return ", or ".join(words)


def type_text(leaf: _Leaf) -> str:
    """What a valid value is, for people: ``number in (0, 100000] A/m``, ``integer in [0, 10] samples``,
    ``one of: pd, proposed``, ``true or false``, ``text``."""
    if leaf.choices is not None:
        more = ", or a control law from another package" if leaf.check == "control_law" else ""
        return "one of: " + ", ".join(str(c) for c in leaf.choices) + more
    if leaf.type is bool:
        return "true or false"
    if leaf.type is str:
        return "text" if leaf.pattern is None else f"text: {pattern_text(leaf.pattern)}"
    name = "integer" if leaf.type is int else "number"
    if leaf.lo is not None or leaf.hi is not None:
        lo = "-inf" if leaf.lo is None else _fmt_num(leaf.lo)
        hi = "inf" if leaf.hi is None else _fmt_num(leaf.hi)
        left = "(" if leaf.lo_open or leaf.lo is None else "["
        right = ")" if leaf.hi_open or leaf.hi is None else "]"
        name += f" in {left}{lo}, {hi}{right}"
    return f"{name} {leaf.unit}".rstrip()


def toml_value(value: Any) -> str:
    """A scalar as TOML (strings as basic strings, floats always with a point or exponent)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        text = repr(value)
        return text if any(c in text for c in ".eE") else text + ".0"
    return json.dumps(str(value))


def _tables() -> list[tuple[str, str, list[_Leaf]]]:
    """(table name or "" for the top level, the table's doc, its leaves), in declaration order."""
    schema = _schema()
    hints = get_type_hints(BenchConfig)
    top: list[_Leaf] = [n for n in schema.values() if isinstance(n, _Leaf)]
    out: list[tuple[str, str, list[_Leaf]]] = [("", (BenchConfig.__doc__ or "").strip(), top)]
    for f in fields(BenchConfig):
        node = schema[f.name]
        if isinstance(node, dict):
            cls = hints[f.name]
            doc = " ".join((cls.__doc__ or "").split()) if is_dataclass(cls) else ""
            out.append((f.name, doc, _leaves(node)))
    return out


def dump_toml(base: Mapping[str, Any] | None = None, title: str = "") -> str:
    """Every key as commented TOML: the type and range, the default (and the value ``base`` gives it,
    e.g. a procedure's own defaults), the meaning; ``key = value`` with the effective value. Loads back
    with :func:`bench.config.load_config` to the configuration it describes."""
    values = flatten(config_to_dict(load_config(base=base)))
    lines = [f"# maglev-bench configuration{f': {title}' if title else ''} (every key; `maglev-bench config "
             f"--dump` wrote it).",
             "# Load it with `--config FILE.toml`; keys left out keep their defaults. Units are in the key names.",
             ""]
    for table, doc, leaves in _tables():
        if table:
            lines += [f"[{table}]", *textwrap.wrap(doc, 110, initial_indent="# ", subsequent_indent="# ")]
        for leaf in leaves:
            value = values[leaf.key]
            note = f"default {toml_value(leaf.default)}"
            if value != leaf.default:
                note = f"{note}; {title or 'the procedure'} sets {toml_value(value)}"
            if leaf.doc:
                lines += textwrap.wrap(leaf.doc, 110, initial_indent="# ", subsequent_indent="#   ")
            lines.append(f"#   {type_text(leaf)}; {note}")
            lines.append(f"{leaf.key.rsplit('.', 1)[-1]} = {toml_value(value)}")
        lines.append("")
    return "\n".join(lines)


def key_lines(leaf: _Leaf, value: Any, width: int, indent: str = "  ") -> list[str]:
    """``key = value   (type)`` and the meaning wrapped below it."""
    head = f"{indent}{leaf.key.rsplit('.', 1)[-1] if indent == '  ' else leaf.key} = {toml_value(value)}"
    typ = type_text(leaf)
    sub = indent + "    "
    out = [f"{head}   ({typ})"] if len(head) + 5 + len(typ) <= width else \
        [head, *textwrap.wrap(f"({typ})", width, initial_indent=sub, subsequent_indent=sub + " ")]
    if leaf.doc:
        out += textwrap.wrap(leaf.doc, width, initial_indent=sub, subsequent_indent=sub)
    return out


def leaf_of(key: str) -> _Leaf:
    """The schema leaf of a dotted key (KeyError if there is none)."""
    return {leaf.key: leaf for leaf in _leaves(_schema())}[key]


def describe_text(width: int = 100, defaults: Mapping[str, Any] | None = None) -> str:
    """Every key grouped by table: ``key = default`` and its type on one line, the meaning wrapped
    below it (what ``maglev-bench list --all-keys`` prints)."""
    values = flatten(config_to_dict(load_config(base=defaults)))
    width = max(width, 60)
    lines: list[str] = []
    for table, doc, leaves in _tables():
        lines += textwrap.wrap(f"[{table}]  {doc}" if table else "(top level)", width, subsequent_indent="    ")
        for leaf in leaves:
            lines += key_lines(leaf, values[leaf.key], width)
        lines.append("")
    return "\n".join(lines)
