"""``--wait-go``: a bench process (controller, plant emulator, recorder) started before its configuration.

The orchestrator starts its processes at once, before the hub's URL and the telemetry port are known: each
does its imports (numpy, numba and its cached kernels, cantools, Zenoh, Rerun: most of a process's start-up)
and then blocks on stdin until the orchestrator has written ``DIR/config.json`` and says go (a line). End of
input instead (the orchestrator gave up or died) ends the process before it has done anything.
"""

from __future__ import annotations

import argparse
import sys


def add_wait_go(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--wait-go", action="store_true",
                    help="read the configuration only after a line on stdin (the orchestrator starts the process "
                         "early, so its imports overlap the bench's start-up; end of input: exit, nothing done)")


def wait_for_go(args: argparse.Namespace) -> bool:
    """With ``--wait-go``: block until the go; False at end of input (then exit without doing anything)."""
    return not args.wait_go or bool(sys.stdin.readline())
