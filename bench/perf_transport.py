"""Benchmark of the CAN transports: ``python -m bench.perf_transport [--quick]``.

For each transport available here it measures, between two endpoints A and B (two threads for
``virtual``, two processes otherwise):

- one-way throughput of 64-byte CAN FD frames (A sends as fast as it can, B counts; frames/s at B from
  the first to the last frame; frames lost are reported);
- ping-pong round trip (A sends, B echoes, A waits): p50 / p99 / max;
- bare lockstep periods/s: per period SYNC from A, 3 sample frames (64 B FD) from B, 1 command frame
  (64 B FD) from A, i.e. 5 frames per period, as fast as possible.

Transports: ``virtual``; ``remote`` through a CanHub (endpoints in two processes, and two clients in one
process as a plant emulator with several nodes would be); ``udp_multicast`` inside a network namespace
this script creates (``ip netns add``) and deletes; ``socketcan`` on a vcan inside such a namespace. Each
that cannot run here is skipped with the reason. Every loop is bounded in count and time; the script
stops by itself.

Internally the same module runs as ``--role initiator`` (A, spawning B) and ``--role responder`` (B); A and
B coordinate over B's stdin/stdout, the frames go over the bus under test.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import queue
import shutil
import statistics
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import can

from drivers.hub import python_argv
from drivers.transport import BusConfig, drain, open_bus

REPO = Path(__file__).resolve().parents[1]

ID_TPUT = 0x0F0
ID_PING = 0x0A0
ID_PONG = 0x0A1
ID_SYNC = 0x080
ID_SAMPLE = (0x181, 0x182, 0x183)
ID_CMD = 0x201
PAYLOAD = 64
CTRL_TIMEOUT = 30.0  # one control-line exchange
FRAME_TIMEOUT = 2.0  # one awaited frame


@dataclass(frozen=True)
class Sizes:
    throughput: int = 20_000
    pingpong: int = 2_000
    lockstep: int = 3_000
    warmup: int = 100


QUICK = Sizes(throughput=3_000, pingpong=300, lockstep=500, warmup=20)


def fd(arb_id: int, payload: bytes) -> can.Message:
    return can.Message(arbitration_id=arb_id, data=payload, is_fd=True, bitrate_switch=True, is_extended_id=False)


def seq_payload(i: int) -> bytes:
    return i.to_bytes(4, "little") + bytes(PAYLOAD - 4)


def seq_of(msg: can.Message) -> int:
    return int.from_bytes(bytes(msg.data[:4]), "little")


# ---------------------------------------------------------------------------------- control channel


class Control(Protocol):
    def send_line(self, line: str) -> None: ...
    def recv_line(self, timeout: float = CTRL_TIMEOUT) -> str: ...


class QueueControl:
    """Control channel between two threads."""

    def __init__(self, tx: queue.Queue[str], rx: queue.Queue[str]) -> None:
        self.tx, self.rx = tx, rx

    def send_line(self, line: str) -> None:
        self.tx.put(line)

    def recv_line(self, timeout: float = CTRL_TIMEOUT) -> str:
        try:
            return self.rx.get(timeout=timeout)
        except queue.Empty:
            raise TimeoutError("control channel: no answer") from None


class PipeControl:
    """Control channel to a child process over its stdin/stdout (read by a thread, so waits are bounded)."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stdin is not None and proc.stdout is not None
        self.proc = proc
        self._lines: queue.Queue[str] = queue.Queue()
        self._reader = threading.Thread(target=self._read, args=(proc.stdout,), daemon=True)
        self._reader.start()

    def _read(self, stream: Any) -> None:
        for line in stream:
            self._lines.put(line.rstrip("\n"))
        self._lines.put("<eof>")

    def send_line(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def recv_line(self, timeout: float = CTRL_TIMEOUT) -> str:
        try:
            line = self._lines.get(timeout=timeout)
        except queue.Empty:
            raise TimeoutError("responder process: no answer") from None
        if line == "<eof>":
            raise RuntimeError(f"responder process ended (code {self.proc.poll()})")
        return line


class StdioControl:
    """The responder's side of PipeControl."""

    def send_line(self, line: str) -> None:
        sys.stdout.write(line + "\n")
        sys.stdout.flush()

    def recv_line(self, timeout: float = CTRL_TIMEOUT) -> str:
        line = sys.stdin.readline()
        if not line:
            return "quit"  # the initiator is gone
        return line.rstrip("\n")


# ---------------------------------------------------------------------------------------- endpoints


def responder(bus: can.BusABC, ctl: Control) -> None:
    """Endpoint B: answers the initiator's phases until told to quit."""
    ctl.send_line("ready")
    while True:
        cmd, *args = ctl.recv_line().split()
        if cmd == "quit":
            return
        n = int(args[0])
        drain(bus)
        if cmd == "tput":
            ctl.send_line("go")
            count, t_first, t_last = 0, 0.0, 0.0
            last_seq, reordered = -1, 0
            while count < n:
                msg = bus.recv(FRAME_TIMEOUT)
                if msg is None:
                    break
                if msg.arbitration_id != ID_TPUT:
                    continue
                t_last = time.perf_counter()
                if count == 0:
                    t_first = t_last
                s = seq_of(msg)
                reordered += s < last_seq
                last_seq = s
                count += 1
            ctl.send_line(json.dumps({"count": count, "dt": t_last - t_first, "reordered": reordered}))
        elif cmd == "echo":
            ctl.send_line("go")
            echoed = 0
            while echoed < n:
                msg = bus.recv(FRAME_TIMEOUT)
                if msg is None:
                    break
                if msg.arbitration_id == ID_PING:
                    bus.send(fd(ID_PONG, bytes(msg.data)))
                    echoed += 1
            ctl.send_line(json.dumps({"echoed": echoed}))
        elif cmd == "lockstep":
            ctl.send_line("go")
            done, late = 0, 0
            while done < n:
                msg = bus.recv(FRAME_TIMEOUT)
                if msg is None:
                    break
                if msg.arbitration_id != ID_SYNC:
                    continue
                k = seq_of(msg)
                for arb_id in ID_SAMPLE:
                    bus.send(fd(arb_id, seq_payload(k)))
                cmd_msg = bus.recv(FRAME_TIMEOUT)
                while cmd_msg is not None and cmd_msg.arbitration_id != ID_CMD:
                    cmd_msg = bus.recv(FRAME_TIMEOUT)
                if cmd_msg is None:
                    break
                late += seq_of(cmd_msg) != k
                done += 1
            ctl.send_line(json.dumps({"periods": done, "mismatched": late}))
        else:
            ctl.send_line(json.dumps({"error": f"unknown command {cmd!r}"}))


def _pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, round(q * (len(s) - 1)))]


