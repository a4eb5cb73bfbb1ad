"""drivers.hub.CanHub: python-can-remote's server as a child process, and clients of it."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from drivers.hub import CanHub, HubError
from drivers.transport import BusConfig, TransportError, drain, open_bus

REPO = Path(__file__).resolve().parents[2]


def fd_frame(arb_id: int, seed: int = 0, n: int = 64) -> can.Message:
    return can.Message(
        arbitration_id=arb_id,
        data=bytes((seed + i) % 256 for i in range(n)),
        is_fd=True,
        bitrate_switch=True,
        is_extended_id=False,
    )


def classic_frame(arb_id: int, seed: int = 0) -> can.Message:
    return can.Message(arbitration_id=arb_id, data=bytes((seed + i) % 256 for i in range(8)), is_extended_id=False)


def assert_same_frame(got: can.Message | None, sent: can.Message) -> None:
    assert got is not None, f"frame {sent.arbitration_id:#x} did not arrive"
    assert (got.arbitration_id, got.is_extended_id, got.is_fd, got.bitrate_switch, got.dlc) == (
        sent.arbitration_id,
        sent.is_extended_id,
        sent.is_fd,
        sent.bitrate_switch,
        sent.dlc,
    )
    assert bytes(got.data) == bytes(sent.data)


def pid_gone(pid: int) -> bool:
    """True if no process (not even a zombie) has this PID."""
    return not Path(f"/proc/{pid}").exists()


def port_free(port: int) -> bool:
    with socket.socket() as probe:
        probe.settimeout(0.5)
        if probe.connect_ex(("127.0.0.1", port)) == 0:
            return False
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
            s.listen()
        except OSError:
            return False
    return True


@pytest.fixture(scope="module", params=["fast", "can-remote"])
def hub(request: pytest.FixtureRequest) -> Iterator[CanHub]:
    """Every test over both hub servers (drivers.fast_hub and python-can-remote's own)."""
    with CanHub(server=request.param) as h:
        yield h


@pytest.fixture
def pair(hub: CanHub) -> Iterator[tuple[can.BusABC, can.BusABC]]:
    a = open_bus(hub.bus_config())
    b = open_bus(hub.bus_config())
    try:
        # Both on the bus before a test sends: python-can-remote's server answers a client's bus request
        # from that client's thread and can fan out another's first frames before the bus behind it is
        # attached (under a loaded machine the first of 1000 frames was once lost that way). A probe each
        # way, until each end hears the other; what a test then sends must all arrive.
        for src, dst in ((a, b), (b, a)):
            deadline = time.monotonic() + 10.0
            while True:
                src.send(classic_frame(0x7FF))
                got = dst.recv(0.2)
                if got is not None and got.arbitration_id == 0x7FF:
                    break
                assert time.monotonic() < deadline, "the pair never heard each other"
        time.sleep(0.05)
        drain(a)
        drain(b)
        yield a, b
    finally:
        a.shutdown()
        b.shutdown()


def test_hub_is_a_separate_process_on_loopback(hub: CanHub) -> None:
    assert hub.alive()
    assert hub.pid != os.getpid()
    assert hub.url == f"ws://127.0.0.1:{hub.port}/"
    cmdline = Path(f"/proc/{hub.pid}/cmdline").read_bytes().split(b"\0")
    assert {b"drivers.fast_hub", b"drivers.can_remote_hub"} & set(cmdline) and b"127.0.0.1" in cmdline
    assert hub.bus_config() == BusConfig(interface="remote", channel=hub.url, token_file=hub.token_file)


def test_classic_and_fd_frames_both_ways(pair: tuple[can.BusABC, can.BusABC]) -> None:
    a, b = pair
    for src, dst in ((a, b), (b, a)):
        for sent in (classic_frame(0x10, 3), fd_frame(0x123, 7), fd_frame(0x7FF, 9, n=20)):
            src.send(sent)
            assert_same_frame(dst.recv(2.0), sent)
    assert a.recv(0.05) is None and b.recv(0.05) is None  # no echo of own frames
    ext = can.Message(arbitration_id=0x1ABCDEF, data=b"\xaa" * 64, is_fd=True, is_extended_id=True)
    a.send(ext)
    assert_same_frame(b.recv(2.0), ext)


def test_fd_without_brs_and_esi_preserved(pair: tuple[can.BusABC, can.BusABC]) -> None:
    a, b = pair
    sent = can.Message(
        arbitration_id=0x55, data=bytes(range(64)), is_fd=True, bitrate_switch=False,
        error_state_indicator=True, is_extended_id=False,
    )  # fmt: skip
    a.send(sent)
    got = b.recv(2.0)
    assert_same_frame(got, sent)
    assert got is not None and got.error_state_indicator


def test_frames_from_one_client_arrive_in_order(pair: tuple[can.BusABC, can.BusABC]) -> None:
    a, b = pair
    n = 1000
    for i in range(n):
        a.send(fd_frame(0x200 + i % 3, seed=i) if i % 2 else classic_frame(0x300, seed=i))
    got: list[int] = []
    for _ in range(n):
        # (20 s: python-can-remote's server, a thread per client, once kept the last frame over 5 s while
        # the suite loaded both cores; a frame it dropped would still fail here)
        msg = b.recv(20.0)
        assert msg is not None, f"only {len(got)} of {n} frames arrived"
        got.append(msg.data[0])
    assert got == [i % 256 for i in range(n)]


def test_filters_apply_to_remote_clients(pair: tuple[can.BusABC, can.BusABC]) -> None:
    a, b = pair
    b.set_filters([{"can_id": 0x42, "can_mask": 0x7FF, "extended": False}])
    a.send(classic_frame(0x41))
    a.send(classic_frame(0x42))
    got = b.recv(2.0)
    assert got is not None and got.arbitration_id == 0x42
    assert b.recv(0.05) is None


def test_receive_own_messages_passes_to_the_hub(hub: CanHub) -> None:
    with open_bus(hub.bus_config(receive_own_messages=True)) as a:
        sent = fd_frame(0x66)
        a.send(sent)
        assert_same_frame(a.recv(2.0), sent)


def test_stop_leaves_no_process_and_frees_the_port() -> None:
    h = CanHub(stop_timeout=5.0)
    with h:
        pid, port = h.pid, h.port
        bus = open_bus(h.bus_config())
        bus.send(classic_frame(1))
    assert not h.alive()
    assert pid_gone(pid), f"hub pid {pid} still exists"
    assert port_free(port), f"port {port} still taken"
    assert h.log_path is None  # temporary log removed
    with pytest.raises(can.CanOperationError):  # the client notices the hub is gone
        for _ in range(100):
            bus.send(classic_frame(2))
            bus.recv(0.02)
    t0 = time.monotonic()
    bus.shutdown()
    assert time.monotonic() - t0 < 2.0
    h.stop()  # idempotent


def test_hub_killed_outright_is_reaped_and_clients_fail_cleanly() -> None:
    with CanHub() as h:
        bus = open_bus(h.bus_config())
        try:
            os.kill(h.pid, signal.SIGKILL)  # our own child
            with pytest.raises(can.CanOperationError, match=r"closed|failed"):
                bus.recv(5.0)
        finally:
            bus.shutdown()
        pid = h.pid
    assert pid_gone(pid)


_DYING_CLIENT = textwrap.dedent(
    """
    import sys, can
    from drivers.transport import BusConfig, open_bus
    bus = open_bus(BusConfig("remote", sys.argv[1], token_file=sys.argv[2]))
    print("ready", flush=True)
    i = 0
    while True:  # flood until killed
        bus.send(can.Message(arbitration_id=0x400, data=bytes([i % 256]) * 64, is_fd=True, is_extended_id=False))
        i += 1
    """
)


def test_a_client_process_dying_does_not_break_the_others(hub: CanHub) -> None:
    a = open_bus(hub.bus_config())
    b = open_bus(hub.bus_config())
    env = dict(os.environ, PYTHONPATH=str(REPO))
    child = subprocess.Popen(
        [sys.executable, "-c", _DYING_CLIENT, hub.url, hub.token_file], stdout=subprocess.PIPE, text=True, cwd=REPO,
        env=env
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "ready"
        first = a.recv(5.0)
        assert first is not None and first.arbitration_id == 0x400
        child.send_signal(signal.SIGKILL)  # mid-frame, most likely
        child.wait(5.0)
        time.sleep(0.2)
        drain(a, 0.2)
        drain(b, 0.2)
        for i in range(50):
            sent = fd_frame(0x11, seed=i)
            a.send(sent)
            assert_same_frame(b.recv(2.0), sent)
            back = classic_frame(0x12, seed=i)
            b.send(back)
            assert_same_frame(a.recv(2.0), back)
        assert hub.alive()
        with open_bus(hub.bus_config()) as c:  # new clients still connect
            c.send(classic_frame(0x13))
            assert_same_frame(a.recv(2.0), classic_frame(0x13))
            assert_same_frame(b.recv(2.0), classic_frame(0x13))
    finally:
        if child.poll() is None:
            child.kill()
        child.wait()
        if child.stdout is not None:
            child.stdout.close()
        a.shutdown()
        b.shutdown()


def test_failed_start_quotes_the_server_log(monkeypatch: pytest.MonkeyPatch) -> None:
    h = CanHub(start_timeout=5.0)
    monkeypatch.setattr(h, "command", lambda port: [sys.executable, "-m", "can_remote", "--no-such-flag"])
    with pytest.raises(HubError, match=r"(?s)exited with code 2.*no-such-flag"):
        h.start(attempts=1)
    assert not h.alive()
    assert h.log_path is None


def test_remote_client_to_a_stopped_hub_is_a_transport_error() -> None:
    with CanHub() as h:
        url = h.url
    with pytest.raises(TransportError, match="remote"):
        open_bus(BusConfig("remote", url))


def test_pid_before_start_is_an_error() -> None:
    with pytest.raises(HubError, match="not started"):
        _ = CanHub().pid
    with contextlib.suppress(HubError):
        CanHub().stop()


def test_remote_client_has_nagle_off(pair: tuple[can.BusABC, can.BusABC]) -> None:
    # With Nagle on, a lockstep period stalls ~40 ms per burst of small frames (delayed ACKs).
    for bus in pair:
        assert bus.socket.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0  # type: ignore[attr-defined]


def test_fast_websocket_framing_is_the_stock_protocol() -> None:
    """FastWebSocket's frames read back with the stock reader and the other way round (masked client
    frames, unmasked server frames, the three length encodings), several frames per recv."""
    import socket as _socket

    from can_remote.websocket import WebSocket

    from drivers.fast_websocket import FastWebSocket, xor_mask

    assert xor_mask(xor_mask(b"abcdefg", b"\x01\x02\x03\x04"), b"\x01\x02\x03\x04") == b"abcdefg"
    payloads = [bytearray(b"x" * n) for n in (0, 1, 80, 125, 126, 300, 70000)]
    for fast_client in (True, False):
        s1, s2 = _socket.socketpair()
        try:
            client: WebSocket = (FastWebSocket if fast_client else WebSocket)(None, "p", sock=s1)
            server: WebSocket = (WebSocket if fast_client else FastWebSocket)(None, "p", sock=s2)
            client.mask = True                 # a client masks its frames, a server does not
            for p in payloads:
                client.send_frame(2, p)
            for p in payloads:
                assert server.wait(5.0)
                assert server.read_frame() == (2, p)
            for p in payloads:
                server.send_frame(2, p)
            for p in payloads:
                assert client.wait(5.0)
                assert client.read_frame() == (2, p)
        finally:
            s1.close()
            s2.close()


def test_a_batch_arrives_as_its_frames_in_order(pair: tuple[can.BusABC, can.BusABC]) -> None:
    """send_all: one write on the hub connection, the same frames at the other end (both hub servers)."""
    from drivers.transport import send_all

    a, b = pair
    sent = [fd_frame(0x110 + k, seed=k) for k in range(3)] + [classic_frame(0x120, seed=9)]
    send_all(a, sent)
    for msg in sent:
        assert_same_frame(b.recv(5.0), msg)


def test_fast_hub_judges_each_identifier_once_as_its_filters_say() -> None:
    import socket

    from drivers.fast_hub import Client

    with socket.socket() as sock:
        client = Client(sock, "test", filters=[(0x100, 0x7F0, False), (0x7FF, 0x7FF, None)])
        for _ in range(2):      # (the second round is answered from the verdicts)
            assert client.accepts(0x10F, False) and not client.accepts(0x10F, True)
            assert not client.accepts(0x110, False) and client.accepts(0x7FF, True)
        assert len(client.verdicts) == 4
        assert Client(sock, "all").accepts(0x123, False)


# ------------------------------------------------------------------------------ the hub's token


def _upgrade_status(port: int, path: str, headers: dict[str, str] | None = None) -> str:
    """The status line a raw WebSocket upgrade request (python-can-remote's subprotocol) gets."""
    import base64

    lines = [f"GET {path} HTTP/1.1", f"Host: 127.0.0.1:{port}", "Upgrade: websocket", "Connection: Upgrade",
             f"Sec-WebSocket-Key: {base64.b64encode(os.urandom(16)).decode()}", "Sec-WebSocket-Version: 13",
             "Sec-WebSocket-Protocol: can.binary+json.v1", *(f"{k}: {v}" for k, v in (headers or {}).items())]
    with socket.create_connection(("127.0.0.1", port), timeout=3.0) as s:
        s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        data = b""
        while b"\r\n" not in data:
            chunk = s.recv(4096)
            if not chunk:
                break
            data += chunk
    return data.split(b"\r\n", 1)[0].decode(errors="replace")


def test_a_client_without_the_token_is_refused_and_the_refusal_logged(hub: CanHub) -> None:
    from can_remote import RemoteBus

    before = len(hub.refusals())
    for url in (hub.url, hub.url + "not-the-token", hub.url + hub.client_url.rsplit("/", 1)[1] + "x"):
        with pytest.raises(AssertionError):        # the stock client's handshake check: no 101 Switching Protocols
            RemoteBus(url)
    token_path = "/" + hub.client_url.rsplit("/", 1)[1]
    # a web page may open a WebSocket to 127.0.0.1: even with the token, a request with an Origin is refused
    assert _upgrade_status(hub.port, token_path, {"Origin": "https://example.org"}).startswith("HTTP/1.1 403")
    assert _upgrade_status(hub.port, "/").startswith("HTTP/1.1 403")
    assert _upgrade_status(hub.port, token_path).startswith("HTTP/1.1 101")
    with pytest.raises(TransportError, match="refused the connection: no token"):
        open_bus(BusConfig("remote", hub.url))
    deadline = time.monotonic() + 5.0
    while len(hub.refusals()) < before + 6 and time.monotonic() < deadline:
        time.sleep(0.05)
    new = hub.refusals()[before:]
    reasons = [r.partition("): ")[2] for r in new]
    assert reasons.count("no token") == 3 and reasons.count("wrong token") == 2, new
    assert any(r.startswith("a web page's request (Origin: https://example.org") for r in reasons), new
    assert all(f"(uid {os.getuid()})" in r for r in new), new       # who tried: the uid on the other end
    # the bench's own clients (the token file) and a plain RemoteBus with the token still get in
    with open_bus(hub.bus_config()) as a, RemoteBus(hub.client_url) as b:
        msg = fd_frame(0x123, 7)
        a.send(msg)
        got = b.recv(5.0)
        while got is not None and got.arbitration_id != 0x123:
            got = b.recv(5.0)
        assert_same_frame(got, msg)


def test_the_token_stays_private() -> None:
    with CanHub() as h:
        token = h.client_url.rsplit("/", 1)[1]
        assert len(token) >= 40
        path = Path(h.token_file)
        assert path.read_text().strip() == token
        assert path.stat().st_mode & 0o777 == 0o600 and path.parent.stat().st_mode & 0o777 == 0o700
        assert token.encode() not in Path(f"/proc/{h.pid}/cmdline").read_bytes()   # (world-readable)
        assert token not in repr(h.bus_config()) and token not in h.url
        with open_bus(h.bus_config()) as bus:
            assert token not in str(getattr(bus, "channel", "")) and token not in str(bus)   # (its channel_info)
        leaky = path.parent / "leaky"
        leaky.write_text(token + "\n")
        leaky.chmod(0o644)
        with pytest.raises(TransportError, match="other users may read it"):
            open_bus(BusConfig("remote", h.url, token_file=str(leaky)))
    assert not path.exists() and not path.parent.exists()


def test_the_hub_refuses_to_start_with_a_readable_token_file(tmp_path: Path) -> None:
    token = tmp_path / "token"
    token.write_text("x" * 43 + "\n")
    token.chmod(0o644)
    for module in ("drivers.fast_hub", "drivers.can_remote_hub"):
        proc = subprocess.run([sys.executable, "-m", module, "--channel", "c", "-p", "0", "--token-file", str(token)],
                              capture_output=True, text=True, cwd=REPO, timeout=60,
                              env=dict(os.environ, PYTHONPATH=str(REPO)))
        assert proc.returncode != 0 and "other users may read it" in proc.stderr, (module, proc.stderr)


def test_a_killed_starter_s_token_directory_goes_with_the_next_hub(tmp_path: Path) -> None:
    """A SIGKILLed orchestrator cannot clean up: its hub dies with it (the parent-death signal) and its token
    directory, named by its PID, is removed by the next hub started on this machine."""
    script = tmp_path / "starter.py"
    script.write_text(textwrap.dedent("""
        import time
        from drivers.hub import CanHub
        hub = CanHub().start()
        print(hub.pid, hub.token_file, flush=True)
        time.sleep(600)
    """))
    starter = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                               cwd=Path(__file__).resolve().parents[2])
    try:
        assert starter.stdout is not None
        pid_text, token_file = starter.stdout.readline().split()
    finally:
        starter.kill()
        starter.wait(10)
    hub_pid, token_dir = int(pid_text), Path(token_file).parent
    assert token_dir.name.startswith(f"maglev-hub-{starter.pid}-")
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and _running(hub_pid):
        time.sleep(0.05)
    assert not _running(hub_pid), f"the hub (pid {hub_pid}) outlived its killed starter"
    alive = Path(tempfile.mkdtemp(prefix=f"maglev-hub-{os.getpid()}-"))     # (a live starter's: kept)
    other = Path(tempfile.mkdtemp(prefix="maglev-hub-notapid-"))             # (not named by a PID: kept)
    try:
        with CanHub() as hub:
            assert Path(hub.token_file).exists()
            assert not token_dir.exists(), f"{token_dir} left behind"
            assert alive.exists() and other.exists()
    finally:
        shutil.rmtree(alive, ignore_errors=True)
        shutil.rmtree(other, ignore_errors=True)


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False
