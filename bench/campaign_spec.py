"""Campaign specs (TOML): parsed, validated at the edge, and planned into runs. Pure: nothing is written.

The language (docs/campaigns.md has the full reference)::

    [campaign]
    procedure = "eccentric-load"
    runs = 200            # runs per grid point (required when a key is drawn at random)
    seed = 1              # campaign seed: every run's draws and sensor seed derive from it
    [set]                 # fixed overrides for every run, as --set
    level = "mil"
    [vary."load.mass_kg"]
    uniform = [0.0, 30.0]       # random: uniform, loguniform, normal (+ within), choice (+ weights), integers
    [vary."control.rate_hz"]
    values = [500, 1000]        # grid: values, linspace = [a, b, n]; the grid's points multiply
    [derive]
    "travel.duration_s" = "2 * abs(travel.distance_m) + 1"    # computed per run from the other keys
    [expect]
    outcome = "PASS if load.mass_kg < 20 else FAIL"           # or cases, measurement ranges, a reason

Every varied, set or derived key must be a configuration key and every value must be valid for it (the
configuration's own checks, :mod:`bench.config`); every name an expression reads must be a configuration
key or a measurement of the procedure. All problems are reported together (:class:`SpecError`).
"""

from __future__ import annotations

import difflib
import hashlib
import itertools
import json
import math
import os
import tomllib
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, get_args, get_origin

import numpy as np

from bench.campaign_expr import OUTCOME_WORDS, Expr, ExprError, parse_expr
from bench.config import (
    BenchConfig,
    ConfigError,
    _parse_override_value,
    check_value,
    closest_key,
    config_keys,
    config_to_dict,
    flatten,
    key_expected,
    key_type,
)

GRID_KINDS = ("values", "linspace")
RANDOM_KINDS = ("uniform", "loguniform", "normal", "choice", "integers")
DIST_KINDS = (*GRID_KINDS, *RANDOM_KINDS)
AXIS_OPTIONS = ("within", "weights")
CAMPAIGN_KEYS = ("procedure", "runs", "seed", "seed_key", "keep", "workers", "scheduler", "description")
TOP_KEYS = ("campaign", "set", "vary", "derive", "expect")
EXPECT_KEYS = ("outcome", "reason", "measurements", "case")
CASE_KEYS = ("when", "outcome", "reason", "measurements")
CHECK_KEYS = ("min", "max", "equals", "one_of")
KEEP_MODES = ("disagreeing", "all", "none")
MAX_RUNS = 100_000
MAX_PROBLEMS = 12
Keep = Literal["disagreeing", "all", "none"]


class SpecError(ValueError):
    """An invalid campaign spec; ``problems`` has one line per problem, each naming the key and the value."""

    def __init__(self, problems: str | Sequence[str]) -> None:
        self.problems: tuple[str, ...] = (problems,) if isinstance(problems, str) else tuple(problems)
        shown = list(self.problems[:MAX_PROBLEMS])
        if len(self.problems) > MAX_PROBLEMS:
            shown.append(f"... and {len(self.problems) - MAX_PROBLEMS} more problems")
        super().__init__("\n".join(shown))


def _suggest(word: str, known: Sequence[str]) -> str:
    close = difflib.get_close_matches(word, list(known), n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else ""


def format_override(key: str, value: Any) -> str:
    """``key=VALUE`` such that ``--set`` (bench.config's parser) reads back exactly ``value``."""
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, int):
        text = str(value)
    elif isinstance(value, float):
        text = repr(value)          # the shortest text that reads back as the same double (TOML accepts it)
    elif isinstance(value, str):
        text = value if _parse_override_value(value) == value and value.strip() == value and value else \
            json.dumps(value)
    else:
        raise TypeError(f"{key}: cannot write {value!r} as an override")
    return f"{key}={text}"


# --------------------------------------------------------------------------------------------------
# Varied keys
# --------------------------------------------------------------------------------------------------


