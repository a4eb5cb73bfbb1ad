"""Suite-wide leak check: a test must not leave a child process, a non-daemon thread or a listening socket.

Before each test the fixture records this process's direct children (from /proc/self/task/*/children, or
the ppid field of /proc/*/stat where the kernel lacks that file) and the live threads. After the test (and
after its own fixtures are torn down) any new child still running, or new non-daemon thread still alive,
gets up to ``LEAK_GRACE_S`` to end; one that does not makes the test error at teardown, naming it.
Zombies (exited, not yet reaped) count as ended. Listening TCP sockets this process owns (a Zenoh
session not closed, a server left open) are compared the same way. Nothing is killed. The check costs a
few /proc reads per test and sleeps only when something new is still running.

A test that hands a process or thread on deliberately (to a later test) is marked ``@pytest.mark.leaks_ok``.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

LEAK_GRACE_S = 1.0
_POLL_S = 0.02
_PROC = Path("/proc")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "leaks_ok: skip the leak check (child processes, non-daemon threads)")


def _stat_fields(pid: int) -> tuple[str, int] | None:
    """(state, ppid) of ``pid`` from /proc/PID/stat, or None if it is gone."""
    try:
        raw = (_PROC / str(pid) / "stat").read_bytes()
    except OSError:
        return None
    rest = raw[raw.rfind(b")") + 2 :].split()  # the command name may contain spaces and parentheses
    return rest[0].decode(), int(rest[1])


def _children(pid: int) -> set[int] | None:
    """Direct children of ``pid``; None where /proc is not there (not Linux)."""
    task_dir = _PROC / str(pid) / "task"
    try:
        tids = os.listdir(task_dir)
    except OSError:
        return None
    kids: set[int] = set()
    have_children_file = False
    for tid in tids:
        try:
            kids.update(int(x) for x in (task_dir / tid / "children").read_text().split())
            have_children_file = True
        except OSError:
            continue
    if have_children_file:
        return kids
    for entry in os.listdir(_PROC):  # kernel without CONFIG_PROC_CHILDREN: scan every ppid
        if entry.isdigit():
            fields = _stat_fields(int(entry))
            if fields is not None and fields[1] == pid:
                kids.add(int(entry))
    return kids


def _running(pid: int, parent: int) -> bool:
    fields = _stat_fields(pid)
    return fields is not None and fields[0] not in ("Z", "X") and fields[1] == parent


def _cmdline(pid: int) -> str:
    try:
        raw = (_PROC / str(pid) / "cmdline").read_bytes()
    except OSError:
        return "?"
    return raw.replace(b"\0", b" ").decode(errors="replace").strip()[:200] or "?"


def _listening() -> set[str]:
    """``host:port`` of every TCP socket in LISTEN state that this process owns (/proc/self/fd -> inode,
    matched against /proc/self/net/tcp{,6})."""
    inodes = set()
    try:
        for fd in os.listdir("/proc/self/fd"):
            with contextlib.suppress(OSError):
                target = os.readlink(f"/proc/self/fd/{fd}")
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
    except OSError:
        return set()
    out = set()
    for table in ("tcp", "tcp6"):
        try:
            lines = Path(f"/proc/self/net/{table}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if len(f) > 9 and f[3] == "0A" and f[9] in inodes:   # 0A = LISTEN
                out.add(f"{table}:{f[1]}")
    return out


def _describe(pids: set[int], threads: list[threading.Thread], sockets: set[str] = frozenset()) -> str:
    parts = [f"child process {pid}: {_cmdline(pid)}" for pid in sorted(pids)]
    parts += [f"non-daemon thread {t.name!r} (ident {t.ident})" for t in threads]
    parts += [f"listening socket {s} (hex address:port)" for s in sorted(sockets)]
    return "; ".join(parts)


@pytest.fixture(autouse=True)
def _no_leaked_processes_or_threads(request: pytest.FixtureRequest) -> Iterator[None]:
    if request.node.get_closest_marker("leaks_ok") is not None:
        yield
        return
    me = os.getpid()
    kids_before = _children(me)
    threads_before = set(threading.enumerate())
    sockets_before = _listening()
    yield
    if kids_before is None:
        kids_before = set()

    def leaks() -> tuple[set[int], list[threading.Thread], set[str]]:
        kids = _children(me) or set()
        new_kids = {pid for pid in kids - kids_before if _running(pid, me)}
        new_threads = [t for t in threading.enumerate() if t not in threads_before and not t.daemon and t.is_alive()]
        return new_kids, new_threads, _listening() - sockets_before

    kids, threads, sockets = leaks()
    deadline = time.monotonic() + LEAK_GRACE_S
    while (kids or threads or sockets) and time.monotonic() < deadline:
        time.sleep(_POLL_S)
        kids, threads, sockets = leaks()
    if kids or threads or sockets:
        pytest.fail(f"test left running after {LEAK_GRACE_S:.0f} s: {_describe(kids, threads, sockets)}",
                    pytrace=False)


def _ip(*args: str, timeout: float = 10.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=timeout, check=False)


@pytest.fixture
def netns() -> Iterator[str]:
    """A fresh network namespace with lo up and a multicast route; deleted afterwards."""
    if shutil.which("ip") is None:
        pytest.skip("the 'ip' command (iproute2) is not installed")
    name = f"mbtest-{uuid.uuid4().hex[:8]}"
    made = _ip("netns", "add", name)
    if made.returncode != 0:
        pytest.skip(f"'ip netns add {name}' is not permitted here: {made.stderr.strip() or made.returncode}")
    try:
        for cmd in (("link", "set", "lo", "up"), ("route", "add", "224.0.0.0/4", "dev", "lo")):
            r = _ip("netns", "exec", name, "ip", *cmd)
            assert r.returncode == 0, f"ip netns exec {name} ip {' '.join(cmd)}: {r.stderr}"
        yield name
    finally:
        r = _ip("netns", "del", name)
        assert r.returncode == 0, f"ip netns del {name}: {r.stderr}"
