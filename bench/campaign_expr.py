"""A small, safe expression language for campaign specs (``[expect]``, ``[derive]``).

Expressions are parsed with Python's own parser (``ast.parse(mode="eval")``) and then checked against a
whitelist: nothing is ever handed to ``eval``. What is allowed:

* literals: numbers, strings, ``true``/``false`` (or ``True``/``False``), lists/tuples of literals;
  the bare words ``PASS``, ``FAIL``, ``ERROR``, ``ABORTED`` are the outcome strings;
* names: a configuration key as written in TOML (``load.mass_kg``, ``controller.kind``, ``level``) or a
  measurement of the same run (``settle_time_s``, or ``phase.measurement`` where two phases share a name);
* arithmetic ``+ - * / // % **`` on numbers, comparisons (chained: ``0 < x <= 1``), ``in``/``not in``
  (a list, or a substring of a string), ``and``/``or``/``not``, ``A if COND else B``;
* calls to the functions in :data:`FUNCTIONS` (``abs``, ``min``, ``max``, ``sqrt``, ``hypot``, ...).

Arithmetic is on numbers only (no string repetition), ``**`` is done in floating point (an overflow is an
error, not a hang), and an expression is at most :data:`MAX_SOURCE` characters. Every name an expression
uses is known after parsing (:attr:`Expr.names`), so a spec is checked against the configuration schema
and the procedure's measurements before anything runs.
"""

from __future__ import annotations

import ast
import math
import operator
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

MAX_SOURCE = 2000
OUTCOME_WORDS = {"PASS": "PASS", "FAIL": "FAIL", "ERROR": "ERROR", "ABORTED": "ABORTED"}
CONSTANTS: Mapping[str, Any] = {**OUTCOME_WORDS, "true": True, "false": False, "True": True, "False": False,
                                "pi": math.pi, "inf": math.inf}


def _clip(x: float, lo: float, hi: float) -> float:
    return min(max(x, lo), hi)


FUNCTIONS: Mapping[str, Callable[..., Any]] = {
    "abs": abs, "min": min, "max": max, "round": round, "sqrt": math.sqrt, "hypot": math.hypot,
    "exp": math.exp, "log": math.log, "log10": math.log10, "sin": math.sin, "cos": math.cos, "tan": math.tan,
    "atan2": math.atan2, "floor": math.floor, "ceil": math.ceil, "isfinite": math.isfinite, "clip": _clip,
}

_BINOPS: Mapping[type, Callable[[Any, Any], Any]] = {
    ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv,
    ast.FloorDiv: operator.floordiv, ast.Mod: operator.mod,
    ast.Pow: lambda a, b: math.pow(float(a), float(b)),
}
_CMPOPS: Mapping[type, Callable[[Any, Any], bool]] = {
    ast.Eq: operator.eq, ast.NotEq: operator.ne, ast.Lt: operator.lt, ast.LtE: operator.le, ast.Gt: operator.gt,
    ast.GtE: operator.ge, ast.In: lambda a, b: a in b, ast.NotIn: lambda a, b: a not in b,
}


class ExprError(ValueError):
    """An expression that does not parse, uses something not allowed, or cannot be evaluated."""


def _dotted(node: ast.AST) -> str | None:
    """``load.mass_kg`` (an Attribute chain on a Name) -> "load.mass_kg"; anything else -> None."""
    parts: list[str] = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name):
        parts.append(node.id)
        return ".".join(reversed(parts))
    return None


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


@dataclass(frozen=True)
class Expr:
    """A parsed, checked expression. ``names``: the dotted names it reads (constants and functions aside)."""

    source: str
    tree: ast.Expression
    names: frozenset[str]

    def evaluate(self, env: Mapping[str, Any]) -> Any:
        """The value with ``env`` giving every name (ExprError naming what failed)."""
        try:
            return _eval(self.tree.body, env)
        except ExprError as exc:
            raise ExprError(f"{self.source!r}: {exc}") from None
        except (TypeError, ValueError, ArithmeticError) as exc:
            raise ExprError(f"{self.source!r}: {type(exc).__name__}: {exc}") from None

    def __str__(self) -> str:
        return self.source


def parse_expr(source: str) -> Expr:
    """Parse and check ``source`` (ExprError with the reason if it is not an allowed expression)."""
    if not isinstance(source, str):
        raise ExprError(f"expected an expression string, got {type(source).__name__}")
    if len(source) > MAX_SOURCE:
        raise ExprError(f"expression longer than {MAX_SOURCE} characters")
    try:
        tree = ast.parse(source.strip(), mode="eval")
    except SyntaxError as exc:
        raise ExprError(f"{source!r}: syntax error: {exc.msg}") from None
    names: set[str] = set()
    _check(tree.body, names, source)
    return Expr(source, tree, frozenset(names))


