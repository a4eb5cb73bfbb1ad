"""Who gets into a running bench (README "Faults and safety", Security): every listener, every user.

A bench is started as a user would (``maglev-bench up`` in a subprocess) with Zenoh authentication and a
read-only user; its listening ports are found with ``ss -ltnp`` from the PIDs of its process tree, and
every one of them is attacked from outside with plain Zenoh sessions and raw WebSocket requests (no bench
code on the attacking side): without credentials, as the read-only user, and with wildcard keys.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import re
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import pytest
import zenoh

from bench.config import ConfigError, TelemetryConfig, load_config
from bench.interactive import EXIT_AUTH
from bench.telemetry import AuthRefused, Telemetry, endpoint, free_port, port_free

REPO = Path(__file__).resolve().parents[2]
USERS = {"bench": "b3nch-pw", "operator": "op-pw", "watcher": "w-pw"}


# --- credentials, process trees, raw attackers ---------------------------------------------------------

def write_credentials(d: Path, users: dict[str, str] = USERS) -> dict[str, Path]:
    """``users.txt`` (user:password per line) and one ``<user>.pw`` per user, all mode 0600."""
    d.mkdir(parents=True, exist_ok=True)
    files = {"dictionary": d / "users.txt"}
    files["dictionary"].write_text("".join(f"{u}:{p}\n" for u, p in users.items()))
    for user, pw in users.items():
        files[user] = d / f"{user}.pw"
        files[user].write_text(pw + "\n")
    for f in files.values():
        f.chmod(0o600)
    return files


def auth_overrides(files: dict[str, Path], readonly: str = "watcher") -> list[str]:
    return ["telemetry.auth_user=bench", f"telemetry.auth_password_file={files['bench']}",
            f"telemetry.auth_dictionary_file={files['dictionary']}", f"telemetry.acl_readonly_users={readonly}"]


def descendants(pid: int) -> set[int]:
    """``pid`` and every process below it (from /proc/*/stat)."""
    children: dict[int, set[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                raw = Path(f"/proc/{entry}/stat").read_bytes()
            except OSError:
                continue
            children.setdefault(int(raw[raw.rfind(b")") + 2:].split()[1]), set()).add(int(entry))
    out: set[int] = set()
    todo = [pid]
    while todo:
        p = todo.pop()
        if p not in out:
            out.add(p)
            todo.extend(children.get(p, ()))
    return out


def listening(pids: set[int], netns: str | None = None) -> list[tuple[str, int, int, str]]:
    """``(host, port, pid, program)`` of every TCP socket in LISTEN state owned by one of ``pids``, as
    ``ss -ltnp`` reports them (in network namespace ``netns``)."""
    argv = ["ss", "-Hltnp"] if netns is None else ["ip", "netns", "exec", netns, "ss", "-Hltnp"]
    out = subprocess.run(argv, capture_output=True, text=True, check=True).stdout
    found = set()
    for line in out.splitlines():
        host, _, port = line.split()[3].rpartition(":")
        for name, pid in re.findall(r'\("([^"]+)",pid=(\d+),', line):
            if int(pid) in pids:
                found.add((host.strip("[]"), int(port), int(pid), name))
    return sorted(found)


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return "?"


def raw_zenoh_config(ep: str, user: str = "", password: str = "", tls_ca: str = "") -> zenoh.Config:
    """A plain Zenoh client of ``ep``: what anyone could write, nothing of the bench's code."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    conf.insert_json5("connect/timeout_ms", "3000")     # (a port that is not Zenoh's: give up sooner than 10 s)
    if user:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    if tls_ca:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(tls_ca))
    return conf


@contextlib.contextmanager
def raw_session(ep: str, user: str = "", password: str = "", tls_ca: str = "") -> Iterator[zenoh.Session | None]:
    """A raw session, or None when the endpoint refuses it (nobody there, or authentication refused)."""
    try:
        session = zenoh.open(raw_zenoh_config(ep, user, password, tls_ca))
    except zenoh.ZError:
        yield None
        return
    try:
        yield session
    finally:
        session.close()


def raw_queries(session: zenoh.Session, queries: dict[str, bytes], timeout_s: float = 2.0) -> dict[str, list[str]]:
    """Every reply to each query (all sent at once), as text (``ok: ...`` or ``err: ...``)."""
    pending = {key: session.get(key, payload=payload, timeout=timeout_s) for key, payload in queries.items()}
    replies: dict[str, list[str]] = {}
    for key, handler in pending.items():
        for reply in handler:
            if reply.ok is not None:
                replies.setdefault(key, []).append("ok: " + reply.ok.payload.to_bytes().decode(errors="replace"))
            elif reply.err is not None:
                replies.setdefault(key, []).append("err: " + reply.err.payload.to_bytes().decode(errors="replace"))
    return replies


def raw_query(session: zenoh.Session, key: str, payload: bytes = b"{}", timeout_s: float = 2.0) -> list[str]:
    return raw_queries(session, {key: payload}, timeout_s).get(key, [])


def websocket_status(host: str, port: int, path: str = "/", headers: dict[str, str] | None = None) -> str:
    """The status line a raw WebSocket upgrade request for python-can-remote's protocol gets."""
    key = base64.b64encode(os.urandom(16)).decode()
    lines = [f"GET {path} HTTP/1.1", f"Host: {host}:{port}", "Upgrade: websocket", "Connection: Upgrade",
             f"Sec-WebSocket-Key: {key}", "Sec-WebSocket-Version: 13", "Sec-WebSocket-Protocol: can.binary+json.v1",
             *(f"{k}: {v}" for k, v in (headers or {}).items())]
    data = b""
    try:
        conn = socket.create_connection((host, port), timeout=3.0)
    except OSError as exc:
        return f"no connection: {exc}"
    with conn as s:
        s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        with contextlib.suppress(OSError):
            while b"\r\n" not in data:
                chunk = s.recv(4096)
                if not chunk:
                    break
                data += chunk
    return data.split(b"\r\n", 1)[0].decode(errors="replace")


# --- settings that would not protect what they seem to: refused before anything runs ----------------------

def _security_cases(files: dict[str, Path], leaky: Path, ca: Path) -> list[tuple[list[str], str]]:
    auth = auth_overrides(files)
    return [
        (["telemetry.listen_host=0.0.0.0"], "telemetry.listen_host = '0.0.0.0' without authentication"),
        (["telemetry.auth_user=bench"], "expected telemetry.auth_password_file too"),
        ([f"telemetry.auth_password_file={files['bench']}"], "expected telemetry.auth_user too"),
        (["telemetry.acl_readonly_users=watcher"], "read-only users need authentication"),
        ([*auth, "telemetry.acl_readonly_users=bench"], "the bench's own user 'bench' cannot be read-only"),
        ([*auth[:2], f"telemetry.auth_dictionary_file={leaky}"], "other users may read it (mode 0644)"),
        ([*auth, "telemetry.connect=tcp/10.0.0.9:7447"], "over tcp the bench cannot tell its router"),
        (["telemetry.connect=tls/10.0.0.9:7447"], "needs telemetry.tls_root_ca_file"),
        ([f"telemetry.tls_root_ca_file={ca}.missing"], "no such file: expected a PEM certificate"),
        ([*auth, "telemetry.viewer=serve"], "the Rerun viewer's gRPC port 9876 and web port 9090 would listen"),
        ([*auth, "telemetry.viewer=spawn", "telemetry.viewer_port=9911"], "the Rerun viewer's gRPC port 9911 would"),
    ]


def test_settings_that_would_not_protect_the_bench_are_refused(tmp_path: Path) -> None:
    files = write_credentials(tmp_path / "creds")
    leaky = tmp_path / "leaky.txt"
    leaky.write_text(files["dictionary"].read_text())
    leaky.chmod(0o644)
    ca = tmp_path / "ca.pem"
    for overrides, message in _security_cases(files, leaky, ca):
        with pytest.raises(ConfigError, match=re.escape(message)):
            load_config(overrides=overrides)
    # the same settings without the flaw load (each refusal is about the flaw, not the keys)
    for ok in ([*auth_overrides(files)], [*auth_overrides(files), "telemetry.viewer=none"],
               [*auth_overrides(files), "telemetry.viewer=connect", "telemetry.viewer_url=rerun+http://127.0.0.1:1/proxy"],
               ["telemetry.viewer=serve"], [*auth_overrides(files), "telemetry.listen_host=0.0.0.0"]):
        load_config(overrides=ok)


def test_the_cli_refuses_them_with_exit_2_and_writes_nothing(tmp_path: Path) -> None:
    files = write_credentials(tmp_path / "creds")
    out = tmp_path / "run"
    sets = [a for o in [*auth_overrides(files), "telemetry.viewer=serve"] for a in ("--set", o)]
    proc = subprocess.run([sys.executable, "-m", "bench.cli", "run", "levitation", "--out", str(out), *sets],
                          capture_output=True, text=True, cwd=REPO, timeout=120,
                          env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert proc.returncode == 2, proc.stderr
    assert "telemetry.viewer = 'serve' with authentication on" in proc.stderr and "Traceback" not in proc.stderr
    assert not out.exists()


def test_a_router_refuses_an_endpoint_it_could_not_protect(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from bench.router import main as router_main

    files = write_credentials(tmp_path / "creds")
    auth = [a for o in auth_overrides(files) for a in ("--set", o)]
    port = free_port()
    for argv, message in (
            (["--listen", f"udp/127.0.0.1:{port}"], "expected tcp/HOST:PORT or tls/HOST:PORT"),
            (["--listen", "tcp/127.0.0.1:99999"], "expected tcp/HOST:PORT or tls/HOST:PORT"),
            (["--listen", f"tcp/0.0.0.0:{port}"], "without authentication: anyone on that network"),
            (["--listen", f"tls/127.0.0.1:{port}", *auth], "needs telemetry.tls_cert_file and telemetry.tls_key_file"),
            (["--listen", f"tcp/127.0.0.1:{port}", "--set", "telemetry.acl_readonly_users=x"], "need authentication")):
        assert router_main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("bench.router: ") and message in err, (argv, err)
    assert port_free("127.0.0.1", port)


# --- the access control of one authenticating endpoint, session by session (no bench processes) --------

@pytest.fixture
def plane(tmp_path: Path) -> Iterator[tuple[TelemetryConfig, dict[str, Path], Telemetry, Telemetry]]:
    """A bench-role session with a command, a status and a recorder queryable, and a process-role client
    (the bench's own user) that publishes: ``(config, password files, bench, process)``."""
    files = write_credentials(tmp_path / "creds")
    tcfg = load_config(overrides=[*auth_overrides(files), f"telemetry.listen_port={free_port()}"]).telemetry
    ep = endpoint(tcfg.listen_host, tcfg.listen_port)
    with Telemetry(tcfg, "bench", ep, "bench") as bench, Telemetry(tcfg, "process", ep, "controller") as proc:
        bench.serve("bench/cmd/**", lambda t, p: (True, json.dumps({"command": t}).encode()), blocking=False)
        bench.serve("bench/status", lambda *_: (True, b'{"ok": true}'), blocking=False)
        proc.serve("recorder/finish", lambda *_: (True, b'{"samples": {}}'), blocking=False)
        yield tcfg, files, bench, proc


def _as(tcfg: TelemetryConfig, files: dict[str, Path], user: str | None) -> Telemetry:
    cfg = replace(tcfg, auth_user=user or "", auth_password_file=str(files[user]) if user else "")
    return Telemetry(cfg, "client", endpoint(tcfg.listen_host, tcfg.listen_port), "client")


def test_the_endpoint_lets_each_user_do_what_its_role_allows_and_nothing_else(
        plane: tuple[TelemetryConfig, dict[str, Path], Telemetry, Telemetry]) -> None:
    tcfg, files, bench, proc = plane
    with pytest.raises(AuthRefused, match="requires a user and a password"):
        _as(tcfg, files, None)
    mallory = replace(tcfg, auth_user="mallory", auth_password_file=str(files["watcher"]))
    with pytest.raises(AuthRefused, match="for user 'mallory'"):
        Telemetry(mallory, "client", endpoint(tcfg.listen_host, tcfg.listen_port), "client")
    seen: list[str] = []
    bench.subscribe("**", lambda smp: seen.append(smp.payload.decode()))
    with _as(tcfg, files, "operator") as op, _as(tcfg, files, "watcher") as watcher, \
            _as(tcfg, files, "watcher") as reader:
        got: list[str] = []             # (another session: a session delivers its own puts to itself)
        reader.subscribe("**", lambda smp: got.append(smp.payload.decode()))
        time.sleep(0.3)
        allowed = {"bench/cmd/levitate/by/operator": b"{}", "bench/status": b""}
        denied = {f"maglev/bench1/{k}": b"{}" for k in (
            "bench/cmd/levitate", "bench/cmd/levitate/by/watcher", "bench/cmd/levitate/by/bench", "bench/c$*/levitate",
            "bench/cmd/levitate/by/operator/x", "recorder/finish", "**", "@/**")}
        for k, payload in allowed.items():
            assert op.query(k, payload, 3.0)
        assert raw_queries(op.session, denied, 1.5) == {}
        assert watcher.query("bench/status", b"", 3.0)
        assert raw_queries(watcher.session, {**denied, "maglev/bench1/bench/cmd/levitate/by/operator": b"{}"},
                           1.5) == {}
        # nobody but the bench publishes or declares liveliness: a forged event or "alive/recorder" vanishes
        for name, user in (("operator", op), ("watcher", watcher)):
            user.put_json("controller/events", {"text": f"forged by {name}"})
            user.session.liveliness().declare_token("maglev/bench1/alive/recorder")
        proc.put_json("controller/events", {"text": "real"})
        time.sleep(0.5)
        assert seen == ['{"text":"real"}'], seen      # the process's only, not the users'
        assert got == ['{"text":"real"}'], got        # and a read-only user receives it
        assert bench.alive() == ["bench", "controller"], "a user's liveliness token got through"


