"""The ``maglev-bench`` command line: exit codes, clear errors without tracebacks, run directories."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bench.cli import main
from bench.config import load_config
from bench.trace_file import load_trace
from controller.statemachine import State
from procedures.common import CONTROLLED_LANDING_SPEED_MM_S, pad_floor_z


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
    sections: dict[str, str] = {}          # (keys are grouped by table: "[control] ...", then "  rate_hz = ...")
    table = ""
    for line in out.splitlines():
        if line.startswith("["):
            table = line[1:line.index("]")]
        sections[table] = sections.get(table, "") + line + "\n"
    for key in ("controller.kind", "control.rate_hz", "control.delay_samples", "tray.mass_kg", "load.mass_kg",
                "load.x_m", "load.y_m", "sensors.noise_um", "sensors.bias_um", "sensors.seed",
                "travel.distance_m", "level"):
        table, _, leaf = key.rpartition(".")
        assert f"\n  {leaf} = " in sections.get(table, ""), key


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

    refused = run_cli("run", "levitation", "--out", str(out), "--no-figures", "--quiet", "--set",
                      "control.rate_hz=500", "--set", "level=mil")       # the stability check refuses it
    assert refused.returncode == 2 and "control.rate_hz = 500 with 1 sample of delay" in refused.stderr
    assert not out.with_name("lev-2").exists()
    bad = run_cli("run", "levitation", "--out", str(out), "--no-figures", "--quiet", "--set", "control.rate_hz=500",
                  "--set", "control.allow_unstable=true", "--set", "level=mil")
    assert bad.returncode == 1, bad.stderr
    assert "Traceback" not in bad.stderr
    second = out.with_name("lev-2")
    assert json.loads((second / "record.json").read_text())["outcome"] == "FAIL"
    assert json.loads((out / "record.json").read_text()) == first  # the earlier run is untouched


def test_ctrl_c_aborts_once_writes_the_record_and_exits(tmp_path: Path) -> None:
    """Two Ctrl-C in a row (a second one inside OpenHTF's handler used to deadlock it): the run ends as
    ABORTED with its record written, and the process exits by itself. The hovering tray lands under
    control first (it used to be dropped: coils off at once), and the record says so (``sil``:
    tests/bench/test_teardown.py)."""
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
    record = json.loads((out / "record.json").read_text())
    assert record["outcome"] == "ABORTED"
    teardown = {ph["name"]: ph for ph in record["phases"]}["safe_end"]["measurements"]["teardown"]
    assert teardown["measured_value"].startswith("landed under control")
    tr = load_trace(out)
    t, z, state, current = tr.t, tr.z, tr.state, tr.current
    changes = state[np.r_[0, np.flatnonzero(np.diff(state)) + 1]].tolist()
    assert changes[-3:] == [State.LEVITATING, State.LANDING, State.IDLE], changes
    t_landing = float(t[np.flatnonzero(state == State.LANDING)[0]])
    vz = np.gradient(z, t)
    touchdown = (z < pad_floor_z(load_config()) + 0.5e-3) & (t >= t_landing)
    assert touchdown.any() and -np.min(vz[touchdown]) * 1e3 <= CONTROLLED_LANDING_SPEED_MM_S   # a drop: 313 mm/s
    assert float(np.nanmax(current[-1])) < 0.05
    events = [e["event"] for e in json.loads((out / "events.json").read_text())]
    assert "tear-down: the procedure left the tray LEVITATING: landing under control" in events
    assert events.index("state LANDING") < events.index("state IDLE")
    assert any(e.startswith("tear-down: landed under control") for e in events)


def test_the_teardown_limit_fails_only_a_tray_it_had_to_drop() -> None:
    from bench.runner import LandedOrNothingToLand

    limit = LandedOrNothingToLand()
    assert limit("nothing to land: the tray is on its pads (state IDLE)")
    assert limit("landed under control (IDLE after 1.70 s)")
    assert limit("the controller is gone; the tray landed on the coil drivers' watchdogs")
    assert not limit("coils de-energised: the landing did not reach IDLE within 2.20 s (state LANDING)")
    assert not limit(None)


def test_a_reader_that_goes_away_ends_the_command_without_a_traceback() -> None:
    """`maglev-bench list | head -1`: the pipe closes after the first line; no BrokenPipeError traceback."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "list", "--all-keys"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    assert proc.stdout is not None and proc.stderr is not None
    first = proc.stdout.readline()
    proc.stdout.close()                       # the reader goes away
    err = proc.stderr.read().decode()
    proc.wait(60)
    assert first.strip() == b"levitation"
    assert "Traceback" not in err and "BrokenPipeError" not in err, err


def test_the_wall_a_command_prints_is_its_own_even_when_a_shell_ran_other_work_first() -> None:
    """``bash -c "pip install ... && maglev-bench run ..."`` runs its last command in the shell's own process
    (exec): that process's age counts the install. The command's printed wall must not (it said 131.5 s for
    a 71 s command after the README's install); a plain start still counts the interpreter's start-up."""
    import subprocess
    import sys

    code = "from bench.cli import command_wall_s; print(command_wall_s())"
    execd = subprocess.run(["bash", "-c", f"sleep 3 && exec {sys.executable} -c '{code}'"], capture_output=True,
                           text=True, timeout=60, check=True)
    assert float(execd.stdout) < 2.0, execd.stdout
    plain = subprocess.run([sys.executable, "-c", f"import time; time.sleep(0.5); {code}"], capture_output=True,
                           text=True, timeout=60, check=True)
    assert 0.5 <= float(plain.stdout) < 10.0, plain.stdout