def _check(node: ast.AST, names: set[str], source: str) -> None:
    def bad(what: str) -> ExprError:
        return ExprError(f"{source!r}: {what} is not allowed (allowed: numbers, strings, names of configuration "
                         f"keys and measurements, arithmetic, comparisons, and/or/not, X if C else Y, and the "
                         f"functions {', '.join(FUNCTIONS)})")

    if isinstance(node, ast.Constant):
        if not isinstance(node.value, int | float | str | bool):
            raise bad(f"the constant {node.value!r}")
        return
    if isinstance(node, ast.Name | ast.Attribute):
        name = _dotted(node)
        if name is None:
            raise bad("an attribute of a non-name")
        if any(part.startswith("_") for part in name.split(".")):
            raise bad(f"the name {name!r} (names never start with '_')")
        if name not in CONSTANTS and name not in FUNCTIONS:
            names.add(name)
        elif name in FUNCTIONS:
            raise bad(f"the function {name!r} without a call")
        return
    if isinstance(node, ast.BinOp):
        if type(node.op) not in _BINOPS:
            raise bad(f"the operator {type(node.op).__name__}")
        _check(node.left, names, source)
        _check(node.right, names, source)
        return
    if isinstance(node, ast.UnaryOp):
        if not isinstance(node.op, ast.USub | ast.UAdd | ast.Not):
            raise bad(f"the operator {type(node.op).__name__}")
        _check(node.operand, names, source)
        return
    if isinstance(node, ast.BoolOp):
        for v in node.values:
            _check(v, names, source)
        return
    if isinstance(node, ast.Compare):
        for op in node.ops:
            if type(op) not in _CMPOPS:
                raise bad(f"the comparison {type(op).__name__}")
        _check(node.left, names, source)
        for c in node.comparators:
            _check(c, names, source)
        return
    if isinstance(node, ast.IfExp):
        for part in (node.test, node.body, node.orelse):
            _check(part, names, source)
        return
    if isinstance(node, ast.List | ast.Tuple):
        for e in node.elts:
            _check(e, names, source)
        return
    if isinstance(node, ast.Call):
        fname = _dotted(node.func)
        if fname not in FUNCTIONS:
            raise bad(f"a call to {fname or 'an expression'!r}")
        if node.keywords or any(isinstance(a, ast.Starred) for a in node.args):
            raise bad("keyword or * arguments")
        for a in node.args:
            _check(a, names, source)
        return
    raise bad(type(node).__name__)


def _eval(node: ast.AST, env: Mapping[str, Any]) -> Any:
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, ast.Name | ast.Attribute):
        name = _dotted(node)
        assert name is not None   # checked at parse time
        if name in CONSTANTS:
            return CONSTANTS[name]
        if name not in env:
            raise ExprError(f"{name!r} has no value in this run")
        value = env[name]
        if value is None:
            raise ExprError(f"{name!r} has no value in this run (the measurement was not set)")
        return value
    if isinstance(node, ast.BinOp):
        left, right = _eval(node.left, env), _eval(node.right, env)
        if not (_is_number(left) and _is_number(right)):
            raise ExprError(f"arithmetic needs numbers, got {left!r} and {right!r}")
        number = _BINOPS[type(node.op)](left, right)
        if isinstance(number, float) and math.isinf(number) and math.isfinite(left) and math.isfinite(right):
            raise ExprError("arithmetic overflow")
        return number
    if isinstance(node, ast.UnaryOp):
        value = _eval(node.operand, env)
        if isinstance(node.op, ast.Not):
            return not _truth(value)
        if not _is_number(value):
            raise ExprError(f"unary minus/plus needs a number, got {value!r}")
        return -value if isinstance(node.op, ast.USub) else +value
    if isinstance(node, ast.BoolOp):
        if isinstance(node.op, ast.And):
            result: Any = True
            for v in node.values:
                result = _eval(v, env)
                if not _truth(result):
                    return result
            return result
        for v in node.values:
            result = _eval(v, env)
            if _truth(result):
                return result
        return False
    if isinstance(node, ast.Compare):
        left = _eval(node.left, env)
        for op, comp in zip(node.ops, node.comparators, strict=True):
            right = _eval(comp, env)
            if isinstance(op, ast.Lt | ast.LtE | ast.Gt | ast.GtE) and not (
                    (_is_number(left) and _is_number(right)) or (isinstance(left, str) and isinstance(right, str))):
                raise ExprError(f"cannot order {left!r} and {right!r}")
            if isinstance(op, ast.In | ast.NotIn) and not isinstance(right, list | tuple | str):
                raise ExprError(f"'in' needs a list or a string on its right, got {right!r}")
            if isinstance(op, ast.In | ast.NotIn) and isinstance(right, str) and not isinstance(left, str):
                raise ExprError(f"'in' a string needs a string on its left, got {left!r}")
            if not _CMPOPS[type(op)](left, right):
                return False
            left = right
        return True
    if isinstance(node, ast.IfExp):
        return _eval(node.body, env) if _truth(_eval(node.test, env)) else _eval(node.orelse, env)
    if isinstance(node, ast.List | ast.Tuple):
        return [_eval(e, env) for e in node.elts]
    if isinstance(node, ast.Call):
        fname = _dotted(node.func)
        assert fname is not None
        args = [_eval(a, env) for a in node.args]
        if not all(_is_number(a) for a in args):
            raise ExprError(f"{fname}() needs numbers, got {args!r}")
        return FUNCTIONS[fname](*args)
    raise ExprError(f"cannot evaluate {type(node).__name__}")  # pragma: no cover - rejected by _check


def _truth(value: Any) -> bool:
    if isinstance(value, bool):
        return value
    raise ExprError(f"a condition must be true or false, got {value!r}")
