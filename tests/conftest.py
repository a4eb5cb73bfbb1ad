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

from bench.numba_cache import use_user_cache

# The kernels' cache where the bench's own command puts it (bench/numba_cache.py), set before any test
# module imports numba: the kernels this process compiles and those its `maglev-bench` children load are
# one cache, compiled once per checkout.
use_user_cache()

LEAK_GRACE_S = 1.0
_POLL_S = 0.02
_PROC = Path("/proc")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "leaks_ok: skip the leak check (child processes, non-daemon threads)")
    # (pytest-xdist registers it; declared here too so that `-p no:xdist` runs without a warning)
    config.addinivalue_line("markers", "xdist_group(name): run on one xdist worker with the rest of its group")


#: The xdist group of the tests whose verdict depends on the wall clock (a real-time loop, a paced bench, a
#: stopped process's gap): one worker runs them one after another, so two of them never share the cores.
REALTIME = "realtime"


def _group(item: pytest.Item) -> str | None:
    mark = item.get_closest_marker("xdist_group")
    if mark is None:
        return None
    return str(mark.args[0] if mark.args else mark.kwargs.get("name", "default"))


@pytest.hookimpl(tryfirst=True)     # (before xdist's own hook, which reads the marks into the node ids)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under ``--dist loadgroup``: the tests of a module that share a module-scoped fixture of that module (a
    run, a cluster, a compiled codec) go to one worker, so the fixture is built once rather than once per
    worker. If one of them is in an explicit group (``realtime``), the module's sharers join that group."""
    sharers: dict[str, list[pytest.Item]] = {}
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        if info is None:
            continue
        module = item.nodeid.split("::", 1)[0]
        for defs in info.name2fixturedefs.values():
            if any(d.scope in ("module", "class", "package") and d.baseid.startswith(module) for d in defs):
                sharers.setdefault(module, []).append(item)
                break
    for module, group in sharers.items():
        explicit = {g for g in map(_group, group) if g is not None}
        assert len(explicit) <= 1, f"{module}: tests sharing a module fixture are in xdist groups {explicit}"
        name = explicit.pop() if explicit else module
        for item in group:
            if _group(item) is None:
                item.add_marker(pytest.mark.xdist_group(name))

    # The longest first (xdist hands the workers tests in this order: a long one last is the run's tail), then
    # the realtime chain; the rest as collected. (Stable: a module's sharers stay together.)
    def rank(item: pytest.Item) -> int:
        for i, prefix in enumerate(LONGEST_FIRST):
            if item.nodeid.startswith(prefix):
                return i
        return len(LONGEST_FIRST) + (0 if _group(item) == REALTIME else 1)

    items.sort(key=rank)


#: Tests measured at minutes each on CI's 2 cores (planning the full campaigns, the campaigns run end to end,
#: the figure layout's runs).
LONGEST_FIRST = ("tests/bench/test_campaign_spec.py::test_shipped_campaigns_are_valid", "tests/test_campaigns_small.py",
                 "tests/bench/test_campaign.py", "tests/bench/test_figure_layout.py")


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
