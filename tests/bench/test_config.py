"""Tests for the bench configuration loader (bench/config.py)."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.config import (
    BenchConfig,
    ConfigError,
    ControllerConfig,
    config_to_dict,
    describe_keys,
    flatten,
    load_config,
)

# --------------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------------


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    raise TypeError(v)


def to_toml(d: dict[str, Any]) -> str:
    """Minimal TOML writer for the config's two-level structure (no tomli_w dependency)."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in d.items() if not isinstance(v, dict)]
    for table, sub in d.items():
        if isinstance(sub, dict):
            lines.append(f"\n[{table}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in sub.items())
    return "\n".join(lines) + "\n"


def write(tmp_path: Path, text: str, name: str = "bench.toml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def problems(excinfo: pytest.ExceptionInfo[ConfigError]) -> list[str]:
    lines = str(excinfo.value).splitlines()
    assert tuple(lines) == excinfo.value.problems
    return lines


# --------------------------------------------------------------------------------------------------
# defaults, file, precedence
# --------------------------------------------------------------------------------------------------


def test_defaults_load() -> None:
    cfg = load_config()
    assert cfg == BenchConfig()
    assert cfg.controller.kind == "proposed"
    assert cfg.control.delay_samples == 1
    assert cfg.tray.mass_kg == 60.0


def test_defaults_are_themselves_valid() -> None:
    # Feeding every default back in explicitly must pass validation (catches a default outside its range).
    assert load_config(base=config_to_dict(BenchConfig())) == BenchConfig()


def test_config_is_frozen() -> None:
    cfg = load_config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.tray.mass_kg = 1.0  # type: ignore[misc]


def test_toml_file_values_apply(tmp_path: Path) -> None:
    p = write(tmp_path, """
        [controller]
        kind = "pd"
        kp_a_per_m = 2000
        [control]
        delay_samples = 3
        [load]
        mass_kg = 12.5
        x_m = -0.25
    """)
    cfg = load_config(p)
    assert cfg.controller.kind == "pd"
    assert cfg.controller.kp_a_per_m == 2000.0
    assert isinstance(cfg.controller.kp_a_per_m, float)  # int accepted for float fields and converted
    assert cfg.control.delay_samples == 3
    assert cfg.load == dataclasses.replace(BenchConfig().load, mass_kg=12.5, x_m=-0.25)
    # untouched fields keep their defaults
    assert cfg.tray == BenchConfig().tray
    assert cfg.controller.kd_a_s_per_m == ControllerConfig().kd_a_s_per_m


def test_path_accepts_str_and_pathlike(tmp_path: Path) -> None:
    p = write(tmp_path, "[tray]\nmass_kg = 70.0\n")
    assert load_config(str(p)).tray.mass_kg == 70.0
    assert load_config(p).tray.mass_kg == 70.0


def test_precedence_overrides_beat_file_beat_base(tmp_path: Path) -> None:
    base = {"tray": {"mass_kg": 10.0, "current_max_a": 5.0}, "load.mass_kg": 1.0, "travel.start_s": 1.0}
    p = write(tmp_path, "[tray]\nmass_kg = 20.0\n[load]\nmass_kg = 2.0\n")
    overrides = ["tray.mass_kg=30"]

    cfg = load_config(p, overrides, base=base)
    assert cfg.tray.mass_kg == 30.0  # override > file > base
    assert cfg.load.mass_kg == 2.0  # file > base
    assert cfg.tray.current_max_a == 5.0  # base > default
    assert cfg.travel.start_s == 1.0  # base (flat dotted key) > default
    assert cfg.travel.duration_s == BenchConfig().travel.duration_s  # default

    assert load_config(p, base=base).tray.mass_kg == 20.0
    assert load_config(base=base).tray.mass_kg == 10.0


def test_later_override_wins() -> None:
    cfg = load_config(overrides=["tray.mass_kg=10", "tray.mass_kg=11"])
    assert cfg.tray.mass_kg == 11.0


def test_base_flat_and_nested_are_equivalent() -> None:
    nested = {"controller": {"kind": "pose", "alpha_max": 0.25}, "sensors": {"seed": 7}}
    flat = {"controller.kind": "pose", "controller.alpha_max": 0.25, "sensors.seed": 7}
    assert load_config(base=nested) == load_config(base=flat)
    assert load_config(base=flat).controller.kind == "pose"
    assert load_config(base=flat).sensors.seed == 7


def test_load_config_does_not_mutate_base() -> None:
    base = {"controller": {"kind": "pose"}, "tray.mass_kg": 3}
    snapshot = copy.deepcopy(base)
    load_config(base=base, overrides=["controller.kind=pd"])
    assert base == snapshot


# --------------------------------------------------------------------------------------------------
# override value parsing
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("override", "getter", "expected"),
    [
        ("controller.kp_a_per_m=10", lambda c: c.controller.kp_a_per_m, 10.0),
        ("controller.trip_load_kg=10", lambda c: c.controller.trip_load_kg, 10.0),
        ('controller.kind="pd"', lambda c: c.controller.kind, "pd"),
        ("controller.kind=pd", lambda c: c.controller.kind, "pd"),  # bare string
        ("controller.kind=local-integrators", lambda c: c.controller.kind, "local-integrators"),
        ("  control.delay_samples = 4 ", lambda c: c.control.delay_samples, 4),
        ("control.delay_samples=2.0", lambda c: c.control.delay_samples, 2),  # integral float for int
        ("load={mass_kg = 3.0, x_m = 0.1}", lambda c: (c.load.mass_kg, c.load.x_m), (3.0, 0.1)),
        ("travel.distance_m=-0.1", lambda c: c.travel.distance_m, -0.1),
    ],
)
def test_override_values_parse(override: str, getter: Any, expected: Any) -> None:
    got = getter(load_config(overrides=[override]))
    assert got == expected
    assert type(got) is type(expected)


def test_integral_float_for_int_field_becomes_int() -> None:
    cfg = load_config(overrides=["control.delay_samples=1.0"])
    assert cfg.control.delay_samples == 1 and type(cfg.control.delay_samples) is int


# --------------------------------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------------------------------


def test_config_error_is_value_error() -> None:
    assert issubclass(ConfigError, ValueError)


def test_unknown_key_lists_known_keys_and_suggests() -> None:
    with pytest.raises(ConfigError) as ei:
        load_config(overrides=["tray.mas_kg=70"])
    msg = str(ei.value)
    assert "tray.mas_kg" in msg
    assert "70" in msg
    for known in ("mass_kg", "k_mag_n_m2_per_a2", "current_max_a", "coil_bandwidth_hz"):
        assert known in msg
    assert "did you mean 'mass_kg'" in msg
    assert "controller" not in msg  # only keys at that level are listed


def test_unknown_key_suggestion_ignores_unit_suffix() -> None:
    with pytest.raises(ConfigError, match=r"did you mean 'kp_a_per_m'"):
        load_config(overrides=["controller.kpp=1"])


def test_unknown_top_level_key(tmp_path: Path) -> None:
    p = write(tmp_path, "[contoller]\nkind = 'pd'\n")
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    msg = str(ei.value)
    assert "contoller" in msg
    assert "did you mean 'controller'" in msg
    for known in ("level", "controller", "control", "tray", "load", "sensors", "estimator", "travel"):
        assert known in msg
    assert str(p) in msg  # names where the bad key came from


def test_unknown_key_without_close_match_has_no_suggestion() -> None:
    with pytest.raises(ConfigError) as ei:
        load_config(overrides=["estimator.zzzzzz=1"])
    assert "estimator.zzzzzz" in str(ei.value)
    assert "r_um, observer_hz" in str(ei.value)
    assert "did you mean" not in str(ei.value)


@pytest.mark.parametrize("value", ["true", "false"])
def test_bool_rejected_for_float(value: str) -> None:
    with pytest.raises(ConfigError) as ei:
        load_config(overrides=[f"tray.mass_kg={value}"])
    msg = str(ei.value)
    assert "tray.mass_kg" in msg
    assert value.capitalize() in msg  # the bad value (Python repr of the parsed bool)
    assert "float in [1, 500] kg" in msg
    assert "bool" in msg


def test_bool_rejected_for_int() -> None:
    with pytest.raises(ConfigError) as ei:
        load_config(base={"sensors": {"seed": True}})
    msg = str(ei.value)
    assert "sensors.seed" in msg and "True" in msg and "int in [0, 4294967295]" in msg


def test_non_integral_float_rejected_for_int() -> None:
    with pytest.raises(ConfigError) as ei:
        load_config(overrides=["control.delay_samples=1.5"])
    msg = str(ei.value)
    assert "control.delay_samples" in msg and "1.5" in msg and "int in [0, 10]" in msg


def test_string_rejected_for_float() -> None:
    with pytest.raises(ConfigError) as ei:
        load_config(overrides=["tray.mass_kg=heavy"])
    msg = str(ei.value)
    assert "tray.mass_kg" in msg and "'heavy'" in msg and "float" in msg and "str" in msg


def test_list_rejected_for_float() -> None:
    with pytest.raises(ConfigError) as ei:
        load_config(overrides=["tray.mass_kg=[1, 2]"])
    msg = str(ei.value)
    assert "tray.mass_kg" in msg and "[1, 2]" in msg and "list" in msg


def test_literal_choice_must_be_valid() -> None:
    with pytest.raises(ConfigError) as ei:
        load_config(overrides=["controller.kind=pid"])
    msg = str(ei.value)
    assert "controller.kind" in msg and "'pid'" in msg
    for choice in ("'pd'", "'proposed'", "'pose'", "'local-integrators'"):
        assert choice in msg
    assert "did you mean 'pd'" in msg


def test_literal_rejects_non_string() -> None:
    with pytest.raises(ConfigError) as ei:
        load_config(base={"level": 3})
    assert "level = 3" in str(ei.value) and "one of 'mil'" in str(ei.value)


def test_table_where_value_expected() -> None:
    with pytest.raises(ConfigError) as ei:
        load_config(overrides=["controller.kind={a = 1}"])
    msg = str(ei.value)
    assert "controller.kind" in msg and "{'a': 1}" in msg and "got a table" in msg and "'pd'" in msg


def test_value_where_table_expected(tmp_path: Path) -> None:
    p = write(tmp_path, "tray = 5\n")
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    msg = str(ei.value)
    assert "tray = 5" in msg and "expected a table" in msg and "mass_kg" in msg


def test_dotted_key_through_a_value() -> None:
    with pytest.raises(ConfigError) as ei:
        load_config(overrides=["controller.kind.sub=1"])
    msg = str(ei.value)
    assert "controller.kind.sub" in msg and "not a table" in msg


@pytest.mark.parametrize(
    ("override", "expected_text"),
    [
        ("tray.mass_kg=0.5", "[1, 500] kg"),  # below inclusive lo
        ("tray.mass_kg=500.5", "[1, 500] kg"),  # above inclusive hi
        ("controller.kp_a_per_m=0", "(0, 100000] A/m"),  # at exclusive lo
        ("controller.kp_a_per_m=-3", "(0, 100000] A/m"),
        ("tray.k_mag_n_m2_per_a2=0.0", "(0, 1] N·m²/A²"),
        ("estimator.r_um=0.1", "(0.1, 1000] µm"),
        ("control.rate_hz=20001", "[50, 20000] Hz"),
        ("control.delay_samples=11", "int in [0, 10]"),
        ("sensors.seed=-1", "int in [0, 4294967295]"),
        ("controller.alpha_max=0.95", "float in [0, 0.9]"),
        ("controller.ki_heave_n_per_m_s=-1", "N/(m·s)"),
        ("controller.ki_roll_per_rad_s=-1", "1/(rad·s)"),
    ],
)
def test_out_of_range(override: str, expected_text: str) -> None:
    key, value = override.split("=")
    with pytest.raises(ConfigError) as ei:
        load_config(overrides=[override])
    (line,) = problems(ei)
    assert line.startswith(f"{key} = ")
    assert value in line or repr(float(value)) in line
    assert "out of range" in line
    assert expected_text in line


@pytest.mark.parametrize(
    "override",
    ["controller.kp_a_per_m=1e-9", "controller.kd_a_s_per_m=0", "controller.kd_a_s_per_m=1000",
     "tray.mass_kg=1", "tray.mass_kg=500", "sensors.seed=4294967295", "tray.k_mag_n_m2_per_a2=1.0"],
)
def test_boundaries_inclusive_or_just_inside_open(override: str) -> None:
    key, value = override.split("=")
    section, name = key.split(".")
    cfg = load_config(overrides=[override])
    assert getattr(getattr(cfg, section), name) == float(value)


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "+nan"])
def test_nan_and_inf_rejected(value: str) -> None:
    with pytest.raises(ConfigError) as ei:
        load_config(overrides=[f"controller.derivative_cutoff_hz={value}"])
    msg = str(ei.value)
    assert "controller.derivative_cutoff_hz" in msg
    assert value.lstrip("+") in msg
    assert "finite" in msg and "[1, 10000] Hz" in msg