# --- a bench that stays up, as `maglev-bench up` runs it -----------------------------------------------

@dataclass
class UpBench:
    proc: subprocess.Popen[str]
    endpoint: str
    run_dir: Path
    files: dict[str, Path]

    def pids(self) -> set[int]:
        return descendants(self.proc.pid)


def start_up(tmp: Path, overrides: list[str], *, netns: str | None = None,
             files: dict[str, Path] | None = None) -> UpBench:
    port = free_port()
    files = files if files is not None else write_credentials(tmp / "creds")
    argv = [sys.executable, "-m", "bench.cli", "up", "--pace", "manual", "--out", str(tmp / "up"),
            "--set", "level=sil", "--set", f"telemetry.listen_port={port}",
            *[a for o in [*auth_overrides(files), *overrides] for a in ("--set", o)]]
    if netns is not None:
        argv = ["ip", "netns", "exec", netns, *argv]
    proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert proc.stdout is not None
    banner = []
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        banner.append(line)
        if "Ctrl-C (or cmd shutdown)" in line:
            run_dir = Path(re.search(r"record in (\S+)", "".join(banner)).group(1))  # type: ignore[union-attr]
            return UpBench(proc, endpoint("127.0.0.1", port), run_dir, files)
    proc.kill()
    raise AssertionError("up did not come up: " + "".join(banner) + proc.stdout.read())


