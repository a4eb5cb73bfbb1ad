"""``--wait-go``: a bench process (controller, plant emulator, recorder) started before its configuration.

The orchestrator starts its processes at once, before the hub's URL and the telemetry port are known: each
does its imports (numpy, numba and its cached kernels, cantools, Zenoh, Rerun: most of a process's start-up)
and then blocks on stdin until the orchestrator has written ``DIR/config.json`` and says go (a line). End of
input instead (the orchestrator gave up or died) ends the process before it has done anything.
"""

from __future__ import annotations

import argparse
import socket
import sys
import threading
from collections.abc import Callable

from drivers.hosted_hub import HostedHubBus
from drivers.hub_token import TokenFileError, read_token_file


def add_wait_go(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--wait-go", action="store_true",
                    help="read the configuration only after a line on stdin (the orchestrator starts the process "
                         "early, so its imports overlap the bench's start-up; end of input: exit, nothing done)")


def wait_for_go(args: argparse.Namespace, serve: Callable[[float], None] | None = None) -> bool:
    """With ``--wait-go``: block until the go; False at end of input (then exit without doing anything).
    ``serve(timeout_s)``: what the process must go on doing meanwhile (a hosted CAN hub's loop, whose clients
    connect before the go), called until the line comes."""
    if not args.wait_go:
        return True
    if serve is None:
        return bool(sys.stdin.readline())
    line: list[str] = []
    came = threading.Event()

    def read() -> None:
        try:
            line.append(sys.stdin.readline())
        finally:
            came.set()

    threading.Thread(target=read, name="wait-go", daemon=True).start()
    while not came.is_set():
        serve(0.02)
    return bool(line and line[0])


def open_hosted_hub(fd: int, token_file: str, prog: str) -> HostedHubBus:
    """The CAN hub this process hosts (``--hub-fd``: the listening socket its starter made and handed over;
    ``drivers.hosted_hub``), serving from now on whenever the process waits for a frame (pass its ``serve``
    to :func:`wait_for_go`). SystemExit naming the file when the token cannot be read."""
    try:
        token = read_token_file(token_file)
    except TokenFileError as exc:
        raise SystemExit(f"{prog}: --hub-token-file {token_file}: {exc}") from None
    return HostedHubBus(socket.socket(fileno=fd), token)


def add_hosted_hub(ap: argparse.ArgumentParser) -> None:
    """``--hub-fd FD --hub-token-file FILE``: the process hosts its run's CAN hub (``drivers.hosted_hub``)."""
    ap.add_argument("--hub-fd", type=int, help="host the run's CAN hub on this inherited listening socket "
                                              "(drivers.hosted_hub; bus.hub_server = hosted)")
    ap.add_argument("--hub-token-file", help="with --hub-fd: the file holding the hub's client token")


def hosted_hub_of(ap: argparse.ArgumentParser, args: argparse.Namespace, prog: str) -> HostedHubBus | None:
    """The hub :func:`add_hosted_hub`'s arguments ask this process to host (None without them), serving from
    now on; the two arguments go together (an argparse error otherwise)."""
    if (args.hub_fd is None) != (args.hub_token_file is None):
        ap.error("--hub-fd and --hub-token-file go together")
    return open_hosted_hub(args.hub_fd, args.hub_token_file, prog) if args.hub_fd is not None else None


def go_or_quit(args: argparse.Namespace, hosted: HostedHubBus | None) -> bool:
    """:func:`wait_for_go`, serving the hosted hub meanwhile; False (the hub closed): exit, nothing done."""
    if wait_for_go(args, hosted.serve if hosted is not None else None):
        return True
    if hosted is not None:
        hosted.shutdown()
    return False