def test_inf_rejected_for_int_field() -> None:
    with pytest.raises(ConfigError, match=r"control\.delay_samples = inf"):
        load_config(overrides=["control.delay_samples=inf"])


def test_toml_syntax_error_names_file_line_and_column(tmp_path: Path) -> None:
    p = write(tmp_path, '[controller]\nkind = "pd"\nkp_a_per_m = = 3\n', name="broken.toml")
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    msg = str(ei.value)
    assert "broken.toml" in msg
    assert "line 3" in msg
    assert "column" in msg


def test_missing_file_names_path(tmp_path: Path) -> None:
    missing = tmp_path / "nope" / "bench.toml"
    with pytest.raises(ConfigError) as ei:
        load_config(missing)
    assert str(missing) in str(ei.value)
    assert "not found" in str(ei.value)


@pytest.mark.parametrize("bad", ["controller.kind", "=3", "  = pd", ".kind=pd", "controller..kind=pd"])
def test_malformed_override(bad: str) -> None:
    with pytest.raises(ConfigError) as ei:
        load_config(overrides=[bad])
    assert repr(bad) in str(ei.value)
    assert "dotted.key=VALUE" in str(ei.value)


def test_single_string_override_is_not_split_into_characters() -> None:
    assert load_config(overrides="tray.mass_kg=42").tray.mass_kg == 42.0