def stop_up(bench: UpBench) -> str:
    if bench.proc.poll() is None:
        bench.proc.terminate()       # up's SIGTERM: lands the tray and stops every process of the bench
    try:
        out, _ = bench.proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        bench.proc.kill()
        out, _ = bench.proc.communicate()
    return out


@pytest.fixture(scope="module")
def up_bench(tmp_path_factory: pytest.TempPathFactory) -> Iterator[UpBench]:
    bench = start_up(tmp_path_factory.mktemp("secure-up"), [])
    try:
        yield bench
    finally:
        stop_up(bench)


def _status(ep: str) -> dict[str, Any]:
    with raw_session(ep, "operator", USERS["operator"]) as s:
        assert s is not None, "the operator could not connect to the bench endpoint"
        replies = raw_query(s, "maglev/bench1/bench/status", b"", 5.0)
    assert replies and replies[0].startswith("ok: "), replies
    return json.loads(replies[0][4:])


def _acted(reply: str) -> bool:
    """Whether a reply says something was done (a command executed, the recording finished), rather than
    read (status, schema) or refused."""
    if not reply.startswith("ok: "):
        return False
    try:
        obj = json.loads(reply[4:])
    except ValueError:
        return True
    return not isinstance(obj, dict) or bool({"command", "samples", "shutdown"} & set(obj))


