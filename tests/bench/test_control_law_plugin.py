"""A control law from the user's own package (controller.laws, docs/control-laws.md): the toy package
tests/data/toy_law (a decentralised PD) found by its entry point and as ``module:Class``, validated at the
edge, levitating and judged by travel as the bench's own ``pd`` is, at mil and at sil (MIL = SIL exactly).

The toy package is not pip-installed: its directory and a site directory holding its ``.dist-info`` (the
entry point, top_level.txt) go on sys.path and on PYTHONPATH (which the bench's children inherit).
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench.config import ConfigError, load_config
from bench.runner import RunResult, run_procedure
from controller import laws
from tests.plugin_site import plugin_on_path, project_of

TOY = Path(__file__).resolve().parents[1] / "data" / "toy_law"
TARGET = "toy_law.pd:DecentralisedPd"
SHORT = ["levitation.hold_s=1.0"]


def _version() -> str:
    return str(project_of(TOY)["version"])


@pytest.fixture(scope="module", autouse=True)
def toy_law(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The toy package importable and its distribution (entry point ``toy-pd``) visible, here and in children."""
    with plugin_on_path(TOY, tmp_path_factory.mktemp("site")) as site:
        yield site


def test_shipped_kinds_are_the_controllers_registry() -> None:
    from controller.tray_controller import KINDS

    assert tuple(KINDS) == laws.SHIPPED_KINDS


def test_resolved_by_entry_point_and_by_target() -> None:
    assert "toy-pd" in laws.known_kinds()
    by_name, by_target = laws.resolve("toy-pd"), laws.resolve(TARGET)
    for ref in (by_name, by_target):
        assert (ref.target, ref.distribution, ref.version, ref.model_kind) == (TARGET, "toy-law", _version(), "pd")
        assert ref.pose_control is False
    assert laws.describe("toy-pd")["kind"] == "toy-pd"
    assert laws.describe("pd") == {"kind": "pd", "plugin": False}


@pytest.mark.parametrize(("kind", "fragment"), [
    ("pdd", "is unknown; expected one of 'pd', 'proposed', 'pose', 'pose-qp', 'local-integrators', 'toy-pd'"),
    ("toy_pd", "did you mean 'toy-pd'?"),
    ("toy_law.nowhere:Law", "cannot import module 'toy_law.nowhere'"),
    ("toy_law.pd:Missing", "has no attribute 'Missing'"),
    ("toy_law:__doc__", "is not a control law"),
])
def test_bad_kind_is_refused_at_the_edge(kind: str, fragment: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_config(overrides=[f"controller.kind={kind}"])
    assert f"controller.kind = {kind!r}" in str(err.value) and fragment in str(err.value), str(err.value)


def test_bad_kind_exits_2_and_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "bench.cli", "run", "levitation", "--out", str(out),
                           "--set", "controller.kind=toy_law.pd:Nope"], capture_output=True, text=True,
                          timeout=120, check=False, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "controller.kind = 'toy_law.pd:Nope'" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert "toy-pd" in proc.stderr                   # the known kinds, with the installed entry point
    assert not out.exists()


def _record(result: RunResult) -> dict[str, Any]:
    return json.loads((result.out_dir / "record.json").read_text())


def _failed(result: RunResult) -> set[str]:
    return {name for ph in _record(result)["phases"] for name, m in ph["measurements"].items()
            if m.get("outcome") == "FAIL"}


@pytest.fixture(scope="module")
def mil_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, RunResult]:
    tmp = tmp_path_factory.mktemp("law")
    out = {}
    for key, proc, kind in (("lev", "levitation", "toy-pd"), ("travel", "travel", TARGET),
                            ("travel-pd", "travel", "pd")):
        out[key] = run_procedure(proc, tmp / key, overrides=["level=mil", f"controller.kind={kind}",
                                                             *(SHORT if proc == "levitation" else [])],
                                 progress=False, figures=False)
    return out


def test_plugin_law_levitates_at_mil_and_the_record_names_it(mil_runs: dict[str, RunResult]) -> None:
    res = mil_runs["lev"]
    assert res.outcome == "PASS", _failed(res)
    cut = _record(res)["metadata"]["controller_under_test"]
    assert cut == {"kind": "toy-pd", "plugin": True, "target": TARGET, "distribution": "toy-law",
                   "version": _version(), "model_kind": "pd"}
    assert res.trace is not None and float(np.max(res.trace.current_cmd)) > 0


def test_travel_judges_the_plugin_pd_as_the_bench_pd(mil_runs: dict[str, RunResult]) -> None:
    law, pd = mil_runs["travel"], mil_runs["travel-pd"]
    assert pd.outcome == "FAIL"                      # (a)'s uniform bias pitches the tray along the move
    assert law.outcome == pd.outcome
    assert _failed(law) == _failed(pd) != set()
    assert _record(pd)["metadata"]["controller_under_test"] == {"kind": "pd", "plugin": False}


def test_plugin_law_sil_equals_mil_exactly(tmp_path: Path, mil_runs: dict[str, RunResult]) -> None:
    mil = mil_runs["lev"]
    sil = run_procedure("levitation", tmp_path / "sil", progress=False, figures=False,
                        overrides=["level=sil", "bus.interface=remote", "controller.kind=toy-pd", *SHORT])
    assert sil.outcome == mil.outcome == "PASS"
    assert sil.trace is not None and mil.trace is not None
    n = mil.trace.length
    assert sil.trace.length == n
    for name in ("z", "roll", "pitch", "current", "current_cmd", "gap_meas", "force"):
        np.testing.assert_array_equal(getattr(sil.trace, name)[:n], getattr(mil.trace, name)[:n], err_msg=name)



def test_plugin_law_runs_at_hil(tmp_path: Path) -> None:
    """level hil against a stand-in for the rig (a hub and a plant-emulator process this test starts, as
    test_sil's hil test): the bench's controller child finds the law (PYTHONPATH) and runs it in real time.
    Real time on this 2-core machine cannot hold the loop, so this checks the mechanics and the record."""
    from bench.config import config_to_dict
    from drivers.hub import CanHub

    with CanHub() as hub:
        rig_cfg = load_config(overrides=["bus.clock=realtime", "telemetry.enabled=false"])
        rig_dir = tmp_path / "rig"
        rig_dir.mkdir()
        (rig_dir / "config.json").write_text(json.dumps(
            {**config_to_dict(rig_cfg), "bus": {"interface": "remote", "channel": hub.url, "clock": "realtime",
                                                "hub_token_file": hub.token_file}}))
        with (rig_dir / "rig.log").open("wb") as log:
            rig = subprocess.Popen([sys.executable, "-P", "-m", "bench.hosts.plant_process", "--config",
                                    str(rig_dir / "config.json"), "--out", str(rig_dir)], stdout=log,
                                   stderr=subprocess.STDOUT)
        try:
            res = run_procedure("levitation", tmp_path / "hil", progress=False, figures=False,
                                overrides=["level=hil", "bus.interface=remote", f"bus.channel={hub.url}",
                                           f"bus.hub_token_file={hub.token_file}", "bus.clock=realtime",
                                           "controller.kind=toy-pd", *SHORT])
        finally:
            rig.terminate()
            rig.wait(10)
    logs = (rig_dir / "rig.log").read_text()[-1500:]
    assert res.outcome in ("PASS", "FAIL"), logs
    assert _record(res)["metadata"]["controller_under_test"]["target"] == TARGET
    assert res.trace is not None and res.trace.length > 2000 and float(np.max(res.trace.current_cmd)) > 0