def test_all_errors_collected_one_per_line(tmp_path: Path) -> None:
    p = write(tmp_path, "[tray]\nmass_kg = 0.0\n[load]\nz_m = 1.0\n")
    base = {"sensors": {"seed": 1.5}}
    with pytest.raises(ConfigError) as ei:
        load_config(p, ["controller.kind=nope", "control.rate_hz=true", "no-equals-sign"], base=base)
    lines = problems(ei)
    assert len(lines) == 6
    for needle in ("sensors.seed", "tray.mass_kg", "load.z_m", "controller.kind", "control.rate_hz",
                   "no-equals-sign"):
        assert sum(needle in line for line in lines) == 1, needle
    # each line names its source
    assert "(base)" in lines[0]
    assert str(p) in lines[1] and str(p) in lines[2]
    assert "override 'controller.kind=nope'" in lines[3]


def test_file_error_still_reports_override_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as ei:
        load_config(tmp_path / "missing.toml", ["tray.mass_kg=0"])
    lines = problems(ei)
    assert len(lines) == 2 and "missing.toml" in lines[0] and "tray.mass_kg" in lines[1]


def test_valid_later_layer_does_not_hide_invalid_earlier_layer(tmp_path: Path) -> None:
    # an invalid base value is reported even if a file would replace it: every layer must be valid
    p = write(tmp_path, "[tray]\nmass_kg = 70.0\n")
    with pytest.raises(ConfigError, match=r"tray\.mass_kg = -1"):
        load_config(p, base={"tray.mass_kg": -1})