ATTACKS = ("bench/cmd/levitate", "bench/cmd/run-until", "bench/cmd/shutdown", "bench/c$*/levitate",
           "bench/*/levitate", "*/cmd/levitate", "**", "bench/cmd/levitate/by/operator",
           "bench/cmd/levitate/by/watcher", "bench/cmd/shutdown/by/watcher", "bench/cmd/mark/by/watcher",
           "recorder/finish")


def test_every_listener_refuses_strangers_and_the_read_only_user_commands_nothing(up_bench: UpBench) -> None:
    before = _status(up_bench.endpoint)
    ports = listening(up_bench.pids())
    assert ports, "no listening socket found for the bench's processes"
    executed, watched = [], []
    for host, port, pid, _ in ports:
        who = f"{host}:{port} ({cmdline(pid)[:80]})"
        for proto in ("tcp",):
            ep = endpoint(host, port).replace("tcp/", f"{proto}/")
            with raw_session(ep) as anonymous:
                assert anonymous is None, f"{who}: a client without credentials got in"
            with raw_session(ep, "watcher", "wrong") as guess:
                assert guess is None, f"{who}: a wrong password got in"
            with raw_session(ep, "watcher", USERS["watcher"]) as watcher:
                if watcher is None:
                    continue             # (not a Zenoh listener, or refuses even the watcher: fine)
                # the read-only user is in: it may read (so the refusals below are the ACL's, not a dead link)
                readable = raw_query(watcher, "maglev/bench1/bench/status", b"", 5.0)
                assert readable and readable[0].startswith("ok: "), f"{who}: {readable}"
                watched.append(port)
                queries = {f"maglev/bench1/{key}": json.dumps({"t_s": 30.0} if "run-until" in key else {}).encode()
                           for key in ATTACKS}
                for key, replies in raw_queries(watcher, queries, 2.0).items():
                    executed += [f"{who} {key}: {r[:160]}" for r in replies if _acted(r)]
        # a CAN client without the hub's token (on every port: whichever is the hub must refuse it)
        status = websocket_status(host, port)
        assert not status.startswith("HTTP/1.1 101"), f"{who}: a WebSocket without the hub's token got in"
    assert not executed, "the read-only user's commands were executed:\n" + "\n".join(executed)
    assert watched == [int(up_bench.endpoint.rsplit(":", 1)[1])], (watched, ports)   # the one Zenoh listener
    print("ports tried:", ", ".join(f"{h}:{p} ({cmdline(pid)[:60]})" for h, p, pid, _ in ports))
    assert up_bench.proc.poll() is None, "the bench was shut down"
    after = _status(up_bench.endpoint)
    assert after["state"] == "IDLE" and after["t_s"] == before["t_s"], after
    recorder = [p for p in up_bench.pids() if "bench.recorder" in cmdline(p)]
    assert recorder, "the recorder is gone (someone finished the recording)"