def _is_num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class Axis:
    """One varied key: a grid axis (``values``, ``linspace``) or a random draw (the other kinds)."""

    key: str
    kind: str
    args: tuple[Any, ...]
    within: tuple[float, float] | None = None
    weights: tuple[float, ...] | None = None
    integral: bool = False       # the key is an int: grid points and draws are ints

    @property
    def grid(self) -> bool:
        return self.kind in GRID_KINDS

    def points(self) -> list[Any]:
        """The grid points (grid axes only)."""
        if self.kind == "values":
            return list(self.args)
        a, b, n = self.args
        pts = [float(x) for x in np.linspace(a, b, int(n))]
        return [round(p) for p in pts] if self.integral else pts

    def draw(self, rng: np.random.Generator) -> Any:
        """One random value (random axes only); deterministic for a given generator state."""
        if self.kind == "uniform":
            return float(rng.uniform(self.args[0], self.args[1]))
        if self.kind == "loguniform":
            return float(math.exp(rng.uniform(math.log(self.args[0]), math.log(self.args[1]))))
        if self.kind == "integers":
            return int(rng.integers(self.args[0], self.args[1], endpoint=True))
        if self.kind == "choice":
            p = None if self.weights is None else np.asarray(self.weights) / sum(self.weights)
            return self.args[int(rng.choice(len(self.args), p=p))]
        mean, sd = self.args                      # normal, optionally truncated to `within`
        for _ in range(10_000):
            x = float(rng.normal(mean, sd))
            if self.within is None or self.within[0] <= x <= self.within[1]:
                return x
        raise SpecError(f"vary.{self.key!r}: normal {list(self.args)} almost never falls within {self.within}")

    def describe(self) -> str:
        extra = f", within {list(self.within)}" if self.within else ""
        return f"{self.kind} {list(self.args)}{extra}"


def _parse_axis(key: str, table: Mapping[str, Any], problems: list[str]) -> Axis | None:
    where = f"vary.{json.dumps(key)}"
    if key not in config_keys():
        close = closest_key(key)
        problems.append(f"{where}: {key!r} is not a configuration key"
                        + (f"; did you mean {close!r}?" if close else " (maglev-bench list --all-keys lists them)"))
        return None
    kinds = [k for k in table if k in DIST_KINDS]
    for k in table:
        if k not in DIST_KINDS and k not in AXIS_OPTIONS:
            problems.append(f"{where}.{k} = {table[k]!r}: unknown option; expected one of {', '.join(DIST_KINDS)} "
                            f"(and {', '.join(AXIS_OPTIONS)}){_suggest(k, (*DIST_KINDS, *AXIS_OPTIONS))}")
    if len(kinds) != 1:
        problems.append(f"{where}: expected exactly one of {', '.join(DIST_KINDS)}, got "
                        f"{', '.join(kinds) or 'none'}")
        return None
    kind = kinds[0]
    raw = table[kind]
    tp = key_type(key)
    numeric = tp in (int, float)
    integral = tp is int
    n_before = len(problems)

    def bad(msg: str) -> None:
        problems.append(f"{where}.{kind} = {raw!r}: {msg}")

    def valid(value: Any, what: str) -> Any:
        try:
            return check_value(key, value)
        except ConfigError:
            bad(f"{what} {value!r} is not a valid {key}: expected {key_expected(key)}")
            return None

    if not isinstance(raw, list) or not raw:
        bad("expected a non-empty list")
        return None
    within = table.get("within")
    weights = table.get("weights")
    if within is not None and kind != "normal":
        problems.append(f"{where}.within: only a normal draw takes 'within' (a truncation range)")
    if weights is not None and kind != "choice":
        problems.append(f"{where}.weights: only a choice takes 'weights'")
    args: tuple[Any, ...]
    if kind in ("values", "choice"):
        args = tuple(valid(v, "value") for v in raw)
        if weights is not None and (not isinstance(weights, list) or len(weights) != len(raw)
                                    or not all(_is_num(w) and w >= 0 for w in weights) or sum(weights) <= 0):
            problems.append(f"{where}.weights = {weights!r}: expected {len(raw)} non-negative numbers, not all 0")
    elif not numeric:
        bad(f"{key} is {key_expected(key)}: give its values with values = [...] or choice = [...]")
        return None
    elif kind == "linspace":
        if len(raw) != 3 or not (_is_num(raw[0]) and _is_num(raw[1])) or not isinstance(raw[2], int) \
                or isinstance(raw[2], bool) or raw[2] < 1:
            bad("expected [first, last, count] with a whole count >= 1")
            return None
        args = (raw[0], raw[1], raw[2])
        probe = Axis(key, kind, args, integral=integral)
        pts = [float(p) for p in np.linspace(float(raw[0]), float(raw[1]), int(raw[2]))]
        if integral and any(abs(p - round(p)) > 1e-9 for p in pts):
            bad(f"{key} is an integer; the points {pts} are not")
        else:
            for p in probe.points():
                valid(p, "point")
    elif kind == "integers":
        if not integral:
            bad(f"{key} is {key_expected(key)}: integers draws whole numbers; use uniform = [a, b]")
            return None
        if len(raw) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) for v in raw) or raw[0] > raw[1]:
            bad("expected [lowest, highest] whole numbers, lowest <= highest (both included)")
            return None
        args = (valid(raw[0], "lowest"), valid(raw[1], "highest"))
    else:  # uniform, loguniform, normal: floats
        if integral:
            bad(f"{key} is {key_expected(key)}: {kind} draws real numbers; use integers = [lo, hi] or values")
            return None
        if len(raw) != 2 or not all(_is_num(v) for v in raw):
            bad("expected two finite numbers")
            return None
        if kind == "normal":
            if not raw[1] > 0:
                bad("expected [mean, standard deviation > 0]")
            args = (float(raw[0]), float(raw[1]))
            if within is not None:
                if not (isinstance(within, list) and len(within) == 2 and all(_is_num(v) for v in within)
                        and within[0] < within[1]):
                    problems.append(f"{where}.within = {within!r}: expected [low, high] with low < high")
                else:
                    valid(within[0], "within low")
                    valid(within[1], "within high")
        else:
            if not raw[0] < raw[1]:
                bad("expected [low, high] with low < high")
            if kind == "loguniform" and not raw[0] > 0:
                bad("a log-uniform range must be above 0")
            args = (float(raw[0]), float(raw[1]))
            valid(raw[0], "low")
            valid(raw[1], "high")
    if len(problems) > n_before:
        return None
    win = (float(within[0]), float(within[1])) if kind == "normal" and within is not None else None
    return Axis(key, kind, args, within=win, weights=tuple(weights) if weights is not None else None,
                integral=integral)


