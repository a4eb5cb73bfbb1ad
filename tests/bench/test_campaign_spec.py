"""Campaign specs: the expression language, validation at the edge (bad spec -> exit 2, message, nothing
written), planning (reproducible draws and seeds, grid counts), expectations, and re-run lines that
reproduce each run's configuration exactly. Pure: no cluster, no run."""

from __future__ import annotations

import math
import shlex
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bench import cli
from bench.campaign import prepare_out_dir, rerun_command
from bench.campaign_expr import ExprError, parse_expr
from bench.campaign_spec import SpecError, format_override, parse_spec, plan
from bench.config import config_to_dict, load_config
from bench.runner import resolve_config
from procedures import get_procedure

GOOD = """
[campaign]
procedure = "levitation"
runs = 3
seed = 5
[set]
level = "mil"
"levitation.hold_s" = 0.5
[vary."controller.kp_a_per_m"]
values = [1300.0, 1700.0]
[vary."controller.kd_a_s_per_m"]
uniform = [9.0, 11.0]
[expect]
outcome = "PASS"
"""


def spec_of(text: str, cli_set: tuple[str, ...] = ()) -> Any:
    import tomllib

    return parse_spec(tomllib.loads(text), cli_set)


# --- expressions -------------------------------------------------------------------------------------


@pytest.mark.parametrize("source, env, value", [
    ("PASS if load.mass_kg < 20 else FAIL", {"load.mass_kg": 12.0}, "PASS"),
    ("PASS if load.mass_kg < 20 else FAIL", {"load.mass_kg": 25.0}, "FAIL"),
    ("0 < x <= 1", {"x": 1.0}, True),
    ("0 < x <= 1", {"x": 0.0}, False),
    ("abs(a) + max(b, 2) * 3", {"a": -1.5, "b": 1.0}, 7.5),
    ("hypot(load.x_m, load.y_m) > 0.3 and not landed", {"load.x_m": 0.3, "load.y_m": 0.3, "landed": False}, True),
    ("'gap error' in cause", {"cause": "gap error +1.6 mm"}, True),
    ("kind in ['coil-trip', 'bus-silent']", {"kind": "coil-trip"}, True),
    ("2 ** 10", {}, 1024.0),
    ("controller.kind == 'pd' or false", {"controller.kind": "pose"}, False),
])
def test_expressions_evaluate(source: str, env: dict[str, Any], value: Any) -> None:
    assert parse_expr(source).evaluate(env) == value


@pytest.mark.parametrize("source", [
    "__import__('os').system('true')", "open('/etc/passwd')", "x.__class__", "(lambda: 1)()", "[i for i in x]",
    "x[0]", "f'{x}'", "exec('1')", "abs(x=1)", "a := 1", "{1: 2}", "x.y()", "import os",
])
def test_expressions_refuse_what_is_not_allowed(source: str) -> None:
    with pytest.raises(ExprError):
        parse_expr(source)


@pytest.mark.parametrize("source, env", [
    ("'a' * 1000000", {}),            # no string repetition
    ("10 ** 10 ** 10", {}),           # float power: overflow is an error, not a hang
    ("x < 1", {"x": "text"}),
    ("y", {}),                        # unknown at evaluation
    ("m > 1", {"m": None}),           # a measurement that was not set
    ("1 if x else 2", {"x": 1.0}),    # a condition must be true or false
])
def test_expression_errors_at_evaluation(source: str, env: dict[str, Any]) -> None:
    with pytest.raises(ExprError):
        parse_expr(source).evaluate(env)


numbers = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False) | st.integers(-1000, 1000)


@settings(max_examples=60, deadline=None)
@given(st.lists(numbers, min_size=3, max_size=3), st.sampled_from(["+", "-", "*"]),
       st.sampled_from(["<", "<=", ">", "=="]))
def test_arithmetic_and_comparison_agree_with_python(xs: list[float], op: str, cmp: str) -> None:
    """On numbers the language means what Python means (the oracle is Python on the same literals)."""
    a, b, c = xs
    source = f"a {op} b {cmp} c"
    assert parse_expr(source).evaluate({"a": a, "b": b, "c": c}) == eval(source, {}, {"a": a, "b": b, "c": c})


