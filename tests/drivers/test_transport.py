"""drivers.transport: the registry, the virtual bus, socketcan errors and udp_multicast in a namespace."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
import uuid
from pathlib import Path

import can
import pytest

from drivers.transport import TRANSPORTS, BusConfig, BusError, TransportError, drain, open_bus

REPO = Path(__file__).resolve().parents[2]


def fd_frame(arb_id: int = 0x123, n: int = 64, seed: int = 0) -> can.Message:
    return can.Message(
        arbitration_id=arb_id,
        data=bytes((seed + i) % 256 for i in range(n)),
        is_fd=True,
        bitrate_switch=True,
        is_extended_id=False,
    )


def assert_same_frame(got: can.Message | None, sent: can.Message) -> None:
    assert got is not None, "no frame received"
    assert got.arbitration_id == sent.arbitration_id
    assert got.is_extended_id == sent.is_extended_id
    assert got.is_fd == sent.is_fd
    assert got.bitrate_switch == sent.bitrate_switch
    assert got.dlc == sent.dlc
    assert bytes(got.data) == bytes(sent.data)


def _channel() -> str:
    return f"test-{uuid.uuid4().hex[:8]}"


# --------------------------------------------------------------------------------------------- virtual


def test_virtual_back_to_back_fd_frame_intact() -> None:
    ch = _channel()
    with open_bus(BusConfig("virtual", ch)) as a, open_bus(BusConfig("virtual", ch)) as b:
        for sent in (fd_frame(0x123), fd_frame(0x7FF, 12, seed=5)):
            a.send(sent)
            assert_same_frame(b.recv(1.0), sent)
        classic = can.Message(arbitration_id=0x10, data=b"\x01\x02", is_extended_id=False)
        b.send(classic)
        got = a.recv(1.0)
        assert_same_frame(got, classic)
        assert a.recv(0) is None  # nothing else, and no own frame echoed
        assert b.recv(0) is None


def test_virtual_receive_own_messages_and_drain() -> None:
    ch = _channel()
    with open_bus(BusConfig("virtual", ch, receive_own_messages=True)) as a:
        for i in range(5):
            a.send(fd_frame(0x100 + i))
        assert a.recv(1.0) is not None
        assert drain(a) == 4
        assert drain(a, timeout=0.01) == 0
        assert a.protocol is can.CanProtocol.CAN_FD


def test_virtual_classic_protocol_when_fd_off() -> None:
    with open_bus(BusConfig("virtual", _channel(), fd=False)) as a:
        assert a.protocol is can.CanProtocol.CAN_20


# -------------------------------------------------------------------------------------------- registry


def test_unknown_transport_lists_known_ones() -> None:
    with pytest.raises(TransportError) as info:
        open_bus(BusConfig("carrier-pigeon", "x"))
    msg = str(info.value)
    assert "carrier-pigeon" in msg
    for name in ("remote", "socketcan", "udp_multicast", "virtual"):
        assert name in msg
        assert name in TRANSPORTS
    assert isinstance(info.value, ValueError)
    assert isinstance(info.value, BusError)


def test_socketcan_missing_interface_says_how_to_create_it() -> None:
    missing = "vcanx" + uuid.uuid4().hex[:6]
    assert not Path("/sys/class/net", missing).exists()
    with pytest.raises(TransportError) as info:
        open_bus(BusConfig("socketcan", missing))
    msg = str(info.value)
    assert "'socketcan'" in msg and repr(missing) in msg
    assert "ip link add dev vcan0 type vcan && ip link set up vcan0" in msg


def test_socketcan_rejects_a_non_can_interface() -> None:
    with pytest.raises(TransportError, match="not a CAN interface"):
        open_bus(BusConfig("socketcan", "lo"))


def test_opener_failure_is_wrapped_with_interface_channel_and_cause() -> None:
    from drivers.hub import free_port

    url = f"ws://127.0.0.1:{free_port()}/"  # nothing listens there
    with pytest.raises(TransportError) as info:
        open_bus(BusConfig("remote", url))
    msg = str(info.value)
    assert "'remote'" in msg and url in msg and "ConnectionRefusedError" in msg
    assert isinstance(info.value.__cause__, ConnectionRefusedError)


def test_remote_needs_a_url() -> None:
    with pytest.raises(TransportError, match=re.escape("ws://127.0.0.1:PORT/")):
        open_bus(BusConfig("remote", ""))


def test_udp_multicast_refused_outside_a_test_namespace() -> None:
    # This test process runs in the machine's namespace (it has a real interface, not only lo).
    if _only_loopback_here():
        pytest.skip("this process already runs in a namespace with only loopback")
    with pytest.raises(TransportError, match="only for tests inside a network namespace"):
        open_bus(BusConfig("udp_multicast", "239.74.163.2"))


def _only_loopback_here() -> bool:
    lines = Path("/proc/self/net/dev").read_text().splitlines()[2:]
    return [ln.split(":", 1)[0].strip() for ln in lines] == ["lo"]


# ------------------------------------------------------------------------------ udp_multicast in netns

N_UDP = 200

_RESPONDER = textwrap.dedent(
    """
    import json, sys, can
    from drivers.transport import BusConfig, open_bus
    n = int(sys.argv[1])
    own = 0
    with open_bus(BusConfig("udp_multicast", sys.argv[2])) as bus:
        print("ready", bus.rcvbuf, flush=True)
        echoed = 0
        while echoed < n:
            msg = bus.recv(5.0)
            if msg is None:
                print(json.dumps({"echoed": echoed, "error": "timeout"}), flush=True)
                sys.exit(3)
            if msg.arbitration_id != 0x100:
                own += 1
                continue
            bus.send(can.Message(arbitration_id=0x101, data=msg.data, is_fd=msg.is_fd,
                                 bitrate_switch=msg.bitrate_switch, is_extended_id=False))
            echoed += 1
        print(json.dumps({"echoed": echoed, "own": own}), flush=True)
    """
)

_INITIATOR = textwrap.dedent(
    """
    import json, sys, can
    from drivers.transport import BusConfig, open_bus
    n = int(sys.argv[1])
    bad = own = 0
    with open_bus(BusConfig("udp_multicast", sys.argv[2])) as bus:
        for i in range(n):
            data = bytes((i + k) % 256 for k in range(64))
            bus.send(can.Message(arbitration_id=0x100, data=data, is_fd=True, bitrate_switch=True,
                                 is_extended_id=False))
            msg = bus.recv(5.0)
            while msg is not None and msg.arbitration_id == 0x100:
                own += 1
                msg = bus.recv(5.0)
            if msg is None:
                print(json.dumps({"got": i, "error": "timeout"}), flush=True)
                sys.exit(3)
            if not (msg.arbitration_id == 0x101 and bytes(msg.data) == data and msg.is_fd
                    and msg.bitrate_switch and len(msg.data) == 64):
                bad += 1
    print(json.dumps({"got": n, "bad": bad, "own": own}), flush=True)
    sys.exit(1 if bad or own else 0)
    """
)


def _ip(*args: str, timeout: float = 10.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=timeout, check=False)


def _in_netns(ns: str, code: str, *args: str) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen(
        ["ip", "netns", "exec", ns, sys.executable, "-c", code, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env=env,
    )


def _finish(proc: subprocess.Popen[str], timeout: float = 30.0) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return proc.returncode, out, err


def test_udp_multicast_two_processes_in_a_namespace(netns: str) -> None:
    channel = "239.74.163.2:43113"
    responder = _in_netns(netns, _RESPONDER, str(N_UDP), channel)
    initiator: subprocess.Popen[str] | None = None
    try:
        assert responder.stdout is not None
        ready = responder.stdout.readline()  # bounded: the responder exits after 5 s without frames
        assert ready.startswith("ready"), f"responder did not start: {ready!r} {_finish(responder)}"
        rcvbuf = int(ready.split()[1])
        assert rcvbuf >= 256 * 1024, f"receive buffer not enlarged: {rcvbuf}"
        initiator = _in_netns(netns, _INITIATOR, str(N_UDP), channel)
        code_i, out_i, err_i = _finish(initiator)
        code_r, out_r, err_r = _finish(responder)
    finally:
        for p in (responder, initiator):
            if p is not None and p.poll() is None:
                p.kill()
                p.communicate()
    assert code_i == 0, f"initiator: {out_i} {err_i}"
    assert code_r == 0, f"responder: {out_r} {err_r}"
    result_i = json.loads(out_i.strip().splitlines()[-1])
    result_r = json.loads(out_r.strip().splitlines()[-1])
    assert result_i == {"got": N_UDP, "bad": 0, "own": 0}
    assert result_r == {"echoed": N_UDP, "own": 0}  # neither side saw its own frames


def test_transport_bench_runs_on_virtual(capsys: pytest.CaptureFixture[str]) -> None:
    from bench import perf_transport as transport_bench

    assert transport_bench.main(["--quick", "--only", "virtual"]) == 0
    out = capsys.readouterr().out
    assert "frames/s one way" in out and "periods/s" in out and "FAILED" not in out


def test_transport_bench_runs_with_the_hub_hosted_by_the_responder(capsys: pytest.CaptureFixture[str]) -> None:
    from bench import perf_transport as transport_bench

    assert transport_bench.main(["--quick", "--only", "remote-hosted"]) == 0
    out = capsys.readouterr().out
    assert "the hub hosted by B" in out and "lockstep" in out and "FAILED" not in out, out


# --- any python-can interface, by configuration -------------------------------------------------------


def test_a_python_can_interface_opens_through_can_bus_with_the_bitrates_and_timing() -> None:
    """The generic path (``can.Bus`` with channel, bitrate, fd, data_bitrate, timing), exercised with
    python-can's own virtual interface (the hardware ones need their adapters)."""
    from drivers.transport import _open_python_can

    channel = f"generic-{uuid.uuid4().hex}"
    timing = ("f_clock=80000000,nom_brp=1,nom_tseg1=119,nom_tseg2=40,nom_sjw=40,data_brp=1,data_tseg1=11,"
              "data_tseg2=4,data_sjw=4")
    a = _open_python_can(BusConfig(interface="virtual", channel=channel, timing=timing))
    b = _open_python_can(BusConfig(interface="virtual", channel=channel, bitrate=500_000, fd=False))
    try:
        a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        got = b.recv(2.0)
        assert got is not None and got.arbitration_id == 0x123 and bytes(got.data) == b"\x01\x02"
    finally:
        a.shutdown()
        b.shutdown()


