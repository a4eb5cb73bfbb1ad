"""The ``maglev-bench`` command line: exit codes, clear errors without tracebacks, run directories."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench.cli import main


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], capture_output=True, text=True,
                          timeout=300, check=False)


def test_list_shows_procedures_and_parameters(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name in ("levitation", "travel", "eccentric-load"):
        assert f"\n{name}\n" in f"\n{out}"
    assert "load.mass_kg = 10.0" in out          # the eccentric-load procedure's own default
    assert "travel.start_s = 3.09" in out


def test_list_all_keys(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["list", "--all-keys"]) == 0
    out = capsys.readouterr().out
    for key in ("controller.kind", "control.rate_hz", "control.delay_samples", "tray.mass_kg", "load.mass_kg",
                "load.x_m", "load.y_m", "sensors.noise_um", "sensors.bias_um", "sensors.seed",
                "travel.distance_m", "level"):
        assert f"  {key} = " in out, key


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["run", "levitaton", "--out", "{out}"], "unknown procedure 'levitaton'"),
        (["run", "levitation", "--out", "{out}", "--set", "controller.kind=fuzzy"], "controller.kind"),
        (["run", "levitation", "--out", "{out}", "--set", "control.rate_hz=-5"], "control.rate_hz"),
        (["run", "levitation", "--out", "{out}", "--set", "no_equals_sign"], "no_equals_sign"),
        (["run", "levitation", "--out", "{out}", "--set", "tray.mass=60"], "tray.mass"),
        (["run", "levitation", "--out", "{out}", "--set", "level=hil"], "level"),
        (["run", "eccentric-load", "--out", "{out}", "--set", "eccentric.pose_on_s=50"], "pose_on_s"),
        (["run", "eccentric-load", "--out", "{out}", "--set", "controller.kind=pd"], "controller.kind"),
        (["run", "levitation", "--out", "{out}", "--config", "{missing}"], "missing.toml"),
    ],
)
def test_bad_input_exits_2_with_a_clear_message(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                args: list[str], expected: str) -> None:
    out = tmp_path / "run"
    argv = [a.format(out=out, missing=tmp_path / "missing.toml") for a in args]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert expected in err
    assert "Traceback" not in err
    assert not out.exists()  # nothing written for a rejected run


def test_toml_syntax_error_names_file_and_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bench.toml"
    bad.write_text("[controller]\nkind = 'pd'\nkp_a_per_m = = 3\n")
    assert main(["run", "levitation", "--out", str(tmp_path / "run"), "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bench.toml" in err and "line 3" in err


def test_missing_out_is_a_usage_error() -> None:
    proc = run_cli("run", "levitation")
    assert proc.returncode == 2
    assert "--out" in proc.stderr and "Traceback" not in proc.stderr


def test_run_pass_then_fail_exit_codes_and_no_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "lev"
    ok = run_cli("run", "levitation", "--out", str(out), "--no-figures", "--quiet", "--set", "level=mil")
    assert ok.returncode == 0, ok.stderr
    assert "settle_time_s" in ok.stdout and "levitation: PASS" in ok.stdout
    first = json.loads((out / "record.json").read_text())
    assert first["outcome"] == "PASS"

    bad = run_cli("run", "levitation", "--out", str(out), "--no-figures", "--quiet", "--set", "control.rate_hz=500",
                  "--set", "level=mil")
    assert bad.returncode == 1, bad.stderr
    assert "Traceback" not in bad.stderr
    second = out.with_name("lev-2")
    assert json.loads((second / "record.json").read_text())["outcome"] == "FAIL"
    assert json.loads((out / "record.json").read_text()) == first  # the earlier run is untouched


def test_ctrl_c_aborts_once_writes_the_record_and_exits(tmp_path: Path) -> None:
    """Two Ctrl-C in a row (a second one inside OpenHTF's handler used to deadlock it): the run ends as
    ABORTED with its record written, and the process exits by itself."""
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "run", "levitation", "--out", str(out), "--quiet",
                             "--no-figures", "--set", "level=mil", "--set", "levitation.hold_s=120"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not out.exists() and time.monotonic() < deadline:    # made just before the test executes
            time.sleep(0.1)
        time.sleep(4.0)                       # inside the 120 s hover (MIL runs it in about 15 s)
        proc.send_signal(signal.SIGINT)
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 1, err
    assert "Ctrl-C: aborting" in err and "Traceback" not in err
    assert json.loads((out / "record.json").read_text())["outcome"] == "ABORTED"