# --- validation: every bad spec exits 2, names the key and value, writes nothing -----------------------


BAD_SPECS = [
    ("no campaign table", '[set]\nlevel = "mil"\n', "[campaign]: missing"),
    ("unknown procedure", '[campaign]\nprocedure = "levitaton"\n', "did you mean 'levitation'"),
    ("unknown top table", GOOD + "[varry]\n", "unknown table; expected"),
    ("unknown campaign key", GOOD.replace("seed = 5", "seeed = 5"), "did you mean 'seed'"),
    ("unknown varied key", GOOD.replace('"controller.kd_a_s_per_m"', '"controller.kd_as_per_m"'),
     "'controller.kd_as_per_m' is not a configuration key; did you mean 'controller.kd_a_s_per_m'"),
    ("value out of range", GOOD.replace("[9.0, 11.0]", "[9.0, 1100.0]"), "high 1100.0 is not a valid"),
    ("grid value out of range", GOOD.replace("[1300.0, 1700.0]", "[1300.0, -5.0]"), "value -5.0"),
    ("uniform on an int key", GOOD + '[vary."control.delay_samples"]\nuniform = [0, 3]\n', "use integers"),
    ("uniform on a choice key", GOOD + '[vary."controller.kind"]\nuniform = [0, 1]\n', "values = [...]"),
    ("bad choice", GOOD + '[vary."controller.kind"]\nvalues = ["pd", "pid"]\n', "'pid' is not a valid"),
    ("two distributions", GOOD.replace("uniform = [9.0, 11.0]", "uniform = [9.0, 11.0]\nvalues = [10.0]"),
     "exactly one of"),
    ("unknown distribution option", GOOD.replace("uniform = [9.0, 11.0]", "unifrom = [9.0, 11.0]"),
     "did you mean 'uniform'"),
    ("bad set value", GOOD.replace('level = "mil"', 'level = "mill"'), "did you mean 'mil'"),
    ("set and varied", GOOD.replace('"levitation.hold_s" = 0.5', '"controller.kp_a_per_m" = 1500.0'),
     "a key is either set or varied"),
    ("random without runs", GOOD.replace("runs = 3\n", ""), "campaign.runs: missing"),
    ("linspace count", GOOD.replace("values = [1300.0, 1700.0]", "linspace = [1300.0, 1700.0, 0]"),
     "count >= 1"),
    ("bad expression", GOOD.replace('outcome = "PASS"', 'outcome = "PASS if __import__(1) else FAIL"'),
     "is not allowed"),
    ("unknown name in expect", GOOD.replace('outcome = "PASS"', 'outcome = "PASS if settle_tme_s < 1 else FAIL"'),
     "'settle_tme_s' is neither a configuration key nor a measurement"),
    ("unknown measurement check", GOOD + '[expect.measurements]\novershoot = {max = 50}\n',
     "expect.measurements.overshoot: not a measurement"),
    ("outcome word wrong", GOOD.replace('outcome = "PASS"', 'outcome = "\'PASSED\'"'), "gave 'PASSED'"),
    ("derive out of range", GOOD + '[derive]\n"levitation.lift_s" = "controller.kd_a_s_per_m * 100"\n',
     "out of range"),
    ("normal draws out of range", GOOD + '[vary."load.mass_kg"]\nnormal = [0.0, 5.0]\n', "load.mass_kg"),
    ("schedule the procedure refuses", '[campaign]\nprocedure = "eccentric-load"\n[set]\nlevel = "mil"\n'
     '[vary."eccentric.pose_on_s"]\nvalues = [9.0, 40.0]\n', "run 1 (eccentric.pose_on_s=40): eccentric-load"),
    ("a default case not last", GOOD.replace('[expect]\noutcome = "PASS"',
                                             '[[expect.case]]\noutcome = "PASS"\n[[expect.case]]\nwhen = "true"\n'
                                             'outcome = "FAIL"'), "put it last"),
    ("one_of not a list", GOOD + '[expect.measurements]\nhover_gap_mm = {one_of = "held"}\n',
     "hover_gap_mm.one_of = 'held': expected a non-empty list of values"),
    ("one_of with a bound", GOOD + '[expect.measurements]\nhover_gap_mm = {one_of = [5.0], max = 6}\n',
     "'one_of' excludes 'min', 'max', 'equals'"),
    ("TOML syntax", "[campaign\n", "TOML syntax error"),
]