def initiator(bus: can.BusABC, ctl: Control, sizes: Sizes) -> dict[str, Any]:
    """Endpoint A: runs the three phases against a responder; returns the results."""
    out: dict[str, Any] = {}
    line = ctl.recv_line()
    if line != "ready":
        raise RuntimeError(f"responder not ready: {line!r}")

    # 1. one-way throughput, A -> B
    n = sizes.throughput
    ctl.send_line(f"tput {n}")
    ctl.recv_line()
    time.sleep(0.05)
    t0 = time.perf_counter()
    for i in range(n):
        bus.send(fd(ID_TPUT, seq_payload(i)))
    t_send = time.perf_counter() - t0
    res = json.loads(ctl.recv_line())
    out["tput_sent"] = n
    out["tput_received"] = res["count"]
    out["tput_reordered"] = res["reordered"]
    out["tput_send_fps"] = n / t_send if t_send > 0 else float("nan")
    out["tput_fps"] = (res["count"] - 1) / res["dt"] if res["count"] > 1 and res["dt"] > 0 else float("nan")

    # 2. ping-pong round trip
    n = sizes.pingpong + sizes.warmup
    ctl.send_line(f"echo {n}")
    ctl.recv_line()
    rtts: list[float] = []
    lost = 0
    for i in range(n):
        t0 = time.perf_counter()
        bus.send(fd(ID_PING, seq_payload(i)))
        deadline = t0 + FRAME_TIMEOUT
        while True:
            msg = bus.recv(max(0.0, deadline - time.perf_counter()))
            if msg is None:
                lost += 1
                break
            if msg.arbitration_id == ID_PONG and seq_of(msg) == i:
                if i >= sizes.warmup:
                    rtts.append(time.perf_counter() - t0)
                break
    res = json.loads(ctl.recv_line())
    out["rtt_n"] = len(rtts)
    out["rtt_lost"] = lost
    out["rtt_p50_us"] = _pct(rtts, 0.50) * 1e6
    out["rtt_p99_us"] = _pct(rtts, 0.99) * 1e6
    out["rtt_max_us"] = max(rtts) * 1e6 if rtts else float("nan")
    out["rtt_mean_us"] = statistics.fmean(rtts) * 1e6 if rtts else float("nan")

    # 3. lockstep periods: SYNC (A) -> 3 samples (B) -> 1 command (A)
    n = sizes.lockstep
    ctl.send_line(f"lockstep {n}")
    ctl.recv_line()
    done = 0
    periods: list[float] = []
    cmd_payload = bytes(PAYLOAD - 4)
    t_start = time.perf_counter()
    for k in range(n):
        t0 = time.perf_counter()
        bus.send(can.Message(arbitration_id=ID_SYNC, data=k.to_bytes(4, "little"), is_extended_id=False))
        got = 0
        while got < len(ID_SAMPLE):
            msg = bus.recv(FRAME_TIMEOUT)
            if msg is None:
                break
            if msg.arbitration_id in ID_SAMPLE and seq_of(msg) == k:
                got += 1
        if got < len(ID_SAMPLE):
            break
        bus.send(fd(ID_CMD, k.to_bytes(4, "little") + cmd_payload))
        periods.append(time.perf_counter() - t0)
        done += 1
    elapsed = time.perf_counter() - t_start
    res = json.loads(ctl.recv_line())
    out["lockstep_periods"] = done
    out["lockstep_mismatched"] = res.get("mismatched")
    out["periods_per_s"] = done / elapsed if done else float("nan")
    out["period_p99_us"] = _pct(periods, 0.99) * 1e6
    ctl.send_line("quit")
    return out