# --------------------------------------------------------------------------------------------------
# property tests
# --------------------------------------------------------------------------------------------------

# (dotted key, lo, hi, lo_open, hi_open) — mirrors the metadata of a few float fields
FLOAT_FIELDS = [
    ("controller.kp_a_per_m", 0.0, 1e5, True, False),
    ("controller.alpha_max", 0.0, 0.9, False, False),
    ("load.x_m", -0.5, 0.5, False, False),
    ("control.rate_hz", 50.0, 20000.0, False, False),
    ("estimator.r_um", 0.1, 1000.0, True, False),
]


def _get(cfg: BenchConfig, key: str) -> Any:
    section, name = key.split(".")
    return getattr(getattr(cfg, section), name)


def test_float_fields_table_matches_dataclass_metadata() -> None:
    # keeps the property tests honest if a range in bench/config.py changes
    for key, lo, hi, lo_open, hi_open in FLOAT_FIELDS:
        section, name = key.split(".")
        sub = type(getattr(BenchConfig(), section))
        (f,) = [f for f in dataclasses.fields(sub) if f.name == name]
        md = f.metadata
        assert (md["lo"], md["hi"], md["lo_open"], md["hi_open"]) == (lo, hi, lo_open, hi_open), key


@st.composite
def in_range(draw: st.DrawFn) -> tuple[str, float]:
    key, lo, hi, lo_open, hi_open = draw(st.sampled_from(FLOAT_FIELDS))
    x = draw(st.floats(min_value=lo, max_value=hi, exclude_min=lo_open, exclude_max=hi_open))
    return key, x


