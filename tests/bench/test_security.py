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
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from bench.telemetry import endpoint, free_port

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


def listening(pids: set[int]) -> list[tuple[str, int, int, str]]:
    """``(host, port, pid, program)`` of every TCP socket in LISTEN state owned by one of ``pids``, as
    ``ss -ltnp`` reports them."""
    out = subprocess.run(["ss", "-Hltnp"], capture_output=True, text=True, check=True).stdout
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


# --- a bench that stays up, as `maglev-bench up` runs it -----------------------------------------------

@dataclass
class UpBench:
    proc: subprocess.Popen[str]
    endpoint: str
    run_dir: Path
    files: dict[str, Path]

    def pids(self) -> set[int]:
        return descendants(self.proc.pid)


def start_up(tmp: Path, overrides: list[str], *, netns: str | None = None) -> UpBench:
    port = free_port()
    files = write_credentials(tmp / "creds")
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


def _status(ep: str) -> dict[str, object]:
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
           "bench/*/levitate", "*/cmd/levitate", "**", "bench/cmd/levitate/by/operator", "recorder/finish")


def test_every_listener_refuses_strangers_and_the_read_only_user_commands_nothing(up_bench: UpBench) -> None:
    before = _status(up_bench.endpoint)
    ports = listening(up_bench.pids())
    assert ports, "no listening socket found for the bench's processes"
    executed = []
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
                queries = {f"maglev/bench1/{key}": json.dumps({"t_s": 30.0} if "run-until" in key else {}).encode()
                           for key in ATTACKS}
                for key, replies in raw_queries(watcher, queries, 2.0).items():
                    executed += [f"{who} {key}: {r[:160]}" for r in replies if _acted(r)]
        # a CAN client without the hub's token (on every port: whichever is the hub must refuse it)
        status = websocket_status(host, port)
        assert not status.startswith("HTTP/1.1 101"), f"{who}: a WebSocket without the hub's token got in"
    assert not executed, "the read-only user's commands were executed:\n" + "\n".join(executed)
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
    assert len(others) == 1 and "drivers.fast_hub" in next(iter(others.values())), owners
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
    assert code == 3 and "authentication refused" in err and "--user NAME --password-file FILE" in err, err
    wrong = tmp_path / "wrong.pw"
    wrong.write_text("guess\n")
    wrong.chmod(0o600)
    code, _, err = run("cmd", "status", "--user", "watcher", "--password-file", str(wrong))
    assert code == 3 and "authentication refused" in err and "user 'watcher'" in err, err
    code, _, err = run("watch", "--duration", "1")
    assert code == 3 and "authentication refused" in err, err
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
            "bench/cmd/run-until/by/bench", "bench/cmd/run-until/by/operator/x")}, 2.0)
    assert not any(_acted(r) for rs in replies.values() for r in rs), replies
    assert _status(up_bench.endpoint)["t_s"] < 59


def test_events_name_who_sent_each_command_and_the_hub_refused_a_rogue(up_bench: UpBench) -> None:
    from can_remote import RemoteBus

    hub = [(host, port) for host, port, pid, _ in listening(up_bench.pids()) if "fast_hub" in cmdline(pid)]
    assert hub
    with pytest.raises(AssertionError):              # the stock client's handshake check: not 101
        RemoteBus(f"ws://{hub[0][0]}:{hub[0][1]}/")   # a rogue CAN client without the token
    output = stop_up(up_bench)
    assert up_bench.proc.returncode == 0, output
    events = [e["event"] for e in json.loads((up_bench.run_dir / "events.json").read_text())]
    assert "levitate (from cmd, user operator)" in events, events
    assert any(e.startswith("CAN hub refused connection from 127.0.0.1:") and e.endswith("no token")
               for e in events), events
    assert "(uid " in next(e for e in events if e.startswith("CAN hub refused"))
