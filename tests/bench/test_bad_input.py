"""Bad input never gives a traceback: every CLI subcommand and argument, config key, value and TOML
syntax, unknown procedure and command-plane request gets a clear one-line error (exit status 2), and a
CAN frame the loops cannot use is counted and ignored."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.command_plane import COMMANDS, CommandError, CommandServer, parse_command
from bench.config import ConfigError, load_config
from bench.telemetry import Request


def _cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], capture_output=True, text=True,
                          timeout=timeout, check=False)


CASES = [
    ([], "required"),
    (["frobnicate"], "invalid choice"),
    (["list", "--bogus"], "unrecognized arguments"),
    (["run"], "procedure"),
    (["run", "fault-sensor-los", "--out", "{out}"], "did you mean 'fault-sensor-loss'"),
    (["run", "levitation", "--out", "{out}", "--set", "telemetry.listen_port=70000"], "telemetry.listen_port"),
    (["run", "levitation", "--out", "{out}", "--set", "bus.clock=sometimes"], "bus.clock"),
    (["run", "levitation", "--out", "{out}", "--set", "sensors.noise_um=[1,2]"], "sensors.noise_um"),
    (["run", "levitation", "--out", "{out}", "--set", "=3"], "=3"),
    (["run", "levitation", "--out", "{out}", "--set", "telemetry.auth_user=a b"], "telemetry.auth_user"),
    (["run", "levitation", "--out", "{out}", "--config", "{bad_toml}"], "line 2"),
    (["run", "levitation", "--out", "{out}", "--config", "{bad_key}"], "contoller"),
    (["run", "levitation", "--out", "{out}", "--viewer", "holo"], "--viewer"),
    (["run", "fault-controller-crash", "--out", "{out}", "--set", "level=mil"], "needs level 'sil'"),
    (["busload", "--rate-hz", "fast"], "invalid float"),
    (["perf", "--repeats", "0"], "--repeats"),
    (["cmd", "levitate", "--endpoint", "http://x"], "--endpoint"),
    (["cmd", "inject", "fault=sensor-noisy", "channel=3", "--endpoint", "tcp/127.0.0.1:1"], "needs a value"),
    (["cmd", "move", "distance_m=9", "--endpoint", "tcp/127.0.0.1:1"], "distance_m"),
    (["watch", "--duration", "-1"], "--duration"),
    (["replay", "{out}/nothing.log"], "nothing.log"),
]


_HARNESS = """
import contextlib, io, json, sys
from bench.cli import main
out = []
for argv in json.loads(sys.stdin.read()):
    err = io.StringIO()
    sys.argv = ["maglev-bench", *argv]          # as the console script sees them
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as exc:               # argparse's usage errors
            code = exc.code
    out.append([code, err.getvalue()])
print(json.dumps(out))
"""


def test_bad_cli_input_is_a_clear_message_and_exit_2(tmp_path: Path) -> None:
    """Every case in one interpreter started as the CLI would be (sys.argv holds the arguments)."""
    import json

    (tmp_path / "bad.toml").write_text("[controller]\nkind = = 'pd'\n")
    (tmp_path / "key.toml").write_text("[contoller]\nkind = 'pd'\n")
    cases = [[a.format(out=tmp_path / "run", bad_toml=tmp_path / "bad.toml", bad_key=tmp_path / "key.toml")
              for a in args] for args, _ in CASES]
    proc = subprocess.run([sys.executable, "-c", _HARNESS], input=json.dumps(cases), capture_output=True, text=True,
                          timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    results = json.loads(proc.stdout.strip().splitlines()[-1])
    for (args, expected), (code, err) in zip(CASES, results, strict=True):
        assert code == 2, (args, code, err)
        assert "Traceback" not in err, (args, err)
        assert expected in err, (args, err)
        assert len([ln for ln in err.splitlines() if ln.startswith(("maglev-bench", "usage", "cli.py"))]) >= 1
    assert not (tmp_path / "run").exists()


def test_the_console_script_takes_config_files(tmp_path: Path) -> None:
    """``--config`` through a real process (OpenHTF must not take it for its own flags)."""
    (tmp_path / "bad.toml").write_text("[controller]\nkind = = 'pd'\n")
    proc = _cli("run", "levitation", "--out", str(tmp_path / "run"), "--config", str(tmp_path / "bad.toml"))
    assert proc.returncode == 2 and "line 2, column 8" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


# --- property-based: the config loader and the command handlers never fail other than cleanly ----------

_values = st.one_of(st.integers(-10**6, 10**6), st.floats(allow_nan=True), st.booleans(), st.text(max_size=12),
                    st.lists(st.integers(), max_size=3))
_keys = st.sampled_from(["level", "bus.clock", "bus.step_timeout_s", "control.rate_hz", "controller.kind",
                         "tray.mass_kg", "sensors.seed", "telemetry.listen_port", "telemetry.listen_host",
                         "telemetry.auth_user", "nope", "tray", "load.x_m.y", ""])


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(_keys, _values), max_size=4))
def test_config_loader_accepts_or_names_the_problem(pairs: list[tuple[str, object]]) -> None:
    import json

    overrides = [f"{k}={json.dumps(v) if not isinstance(v, str) else v}" for k, v in pairs]
    try:
        load_config(overrides=overrides)
    except ConfigError as exc:
        assert str(exc)


@settings(max_examples=150, deadline=None)
@given(st.text(max_size=200))
def test_toml_text_is_parsed_or_refused_with_a_config_error(tmp_path_factory: pytest.TempPathFactory,
                                                             text: str) -> None:
    path = tmp_path_factory.mktemp("toml") / "c.toml"
    path.write_text(text, encoding="utf-8", errors="surrogatepass") if text.isprintable() else path.write_bytes(
        text.encode("utf-8", "replace"))
    try:
        load_config(str(path))
    except ConfigError as exc:
        assert str(exc)


class _FakeBench:
    """What the command server calls, recording instead of acting (a pure handler test)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple[object, ...]]] = []

    def status(self) -> dict[str, object]:
        return {"t_s": 0.0, "state": "IDLE"}

    def __getattr__(self, name: str) -> object:
        return lambda *a, **k: self.calls.append((name, a))