def _vary_tables(data: Mapping[str, Any], prefix: str, problems: list[str]) -> list[tuple[str, Mapping[str, Any]]]:
    """``[vary."load.mass_kg"]`` and ``[vary.load.mass_kg]`` alike: (dotted key, its table), in spec order."""
    out: list[tuple[str, Mapping[str, Any]]] = []
    for k, v in data.items():
        key = prefix + k
        if not isinstance(v, Mapping):
            problems.append(f"vary.{json.dumps(key)} = {v!r}: expected a table such as "
                            f"[vary.{json.dumps(key)}] uniform = [a, b]")
        elif any(d in v for d in DIST_KINDS) or not all(isinstance(x, Mapping) for x in v.values()):
            out.append((key, v))
        else:
            out.extend(_vary_tables(v, key + ".", problems))
    return out


# --------------------------------------------------------------------------------------------------
# Expectations
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Check:
    """A measurement within bounds: ``min``/``max`` (numbers or expressions), ``equals`` a value, or
    ``one_of`` a list of values."""

    name: str
    lo: float | Expr | None = None
    hi: float | Expr | None = None
    equals: Any = None
    one_of: tuple[Any, ...] | None = None

    def exprs(self) -> list[Expr]:
        return [b for b in (self.lo, self.hi) if isinstance(b, Expr)]

    def judge(self, env: Mapping[str, Any]) -> str | None:
        """None when the measurement meets the check, else what is wrong."""
        value = env.get(self.name)
        if value is None:
            return f"{self.name} not measured"
        if self.equals is not None:
            return None if value == self.equals else f"{self.name} = {_fmt(value)}, expected {self.equals!r}"
        if self.one_of is not None:
            return None if value in self.one_of else (f"{self.name} = {_fmt(value)}, expected one of "
                                                      f"{', '.join(repr(v) for v in self.one_of)}")
        if not _is_num(value) and not (isinstance(value, float) and math.isinf(value)):
            return f"{self.name} = {value!r} is not a number"
        lo = self.lo.evaluate(env) if isinstance(self.lo, Expr) else self.lo
        hi = self.hi.evaluate(env) if isinstance(self.hi, Expr) else self.hi
        if lo is not None and not value >= lo:
            return f"{self.name} = {_fmt(value)} < {_fmt(lo)}"
        if hi is not None and not value <= hi:
            return f"{self.name} = {_fmt(value)} > {_fmt(hi)}"
        return None

    def describe(self) -> str:
        if self.equals is not None:
            return f"{self.name} == {self.equals!r}"
        if self.one_of is not None:
            return f"{self.name} in [{', '.join(repr(v) for v in self.one_of)}]"
        if self.lo is not None and self.hi is not None:
            return f"{_fmt(self.lo)} <= {self.name} <= {_fmt(self.hi)}"
        return f"{self.name} >= {_fmt(self.lo)}" if self.lo is not None else f"{self.name} <= {_fmt(self.hi)}"


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