def test_the_bench_endpoint_and_the_hub_are_its_only_listeners(up_bench: UpBench) -> None:
    """The controller, the emulator and the recorder are Zenoh clients of the bench endpoint: they listen
    nowhere (before, each listened on a port of its own that did not check the read-only user)."""
    ports = listening(up_bench.pids())
    owners = {port: cmdline(pid) for _, port, pid, _ in ports}
    bench_port = int(up_bench.endpoint.rsplit(":", 1)[1])
    assert bench_port in owners and "bench.cli up" in owners[bench_port], owners
    others = {p: c for p, c in owners.items() if p != bench_port}
    # the CAN hub: hosted by the plant emulator (bus.hub_server = auto at sil), on the socket the bench handed it
    assert len(others) == 1 and "bench.hosts.plant_process" in (hub := next(iter(others.values()))), owners
    assert "--hub-fd" in hub, owners
    assert all(host == "127.0.0.1" for host, *_ in ports), ports


def test_cmd_and_watch_authenticate_and_say_why_they_are_refused(
        up_bench: UpBench, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    from bench.cli import main as cli_main

    ep, f = up_bench.endpoint, up_bench.files

    def run(*argv: str) -> tuple[int, str, str]:
        code = cli_main([*argv, "--endpoint", ep])
        out, err = capsys.readouterr()
        return code, out, err

    code, _, err = run("cmd", "status")
    assert code == EXIT_AUTH and "authentication refused" in err and "--user NAME --password-file FILE" in err, err
    wrong = tmp_path / "wrong.pw"
    wrong.write_text("guess\n")
    wrong.chmod(0o600)
    code, _, err = run("cmd", "status", "--user", "watcher", "--password-file", str(wrong))
    assert code == EXIT_AUTH and "authentication refused" in err and "user 'watcher'" in err, err
    code, _, err = run("watch", "--duration", "1")
    assert code == EXIT_AUTH and "authentication refused" in err, err
    leaky = tmp_path / "leaky.pw"
    leaky.write_text(USERS["watcher"] + "\n")
    leaky.chmod(0o644)
    code, _, err = run("cmd", "status", "--user", "watcher", "--password-file", str(leaky))
    assert code == 2 and "other users may read it" in err and "chmod 600" in err, err

    watcher = ("--user", "watcher", "--password-file", str(f["watcher"]))
    code, out, _ = run("cmd", "status", *watcher)
    assert code == 0 and json.loads(out)["state"] == "IDLE"
    t0 = time.monotonic()
    code, _, err = run("cmd", "levitate", *watcher)
    assert code == 1 and "user 'watcher' may only watch this bench" in err, err
    assert time.monotonic() - t0 < 10, "the read-only user's refusal should not wait for a timeout"

    operator = ("--user", "operator", "--password-file", str(f["operator"]))
    code, out, err = run("cmd", "levitate", *operator)
    assert code == 0, err
    code, out, err = run("cmd", "run-until", "t_s=2", *operator)
    assert code == 0 and json.loads(out)["state"] == "LEVITATING", (out, err)
    code, out, _ = run("watch", "--duration", "1.5", *watcher)
    assert code == 0, out

    log = [json.loads(line) for line in (up_bench.run_dir / "commands.jsonl").read_text().splitlines()]
    levitate = [e for e in log if e["command"] == "levitate" and e["ok"]]
    assert len(levitate) == 1 and levitate[0]["from"]["user"] == "operator" and levitate[0]["from"]["verified"]
    assert levitate[0]["from"]["client"] == "cmd" and levitate[0]["from"]["pid"] == os.getpid()
    assert all(e["from"]["user"] != "watcher" for e in log), "a read-only user's command reached the bench"


def test_a_wildcard_or_borrowed_key_commands_nothing(up_bench: UpBench) -> None:
    """An operator may command, but only on a concrete key with its own name: the endpoint's access control
    drops a key expression that intersects the command queryable (``bench/c$*/levitate``) and another
    user's key without an answer (without authentication the bench itself refuses wildcard keys:
    tests/bench/test_command_plane.py)."""
    with raw_session(up_bench.endpoint, "operator", USERS["operator"]) as op:
        assert op is not None
        replies = raw_queries(op, {f"maglev/bench1/{k}": b'{"t_s": 60}' for k in (
            "bench/c$*/run-until", "bench/cmd/run-until/by/*", "bench/cmd/run-until/by/watcher",
            "bench/cmd/run-until/by/bench", "bench/cmd/run-until/by/operator/x", "bench/cmd/*/by/operator")}, 2.0)
    assert not any(_acted(r) for rs in replies.values() for r in rs), replies
    # (the access control lets an operator's own bench/cmd/*/by/operator through: the plane refuses it)
    assert any("concrete key" in r for r in replies.get("maglev/bench1/bench/cmd/*/by/operator", [])), replies
    assert _status(up_bench.endpoint)["t_s"] < 59


def test_events_name_who_sent_each_command_and_the_hub_refused_a_rogue(
        up_bench: UpBench, capsys: pytest.CaptureFixture[str]) -> None:
    from can_remote import RemoteBus

    from bench.cli import main as cli_main

    def cmd(user: str, *argv: str) -> int:
        code = cli_main(["cmd", *argv, "--user", user, "--password-file", str(up_bench.files[user]),
                         "--endpoint", up_bench.endpoint])
        capsys.readouterr()
        return code

    assert cmd("operator", "mark", "label=probe-by-operator") == 0
    assert cmd("watcher", "mark", "label=probe-by-watcher") == 1
    hub = [(host, port) for host, port, pid, _ in listening(up_bench.pids()) if "--hub-fd" in cmdline(pid)]
    assert hub
    with pytest.raises(AssertionError):              # the stock client's handshake check: not 101
        RemoteBus(f"ws://{hub[0][0]}:{hub[0][1]}/")   # a rogue CAN client without the token
    output = stop_up(up_bench)
    assert up_bench.proc.returncode == 0, output
    events = [e["event"] for e in json.loads((up_bench.run_dir / "events.json").read_text())]
    log = [json.loads(line) for line in (up_bench.run_dir / "commands.jsonl").read_text().splitlines()]
    assert "probe-by-operator (from cmd, user operator)" in events, events
    assert not any("probe-by-watcher" in e or "user watcher" in e for e in events), events
    # every command that makes an event (all but status/schema/run-until) has one naming its sender
    eventful = [e for e in log if e["ok"] and e["command"] not in ("status", "schema", "run-until", "access")]
    assert eventful and all(e["from"]["user"] == "operator" and e["from"]["verified"] for e in eventful), log
    named = [e for e in events if e.endswith("(from cmd, user operator)")]
    assert len(named) == len(eventful), (named, eventful)
    assert [e for e in log if e["from"]["user"] == "watcher"] == [], "a read-only user's command reached the bench"
    assert any(e.startswith("CAN hub refused connection from 127.0.0.1:") and e.endswith("no token")
               for e in events), events
    assert "(uid " in next(e for e in events if e.startswith("CAN hub refused"))


# --- across a network boundary: the bench in one namespace, the lab (router, tools) in another ----------

def make_tls(d: Path, router_ip: str) -> dict[str, Path]:
    """A throwaway CA and a router certificate for ``router_ip`` (EC P-256, valid for a day)."""
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.UTC)
    ca_key, key = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "maglev test CA")])

    def build(subject: x509.Name, public: ec.EllipticCurvePublicKey) -> x509.CertificateBuilder:
        return (x509.CertificateBuilder().subject_name(subject).issuer_name(ca_name).public_key(public)
                .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
                .not_valid_after(now + datetime.timedelta(days=1)))

    ca = (build(ca_name, ca_key.public_key()).add_extension(x509.BasicConstraints(ca=True, path_length=0), True)
          .sign(ca_key, hashes.SHA256()))
    cert = (build(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "maglev-router")]), key.public_key())
            .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address(router_ip))]), False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), False)
            .sign(ca_key, hashes.SHA256()))
    d.mkdir(parents=True, exist_ok=True)
    files = {"ca": d / "ca.pem", "cert": d / "router.pem", "key": d / "router.key"}
    files["ca"].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    files["cert"].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    files["key"].write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                               serialization.NoEncryption()))
    files["key"].chmod(0o600)
    return files


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10, check=False)