@st.composite
def out_of_range(draw: st.DrawFn) -> tuple[str, float]:
    key, lo, hi, lo_open, hi_open = draw(st.sampled_from(FLOAT_FIELDS))
    below = st.floats(max_value=lo, exclude_max=not lo_open, allow_nan=False)
    above = st.floats(min_value=hi, exclude_min=not hi_open, allow_nan=False)
    x = draw(st.one_of(below, above, st.just(math.nan)))
    return key, x


@settings(max_examples=200, deadline=None)
@given(in_range())
def test_in_range_float_override_round_trips(case: tuple[str, float]) -> None:
    key, x = case
    cfg = load_config(overrides=[f"{key}={x!r}"])
    got = _get(cfg, key)
    assert type(got) is float
    assert got == x
    # and it survives the run-record round trip
    assert load_config(base=config_to_dict(cfg)) == cfg


@settings(max_examples=200, deadline=None)
@given(out_of_range())
def test_out_of_range_float_override_raises_naming_key(case: tuple[str, float]) -> None:
    key, x = case
    with pytest.raises(ConfigError) as ei:
        load_config(overrides=[f"{key}={x!r}"])
    (line,) = problems(ei)
    assert line.startswith(f"{key} = ")


# --------------------------------------------------------------------------------------------------
# config_to_dict / describe_keys / flatten
# --------------------------------------------------------------------------------------------------

NON_DEFAULT = [
    "controller.kind=pose", "controller.kp_a_per_m=1234.5", "control.delay_samples=3",
    "tray.mass_kg=75.25", "load.mass_kg=5", "load.y_m=-0.125", "sensors.seed=99",
    "estimator.observer_hz=42", "travel.distance_m=-0.0625",
]


def test_config_to_dict_is_nested_plain_dict() -> None:
    d = config_to_dict(load_config(overrides=NON_DEFAULT))
    assert set(d) == {f.name for f in dataclasses.fields(BenchConfig)}
    assert {"level", "controller", "control", "tray", "load", "sensors", "estimator", "travel"} <= set(d)
    assert d["controller"]["kind"] == "pose"
    assert d["control"]["delay_samples"] == 3
    assert all(isinstance(v, dict) for k, v in d.items() if k not in ("level", "rig")), d
    json.dumps(d)  # plain data only


def test_dict_round_trip_via_base() -> None:
    cfg = load_config(overrides=NON_DEFAULT)
    assert cfg != BenchConfig()
    nested = json.loads(json.dumps(config_to_dict(cfg)))  # TOML-like nested plain dict
    assert load_config(base=nested) == cfg
    assert load_config(base=flatten(nested)) == cfg


def test_dict_round_trip_via_toml_file(tmp_path: Path) -> None:
    cfg = load_config(overrides=NON_DEFAULT)
    p = write(tmp_path, to_toml(config_to_dict(cfg)))
    assert load_config(p) == cfg


def test_describe_keys_covers_every_leaf() -> None:
    rows = describe_keys()
    flat_defaults = flatten(config_to_dict(BenchConfig()))
    assert [r[0] for r in rows] == list(flat_defaults)
    for key, _text, default, doc in rows:
        assert default == flat_defaults[key]
        assert doc, key
    by_key = {r[0]: r for r in rows}
    assert by_key["controller.kp_a_per_m"][1] == "float in (0, 100000] A/m"
    assert by_key["control.delay_samples"][1] == "int in [0, 10] samples"
    assert by_key["controller.kd_a_s_per_m"][1] == "float in [0, 1000] A·s/m"
    assert by_key["sensors.noise_um"][1] == "float in [0, 100] µm"
    assert "'local-integrators'" in by_key["controller.kind"][1]
    assert by_key["controller.kind"][2] == "proposed"


def test_flatten() -> None:
    assert flatten({"a": {"b": 1, "c": {"d": 2}}, "e": 3}) == {"a.b": 1, "a.c.d": 2, "e": 3}
    assert flatten({}) == {}