# ------------------------------------------------------------------------------------ pair runners


def run_threads(cfg_a: BusConfig, cfg_b: BusConfig, sizes: Sizes) -> dict[str, Any]:
    """A and B in two threads of this process (``virtual``; or two hub clients in one process)."""
    a_to_b: queue.Queue[str] = queue.Queue()
    b_to_a: queue.Queue[str] = queue.Queue()
    bus_a, bus_b = open_bus(cfg_a), open_bus(cfg_b)
    errors: list[BaseException] = []

    def run_b() -> None:
        try:
            responder(bus_b, QueueControl(b_to_a, a_to_b))
        except BaseException as exc:
            errors.append(exc)
            b_to_a.put(json.dumps({"error": repr(exc)}))

    t = threading.Thread(target=run_b, name="bench-responder", daemon=True)
    t.start()
    try:
        return initiator(bus_a, QueueControl(a_to_b, b_to_a), sizes)
    finally:
        a_to_b.put("quit")
        t.join(CTRL_TIMEOUT)
        bus_a.shutdown()
        bus_b.shutdown()
        if errors:
            raise RuntimeError(f"responder thread failed: {errors[0]!r}")


def _child_cmd(role: str, cfg: BusConfig, extra: list[str]) -> list[str]:
    return [
        *python_argv("-m", "bench.perf_transport"),
        "--role",
        role,
        "--config",
        json.dumps(asdict(cfg)),
        *extra,
    ]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


@contextlib.contextmanager
def _child(cmd: list[str], stdin: bool = True, pass_fds: tuple[int, ...] = ()) -> Iterator[subprocess.Popen[str]]:
    """A child process that is always waited for, and killed (by its PID) if it outlives its use."""
    proc = subprocess.Popen(
        cmd,
        stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env=_env(),
        pass_fds=pass_fds,
    )
    try:
        yield proc
    finally:
        if proc.stdin is not None:
            with contextlib.suppress(OSError):
                proc.stdin.close()
        try:
            proc.wait(5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


def run_processes(cfg: BusConfig, sizes: Sizes) -> dict[str, Any]:
    """A in this process, B in a child process."""
    bus = open_bus(cfg)
    try:
        with _child(_child_cmd("responder", cfg, [])) as proc:
            return _initiate(bus, proc, sizes)
    finally:
        bus.shutdown()


def _initiate(bus: can.BusABC, proc: subprocess.Popen[str], sizes: Sizes) -> dict[str, Any]:
    """A's phases against the responder ``proc`` (its stderr's tail in the error when one fails)."""
    try:
        return initiator(bus, PipeControl(proc), sizes)
    except (RuntimeError, TimeoutError) as exc:
        raise RuntimeError(f"{exc}; responder stderr: {_tail(proc)}") from exc


def _tail(proc: subprocess.Popen[str]) -> str:
    if proc.poll() is None:
        return "(still running)"
    return (proc.stderr.read() if proc.stderr else "")[-1500:]


# ------------------------------------------------------------------------------------ namespaces


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=False)