@pytest.fixture
def two_hosts() -> Iterator[tuple[str, str, str, str]]:
    """Two network namespaces joined by a veth pair with private /30 addresses: ``(bench_ns, bench_ip,
    lab_ns, lab_ip)``; both deleted afterwards (with the veth pair), whatever happened."""
    import secrets
    import shutil

    if shutil.which("ip") is None:
        pytest.skip("the 'ip' command (iproute2) is not installed")
    if os.geteuid() != 0:
        pytest.skip(f"'ip netns add' needs root (this is uid {os.geteuid()}); CI runs as root")
    tag = secrets.token_hex(3)
    bench_ns, lab_ns = f"mbsec-b-{tag}", f"mbsec-l-{tag}"
    net = 4 * secrets.randbelow(64)           # 10.250.<x>.<net+1|net+2>/30: no clash with a parallel run
    x = secrets.randbelow(256)
    bench_ip, lab_ip = f"10.250.{x}.{net + 1}", f"10.250.{x}.{net + 2}"
    made: list[str] = []
    try:
        for ns in (bench_ns, lab_ns):
            r = _ip("netns", "add", ns)
            assert r.returncode == 0, f"ip netns add {ns} (as root): {r.stderr}"
            made.append(ns)
        steps: list[tuple[str, ...]] = [("link", "add", f"vb{tag}", "netns", bench_ns, "type", "veth",
                                         "peer", "name", f"vl{tag}", "netns", lab_ns)]
        for ns, dev, ip in ((bench_ns, f"vb{tag}", bench_ip), (lab_ns, f"vl{tag}", lab_ip)):
            steps += [("-n", ns, "link", "set", "lo", "up"), ("-n", ns, "addr", "add", f"{ip}/30", "dev", dev),
                      ("-n", ns, "link", "set", dev, "up")]
        for step in steps:
            r = _ip(*step)
            assert r.returncode == 0, f"ip {' '.join(step)}: {r.stderr}"
        yield bench_ns, bench_ip, lab_ns, lab_ip
    finally:
        failed = [f"ip netns del {ns}: {r.stderr.strip()}" for ns in made
                  if (r := _ip("netns", "del", ns)).returncode != 0]
        leftover = [ns for ns in _ip("netns", "list").stdout.split() if tag in ns]
        assert not failed and not leftover, (failed, leftover)


