"""drivers.hosted_hub: the CAN hub hosted in a node's process (HostedHubBus) and its starter's side (HostedHub).

The host's bus serves the hub only while its owner waits for a frame, so each test runs the host in a
thread of its own that does all the host's bus calls (as the plant emulator's loop does), and the clients
(python-can-remote's, what every other bench process opens) in the test's thread.
"""

from __future__ import annotations

import contextlib
import http.client
import os
import queue
import random
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest

from drivers.hosted_hub import HostedHub, HostedHubBus, decode_message, encode_message
from drivers.hub import HubError
from drivers.transport import BusConfig, TransportError, open_bus


def frame(arb_id: int, seed: int = 0, n: int = 64, fd: bool = True, **kw: object) -> can.Message:
    return can.Message(arbitration_id=arb_id, data=bytes((seed + i) % 256 for i in range(n)), is_fd=fd,
                       bitrate_switch=fd, is_extended_id=bool(kw.get("is_extended_id", False)),
                       error_state_indicator=bool(kw.get("error_state_indicator", False)))


def same_frame(a: can.Message | None, b: can.Message) -> bool:
    return (a is not None and a.arbitration_id == b.arbitration_id and bytes(a.data) == bytes(b.data)
            and a.is_fd == b.is_fd and a.bitrate_switch == b.bitrate_switch and a.dlc == b.dlc
            and a.is_extended_id == b.is_extended_id and a.error_state_indicator == b.error_state_indicator)


class Host:
    """A HostedHubBus driven by a thread of its own: ``call(fn)`` runs ``fn(bus)`` there (between its
    waits for frames); every frame it receives goes to :attr:`received`."""

    def __init__(self, hub: HostedHub) -> None:
        sock_fd = hub.pass_fds[0]
        import socket

        self.bus = HostedHubBus(socket.socket(fileno=os.dup(sock_fd)), Path(hub.token_file).read_text().strip())
        self.received: queue.Queue[can.Message] = queue.Queue()
        self._calls: queue.Queue[tuple[Callable[[HostedHubBus], object], queue.Queue[object]]] = queue.Queue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            with contextlib.suppress(queue.Empty):
                while True:
                    fn, reply = self._calls.get_nowait()
                    try:
                        reply.put(fn(self.bus))
                    except BaseException as exc:  # (to the test's thread)
                        reply.put(exc)
            msg = self.bus.recv(0.005)
            if msg is not None:
                self.received.put(msg)

    def call(self, fn: Callable[[HostedHubBus], object]) -> object:
        reply: queue.Queue[object] = queue.Queue()
        self._calls.put((fn, reply))
        out = reply.get(timeout=10)
        if isinstance(out, BaseException):
            raise out
        return out

    def get(self, timeout: float = 5.0) -> can.Message:
        return self.received.get(timeout=timeout)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.bus.shutdown()


@pytest.fixture
def hub() -> Iterator[HostedHub]:
    with HostedHub("test-host") as h:
        yield h


@pytest.fixture
def host(hub: HostedHub) -> Iterator[Host]:
    h = Host(hub)
    try:
        yield h
    finally:
        h.close()


def client(hub: HostedHub, **kw: object) -> can.BusABC:
    return open_bus(BusConfig("remote", hub.url, token_file=hub.token_file, **kw))  # type: ignore[arg-type]