class _FakePlane:
    cfg = load_config().telemetry

    def serve(self, *a: object, **k: object) -> None:
        pass

    serve_requests = serve


@settings(max_examples=300, deadline=None)
@given(st.sampled_from([*COMMANDS, "bogus", ""]),
       st.one_of(st.binary(max_size=64), st.dictionaries(
           st.sampled_from(["fault", "channel", "value", "t_s", "on", "label", "x"]),
           st.one_of(st.integers(-40000, 40000), st.sampled_from(["sensor-noisy", "frame-drop", "bus-silent",
                                                                  "clear", "coil-trip"]), st.booleans(),
                     st.floats(allow_nan=True)), max_size=4).map(lambda d: __import__("json").dumps(d).encode())))
def test_command_handler_always_replies_and_only_runs_valid_commands(verb: str, payload: bytes) -> None:
    bench = _FakeBench()
    server = CommandServer(bench, _FakePlane())  # type: ignore[arg-type]
    ok, reply = server._on_command(Request(f"bench/cmd/{verb}", payload))
    assert isinstance(reply, bytes) and reply
    if not ok:
        assert bench.calls == [] or verb == "shutdown"
    else:
        parse_command(verb, payload)   # what ran was valid


@pytest.mark.parametrize(("args", "message"), [
    ({"fault": "sensor-bias", "channel": 3}, "needs a value"),
    ({"fault": "sensor-bias", "channel": 3, "value": 9000}, "expected an integer in [-5000, 5000] um"),
    ({"fault": "frame-drop", "channel": 5, "value": 2}, "expected 0 (GAP_LEFT)"),
    ({"fault": "bus-silent", "channel": 1, "value": 10}, "takes no channel"),
    ({"fault": "encoder-lost", "value": 3}, "takes no value"),
])
def test_inject_arguments_are_checked(args: dict[str, object], message: str) -> None:
    with pytest.raises(CommandError, match=message.replace("[", r"\[").replace("(", r"\(").replace(")", r"\)")):
        parse_command("inject", args)


def test_bad_frames_are_counted_and_ignored_by_both_loops(tmp_path: Path) -> None:
    """Unknown id, wrong length, out-of-range enum and a stale counter: the loops count them, log the first
    ones and go on."""
    from bench.config import load_config as lc
    from controller.process import ControllerLoop
    from drivers.codec import TrayCodec
    from drivers.frames import GapSample, Side
    from plantsim.process import EmulatorHost

    cfg = lc(overrides=["level=sil", "bus.interface=virtual"])
    bus = can.Bus(interface="virtual", channel=f"bad-{tmp_path.name}", receive_own_messages=False)
    sender = can.Bus(interface="virtual", channel=f"bad-{tmp_path.name}")
    try:
        codec = TrayCodec()
        loop = ControllerLoop(cfg, bus, codec, tmp_path)
        host = EmulatorHost(cfg, sender, codec, None, "lockstep")
        bad = [can.Message(arbitration_id=0x555, data=b"\x00" * 4, is_extended_id=False),
               can.Message(arbitration_id=0x320, data=b"\x01", is_extended_id=False),
               can.Message(arbitration_id=0x320, data=bytes([99, 0, 0, 0]), is_extended_id=False)]
        for msg in bad:
            host.handle(msg)
            sender.send(msg)
        stale = codec.encode(GapSample(Side.LEFT, 7, (0.005,) * 10))
        sender.send(stale)
        loop.poll(0.2)
        assert host.frame_errors == 3
        assert loop.frame_errors == 3
        events = (tmp_path / "controller_events.jsonl").read_text()
        assert "frame ignored: unknown frame id 0x555" in events and "FaultKind" in events
    finally:
        bus.shutdown()
        sender.shutdown()