@contextlib.contextmanager
def netns() -> Iterator[str]:
    """A fresh network namespace with lo up and an IPv4 multicast route on lo; raises Skip if not allowed."""
    if shutil.which("ip") is None:
        raise Skip("the 'ip' command (iproute2) is not installed")
    name = f"maglev-bench-{uuid.uuid4().hex[:8]}"
    made = _ip("netns", "add", name)
    if made.returncode != 0:
        raise Skip(f"'ip netns add' is not permitted here: {made.stderr.strip()}")
    try:
        for cmd in (("link", "set", "lo", "up"), ("route", "add", "224.0.0.0/4", "dev", "lo")):
            r = _ip("netns", "exec", name, "ip", *cmd)
            if r.returncode != 0:
                raise Skip(f"'ip netns exec {name} ip {' '.join(cmd)}' failed: {r.stderr.strip()}")
        yield name
    finally:
        _ip("netns", "del", name)


def run_in_netns(ns: str, cfg: BusConfig, sizes: Sizes) -> dict[str, Any]:
    """A (and its child B) inside namespace ``ns``: ``ip netns exec NS python -m bench.perf_transport``."""
    sizes_arg = json.dumps(asdict(sizes))
    cmd = ["ip", "netns", "exec", ns, *_child_cmd("initiator", cfg, ["--sizes", sizes_arg])]
    with _child(cmd, stdin=False) as proc:
        try:
            out, err = proc.communicate(timeout=300)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"initiator in {ns} failed (code {proc.returncode}): {err[-1500:]}")
    result: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    return result


class Skip(Exception):
    pass


# ---------------------------------------------------------------------------------------- the runs


def bench_virtual(sizes: Sizes) -> dict[str, Any]:
    ch = f"bench-{uuid.uuid4().hex[:8]}"
    return run_threads(BusConfig("virtual", ch), BusConfig("virtual", ch), sizes)


def bench_remote(sizes: Sizes, threads: bool = False, server: str = "fast") -> dict[str, Any]:
    from drivers.hub import CanHub

    with CanHub(server=server) as hub:
        if threads:
            return run_threads(hub.bus_config(), hub.bus_config(), sizes)
        return run_processes(hub.bus_config(), sizes)


def _hosted_bus(fd: int, token_file: str) -> can.BusABC:
    """B's end of ``remote-hosted``: the hub on the listening socket A handed over, served while B waits for
    a frame (as the plant emulator hosts it, drivers.hosted_hub); B answers its first line only once A's
    client is on the bus."""
    from bench.startup import open_hosted_hub

    bus = open_hosted_hub(fd, token_file, "python -m bench.perf_transport --role responder")
    deadline = time.monotonic() + CTRL_TIMEOUT
    while bus.connections < 1 and time.monotonic() < deadline:
        bus.serve(0.01)
    return bus


def bench_hosted(sizes: Sizes) -> dict[str, Any]:
    """A in this process, a client of the hub that B (a child process) hosts: the bench's default at sil."""
    from drivers.hosted_hub import HostedHub

    with HostedHub("responder") as hub:
        cmd = [*_child_cmd("responder", hub.bus_config(), []), *hub.node_args()]
        with _child(cmd, pass_fds=hub.pass_fds) as proc:
            hub.attach(proc, Path(os.devnull))  # type: ignore[arg-type]
            bus = open_bus(hub.bus_config())
            try:
                return _initiate(bus, proc, sizes)
            finally:
                bus.shutdown()


def bench_udp(sizes: Sizes) -> dict[str, Any]:
    with netns() as ns:
        return run_in_netns(ns, BusConfig("udp_multicast", "239.74.163.2:43113"), sizes)