def connected(host: Host, n: int, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while host.call(lambda b: b.connections) != n:
        assert time.monotonic() < deadline, "the clients never got onto the hosted bus"
        time.sleep(0.01)


def test_binary_messages_round_trip_every_flag() -> None:
    rng = random.Random(7)
    for _ in range(200):
        fd = rng.random() < 0.7
        n = rng.choice([0, 1, 8, 12, 32, 64]) if fd else rng.randint(0, 8)
        msg = can.Message(arbitration_id=rng.randrange(1 << 29), is_extended_id=True, is_fd=fd,
                          bitrate_switch=fd and rng.random() < 0.5, error_state_indicator=fd and rng.random() < 0.5,
                          data=bytes(rng.randrange(256) for _ in range(n)))
        back = decode_message(encode_message(msg, 12.5), "ch")
        assert same_frame(back, msg) and back.timestamp == 12.5 and back.channel == "ch"


def test_frames_go_both_ways_between_the_host_and_clients(hub: HostedHub, host: Host) -> None:
    a, b = client(hub), client(hub)
    try:
        connected(host, 2)
        sent = [frame(0x100 + k, seed=k) for k in range(20)]
        for m in sent:
            a.send(m)
        got_host = [host.get() for _ in sent]
        got_b = [b.recv(5.0) for _ in sent]
        assert all(same_frame(g, m) for g, m in zip(got_host, sent, strict=True))   # in order, to the host
        assert all(same_frame(g, m) for g, m in zip(got_b, sent, strict=True))      # and to the other client
        assert a.recv(0.2) is None                                                 # not back to the sender
        own = frame(0x222, seed=3)
        host.call(lambda bus: bus.send(own))
        assert same_frame(a.recv(5.0), own) and same_frame(b.recv(5.0), own)
        with pytest.raises(queue.Empty):                                           # not back to the host
            host.get(0.2)
        batch = [frame(0x300 + k, seed=k, fd=False, n=8) for k in range(5)]
        host.call(lambda bus: bus.send_batch(batch))
        assert all(same_frame(a.recv(5.0), m) for m in batch)
    finally:
        a.shutdown()
        b.shutdown()


def test_a_client_s_filters_hold_for_the_host_s_frames(hub: HostedHub, host: Host) -> None:
    filtered = open_bus(BusConfig("remote", hub.url, token_file=hub.token_file, accept_ids=(0x101,)))
    try:
        connected(host, 1)
        host.call(lambda bus: bus.send_batch([frame(0x100), frame(0x101, seed=1), frame(0x102)]))
        got = filtered.recv(5.0)
        assert got is not None and got.arbitration_id == 0x101
        assert filtered.recv(0.2) is None
    finally:
        filtered.shutdown()


def test_nodes_are_written_before_monitors_whatever_the_order_they_joined(hub: HostedHub, host: Host) -> None:
    """A connection that filters (a node waiting for its frames) is written before one that takes every frame
    (the bench's log), so the log never delays a loop's frame: the order of the sends per batch."""
    monitor = client(hub)                              # joins first, takes every frame
    node = client(hub, accept_ids=(0x101,))
    try:
        connected(host, 2)

        def sends_in_order(bus: HostedHubBus) -> list[bool]:
            hub_ = bus._hub
            order: list[bool] = []
            flush = hub_._flush

            def noted(c: object) -> None:
                order.append(c.filters is not None)    # type: ignore[attr-defined]
                flush(c)                               # type: ignore[arg-type]
            hub_._flush = noted                        # type: ignore[method-assign]
            try:
                for k in range(5):
                    bus.send_batch([frame(0x100, seed=k), frame(0x101, seed=k)])
            finally:
                hub_._flush = flush                    # type: ignore[method-assign]
            return order
        order = host.call(sends_in_order)
        assert order == [True, False] * 5, order
        assert all(node.recv(5.0) is not None for _ in range(5))
        assert all(monitor.recv(5.0) is not None for _ in range(10))
    finally:
        monitor.shutdown()
        node.shutdown()


def test_a_client_without_the_token_is_refused_and_logged(hub: HostedHub, host: Host, tmp_path: Path,
                                                          capfd: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(TransportError):
        open_bus(BusConfig("remote", hub.url + "not-the-token"))
    conn = http.client.HTTPConnection("127.0.0.1", hub.port, timeout=5)
    conn.request("GET", "/", headers={"Origin": "http://evil.example"})
    assert conn.getresponse().status == 403
    conn.close()
    time.sleep(0.1)
    err = capfd.readouterr().err
    assert "refused connection from 127.0.0.1" in err and "wrong token" in err and "web page" in err
    ok = client(hub)                      # the hub goes on serving the others
    try:
        connected(host, 1)
        ok.send(frame(0x123))
        assert host.get().arbitration_id == 0x123
    finally:
        ok.shutdown()


def test_the_host_s_end_closes_every_client_connection(hub: HostedHub) -> None:
    host = Host(hub)
    c = client(hub)
    try:
        connected(host, 1)
        host.close()
        with pytest.raises(can.CanOperationError):
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline:
                c.recv(0.1)
    finally:
        c.shutdown()


def test_the_starter_s_side(tmp_path: Path) -> None:
    """The socket listens (and takes connections) before the host runs; node_args and pass_fds hand it over;
    attach closes this side's copy; a host that exits before it serves is a HubError naming its log;
    close removes the token directory."""
    hub = HostedHub("plant-emulator")
    token_dir = Path(hub.token_file).parent
    assert oct(token_dir.stat().st_mode & 0o777) == "0o700"
    assert oct(Path(hub.token_file).stat().st_mode & 0o777) == "0o600"
    assert hub.url == f"ws://127.0.0.1:{hub.port}/" and hub.node_args()[0] == "--hub-fd"
    assert hub.death_detail == "the CAN hub died with the plant-emulator process that hosts it"
    log = tmp_path / "host.log"
    log.write_text("boom: the host's last words\n")
    proc = subprocess.Popen([sys.executable, "-c", "import sys; sys.exit(3)"], pass_fds=hub.pass_fds)
    hub.attach(proc, log)         # type: ignore[arg-type]
    assert hub.pass_fds == ()
    proc.wait()
    assert not hub.alive()
    with pytest.raises(HubError, match=r"exited before it answered.*the host's last words"):
        hub.wait_up(5.0)
    hub.close()
    assert not token_dir.exists()
    hub.close()                   # (idempotent)


def test_a_host_that_never_serves_times_out(tmp_path: Path) -> None:
    with HostedHub("slow-host") as hub:
        proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"], pass_fds=hub.pass_fds)
        try:
            hub.attach(proc, tmp_path / "none.log")   # type: ignore[arg-type]
            t0 = time.monotonic()
            with pytest.raises(HubError, match=r"did not answer on 127\.0\.0\.1:.* within 1 s"):
                hub.wait_up(1.0)
            assert time.monotonic() - t0 < 5
        finally:
            proc.kill()
            proc.wait()