# What the lab side does, in its own namespace (one interpreter: raw attackers, the CLI, a subscriber).
_LAB = r"""
import contextlib, io, json, sys, threading, time, zenoh
from bench.cli import main as cli_main
args = json.loads(sys.argv[1])
ep, ca, pw = args["endpoint"], args["ca"], args["pw"]
out = {}
# the bench's own listeners (its endpoint, the CAN hub) are on its loopback: from here, nothing answers
import socket
def tcp_probe(host, port):
    try:
        socket.create_connection((host, port), timeout=2.0).close()
        return "open"
    except ConnectionRefusedError:
        return "refused"        # (the link works: the bench's kernel answered that nothing listens there)
    except OSError as exc:
        return repr(exc)
out["bench_ports"] = {p: tcp_probe(args["bench"][0], p) for p in args["bench"][1]}

def raw(user="", password="", tls=True, endpoint=ep, trust=True):
    c = zenoh.Config()
    c.insert_json5("mode", '"client"'); c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps([endpoint])); c.insert_json5("connect/timeout_ms", "3000")
    if tls and trust: c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(ca))
    if user:
        c.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        secret = open(pw[user]).read().strip() if user in pw else "guess"
        c.insert_json5("transport/auth/usrpwd/password", json.dumps(secret))
    try:
        return zenoh.open(c)
    except zenoh.ZError:
        return None

def cli(*argv):
    err, o = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(o):
        code = cli_main([*argv, "--endpoint", ep, "--set", f"telemetry.tls_root_ca_file={ca}"])
    return {"code": code, "out": o.getvalue(), "err": err.getvalue()}

for name, session in (("anonymous", raw()), ("no_tls", raw("operator", tls=False,
                                                            endpoint=ep.replace("tls/", "tcp/"))),
                      ("untrusted", raw("operator", trust=False)), ("unknown", raw("mallory"))):
    out[name] = session is not None
    if session is not None:
        session.close()
watcher = raw("watcher")
out["watcher_connects"] = watcher is not None
received = {"batches": 0, "events": []}
def on_sample(s):
    k = str(s.key_expr)
    if k.endswith("controller/state"):
        received["batches"] += 1
    elif k.endswith("/events"):
        received["events"].append(json.loads(s.payload.to_bytes())["text"])
sub = watcher.declare_subscriber("maglev/bench1/**", on_sample)
acted = []
pending = {key: watcher.get(f"maglev/bench1/{key}", payload=b"{}", timeout=2.0) for key in (
    "bench/cmd/levitate", "bench/cmd/levitate/by/watcher", "bench/cmd/levitate/by/operator", "bench/c$*/levitate",
    "**", "recorder/finish")}
for key, replies in pending.items():
    for r in replies:
        if r.ok is not None:
            obj = json.loads(r.ok.payload.to_bytes())
            if {"command", "samples", "shutdown"} & set(obj):
                acted.append(key)
out["watcher_acted"] = acted
user = lambda u: ("--user", u, "--password-file", pw[u])
out["status_anonymous"] = cli("cmd", "status")
out["status_watcher"] = cli("cmd", "status", *user("watcher"))
out["levitate_watcher"] = cli("cmd", "levitate", *user("watcher"))
out["levitate_operator"] = cli("cmd", "levitate", *user("operator"))
out["run_operator"] = cli("cmd", "run-until", "t_s=2.5", *user("operator"))
out["watch"] = cli("watch", "--duration", "1", *user("watcher"))
time.sleep(0.5)
sub.undeclare()
watcher.close()
out["received"] = received
print(json.dumps(out))
"""


