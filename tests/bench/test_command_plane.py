"""The command plane: argument validation (pure), and commands to a running bench over Zenoh."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.command_plane import COMMANDS, BenchClient, CommandError, parse_command
from bench.config import load_config
from bench.orchestrator import CanBench
from bench.telemetry import CommandRefused, NoBench, port_free
from bench.trace_file import run_rows


def test_valid_commands_parse() -> None:
    assert parse_command("levitate", b"").args == {}
    cmd = parse_command("move", b'{"distance_m": 0.5, "duration_s": 6}')
    assert cmd.args == {"distance_m": 0.5, "duration_s": 6.0}
    assert parse_command("pose", {"on": False}).args == {"on": False}
    assert parse_command("inject", {"fault": "sensor-lost", "channel": 12}).args == {"fault": "sensor-lost",
                                                                                    "channel": 12}
    assert parse_command("inject", {"fault": "clear"}).args == {"fault": "clear"}


@pytest.mark.parametrize(("verb", "args", "message"), [
    ("fly", {}, "unknown command 'fly': expected one of levitate, land"),
    ("move", {"distance_m": 0.5}, "move: missing argument 'duration_s'"),
    ("move", {"distance_m": "far", "duration_s": 1}, "move: distance_m = 'far': expected a number in [-1, 1.5] m"),
    ("move", {"distance_m": 2.0, "duration_s": 1}, "distance_m = 2.0: expected a number in [-1, 1.5] m"),
    ("move", {"distance_m": math.nan, "duration_s": 1}, "distance_m = nan"),
    ("move", {"distance_m": True, "duration_s": 1}, "distance_m = True"),
    ("move", {"distance_m": 0.1, "duration_s": 1, "speed": 3}, "unknown argument 'speed'"),
    ("pose", {"on": 1}, "pose: on = 1: expected true or false"),
    ("load", {"mass_kg": 31, "x_m": 0, "y_m": 0}, "mass_kg = 31: expected a number in [0, 30] kg"),
    ("inject", {"fault": "gremlins"}, "fault = 'gremlins': expected one of 'sensor-lost'"),
    ("inject", {"fault": "sensor-lost"}, "needs a channel"),
    ("inject", {"fault": "coil-trip", "channel": 5}, "expected 0 (left) or 1 (right)"),
    ("inject", {"fault": "sensor-lost", "channel": 1.5}, "channel = 1.5: expected an integer in [0, 19]"),
    ("run-until", {"t_s": -1}, "t_s = -1: expected a number in [0, 86400] s"),
    ("mark", {"label": "a\nb"}, "label = 'a\\nb': expected a string of 1-120 printable characters"),
])
def test_bad_commands_name_the_value_and_what_was_expected(verb: str, args: dict[str, Any], message: str) -> None:
    with pytest.raises(CommandError) as err:
        parse_command(verb, args)
    assert message in str(err.value)


def test_malformed_json_is_a_command_error() -> None:
    with pytest.raises(CommandError, match="arguments must be a JSON object"):
        parse_command("move", b"{not json")
    with pytest.raises(CommandError, match="expected an object, got list"):
        parse_command("move", b"[1, 2]")


_json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=10),
                            lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner,
                                                                                         max_size=3), max_leaves=8)


@settings(max_examples=400, deadline=None)
@given(st.sampled_from([*COMMANDS, "nope"]),
       st.dictionaries(st.sampled_from(["distance_m", "duration_s", "on", "t_s", "fault", "channel", "label",
                                        "mass_kg", "x_m", "y_m", "start_s", "zz"]), _json_values, max_size=4))
def test_any_request_is_accepted_in_range_or_refused_with_command_error(verb: str, args: dict[str, Any]) -> None:
    try:
        cmd = parse_command(verb, json.dumps(args).encode())
    except CommandError:
        return
    for a in COMMANDS[verb].args:      # what gets through is what the spec allows
        if a.name in cmd.args:
            v = cmd.args[a.name]
            if a.type in (int, float):
                assert isinstance(v, a.type) and math.isfinite(v) and a.lo <= v <= a.hi  # type: ignore[operator]


# --- a running bench --------------------------------------------------------------------------------------

@pytest.fixture
def bench(tmp_path: Path) -> Any:
    cfg = load_config(overrides=["level=sil", "bus.interface=remote", "telemetry.listen_port=0"])
    with CanBench(cfg, tmp_path / "run") as b:
        yield b
    tc = b.cfg.telemetry
    assert port_free(tc.listen_host, tc.listen_port), "the bench endpoint is still open after stop"


def test_commands_over_the_plane_drive_the_bench(bench: CanBench) -> None:
    with BenchClient(bench.cfg.telemetry) as client:
        assert client.status()["state"] == "IDLE"
        assert client.command("levitate")["command"] == "levitate"
        reply = client.command("run-until", t_s=2.0)
        assert reply["t_s"] == pytest.approx(2.0) and reply["state"] == "LEVITATING"
        # a second levitate is refused by the controller, and the reply says why
        with pytest.raises(CommandRefused, match="levitate needs state IDLE"):
            client.command("levitate")
        # a bad request never reaches the bench: refused by the client with the same message ...
        with pytest.raises(CommandError, match=r"distance_m = 9\.0"):
            client.command("move", distance_m=9.0, duration_s=1.0)
        # ... and by the bench itself, for a client that does not check
        with pytest.raises(CommandRefused, match="unknown argument 'speed'"):
            client.telemetry.query("bench/cmd/move", b'{"distance_m": 0.1, "duration_s": 1, "speed": 2}')
        # only concrete keys are commands: a key expression that intersects the command queryable is refused
        # (it used to run the verb of its last chunk), whatever it matches
        for wild in ("bench/c$*/levitate", "*/cmd/levitate", "bench/cmd/levitate/by/*", "bench/*/land"):
            with pytest.raises(CommandRefused, match=r"concrete key|expected bench/access/by"):
                client.telemetry.query(wild, b"{}")
        with pytest.raises(CommandRefused, match="shutdown: this bench runs a procedure"):
            client.command("shutdown")
        client.command("inject", fault="sensor-lost", channel=3)
        client.command("load", mass_kg=5.0, x_m=0.2, y_m=0.0)
        client.command("run-until", t_s=2.5)
        client.command("mark", label="checked")
        assert client.status()["state"] == "LEVITATING"     # one sensor of four under a corner: still held
        # a tear-down closes the plane: it owns the bench, every later command is refused, status still answers
        assert bench.commands.quiesce("tear-down test", timeout_s=5.0)
        try:
            with pytest.raises(CommandRefused, match=r"takes no more commands \(tear-down test\)"):
                client.command("run-until", t_s=3.0)
            assert client.status()["t_s"] == pytest.approx(2.5)
        finally:
            bench.commands.lock.release()
    rows = run_rows(bench.out_dir, "controller")
    plant = run_rows(bench.out_dir, "plant")
    late = rows["t"] > 2.1
    assert np.isnan(rows["gap_meas"][late, 3]).all() and np.isfinite(rows["gap_meas"][late, 2]).all()
    assert np.isnan(plant["gap_sample"][plant["t"] > 2.1, 3]).all()
    labels = [e for _, e in bench.events]
    log = [json.loads(line) for line in (bench.out_dir / "commands.jsonl").read_text().splitlines()]
    # each command's events name who sent it: here a BenchClient without a user (label "client"), by the
    # session it said it was (the log has the whole id)
    sessions = {e["from"]["session"] for e in log if e["ok"]}   # (raw queries above had no attachment)
    assert len(sessions) == 1 and re.fullmatch(r"[0-9a-f]{8,32}", next(iter(sessions)) or ""), sessions
    by = f"(from client, session {next(iter(sessions))[:8]})"
    assert f"inject sensor-lost on channel 3 {by}" in labels and f"checked {by}" in labels, labels
    assert any(e.startswith("load 5.00 kg") and e.endswith(by) for e in labels)
    assert {"levitate", "inject", "load", "run-until", "mark"} <= {e["command"] for e in log if e["ok"]}
    assert all(e["from"]["client"] == "client" and e["from"]["user"] is None for e in log if e["ok"]), log
    assert any(not e["ok"] and "concrete key" in e["error"] for e in log)


def test_no_bench_is_a_clear_error(tmp_path: Path) -> None:
    from bench.telemetry import free_port

    port = free_port()
    tcfg = load_config(overrides=[f"telemetry.listen_port={port}"]).telemetry
    with pytest.raises(NoBench, match=f"no bench listening at tcp/127.0.0.1:{port}"):
        BenchClient(tcfg)