def bench_socketcan(sizes: Sizes) -> dict[str, Any]:
    with netns() as ns:
        r = _ip("netns", "exec", ns, "ip", "link", "add", "dev", "vcan0", "type", "vcan")
        if r.returncode != 0:
            raise Skip(f"cannot create vcan0 in a namespace: {r.stderr.strip()} (no vcan kernel module here)")
        r = _ip("netns", "exec", ns, "ip", "link", "set", "up", "vcan0")
        if r.returncode != 0:
            raise Skip(f"cannot set vcan0 up: {r.stderr.strip()}")
        return run_in_netns(ns, BusConfig("socketcan", "vcan0"), sizes)


def _fmt(name: str, r: dict[str, Any]) -> str:
    loss = r["tput_sent"] - r["tput_received"]
    extra = f", {loss} lost" if loss else ""
    extra += f", {r['tput_reordered']} out of order" if r["tput_reordered"] else ""
    return (
        f"{name:<34} {r['tput_fps']:>9,.0f} frames/s one way{extra} (sender {r['tput_send_fps']:,.0f}/s)\n"
        f"{'':<34} round trip p50 {r['rtt_p50_us']:,.0f} us, p99 {r['rtt_p99_us']:,.0f} us, "
        f"max {r['rtt_max_us']:,.0f} us over {r['rtt_n']}"
        + (f", {r['rtt_lost']} lost" if r["rtt_lost"] else "")
        + f"\n{'':<34} lockstep {r['periods_per_s']:,.0f} periods/s (5 frames/period, "
        f"p99 period {r['period_p99_us']:,.0f} us, {r['lockstep_periods']} periods"
        + (f", {r['lockstep_mismatched']} mismatched" if r["lockstep_mismatched"] else "")
        + ")"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.perf_transport", description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer frames (a few seconds in all)")
    p.add_argument(
        "--only",
        nargs="*",
        help="runs to do: virtual remote remote-can-remote remote-1proc remote-hosted udp_multicast socketcan",
    )
    p.add_argument("--role", choices=["initiator", "responder"], help=argparse.SUPPRESS)
    p.add_argument("--config", help=argparse.SUPPRESS)
    p.add_argument("--hub-fd", type=int, help=argparse.SUPPRESS)          # responder: host the hub on it
    p.add_argument("--hub-token-file", help=argparse.SUPPRESS)
    p.add_argument("--sizes", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    sizes = QUICK if args.quick else Sizes()

    if args.role == "responder":
        cfg = BusConfig(**json.loads(args.config))
        bus = _hosted_bus(args.hub_fd, args.hub_token_file) if args.hub_fd is not None else open_bus(cfg)
        try:
            responder(bus, StdioControl())
        finally:
            bus.shutdown()
        return 0
    if args.role == "initiator":
        cfg = BusConfig(**json.loads(args.config))
        if args.sizes:
            sizes = Sizes(**json.loads(args.sizes))
        print(json.dumps(run_processes(cfg, sizes)))
        return 0

    runs: list[tuple[str, str, Callable[[], dict[str, Any]]]] = [
        ("virtual", "virtual (2 threads, 1 process)", lambda: bench_virtual(sizes)),
        ("remote", "remote via CanHub (2 processes)", lambda: bench_remote(sizes)),
        ("remote-can-remote", "remote, python-can-remote's server",
         lambda: bench_remote(sizes, server="can-remote")),
        ("remote-1proc", "remote, 2 hub clients in 1 process", lambda: bench_remote(sizes, threads=True)),
        ("remote-hosted", "remote, the hub hosted by B", lambda: bench_hosted(sizes)),
        ("udp_multicast", "udp_multicast in a netns", lambda: bench_udp(sizes)),
        ("socketcan", "socketcan vcan0 in a netns", lambda: bench_socketcan(sizes)),
    ]
    print(
        f"CAN transport benchmark: {PAYLOAD}-byte FD frames; python {sys.version.split()[0]}, "
        f"python-can {can.__version__}, {os.cpu_count()} CPUs"
    )
    print(f"sizes: {sizes.throughput} frames one way, {sizes.pingpong} round trips, {sizes.lockstep} periods\n")
    failed = 0
    for key, name, fn in runs:
        if args.only and key not in args.only:
            continue
        t0 = time.perf_counter()
        try:
            result = fn()
        except Skip as exc:
            print(f"{name:<34} skipped: {exc}\n")
            continue
        except Exception as exc:
            failed += 1
            print(f"{name:<34} FAILED: {type(exc).__name__}: {exc}\n")
            continue
        print(_fmt(name, result) + f"\n{'':<34} ({time.perf_counter() - t0:.1f} s)\n")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