def test_a_python_can_interface_without_its_adapter_fails_naming_it() -> None:
    with pytest.raises(TransportError, match=r"cannot open CAN transport 'pcan' on channel 'PCAN_USBBUS1'"):
        open_bus(BusConfig(interface="pcan", channel="PCAN_USBBUS1"))


def test_an_unknown_interface_lists_the_bench_transports_and_python_cans() -> None:
    with pytest.raises(TransportError, match=r"unknown CAN transport 'pcann'.*python-can interface: .*pcan"):
        open_bus(BusConfig(interface="pcann"))


@pytest.mark.parametrize("text, message", [
    ("f_clock=8000000,brp=1,tseg1=5", "expected exactly f_clock, brp, tseg1, tseg2, sjw"),
    ("f_clock=8000000,brp=x,tseg1=5,tseg2=2,sjw=1", "'brp=x': expected name=integer"),
    ("f_clock=8000000,brp=1,tseg1=5,tseg2=2,sjw=9", "not a valid BitTiming"),
])
def test_a_bad_timing_names_what_is_wrong(text: str, message: str) -> None:
    from drivers.transport import parse_timing

    with pytest.raises(ValueError, match=re.escape(message)):
        parse_timing(text)


def test_the_configuration_takes_any_python_can_interface_and_checks_its_timing() -> None:
    from bench.config import ConfigError, load_config
    from bench.params import bus_config

    cfg = load_config(overrides=["bus.interface=kvaser", 'bus.channel="0"', "bus.bitrate=500000", "bus.fd=false",
                                 "bus.timing=f_clock=8000000,brp=1,tseg1=5,tseg2=2,sjw=1"])
    bc = bus_config(cfg)
    assert (bc.interface, bc.channel, bc.bitrate, bc.fd) == ("kvaser", "0", 500_000, False) and bc.timing
    with pytest.raises(ConfigError, match=r"bus.interface = 'kvasr'.*did you mean|bus.interface = 'kvasr'.*kvaser"):
        load_config(overrides=["bus.interface=kvasr"])
    with pytest.raises(ConfigError, match=r"bus.timing = 'f_clock=1': fields f_clock: expected exactly"):
        load_config(overrides=["bus.timing=f_clock=1"])
