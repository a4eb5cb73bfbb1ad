"""Bad input never gives a traceback: every CLI subcommand and argument, config key, value and TOML
syntax, run directory, replayed log, unknown procedure and command-plane request gets a clear message
naming the bad value and what was expected (exit status 2; a partial replay, exit 1, is said to be
partial), nothing is written, and a CAN frame the loops cannot use is counted and ignored.

The catalogue (``CASES``) is one table: each case is the argument vector, what its message must contain
(the value and what was expected), the exit status, and the setup it needs; every case is checked for
no traceback and for an unchanged file tree (its workspace, the run directory it reads, ``/`` for
``--out /``). All cases run in one interpreter, as the console script would (``sys.argv`` set).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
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


Setup = Callable[[Path, Path], None]     # (the case's workspace, the reference run directory)


@dataclass(frozen=True)
class Case:
    """One bad input: ``argv`` ({ws}: the case's empty workspace, {run}: a finished sil run to read),
    the fragments its message must hold, its exit status, where the message goes."""

    id: str
    argv: tuple[str, ...]
    expect: tuple[str, ...]
    code: int = 2
    stream: str = "stderr"
    setup: Setup | None = None
    watch: tuple[str, ...] = field(default=())     # more trees that must stay unchanged ("/", "{run}")


def _copy_run(*names: str, transform: Callable[[str, bytes], bytes] | None = None) -> Setup:
    """Copy files of the reference run into ws/r (optionally changed)."""
    def setup(ws: Path, run: Path) -> None:
        (ws / "r").mkdir()
        for name in names:
            data = (run / name).read_bytes()
            (ws / "r" / name).write_bytes(transform(name, data) if transform else data)
    return setup


def _write(name: str, data: bytes, *, with_config: bool = True) -> Setup:
    def setup(ws: Path, run: Path) -> None:
        (ws / "r").mkdir()
        (ws / "r" / name).write_bytes(data)
        if with_config and name != "config.json":
            shutil.copy(run / "config.json", ws / "r" / "config.json")
    return setup


def _blf_run(*, cut: bool) -> Setup:
    """The reference run's log as BLF (bench.framelog.write_blf, as bus.log = "blf" writes it), its rows and
    config; ``cut``: the file's first half only (a copy that stopped)."""
    def setup(ws: Path, run: Path) -> None:
        import can

        from bench.framelog import write_blf

        (ws / "r").mkdir()
        write_blf(ws / "r" / "can.blf", list(can.LogReader(str(run / "can.log"))))
        if cut:
            data = (ws / "r" / "can.blf").read_bytes()
            (ws / "r" / "can.blf").write_bytes(data[: len(data) // 2])
        for name in ("config.json", "trace.parquet"):
            shutil.copy(run / name, ws / "r" / name)
    return setup


def _half_log(name: str, data: bytes) -> bytes:
    """The first half of the log's lines (whole lines)."""
    return data[: data.index(b"\n", len(data) // 2) + 1] if name == "can.log" else data


def _torn_log(name: str, data: bytes) -> bytes:
    """Cut in the middle of a line (a copy that stopped, a disk that filled)."""
    return data[: data.index(b"\n", len(data) // 2) + 12] if name == "can.log" else data


def _file(name: str, data: bytes = b"x") -> Setup:
    def setup(ws: Path, run: Path) -> None:
        (ws / name).write_bytes(data)
    return setup


def _dir(name: str) -> Setup:
    def setup(ws: Path, run: Path) -> None:
        (ws / name).mkdir()
    return setup


RUN = ("run", "levitation", "--out", "{ws}/out")
CASES = [
    # --- usage ---
    Case("no-command", (), ("required",)),
    Case("unknown-command", ("frobnicate",), ("'frobnicate'", "invalid choice")),
    Case("list-bogus", ("list", "--bogus"), ("--bogus", "unrecognized arguments")),
    Case("run-no-procedure", ("run",), ("procedure", "required")),
    Case("procedure-typo", ("run", "fault-sensor-los", "--out", "{ws}/out"), ("'fault-sensor-los'",
                                                                             "did you mean 'fault-sensor-loss'")),
    # --- configuration values (at every level) ---
    Case("port-range", (*RUN, "--set", "telemetry.listen_port=70000"), ("telemetry.listen_port = 70000",
                                                                        "expected int in [0, 65535]")),
    Case("clock-choice", (*RUN, "--set", "bus.clock=sometimes"), ("bus.clock = 'sometimes'", "expected one of")),
    Case("list-for-float", (*RUN, "--set", "sensors.noise_um=[1,2]"), ("sensors.noise_um = [1, 2]", "expected")),
    Case("empty-key", (*RUN, "--set", "=3"), ("'=3'", "expected 'dotted.key=VALUE'")),
    Case("auth-user", (*RUN, "--set", "telemetry.auth_user=a b"), ("telemetry.auth_user = 'a b'", "expected")),
    Case("toml-syntax", (*RUN, "--config", "{ws}/bad.toml"), ("bad.toml", "line 2"),
         setup=_file("bad.toml", b"[controller]\nkind = = 'pd'\n")),
    Case("toml-key", (*RUN, "--config", "{ws}/key.toml"), ("'contoller'", "did you mean 'controller'"),
         setup=_file("key.toml", b"[contoller]\nkind = 'pd'\n")),
    Case("config-missing", (*RUN, "--config", "{ws}/none.toml"), ("none.toml", "not found")),
    Case("config-directory", (*RUN, "--config", "{ws}/d"), ("cannot read config file", "expected a TOML file"),
         setup=_dir("d")),
    Case("viewer-mode", (*RUN, "--viewer", "holo"), ("--viewer 'holo'", "expected one of")),
    Case("crash-at-mil", ("run", "fault-controller-crash", "--out", "{ws}/out", "--set", "level=mil"),
         ("needs level 'sil'",)),
    Case("listen-host", (*RUN, "--set", "telemetry.listen_host=999.999.999.999"),
         ("telemetry.listen_host = '999.999.999.999'", "expected an IP address")),
    Case("listen-host-mil", (*RUN, "--set", "level=mil", "--set", "telemetry.listen_host=bench.local"),
         ("telemetry.listen_host = 'bench.local'", "expected an IP address")),
    Case("password-file-missing", (*RUN, "--set", "telemetry.auth_password_file={ws}/none.pw"),
         ("telemetry.auth_password_file = ", "none.pw", "no such file; expected the path of a readable file")),
    Case("password-file-mil", (*RUN, "--set", "level=mil", "--set", "telemetry.auth_password_file={ws}/none.pw"),
         ("telemetry.auth_password_file = ", "no such file")),
    Case("dictionary-is-directory", (*RUN, "--set", "telemetry.auth_dictionary_file={ws}/d"),
         ("telemetry.auth_dictionary_file = ", "not a regular file; expected"), setup=_dir("d")),
    Case("viewer-url", (*RUN, "--set", "telemetry.viewer_url=^^^^"),
         ("telemetry.viewer_url = '^^^^'", "expected a Rerun gRPC URL")),
    Case("viewer-url-port", (*RUN, "--viewer", "connect", "rerun+http://127.0.0.1:99999/proxy"),
         ("rerun+http://127.0.0.1:99999/proxy", "expected a Rerun gRPC URL")),
    Case("viewer-connect-no-url", (*RUN, "--set", "telemetry.viewer=connect"),
         ("telemetry.viewer_url = ''", "needs the viewer's URL")),
    Case("hosted-hub-at-hil", (*RUN, "--set", "level=hil", "--set", "bus.hub_server=hosted"),
         ("bus.hub_server = 'hosted' with level = 'hil': refused", "expected bus.hub_server = 'auto' or 'fast'")),
    Case("hub-server-unknown", (*RUN, "--set", "bus.hub_server=plant"),
         ("bus.hub_server = 'plant'", "'auto'", "'hosted'")),
    Case("up-listen-host", ("up", "--out", "{ws}/out", "--set", "telemetry.listen_host=300.1.1.1"),
         ("telemetry.listen_host = '300.1.1.1'", "expected an IP address")),
    # --- the run directory ---
    Case("out-empty", ("run", "levitation", "--out", ""), ("--out ''", "expected a directory path")),
    Case("out-root", ("run", "levitation", "--out", "/"), ("--out '/'", "root directory; expected"),
         watch=("/",)),
    Case("out-under-file", ("run", "levitation", "--out", "{ws}/f/run"), ("is a file, not a directory",
                                                                          "expected a directory path"),
         setup=_file("f")),
    Case("out-is-file", ("run", "levitation", "--out", "{ws}/f"), ("/f' is a file", "expected a directory path"),
         setup=_file("f")),
    Case("out-proc", ("run", "levitation", "--out", "/proc/maglev-run"), ("'/proc/maglev-run'",
                                                                         "expected a directory on a disk")),
    Case("out-sys", ("run", "levitation", "--out", "/sys/maglev-run"), ("'/sys/maglev-run'",
                                                                       "expected a directory on a disk")),
    Case("up-out-empty", ("up", "--out", ""), ("--out ''", "expected a directory path")),
    Case("up-out-under-file", ("up", "--out", "{ws}/f/up"), ("is a file, not a directory",), setup=_file("f")),
    # --- replay ---
    Case("replay-missing", ("replay", "{ws}/nothing.log"), ("nothing.log", "expected DIR/can.log")),
    Case("replay-directory", ("replay", "{ws}/d"), ("/d is not a file", "expected DIR/can.log"), setup=_dir("d")),
    Case("replay-no-config", ("replay", "{ws}/r/can.log"), ("config.json not found", "needs the run's config"),
         setup=_write("can.log", b"(1.0) vcan0 010#00000000\n", with_config=False)),
    Case("replay-half", ("replay", "{ws}/r/can.log"), ("PARTIAL", "of the 5500 periods the run recorded"),
         code=1, stream="stdout", setup=_copy_run("can.log", "config.json", "trace.parquet", transform=_half_log)),
    Case("replay-half-no-rows", ("replay", "{ws}/r/can.log"), ("PARTIAL", "does not end with the bench's STOP"),
         code=1, stream="stdout", setup=_copy_run("can.log", "config.json", transform=_half_log)),
    Case("replay-torn", ("replay", "{ws}/r/can.log"), ("PARTIAL", "its last line is torn", "of the 5500 periods"),
         code=1, stream="stdout", setup=_copy_run("can.log", "config.json", "trace.parquet", transform=_torn_log)),
    Case("replay-blf-torn", ("replay", "{ws}/r/can.blf"), ("PARTIAL", "shorter than its BLF header says",
                                                           "of the 5500 periods"),
         code=1, stream="stdout", setup=_blf_run(cut=True)),
    Case("replay-blf-garbage", ("replay", "{ws}/r/can.blf"), ("not a BLF log", "expected DIR/can.blf"),
         setup=_write("can.blf", b"hello there" * 50)),
    Case("replay-garbage", ("replay", "{ws}/r/can.log"), ("line 2", "'hello there'", "expected '(timestamp) "
                                                          "channel ID#DATA"),
         setup=_write("can.log", b"(1.0) vcan0 010#00000000 R\nhello there\n")),
    Case("replay-bad-hex", ("replay", "{ws}/r/can.log"), ("line 1", "'(1.0) vcan0 0Z0#00'", "expected"),
         setup=_write("can.log", b"(1.0) vcan0 0Z0#00\n")),
    Case("replay-binary", ("replay", "{ws}/r/can.log"), ("line 1: not text (byte 0xff", "expected a candump log"),
         setup=_write("can.log", bytes(range(255, 0, -1)) * 20)),
    Case("replay-config-json", ("replay", "{ws}/r/can.log"), ("config.json: not valid JSON at line 1, column 2",
                                                              "expected the run's configuration"),
         setup=_copy_run("can.log", "config.json", transform=lambda n, d: b"{bad" if n == "config.json" else d)),
    Case("replay-config-list", ("replay", "{ws}/r/can.log"), ("config.json: expected a JSON object", "got list"),
         setup=_copy_run("can.log", "config.json", transform=lambda n, d: b"[1]" if n == "config.json" else d)),
    Case("replay-config-value", ("replay", "{ws}/r/can.log"), ("control.rate_hz = -5", "out of range: expected"),
         setup=_copy_run("can.log", "config.json", transform=lambda n, d: json.dumps(
             {**json.loads(d), "control": {"rate_hz": -5}}).encode() if n == "config.json" else d)),
    Case("replay-config-binary", ("replay", "{ws}/r/can.log"), ("cannot read", "expected the run's configuration"),
         setup=_copy_run("can.log", "config.json", transform=lambda n, d: b"\xff\xfe" if n == "config.json" else d)),
    Case("compare-out-empty", ("compare", "{run}", "{run}", "--out", ""), ("--out ''", "expected a directory path"),
         watch=("{run}",)),
    Case("compare-out-under-file", ("compare", "{run}", "{run}", "--out", "{ws}/f/c"),
         ("is a file, not a directory",), setup=_file("f"), watch=("{run}",)),
    # --- recover ---
    Case("recover-missing", ("recover", "{ws}/none"), ("/none: not a directory", "expected the run directory")),
    Case("recover-not-a-run", ("recover", "{ws}"), ("no record.json", "expected the run directory")),
    Case("recover-final", ("recover", "{run}"), ("record.json is final (outcome 'PASS')", "nothing to recover"),
         watch=("{run}",)),
    Case("recover-bad-record", ("recover", "{ws}/r"), ("record.json: not readable as JSON", "expected the run's "
                                                       "record"), setup=_write("record.json", b"{", with_config=False)),
    # --- the other verbs' numbers ---
    Case("busload-word", ("busload", "--rate-hz", "fast"), ("'fast'", "expected a finite number > 0")),
    Case("busload-nan", ("busload", "--rate-hz", "nan"), ("--rate-hz: 'nan'", "expected a finite number > 0")),
    Case("busload-inf", ("busload", "--bitrate", "inf"), ("--bitrate: 'inf'", "expected a finite number > 0")),
    Case("busload-negative", ("busload", "--data-bitrate", "-5"), ("--data-bitrate: '-5'", "expected")),
    Case("perf-repeats", ("perf", "--repeats", "0"), ("--repeats: '0'", "expected an integer >= 1")),
    Case("perf-hold", ("perf", "--realtime", "--hold-s", "nan"), ("--hold-s: 'nan'", "expected a finite number")),
    Case("perf-procedure", ("perf", "--procedure", "levitaton", "--level", "mil"),
         ("'levitaton'", "expected one of levitation")),
    Case("perf-set", ("perf", "--realtime", "--set", "control.rate_hz=fast"), ("control.rate_hz = 'fast'",
                                                                              "expected float")),
    Case("watch-duration", ("watch", "--duration", "-1"), ("--duration: '-1'", "expected a finite number > 0")),
    Case("watch-duration-nan", ("watch", "--duration", "nan"), ("--duration: 'nan'", "expected")),
    Case("cmd-timeout", ("cmd", "status", "--timeout", "nan"), ("--timeout: 'nan'", "expected a finite number")),
    # --- commands ---
    Case("cmd-endpoint", ("cmd", "levitate", "--endpoint", "http://x"), ("'http://x'", "expected a Zenoh endpoint")),
    Case("cmd-inject-value", ("cmd", "inject", "fault=sensor-noisy", "channel=3", "--endpoint", "tcp/127.0.0.1:1"),
         ("sensor-noisy", "needs a value")),
    Case("cmd-move-range", ("cmd", "move", "distance_m=9", "--endpoint", "tcp/127.0.0.1:1"), ("distance_m",
                                                                                              "expected")),
    Case("cmd-status-args", ("cmd", "status", "extra=1", "--endpoint", "tcp/127.0.0.1:1"),
         ("'extra=1'", "status takes no arguments")),
    Case("cmd-schema-args", ("cmd", "schema", "x=1", "--endpoint", "tcp/127.0.0.1:1"),
         ("'x=1'", "schema takes no arguments")),
]


_HARNESS = """
import contextlib, io, json, os, sys, traceback
from bench.cli import main
out = []
for argv, cwd in json.loads(sys.stdin.read()):
    os.chdir(cwd)
    err, std = io.StringIO(), io.StringIO()
    sys.argv = ["maglev-bench", *argv]          # as the console script sees them
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(std):
        try:
            code = main(argv)
        except SystemExit as exc:               # argparse's usage errors
            code = exc.code
        except BaseException:
            code = "exception"
            err.write(traceback.format_exc())
    out.append([code, err.getvalue(), std.getvalue()])
print(json.dumps(out))
"""


def _tree(root: Path) -> dict[str, tuple[int, int]]:
    """Every file and directory under ``root`` (only its top level for ``/``): size and mtime."""
    if not root.exists():
        return {}
    if root == Path("/"):
        return {p.name: (0, 0) for p in root.iterdir()}
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in [*dirnames, *filenames]:
            st = os.lstat(os.path.join(dirpath, name))
            out[os.path.relpath(os.path.join(dirpath, name), root)] = (st.st_size, st.st_mtime_ns)
    return out


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished sil run to replay and recover (one process, virtual bus: the same record files)."""
    from bench.runner import run_procedure

    res = run_procedure("levitation", tmp_path_factory.mktemp("ref") / "run", progress=False, figures=False,
                        overrides=["level=sil", "bus.interface=virtual", "telemetry.enabled=false",
                                   "levitation.hold_s=0.5", "bus.log=candump"])
    # (the journals went once trace.parquet held their rows: replay counts the periods from it)
    assert res.outcome == "PASS" and (res.out_dir / "trace.parquet").exists()
    assert not (res.out_dir / "controller.bin").exists()
    return res.out_dir


def test_bad_input_catalogue(tmp_path: Path, reference_run: Path) -> None:
    """Each case: its exit status, a message naming the value and what was expected, no traceback, and
    nothing written (its workspace and any tree it names unchanged; the run it would have made absent)."""
    from bench.trace_file import run_rows

    periods = run_rows(reference_run, "controller").shape[0]
    assert periods == 5500, periods    # the replay-half case names it
    work = []
    for case in CASES:
        ws = tmp_path / case.id
        ws.mkdir()
        if case.setup is not None:
            case.setup(ws, reference_run)
        fmt = {"ws": str(ws), "run": str(reference_run)}
        watched = [Path(w.format(**fmt)) for w in case.watch] + [ws]
        work.append((case, [a.format(**fmt) for a in case.argv], ws, {w: _tree(w) for w in watched}))
    proc = subprocess.run([sys.executable, "-c", _HARNESS], input=json.dumps([[argv, str(ws)] for _, argv, ws, _
                                                                               in work]),
                          capture_output=True, text=True, timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads(proc.stdout.strip().splitlines()[-1])
    failures = []
    for (case, argv, ws, before), (code, err, std) in zip(work, results, strict=True):
        text = err if case.stream == "stderr" else std
        problems = []
        if code != case.code:
            problems.append(f"exit {code}, expected {case.code}")
        if "Traceback" in err or "Traceback" in std:
            problems.append("a traceback")
        problems += [f"no {frag!r} in the message" for frag in case.expect if frag not in text]
        problems += [f"{w} changed" for w, tree in before.items() if _tree(w) != tree]
        if (ws / "out").exists():
            problems.append("the run directory was made")
        if problems:
            failures.append(f"{case.id} {argv}: {'; '.join(problems)}\n    stderr: {err.strip()[-600:]}"
                            f"\n    stdout: {std.strip()[-300:]}")
    assert not failures, "\n".join(failures)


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
        def call(*a: object, **k: object) -> object:
            self.calls.append((name, a))
            # (levitate, land and pose reply with the acknowledged state; a waited-for landing says so)
            return {"landed": True} if name == "finish_landing" else _FakeAck()
        return call


class _FakeAck:
    state = 0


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
    from bench.hosts.controller_process import ControllerLoop
    from bench.hosts.plant_process import EmulatorHost
    from drivers.codec import TrayCodec
    from drivers.frames import GapSample, Side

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


@pytest.mark.parametrize("codec_name", ["tray", "ems"])
@pytest.mark.parametrize("kind", ["error", "remote"])
def test_an_error_or_remote_frame_is_never_decoded_as_data(codec_name: str, kind: str) -> None:
    """A bus error frame (socketcan puts the error class in the id: CAN_ERR_TRX = 0x10, SYNC's id) or a
    remote frame carries no signal: both codecs refuse it with a FrameError, whatever its id and length."""
    from drivers.codec import FrameError, TrayCodec
    from drivers.ems_codec import EmsCodec

    codec = TrayCodec() if codec_name == "tray" else EmsCodec()
    sync = codec.encode(__import__("drivers.frames", fromlist=["Sync"]).Sync(counter=1, period_us=1000))
    msg = can.Message(arbitration_id=sync.arbitration_id, data=bytes(sync.data), is_extended_id=False,
                      is_fd=sync.is_fd, is_error_frame=kind == "error", is_remote_frame=kind == "remote",
                      dlc=len(sync.data))
    if kind == "remote":
        msg.data = bytearray()
    with pytest.raises(FrameError, match=f"{kind} frame"):
        codec.decode(msg)