@dataclass(frozen=True)
class Case:
    """One expectation: applies when ``when`` holds (always, without it)."""

    when: Expr | None = None
    outcome: Expr | None = None
    reason: str | None = None            # a text the run's reason must contain
    checks: tuple[Check, ...] = ()

    def exprs(self) -> list[Expr]:
        return [e for e in (self.when, self.outcome) if e is not None] + [e for c in self.checks for e in c.exprs()]

    def describe(self) -> str:
        """The case in one line, as the spec says it ("when ..., outcome ..., reason contains ..., checks")."""
        parts = []
        if self.when is not None:
            parts.append(f"when {self.when.source}")
        if self.outcome is not None:
            parts.append(f"outcome {self.outcome.source}")
        if self.reason is not None:
            parts.append(f"reason contains {self.reason!r}")
        parts += [c.describe() for c in self.checks]
        return ", ".join(parts)


@dataclass(frozen=True)
class Judgement:
    expected: str        # what was expected, in one line ("PASS", "FAIL; reason contains 'x'", ...)
    agrees: bool
    why: str             # empty when the run agrees; else what differs


@dataclass(frozen=True)
class Expectation:
    """The spec's ``[expect]``: the first case whose ``when`` holds judges the run."""

    cases: tuple[Case, ...]

    def exprs(self) -> list[Expr]:
        return [e for c in self.cases for e in c.exprs()]

    def judge(self, env: Mapping[str, Any], outcome: str, reason: str) -> Judgement:
        """Whether the run (its outcome, reason, and ``env``: config keys and measurements) meets it."""
        try:
            case = next((c for c in self.cases if c.when is None or _condition(c.when, env)), None)
            if case is None:
                return Judgement("?", False, "no [[expect.case]] applies to this run")
            parts: list[str] = []
            wrong: list[str] = []
            if case.outcome is not None:
                want = case.outcome.evaluate(env)
                if want not in OUTCOME_WORDS:
                    raise ExprError(f"{case.outcome.source!r} gave {want!r}, expected one of "
                                    f"{', '.join(OUTCOME_WORDS)}")
                parts.append(str(want))
                if outcome != want:
                    wrong.append(f"expected {want}, got {outcome}")
            if case.reason is not None:
                parts.append(f"reason contains {case.reason!r}")
                if case.reason not in reason:
                    wrong.append(f"the reason does not contain {case.reason!r}")
            for check in case.checks:
                parts.append(check.describe())
                problem = check.judge(env)
                if problem is not None:
                    wrong.append(problem)
            return Judgement("; ".join(parts), not wrong, "; ".join(wrong))
        except ExprError as exc:
            return Judgement("?", False, f"the expectation could not be evaluated: {exc}")


def _condition(expr: Expr, env: Mapping[str, Any]) -> bool:
    value = expr.evaluate(env)
    if not isinstance(value, bool):
        raise ExprError(f"{expr.source!r} gave {value!r}, expected true or false")
    return value


def _parse_checks(table: Any, where: str, problems: list[str]) -> tuple[Check, ...]:
    if not isinstance(table, Mapping):
        problems.append(f"{where} = {table!r}: expected a table of measurement = {{min = .., max = ..}}")
        return ()
    checks = []
    for name, spec in flatten_checks(table):
        w = f"{where}.{name}"
        if isinstance(spec, list):
            if len(spec) != 2:
                problems.append(f"{w} = {spec!r}: expected [min, max] or a table {{min = .., max = ..}}")
                continue
            spec = {"min": spec[0], "max": spec[1]}
        if not isinstance(spec, Mapping):
            spec = {"equals": spec}
        for k in spec:
            if k not in CHECK_KEYS:
                problems.append(f"{w}.{k}: unknown; expected {', '.join(CHECK_KEYS)}{_suggest(k, CHECK_KEYS)}")
        bounds: list[float | Expr | None] = []
        for k in ("min", "max"):
            b = spec.get(k)
            if isinstance(b, str):
                try:
                    bounds.append(parse_expr(b))
                except ExprError as exc:
                    problems.append(f"{w}.{k}: {exc}")
                    bounds.append(None)
            elif b is None or _is_num(b):
                bounds.append(b)
            else:
                problems.append(f"{w}.{k} = {b!r}: expected a number or an expression string")
                bounds.append(None)
        exclusive = [k for k in ("equals", "one_of") if k in spec]
        if exclusive and ("min" in spec or "max" in spec or len(exclusive) > 1):
            others = ", ".join(repr(k) for k in CHECK_KEYS if k != exclusive[0])
            problems.append(f"{w}: '{exclusive[0]}' excludes {others}")
        one_of = spec.get("one_of")
        if one_of is not None and (not isinstance(one_of, list) or not one_of):
            problems.append(f"{w}.one_of = {one_of!r}: expected a non-empty list of values")
            one_of = None
        if not any(k in spec for k in CHECK_KEYS):
            problems.append(f"{w}: expected min, max, equals or one_of")
        checks.append(Check(name, bounds[0], bounds[1], spec.get("equals"),
                            tuple(one_of) if one_of is not None else None))
    return tuple(checks)