@pytest.mark.parametrize("name, text, message", BAD_SPECS, ids=[b[0] for b in BAD_SPECS])
def test_bad_spec_exits_2_names_the_problem_and_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                                name: str, text: str, message: str) -> None:
    spec = tmp_path / "spec.toml"
    spec.write_text(text)
    out = tmp_path / "out"
    assert cli.main(["campaign", str(spec), "--out", str(out), "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert not out.exists()


def test_bad_cli_set_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "spec.toml"
    spec.write_text(GOOD)
    assert cli.main(["campaign", str(spec), "--out", str(tmp_path / "o"), "--set", "tray.mass_kg=-1"]) == 2
    assert "tray.mass_kg = -1" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("workers", ["0", "-2", "two"])
def test_bad_worker_count_exits_2_naming_it(tmp_path: Path, capsys: pytest.CaptureFixture[str], workers: str) -> None:
    spec = tmp_path / "spec.toml"
    spec.write_text(GOOD)
    with pytest.raises(SystemExit) as exc:
        cli.main(["campaign", str(spec), "--out", str(tmp_path / "o"), "--workers", workers])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"--workers: {workers!r}: expected an integer >= 1" in err, err
    assert not (tmp_path / "o").exists()


def test_out_dir_that_is_not_a_campaign_is_refused(tmp_path: Path) -> None:
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(SpecError, match="not a campaign directory"):
        prepare_out_dir(tmp_path / "other", spec_of(GOOD))


# --- planning -------------------------------------------------------------------------------------------


def test_grid_times_runs_and_reproducible_draws() -> None:
    spec = spec_of(GOOD)
    plans, configs = plan(spec)
    assert spec.grid_size == 2 and len(plans) == 6
    assert [p.values["controller.kp_a_per_m"] for p in plans] == [1300.0] * 3 + [1700.0] * 3
    again, _ = plan(spec_of(GOOD))
    assert [p.values for p in plans] == [p.values for p in again]
    assert [p.seed for p in plans] == [p.seed for p in again]
    assert len({p.seed for p in plans}) == 6                                # every run its own sensor seed
    assert all(9.0 <= p.values["controller.kd_a_s_per_m"] <= 11.0 for p in plans)
    other, _ = plan(spec_of(GOOD.replace("seed = 5", "seed = 6")))
    assert [p.values for p in other] != [p.values for p in plans]
    assert configs[4].controller.kd_a_s_per_m == plans[4].values["controller.kd_a_s_per_m"]
    assert configs[4].sensors.seed == plans[4].seed


def test_draws_of_a_run_do_not_depend_on_the_campaign_size() -> None:
    """Run i's draws come from child i of the campaign seed: a longer campaign extends a shorter one."""
    one_point = GOOD.replace("values = [1300.0, 1700.0]", "values = [1300.0]")
    small, _ = plan(spec_of(one_point))
    big, _ = plan(spec_of(one_point.replace("runs = 3", "runs = 5")))
    assert [p.values for p in small] == [p.values for p in big[:3]]


def test_distributions_stay_in_their_ranges() -> None:
    text = GOOD + """
[vary."control.delay_samples"]
integers = [0, 2]
[vary."controller.kind"]
choice = ["proposed", "pd"]
weights = [3, 1]
[vary."load.mass_kg"]
normal = [10.0, 30.0]
within = [0.0, 30.0]
[vary."control.rate_hz"]
loguniform = [500.0, 2000.0]
"""
    # (slow rates with delay are unstable: the planning refuses them like `run` does, unless allowed)
    allowed = text.replace('level = "mil"', 'level = "mil"\n"control.allow_unstable" = true')
    plans, _ = plan(spec_of(allowed.replace("runs = 3", "runs = 40")))
    vals = [p.values for p in plans]
    assert {v["control.delay_samples"] for v in vals} == {0, 1, 2}
    assert all(isinstance(v["control.delay_samples"], int) for v in vals)
    kinds = [v["controller.kind"] for v in vals]
    assert set(kinds) == {"proposed", "pd"} and kinds.count("proposed") > kinds.count("pd")
    assert all(0.0 <= v["load.mass_kg"] <= 30.0 for v in vals)
    assert all(500.0 <= v["control.rate_hz"] <= 2000.0 for v in vals)


def test_planning_refuses_an_unstable_run_naming_it_and_the_stability_check() -> None:
    text = GOOD + '[vary."control.rate_hz"]\nvalues = [1000.0, 500.0]\n'
    with pytest.raises(SpecError, match=r"run 3 \(.*control\.rate_hz=500.*refusing to lift: control\.rate_hz = 500 "
                                        r"with 1 sample of delay: closed-loop spectral radius 1\.0\d\d > 1"):
        plan(spec_of(text))


def test_linspace_and_derive() -> None:
    text = GOOD.replace("values = [1300.0, 1700.0]", "linspace = [1200.0, 1800.0, 4]") + \
        '[derive]\n"levitation.settle_band_um" = "controller.kp_a_per_m / 100"\n'
    plans, configs = plan(spec_of(text))
    assert len(plans) == 12
    assert [p.values["controller.kp_a_per_m"] for p in plans[::3]] == [1200.0, 1400.0, 1600.0, 1800.0]
    assert configs[3].levitation.settle_band_um == pytest.approx(14.0)


def test_seed_key_set_by_the_spec_is_left_alone() -> None:
    plans, configs = plan(spec_of(GOOD.replace('level = "mil"', 'level = "mil"\n"sensors.seed" = 42')))
    assert all(p.seed is None for p in plans) and all(c.sensors.seed == 42 for c in configs)


def test_spec_hash_ignores_workers_and_scheduler_but_not_the_runs() -> None:
    base = spec_of(GOOD).spec_hash
    assert spec_of(GOOD.replace("seed = 5", "seed = 5\nworkers = 7")).spec_hash == base
    assert spec_of(GOOD, ("controller.alpha_max=0.4",)).spec_hash != base
    assert spec_of(GOOD.replace("runs = 3", "runs = 4")).spec_hash != base


# --- re-run lines -------------------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(st.floats(min_value=0.0, max_value=30.0), st.floats(min_value=-0.5, max_value=0.5),
       st.sampled_from(["pd", "proposed", "pose"]), st.integers(0, 2**32 - 1))
def test_override_text_reads_back_exactly(mass: float, x: float, kind: str, seed: int) -> None:
    over = [format_override("load.mass_kg", mass), format_override("load.x_m", x),
            format_override("controller.kind", kind), format_override("sensors.seed", seed)]
    cfg = load_config(overrides=over)
    assert (cfg.load.mass_kg, cfg.load.x_m, cfg.controller.kind, cfg.sensors.seed) == (mass, x, kind, seed)


def test_rerun_command_gives_the_runs_configuration(tmp_path: Path) -> None:
    """The printed line, parsed as a shell would and given to the CLI's parser, resolves to the very
    configuration the campaign ran (draws, [set] and seed included)."""
    spec = spec_of(GOOD)
    plans, configs = plan(spec)
    for p, cfg in zip(plans, configs, strict=True):
        argv = shlex.split(rerun_command(spec.procedure, tmp_path, p, 4))
        assert argv[:3] == ["maglev-bench", "run", "levitation"]
        args = cli._parser().parse_args(argv[1:])
        again = resolve_config(get_procedure(args.procedure), args.config, args.overrides)
        assert config_to_dict(again) == config_to_dict(cfg)


# --- expectations ---------------------------------------------------------------------------------------


def test_cases_measurements_and_reason() -> None:
    text = GOOD.replace('[expect]\noutcome = "PASS"', """
[[expect.case]]
when = "controller.kp_a_per_m > 1500"
outcome = "FAIL"
reason = "overshoot"
[[expect.case]]
outcome = "PASS"
measurements.overshoot_um = {max = "controller.kp_a_per_m / 30"}
measurements.hover_gap_mm = [4.9, 5.1]
""")
    expect = spec_of(text).expect
    env = {"controller.kp_a_per_m": 1300.0, "overshoot_um": 20.0, "hover_gap_mm": 5.0}
    j = expect.judge(env, "PASS", "")
    assert j.agrees and j.expected.startswith("PASS")
    j = expect.judge({**env, "overshoot_um": 50.0}, "PASS", "")
    assert not j.agrees and "overshoot_um = 50 > 43.3333" in j.why
    j = expect.judge({**env, "controller.kp_a_per_m": 1700.0}, "FAIL", "settle_time_s = 2 (x <= 1.5)")
    assert not j.agrees and "does not contain 'overshoot'" in j.why
    j = expect.judge({**env, "controller.kp_a_per_m": 1700.0}, "FAIL", "overshoot_um = 70 (x <= 50)")
    assert j.agrees
    j = expect.judge({**env, "hover_gap_mm": None}, "ERROR", "boom")
    assert not j.agrees and "expected PASS, got ERROR" in j.why and "hover_gap_mm not measured" in j.why


def test_expectation_may_read_a_measurement_of_the_same_run() -> None:
    """The rate x delay form: the expected outcome from a quantity the run measures itself."""
    text = GOOD.replace('outcome = "PASS"', 'outcome = "PASS if hover_heave_rms_um < 1 else FAIL"')
    expect = spec_of(text).expect
    assert expect.judge({"hover_heave_rms_um": 0.4}, "PASS", "").agrees
    assert not expect.judge({"hover_heave_rms_um": 3.0}, "PASS", "").agrees
    assert math.isnan(float("nan"))


def test_journal_skips_a_torn_line_and_appends_on_a_fresh_one(tmp_path: Path) -> None:
    """A campaign killed while appending leaves a torn last line: it is not a row, and the next row
    starts on a line of its own (so neither is lost)."""
    from bench.campaign import Journal

    j = Journal(tmp_path / "results.jsonl")
    j.append({"run": 0, "outcome": "PASS"})
    with open(j.path, "ab") as fh:
        fh.write(b'{"run": 1, "outco')
    assert set(j.read()) == {0}
    j.append({"run": 2, "outcome": "FAIL"})
    assert {k: v["outcome"] for k, v in j.read().items()} == {0: "PASS", 2: "FAIL"}


@pytest.mark.parametrize("path", sorted((Path(__file__).resolve().parents[2] / "campaigns").glob("*.toml")),
                         ids=lambda p: p.name)
def test_shipped_campaigns_are_valid(path: Path) -> None:
    """A shipped campaign's spec loads and its runs plan: every run of a campaign of up to PLANNED runs, else
    every grid point's first and last draw and a stride through the rest (the same values and seeds as in
    the whole plan, ``plan(spec, only=...)``). The whole plan of the large ones (travel's 100 runs plan the
    move of each: about 1.5 s a run) is what `maglev-bench campaign` checks before its first run, naming
    any run it refuses (exit 2); the full campaigns' results are in docs/campaigns.md."""
    from bench.campaign_spec import load_spec, run_count

    spec = load_spec(path)
    n = run_count(spec)
    per_point = spec.runs
    ends = {i for p in range(n // per_point) for i in (p * per_point, (p + 1) * per_point - 1)}
    chosen = set(range(n)) if n <= PLANNED else ends | set(range(0, n, max(1, n // PLANNED)))
    plans, _ = plan(spec, only=chosen)
    assert [p.index for p in plans] == sorted(chosen)


PLANNED = 24
"""test_shipped_campaigns_are_valid: campaigns of up to this many runs are planned whole."""


def test_a_partial_plan_is_the_whole_plan_s_runs() -> None:
    spec = spec_of(GOOD.replace("runs = 3", "runs = 7"))
    whole, configs = plan(spec)
    part, part_configs = plan(spec, only={0, 4, 6})
    assert part == [whole[0], whole[4], whole[6]]
    assert part_configs == [configs[0], configs[4], configs[6]]


def test_one_of_accepts_exactly_the_listed_values() -> None:
    """The fault campaigns' form: a sensing-side fault's response is held or landed, never dropped."""
    text = GOOD.replace('[expect]\noutcome = "PASS"', """
[expect]
outcome = "PASS"
measurements.hover_gap_mm = { one_of = [4.5, 5.0] }
""")
    expect = spec_of(text).expect
    assert expect.judge({"hover_gap_mm": 5.0}, "PASS", "").agrees
    j = expect.judge({"hover_gap_mm": 5.5}, "PASS", "")
    assert not j.agrees and "hover_gap_mm = 5.5, expected one of 4.5, 5.0" in j.why
    assert "hover_gap_mm in [4.5, 5.0]" in j.expected


def test_the_report_names_a_few_expectations_once_and_labels_the_rows(tmp_path: Path) -> None:
    """The cases' long texts go above the runs table (E1, E2, ...), not wrapped into every row."""
    from html import escape

    from bench.campaign_report import render

    spec = spec_of(GOOD)
    long_a, long_b = "PASS; min_gap_mm >= 1; landed == True", "PASS; response in ['held', 'landed']"
    rows = [{"run": i, "outcome": "PASS", "expected": e, "agrees": True, "why": "", "wall_s": 1.0,
             "run_dir": f"runs/{i:04d}", "measurements": {}, "values": {}}
            for i, e in enumerate([long_a, long_b, long_a])]
    html = render(spec, rows, total=3, interrupted=False, value_keys=[], out_dir=tmp_path)
    runs = html[html.index('id="all-runs"'):]
    assert runs.count(escape(long_a)) == 1 and runs.count(escape(long_b)) == 1
    assert f"<li>E1: <code>{escape(long_a)}</code></li>" in runs
    assert f"<li>E2: <code>{escape(long_b)}</code></li>" in runs
    assert runs.count("<td>E1</td>") == 2 and runs.count("<td>E2</td>") == 1


def test_a_limit_that_depends_on_the_configuration_is_drawn_against_each_runs_own_limits() -> None:
    """400 runs with 400 different limits drew 800 black lines over the histogram (seen in the eccentric
    report): with more than a few distinct limits each run is placed inside its own band instead."""
    from bench.campaign_report import MANY_LIMITS, _relative_to_limits

    band = [{"outcome": "PASS", "measurements": {"m": 10.0 + i}, "limits": {"m": [8.0 + i, 14.0 + i]}}
            for i in range(MANY_LIMITS + 1)]
    mode, values, left_out = _relative_to_limits(band, "m")  # type: ignore[misc]
    assert mode == "band" and left_out == 0
    assert [v for v, _ in values] == pytest.approx([2 / 6] * len(band))       # (v - low) / (high - low)
    upper = [{"outcome": "FAIL" if i == 0 else "PASS", "measurements": {"m": 5.0}, "limits": {"m": [None, 4.0 + i]}}
             for i in range(MANY_LIMITS + 1)]
    mode, values, _ = _relative_to_limits([*upper, {"outcome": "ERROR", "measurements": {}}], "m")  # type: ignore[misc]
    assert mode == "above" and values[0] == (1.0, "FAIL") and values[-1] == (5.0 - 4.0 - MANY_LIMITS, "PASS")
    few = band[:MANY_LIMITS]                                # a handful of limits: drawn as lines as before
    assert _relative_to_limits(few, "m") is None
    assert _relative_to_limits([{"measurements": {"m": 1.0}, "limits": {}}] * 9, "m") is None


def test_varying_limits_next_to_expect_bounds_keep_the_raw_axis(monkeypatch: pytest.MonkeyPatch) -> None:
    """A measurement [expect] bounds (landing <= 20 mm/s) stays on its own axis, the runs' limits shaded or
    named off scale; without such bounds the same rows are drawn against their own limits."""
    import bench.campaign_report as report

    text = GOOD.replace('[expect]\noutcome = "PASS"', '[expect]\noutcome = "PASS"\n'
                        'measurements.hover_gap_mm = { max = 5.2 }\n')
    rows = [{"outcome": "PASS", "measurements": {"hover_gap_mm": 5.0 + 0.01 * i, "other": 1.0 + i},
             "limits": {"hover_gap_mm": [4.9 + 0.01 * i, 5.1 + 0.01 * i], "other": [0.5 + i, 1.5 + i]}}
            for i in range(8)]
    relative: list[str] = []
    real = report._relative_histogram
    monkeypatch.setattr(report, "_relative_histogram",
                        lambda ax, name, *a: (relative.append(name), real(ax, name, *a))[1])
    assert report.histograms(spec_of(text), rows)
    assert relative == ["other"]