def test_across_hosts_through_a_tls_router_with_authentication(two_hosts: tuple[str, str, str, str],
                                                               tmp_path: Path) -> None:
    bench_ns, bench_ip, lab_ns, lab_ip = two_hosts
    port = free_port()
    tls = make_tls(tmp_path / "tls", lab_ip)
    files = write_credentials(tmp_path / "creds")
    router_ep = f"tls/{lab_ip}:{port}"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    settings = [*auth_overrides(files), f"telemetry.tls_cert_file={tls['cert']}",
                f"telemetry.tls_key_file={tls['key']}"]
    router = subprocess.Popen(["ip", "netns", "exec", lab_ns, sys.executable, "-m", "bench.router", "--listen",
                               router_ep, *[a for s in settings for a in ("--set", s)]],
                              cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    bench: UpBench | None = None
    try:
        assert router.stdout is not None
        line = router.stdout.readline()
        assert line.startswith(f"router listening on {router_ep}"), line + router.stdout.read()
        bench = start_up(tmp_path, [f"telemetry.connect={router_ep}", f"telemetry.tls_root_ca_file={tls['ca']}"],
                         netns=bench_ns, files=files)
        ports = listening(bench.pids(), bench_ns)
        assert ports and all(host == "127.0.0.1" for host, *_ in ports), ports
        lab = subprocess.run(["ip", "netns", "exec", lab_ns, sys.executable, "-c", _LAB, json.dumps({
            "endpoint": router_ep, "ca": str(tls["ca"]), "pw": {u: str(files[u]) for u in USERS},
            "bench": [bench_ip, sorted(p for _, p, *_ in ports)]})],
            cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
        assert lab.returncode == 0, lab.stderr[-3000:]
        out = json.loads(lab.stdout.strip().splitlines()[-1])
    finally:
        if bench is not None:
            stop_up(bench)
        router.terminate()
        try:
            router.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            router.kill()
            router.communicate()
    # refused: no credentials, plain tcp, a router certificate the client cannot check, an unknown user
    assert not any(out[k] for k in ("anonymous", "no_tls", "untrusted", "unknown")), out
    assert set(out["bench_ports"].values()) == {"refused"}, out["bench_ports"]
    assert out["watcher_connects"] and out["watcher_acted"] == [], out
    anonymous = out["status_anonymous"]
    assert anonymous["code"] == EXIT_AUTH and "authentication refused" in anonymous["err"]
    assert out["status_watcher"]["code"] == 0 and json.loads(out["status_watcher"]["out"])["state"] == "IDLE"
    assert out["levitate_watcher"]["code"] == 1 and "may only watch" in out["levitate_watcher"]["err"], out
    assert out["levitate_operator"]["code"] == 0, out["levitate_operator"]
    ran = json.loads(out["run_operator"]["out"])
    assert out["run_operator"]["code"] == 0 and ran["state"] == "LEVITATING", ran
    assert out["watch"]["code"] == 0, out["watch"]
    assert out["received"]["batches"] > 0, out["received"]
    assert "levitate (from cmd, user operator)" in out["received"]["events"], out["received"]
    events = [e["event"] for e in json.loads((bench.run_dir / "events.json").read_text())]
    assert "levitate (from cmd, user operator)" in events, events