def flatten_checks(table: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """``{phase = {m = {min = 1}}}`` (TOML's dotted keys) -> ``[("phase.m", {min = 1})]``."""
    out: list[tuple[str, Any]] = []
    for k, v in table.items():
        if isinstance(v, Mapping) and v and not any(c in v for c in CHECK_KEYS):
            out.extend(flatten_checks(v, f"{prefix}{k}."))
        else:
            out.append((prefix + k, v))
    return out


def _parse_case(table: Mapping[str, Any], where: str, problems: list[str], allowed: Sequence[str]) -> Case:
    for k in table:
        if k not in allowed:
            problems.append(f"{where}.{k}: unknown key; expected {', '.join(allowed)}{_suggest(k, allowed)}")
    exprs: dict[str, Expr | None] = {}
    for k in ("when", "outcome"):
        v = table.get(k)
        exprs[k] = None
        if v is None:
            continue
        try:
            exprs[k] = parse_expr(v)
        except ExprError as exc:
            problems.append(f"{where}.{k}: {exc}")
    reason = table.get("reason")
    if reason is not None and not isinstance(reason, str):
        problems.append(f"{where}.reason = {reason!r}: expected a text the run's reason contains")
        reason = None
    checks = _parse_checks(table["measurements"], f"{where}.measurements", problems) \
        if "measurements" in table else ()
    if exprs["outcome"] is None and not checks and "outcome" not in table and "measurements" not in table:
        problems.append(f"{where}: expected an outcome, measurements, or both")
    return Case(exprs["when"], exprs["outcome"], reason, checks)


def _parse_expect(data: Any, problems: list[str]) -> Expectation:
    if data is None:
        return Expectation((Case(outcome=parse_expr("PASS")),))
    if not isinstance(data, Mapping):
        problems.append(f"expect = {data!r}: expected a table")
        return Expectation(())
    if "case" in data:
        for k in data:
            if k != "case":
                problems.append(f"expect.{k}: with [[expect.case]], put {k!r} inside each case")
        cases_raw = data["case"]
        if not isinstance(cases_raw, list) or not cases_raw or not all(isinstance(c, Mapping) for c in cases_raw):
            problems.append("expect.case: expected one or more [[expect.case]] tables")
            return Expectation(())
        cases = tuple(_parse_case(c, f"expect.case[{i}]", problems, CASE_KEYS) for i, c in enumerate(cases_raw))
        for i, c in enumerate(cases[:-1]):
            if c.when is None:
                problems.append(f"expect.case[{i}]: a case without 'when' applies to every run, so the cases "
                                f"after it never would: put it last")
        return Expectation(cases)
    return Expectation((_parse_case(data, "expect", problems, EXPECT_KEYS[:3]),))


# --------------------------------------------------------------------------------------------------
# The spec and its plan
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CampaignSpec:
    """A validated spec (the CLI's ``--set`` included)."""

    path: str
    procedure: str
    runs: int
    seed: int
    seed_key: str
    fixed: tuple[tuple[str, Any], ...]          # [set], then the command line's --set
    cli_set: tuple[str, ...]
    axes: tuple[Axis, ...]
    derive: tuple[tuple[str, Expr], ...]
    expect: Expectation
    keep: Keep = "disagreeing"
    workers: int | None = None
    scheduler: str | None = None
    description: str = ""
    spec_hash: str = ""
    source: Mapping[str, Any] = field(default_factory=dict)

    @property
    def varied_keys(self) -> tuple[str, ...]:
        return tuple(a.key for a in self.axes)

    @property
    def grid_size(self) -> int:
        return math.prod(len(a.points()) for a in self.axes if a.grid)

    @property
    def total_runs(self) -> int:
        return self.grid_size * self.runs


@dataclass(frozen=True)
class RunPlan:
    """One run of the campaign: its varied and derived values and everything needed to run it alone."""

    index: int
    values: Mapping[str, Any]            # varied keys, then derived keys
    overrides: tuple[str, ...]           # --set KEY=VALUE for maglev-bench run (the campaign's [set] included)
    seed: int | None

    def name(self, width: int = 4) -> str:
        return f"{self.index:0{width}d}"


def spec_hash(data: Mapping[str, Any], cli_set: Sequence[str]) -> str:
    """What makes two campaigns the same (the spec's content and the --set list, not workers or scheduler)."""
    results_only = {k: v for k, v in data.items() if k != "campaign"}
    camp = dict(data.get("campaign", {})) if isinstance(data.get("campaign"), Mapping) else {}
    for k in ("workers", "scheduler", "keep", "description"):
        camp.pop(k, None)
    text = json.dumps({"spec": results_only, "campaign": camp, "set": list(cli_set)}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def load_spec(path: str | os.PathLike[str], cli_set: Sequence[str] = ()) -> CampaignSpec:
    """Read and validate a spec file (SpecError listing every problem)."""
    fname = os.fspath(path)
    try:
        with open(fname, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise SpecError(f"campaign spec not found: {fname}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{fname}: TOML syntax error: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(f"cannot read campaign spec {fname}: {exc}") from None
    return parse_spec(data, cli_set, path=fname)


def parse_spec(data: Mapping[str, Any], cli_set: Sequence[str] = (), *, path: str = "<spec>") -> CampaignSpec:
    from procedures import PluginProcedureError, get_procedure, procedure_names

    problems: list[str] = []
    for k in data:
        if k not in TOP_KEYS:
            problems.append(f"{k}: unknown table; expected {', '.join(TOP_KEYS)}{_suggest(k, TOP_KEYS)}")
    camp = data.get("campaign")
    if not isinstance(camp, Mapping):
        raise SpecError([*problems, "[campaign]: missing (it names the procedure: [campaign] procedure = \"...\")"])
    for k in camp:
        if k not in CAMPAIGN_KEYS:
            problems.append(f"campaign.{k} = {camp[k]!r}: unknown key; expected {', '.join(CAMPAIGN_KEYS)}"
                            f"{_suggest(k, CAMPAIGN_KEYS)}")
    procedure = camp.get("procedure")
    known = procedure_names()
    if not isinstance(procedure, str) or procedure not in known:
        problems.append(f"campaign.procedure = {procedure!r}: expected one of {', '.join(known)}"
                        f"{_suggest(str(procedure), known)}")
    else:
        try:
            get_procedure(procedure)
        except PluginProcedureError as exc:
            problems.append(f"campaign.procedure = {procedure!r}: {exc}")

    def integer(name: str, default: int | None, lo: int, hi: int) -> int | None:
        v = camp.get(name, default)
        if v is None:
            return None
        if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
            problems.append(f"campaign.{name} = {v!r}: expected a whole number in [{lo}, {hi}]")
            return default
        return v

    runs_given = "runs" in camp
    runs = integer("runs", 1, 1, MAX_RUNS) or 1
    seed = integer("seed", 0, 0, 2**63 - 1) or 0
    workers = integer("workers", None, 1, 4096)
    seed_key = camp.get("seed_key", "sensors.seed")
    if not isinstance(seed_key, str) or (seed_key and seed_key not in config_keys()):
        problems.append(f"campaign.seed_key = {seed_key!r}: expected a configuration key (or \"\" for none)")
        seed_key = ""
    elif seed_key and key_type(seed_key) is not int:
        problems.append(f"campaign.seed_key = {seed_key!r}: expected an integer key, it is {key_expected(seed_key)}")
        seed_key = ""
    keep = camp.get("keep", "disagreeing")
    if keep not in KEEP_MODES:
        problems.append(f"campaign.keep = {keep!r}: expected one of {', '.join(KEEP_MODES)}")
        keep = "disagreeing"
    scheduler = camp.get("scheduler")
    if scheduler is not None and not (isinstance(scheduler, str) and "://" in scheduler):
        problems.append(f"campaign.scheduler = {scheduler!r}: expected a Dask scheduler address, e.g. "
                        f"tcp://127.0.0.1:8786")
    description = camp.get("description", "")
    if not isinstance(description, str):
        problems.append(f"campaign.description = {description!r}: expected a text")
        description = ""

    # [set] and --set
    fixed: list[tuple[str, Any]] = []
    set_table = data.get("set", {})
    if not isinstance(set_table, Mapping):
        problems.append(f"set = {set_table!r}: expected a table of configuration keys")
        set_table = {}
    for key, value in flatten(set_table).items():
        try:
            fixed.append((key, check_value(key, value)))
        except ConfigError as exc:
            problems.extend(f"set.{p}" for p in exc.problems)
    for item in cli_set:
        if not isinstance(item, str) or "=" not in item:
            problems.append(f"--set {item!r}: expected KEY=VALUE")
            continue
        key, raw = (s.strip() for s in item.split("=", 1))
        try:
            fixed.append((key, check_value(key, _parse_override_value(raw))))
        except ConfigError as exc:
            problems.extend(f"--set {p}" for p in exc.problems)

    # [vary]
    vary = data.get("vary", {})
    axes: list[Axis] = []
    if not isinstance(vary, Mapping):
        problems.append(f"vary = {vary!r}: expected [vary.\"dotted.key\"] tables")
        vary = {}
    for key, table in _vary_tables(vary, "", problems):
        axis = _parse_axis(key, table, problems)
        if axis is not None:
            axes.append(axis)
    fixed_keys = {k for k, _ in fixed}
    for a in axes:
        if a.key in fixed_keys:
            problems.append(f"vary.{json.dumps(a.key)}: also fixed by [set] or --set; a key is either set or varied")
    if any(not a.grid for a in axes) and not runs_given:
        problems.append("campaign.runs: missing; a key drawn at random needs the number of runs (per grid point)")

    # [derive]
    derive: list[tuple[str, Expr]] = []
    derive_table = data.get("derive", {})
    if not isinstance(derive_table, Mapping):
        problems.append(f"derive = {derive_table!r}: expected a table of \"key\" = \"expression\"")
        derive_table = {}
    for key, src in flatten(derive_table).items():
        if key not in config_keys():
            close = closest_key(key)
            problems.append(f"derive.{json.dumps(key)}: not a configuration key"
                            + (f"; did you mean {close!r}?" if close else ""))
            continue
        if key in fixed_keys or key in {a.key for a in axes}:
            problems.append(f"derive.{json.dumps(key)}: also set or varied")
            continue
        try:
            derive.append((key, parse_expr(src)))
        except ExprError as exc:
            problems.append(f"derive.{json.dumps(key)}: {exc}")

    expect = _parse_expect(data.get("expect"), problems)
    if problems:
        raise SpecError(problems)
    assert isinstance(procedure, str)
    spec = CampaignSpec(path=path, procedure=procedure, runs=runs, seed=seed, seed_key=seed_key,
                        fixed=tuple(fixed), cli_set=tuple(cli_set), axes=tuple(axes), derive=tuple(derive),
                        expect=expect, keep=keep, workers=workers, scheduler=scheduler, description=description,
                        spec_hash=spec_hash(data, cli_set), source=data)
    if spec.total_runs > MAX_RUNS:
        raise SpecError(f"the campaign has {spec.total_runs} runs (grid {spec.grid_size} x runs {runs}); "
                        f"at most {MAX_RUNS}")
    _check_names(spec)
    return spec


def measurement_names(procedure_name: str, cfg: BenchConfig) -> tuple[set[str], set[str]]:
    """(names a run of the procedure measures, their ``phase.name`` forms), from its phases for ``cfg``."""
    from bench.rigs import get_rig
    from bench.runner import check_run
    from procedures import get_procedure
    from procedures.common import make_loop_timing_phase

    procedure = get_procedure(procedure_name)
    rig = get_rig(cfg.rig)
    phases = list(check_run(procedure, cfg))
    if rig.loop_timing and cfg.level != "mil" and not any(getattr(p, "name", "") == "loop_timing" for p in phases):
        phases.append(make_loop_timing_phase(cfg))
    plain: set[str] = {"teardown"} if rig.safe_end else set()
    dotted: set[str] = {"safe_end.teardown"} if rig.safe_end else set()
    for phase in phases:
        for m in getattr(phase, "measurements", []):
            plain.add(m.name)
            dotted.add(f"{phase.name}.{m.name}")
    return plain, dotted


def _check_names(spec: CampaignSpec) -> None:
    """Every name an expression reads is a configuration key or (in [expect]) a measurement of the procedure."""
    from bench.runner import resolve_config
    from procedures import get_procedure
    from procedures.common import ProcedureError

    keys = set(config_keys())
    try:
        cfg = resolve_config(get_procedure(spec.procedure), None, [format_override(k, v) for k, v in spec.fixed])
        plain, dotted = measurement_names(spec.procedure, cfg)
    except (ConfigError, ProcedureError):
        plain, dotted = set(), set()       # the plan reports these, run by run
    problems: list[str] = []
    for key, expr in spec.derive:
        for name in sorted(expr.names - keys):
            problems.append(f"derive.{json.dumps(key)} = {expr.source!r}: {name!r} is not a configuration key"
                            f"{_suggest(name, sorted(keys))}")
    known = keys | plain | dotted
    for expr in spec.expect.exprs():
        for name in sorted(expr.names - known):
            problems.append(f"expect: {expr.source!r}: {name!r} is neither a configuration key nor a measurement "
                            f"of {spec.procedure!r} ({', '.join(sorted(plain))}){_suggest(name, sorted(known))}")
    for case in spec.expect.cases:
        for check in case.checks:
            if check.name not in plain | dotted:
                problems.append(f"expect.measurements.{check.name}: not a measurement of {spec.procedure!r} "
                                f"({', '.join(sorted(plain))}){_suggest(check.name, sorted(plain | dotted))}")
    if problems:
        raise SpecError(problems)


def _choice_type_ok(key: str, value: Any) -> bool:
    tp = key_type(key)
    return get_origin(tp) is not Literal or value in get_args(tp)


def run_count(spec: CampaignSpec) -> int:
    """How many runs the campaign has: its grid's points times ``runs`` (random draws per point)."""
    return math.prod(len(a.points()) for a in spec.axes if a.grid) * spec.runs


def plan(spec: CampaignSpec, only: Collection[int] | None = None) -> tuple[list[RunPlan], list[BenchConfig]]:
    """Every run with its values, overrides and validated configuration (SpecError naming the run, key and
    value if any run's configuration is invalid or its static expectation cannot be evaluated). ``only``:
    just the runs of these indices, each with the same values and seed as in the whole plan."""
    from bench.runner import check_run, resolve_config
    from procedures import get_procedure
    from procedures.common import ProcedureError

    procedure = get_procedure(spec.procedure)
    grid_axes = [a for a in spec.axes if a.grid]
    random_axes = [a for a in spec.axes if not a.grid]
    points = list(itertools.product(*(a.points() for a in grid_axes))) or [()]
    n = len(points) * spec.runs
    children = np.random.SeedSequence(spec.seed).spawn(n)
    fixed_over = [format_override(k, v) for k, v in spec.fixed]
    taken = {k for k, _ in spec.fixed} | set(spec.varied_keys) | {k for k, _ in spec.derive}
    plans: list[RunPlan] = []
    configs: list[BenchConfig] = []
    problems: list[str] = []
    static_exprs = [e for e in spec.expect.exprs() if e.names <= set(config_keys())]
    for i in range(n):
        if only is not None and i not in only:
            continue
        draws_ss, seed_ss = children[i].spawn(2)
        rng = np.random.default_rng(draws_ss)
        values: dict[str, Any] = dict(zip((a.key for a in grid_axes), points[i // spec.runs], strict=True))
        for a in random_axes:
            values[a.key] = a.draw(rng)
        values = {a.key: values[a.key] for a in spec.axes}        # spec order
        over = [*fixed_over, *(format_override(k, v) for k, v in values.items())]
        try:
            env = flatten(config_to_dict(resolve_config(procedure, None, over)))
            for key, expr in spec.derive:
                v = check_value(key, expr.evaluate(env))
                values[key] = v
                over.append(format_override(key, v))
                env[key] = v
            seed = None
            if spec.seed_key and spec.seed_key not in taken:
                seed = int(seed_ss.generate_state(1, np.uint32)[0])
                over.append(format_override(spec.seed_key, seed))
            cfg = resolve_config(procedure, None, over)
            check_run(procedure, cfg)
            env = flatten(config_to_dict(cfg))
            for expr in static_exprs:
                value = expr.evaluate(env)
                if expr in [c.when for c in spec.expect.cases] and not isinstance(value, bool):
                    raise ExprError(f"{expr.source!r} gave {value!r}, expected true or false")
                if expr in [c.outcome for c in spec.expect.cases] and value not in OUTCOME_WORDS \
                        and not isinstance(value, bool):
                    raise ExprError(f"{expr.source!r} gave {value!r}, expected one of {', '.join(OUTCOME_WORDS)}")
        except (ConfigError, ProcedureError, ExprError) as exc:
            shown = ", ".join(f"{k}={_fmt(v)}" for k, v in values.items())
            problems.append(f"run {i} ({shown}): {exc}".replace("\n", "; "))
            continue
        plans.append(RunPlan(i, values, tuple(over), seed))
        configs.append(cfg)
    if problems:
        raise SpecError(problems)
    return plans, configs
