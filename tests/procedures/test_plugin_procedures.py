"""Procedures from other packages (procedures.ENTRY_POINT_GROUP, docs/procedures.md): the example package
tests/data/toy_procedure, made visible with entry points that work and entry points that do not, is listed,
run from the command line at mil, judged and recorded with its origin; each broken entry point is refused
with a message naming it (exit 2, nothing written), and never hides the shipped procedures."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

import procedures
from bench.campaign_spec import SpecError, parse_spec
from tests.plugin_site import plugin_on_path, project_of

TOY = Path(__file__).resolve().parents[1] / "data" / "toy_procedure"
GROUP = procedures.ENTRY_POINT_GROUP
BROKEN = {
    "not-a-procedure": ("toy_procedure.broken:NOT_A_PROCEDURE", "it gives 3 (int), expected a procedures.Procedure"),
    "wrong-name": ("toy_procedure.broken:WRONG_NAME", "the procedure is named 'other-name'; expected the entry "
                                                      "point's name 'wrong-name'"),
    "bad-key": ("toy_procedure.broken:BAD_KEY", "'levitation.nope' is not a configuration key"),
    "not-importable": ("toy_procedure.nowhere:X", "cannot load it (ModuleNotFoundError"),
    "levitation": ("toy_procedure:HOVER_HOLD", "the name 'levitation' is a shipped procedure's"),
}


@pytest.fixture(scope="module", autouse=True)
def toy_procedure(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    eps = {GROUP: {"hover-hold": project_of(TOY)["entry-points"][GROUP]["hover-hold"],  # type: ignore[index]
                   **{name: value for name, (value, _) in BROKEN.items()}}}
    with plugin_on_path(TOY, tmp_path_factory.mktemp("site"), entry_points=eps) as site:
        yield site


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], capture_output=True, text=True, timeout=300,
                          check=False, cwd=cwd)


def test_the_entry_point_gives_the_procedure_with_its_origin() -> None:
    proc = procedures.get_procedure("hover-hold")
    assert proc.module == "toy_procedure.hover" and proc.defaults == {"levitation.hold_s": 2.0}
    assert dict(proc.source) == {"plugin": True, "entry_point": f"{GROUP}:hover-hold = toy_procedure:HOVER_HOLD",
                                 "distribution": "toy-procedure", "version": "0.2.0"}
    names = procedures.procedure_names()
    assert names[:len(procedures.PROCEDURES)] == list(procedures.PROCEDURES) and "hover-hold" in names
    known, problems = procedures.known_procedures()
    assert "hover-hold" in known and set(procedures.PROCEDURES) <= set(known)
    assert known["levitation"] is procedures.PROCEDURES["levitation"]    # a plugin never replaces a shipped one
    assert len(problems) == len(BROKEN)


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_a_broken_entry_point_is_named_with_what_was_expected(name: str) -> None:
    value, fragment = BROKEN[name]
    if name == "levitation":          # the shipped one is found; the entry point's problem is in the list
        assert procedures.get_procedure(name) is procedures.PROCEDURES[name]
        message = next(p for p in procedures.known_procedures()[1] if f"entry point {name!r}" in p)
    else:
        with pytest.raises(procedures.PluginProcedureError) as err:
            procedures.get_procedure(name)
        message = str(err.value)
    assert f"entry point {name!r} = {value!r} of group {GROUP!r}" in message and fragment in message, message


def test_an_unknown_name_lists_the_plugin_procedures() -> None:
    with pytest.raises(procedures.UnknownProcedureError) as err:
        procedures.get_procedure("hover-hodl")
    assert "hover-hold" in str(err.value) and "did you mean 'hover-hold'?" in str(err.value)


def test_list_shows_it_and_reports_the_broken_ones(tmp_path: Path) -> None:
    res = _cli("list", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "hover-hold   (from toy-procedure 0.2.0: maglev_bench.procedures:hover-hold = toy_procedure:HOVER_HOLD)" \
        in res.stdout
    assert "levitation.hold_s" in res.stdout.split("hover-hold", 1)[1]         # its keys, as for the shipped
    for name in procedures.PROCEDURES:
        assert f"\n{name}\n" in f"\n{res.stdout}"
    for name, (value, fragment) in BROKEN.items():
        assert f"entry point {name!r} = {value!r}" in res.stderr and fragment in res.stderr, res.stderr


def test_it_runs_from_the_command_line_and_the_record_names_it(tmp_path: Path) -> None:
    out = tmp_path / "hover"
    res = _cli("run", "hover-hold", "--out", str(out), "--set", "level=mil", "--set", "levitation.hold_s=1.0",
               "--no-figures", "--quiet", cwd=tmp_path)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    record = json.loads((out / "record.json").read_text())
    assert record["outcome"] == "PASS"
    meta = record["metadata"]
    assert meta["procedure"] == "hover-hold"
    assert meta["procedure_source"]["distribution"] == "toy-procedure"
    assert meta["procedure_source"]["version"] == "0.2.0"
    measured = {name: m for ph in record["phases"] for name, m in ph["measurements"].items()}
    assert 4.95 <= measured["hover_gap_mm"]["measured_value"] <= 5.05
    assert measured["heave_drift_um"]["outcome"] == "PASS"
    assert measured["landing_speed_mm_s"]["outcome"] == "PASS"     # the bench's own landing phase judged it


def test_the_shipped_procedures_record_that_they_are_shipped(tmp_path: Path) -> None:
    assert all(dict(p.source) == {"plugin": False} for p in procedures.PROCEDURES.values())


@pytest.mark.parametrize("name", ["not-a-procedure", "bad-key"])
def test_run_of_a_broken_one_exits_2_and_writes_nothing(tmp_path: Path, name: str) -> None:
    out = tmp_path / "out"
    res = _cli("run", name, "--out", str(out), "--set", "level=mil", cwd=tmp_path)
    assert res.returncode == 2, res.stderr[-2000:]
    assert f"entry point {name!r}" in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert not out.exists()


def test_a_campaign_takes_a_plugin_procedure() -> None:
    spec = parse_spec({"campaign": {"procedure": "hover-hold", "runs": 2},
                       "vary": {"levitation.hold_s": {"uniform": [1.0, 2.0]}}})
    assert spec.procedure == "hover-hold"
    with pytest.raises(SpecError) as err:
        parse_spec({"campaign": {"procedure": "bad-key"}})
    assert "campaign.procedure = 'bad-key'" in str(err.value) and "not a configuration key" in str(err.value)
