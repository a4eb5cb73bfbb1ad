"""The embedded CAN hub: python-can-remote's server in a separate process, bound to 127.0.0.1.

    with CanHub() as hub:                       # starts the server, waits until it answers
        a = open_bus(hub.bus_config())          # BusConfig("remote", channel=hub.url, token_file=hub.token_file)
        ...
                                                # exit: SIGTERM, SIGKILL after a timeout, reaped

Every hub has a token of its own (32 random bytes, URL-safe): a client that does not present it is refused
and the refusal logged, so another local user or a web page cannot put frames on the bench's bus (one
forged FAULT_CMD drops a levitated tray). The token is in ``token_file``, in a directory of its own that
only this user can enter (0700; the file 0600), removed when the hub stops; never on a command line
(``/proc/PID/cmdline`` is world-readable), in the configuration or the record. A client's URL is
``ws://127.0.0.1:PORT/<token>`` (``client_url``; ``drivers.transport`` builds it from ``BusConfig.token_file``).

The server (``server="fast"``, the default) is ``python -m drivers.fast_hub``: python-can-remote's protocol
served by one thread and a ``selectors`` loop (see that module: half the per-hop latency of the stock
server's two threads per client). ``server="can-remote"`` runs ``python -m drivers.can_remote_hub
--interface virtual --channel <unique> -H 127.0.0.1 -p <port>``, python-can-remote's own server (with
faster WebSocket framing): one virtual bus inside the server process, every client connection a node on
it. The clients are python-can-remote's ``RemoteBus`` either way. Facts about
python-can-remote 0.3.0 that this relies on:

- It carries CAN FD frames (64 bytes, is_fd, bitrate_switch, error_state_indicator) without ``--fd``: the
  binary websocket protocol has the flags, and the virtual bus does not check. ``--fd`` only forces ``fd``
  into the server-side bus config, which matters for a socketcan backend, not for this one.
- Its log verbosity cannot be lowered from the command line: ``-v`` counts up from 3 ("info" for the
  ``can`` logger) and its own loggers log at DEBUG through the root logger regardless. It only logs per
  connection, not per frame, so its stdout and stderr go to a log file (``log_path``); ``log_tail()``
  reads its end, and a failed start quotes it.
- Frames from one client arrive at the others in order (one TCP connection per client, one virtual bus).
  Timestamps are the server's receive time, not the sender's.
"""

from __future__ import annotations

import contextlib
import ctypes
import http.client
import os
import queue
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from types import TracebackType
from typing import Any

from drivers.transport import BusConfig, BusError

__all__ = ["CanHub", "ChildSpawner", "HubEndpoint", "HubError", "free_port"]

HOST = "127.0.0.1"
#: The hub's server programs (``bus.hub_server``): both speak python-can-remote's protocol to its clients.
HUB_SERVERS = {"fast": "drivers.fast_hub", "can-remote": "drivers.can_remote_hub"}


def python_argv(*args: str) -> list[str]:
    """``[sys.executable, "-P", *args]``: a child Python with the safe import path (``-P``: neither its working
    directory nor a script's folder goes first on ``sys.path``), so a ``controller/`` or ``bench/`` folder where
    the user runs the bench cannot shadow the installed package. Every child Python the bench starts uses it."""
    return [sys.executable, "-P", *args]


class HubError(BusError, RuntimeError):
    """The hub could not be started (the message quotes the end of the server's log)."""


def free_port(host: str = HOST) -> int:
    """A TCP port that was free on ``host`` a moment ago (bind to port 0, read it, close)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def die_with_parent_preexec(parent_pid: int) -> Any:
    """A preexec_fn that makes the child get SIGTERM when the thread that started it ends (Linux
    PR_SET_PDEATHSIG), so a crashed test or bench does not leave a hub behind, and puts it in a process
    group of its own, so a Ctrl-C at the terminal reaches only the orchestrator (which lands the tray and
    then stops its processes in order) and not the controller directly (which would drop the tray).
    The death signal follows the *thread* that forked, not the process: start children through a
    :class:`ChildSpawner`, whose thread lives as long as the process."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        prctl = libc.prctl
    except (OSError, AttributeError):
        return os.setpgrp
    pr_set_pdeathsig = 1
    sigterm = int(signal.SIGTERM)

    def preexec() -> None:
        os.setpgrp()
        prctl(pr_set_pdeathsig, sigterm, 0, 0, 0)
        if os.getppid() != parent_pid:  # the parent died before prctl took effect
            os._exit(1)

    return preexec


class ChildSpawner:
    """Starts child processes from one thread of its own, so that each child's parent-death signal
    (PR_SET_PDEATHSIG, :func:`die_with_parent_preexec`) fires when this *process* dies, whichever thread
    asked for the child: the kernel sends it when the forking thread ends, and this thread ends only with
    the process (it is a daemon blocked on its queue) or at :meth:`close`, after its children are reaped.

    A child forked from a short-lived thread would get its signal when that thread ends (OpenHTF starts
    plugs, and so the bench's processes, in its executor thread); a child forked without the signal
    outlives a SIGKILLed parent, reparented to init (the hub did, still listening)."""

    def __init__(self, name: str = "child-spawner") -> None:
        self._requests: queue.Queue[tuple[list[str], dict[str, Any], queue.Queue[Any]] | None] = queue.Queue()
        self._thread = threading.Thread(target=self._serve, name=name, daemon=True)
        self._thread.start()

    def popen(self, argv: list[str], **kwargs: Any) -> subprocess.Popen[bytes]:
        """``subprocess.Popen(argv, **kwargs)`` forked from the spawner's thread, with the parent-death
        signal and a process group of its own (any ``preexec_fn`` given is replaced)."""
        if not self._thread.is_alive():
            raise HubError("the child spawner is closed")
        reply: queue.Queue[Any] = queue.Queue()
        self._requests.put((argv, kwargs, reply))
        result = reply.get()
        if isinstance(result, BaseException):
            raise result
        proc: subprocess.Popen[bytes] = result
        return proc

    def _serve(self) -> None:
        while True:
            item = self._requests.get()
            if item is None:
                return
            argv, kwargs, reply = item
            try:
                reply.put(subprocess.Popen(argv, **{**kwargs, "preexec_fn": die_with_parent_preexec(os.getpid())}))
            except BaseException as exc:  # to the caller's thread, never lost
                reply.put(exc)

    def close(self) -> None:
        """End the thread (its children, if any are left, then get their parent-death signal)."""
        if self._thread.is_alive():
            self._requests.put(None)
            self._thread.join(5.0)


TOKEN_DIR_PREFIX = "maglev-hub-"
"""A hub's private token directory: ``<tmp>/maglev-hub-<PID of the process that started it>-<random>``."""


def remove_stale_token_dirs(tmp: str | None = None) -> list[Path]:
    """Remove the token directories (this user's, :data:`TOKEN_DIR_PREFIX`) whose starting process is gone:
    a SIGKILLed orchestrator cannot remove its own, and its hub dies with it, so the next hub started on this
    machine does. Returns what was removed. A directory whose process is alive, or not this user's, or not
    named as this module names them, is left alone."""
    base = Path(tmp if tmp is not None else tempfile.gettempdir())
    removed: list[Path] = []
    try:
        entries = list(base.glob(f"{TOKEN_DIR_PREFIX}*-*"))
    except OSError:
        return removed
    me = os.getuid()
    for path in entries:
        pid_text = path.name[len(TOKEN_DIR_PREFIX):].split("-", 1)[0]
        if not pid_text.isdigit():
            continue
        try:
            if path.stat().st_uid != me or not path.is_dir():
                continue
            os.kill(int(pid_text), 0)
        except ProcessLookupError:
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
        except OSError:      # (alive but not ours to signal, or gone meanwhile: leave it)
            continue
    return removed


def write_token_dir(token: str) -> Path:
    """A private token directory (mode 0700, :data:`TOKEN_DIR_PREFIX` and this process's PID, so that a later
    start can tell it stale once this process is gone) holding ``token`` in ``token`` (mode 0600). Stale
    directories of dead processes are removed first."""
    remove_stale_token_dirs()
    token_dir = Path(tempfile.mkdtemp(prefix=f"{TOKEN_DIR_PREFIX}{os.getpid()}-"))
    fd = os.open(token_dir / "token", os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    return token_dir


def refusals_in(log_text: str) -> list[str]:
    """The hub's refused connections in its log's text (``refused connection from ADDRESS (uid N): reason``)."""
    return [line[line.index("refused connection"):] for line in log_text.splitlines() if "refused connection" in line]


def file_tail(path: str | os.PathLike[str] | None, n_bytes: int = 2000) -> str:
    """The last ``n_bytes`` of a log file, decoded ('' when there is none)."""
    if path is None:
        return ""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - n_bytes))
            return f.read().decode("utf-8", "replace")
    except OSError:
        return ""


def hub_answers(port: int, token: str, host: str = HOST, timeout_s: float = 1.0) -> bool:
    """True when a hub's HTTP server answers on the port (not just anything listening), and lets in its
    token (a ``HEAD /<token>`` answered 200 by a ``python-can`` server)."""
    conn = http.client.HTTPConnection(host, port, timeout=timeout_s)
    try:
        conn.request("HEAD", f"/{token}")
        resp = conn.getresponse()
        return resp.status == 200 and "python-can" in (resp.getheader("Server") or "")
    except (OSError, http.client.HTTPException):
        return False
    finally:
        conn.close()


class HubEndpoint:
    """What a hub's starter and its clients read of it, whichever process serves it (:class:`CanHub`, a
    process of its own; ``drivers.hosted_hub.HostedHub``, a node's process): its address, its token file,
    the process it lives in, its log."""

    _token_dir: Path | None
    _log_path: Path | None
    _proc: subprocess.Popen[bytes] | None

    @property
    def port(self) -> int:
        raise NotImplementedError

    @property
    def url(self) -> str:
        """The hub's address (without its token: this is what configurations and logs show)."""
        return f"ws://{HOST}:{self.port}/"

    @property
    def token_file(self) -> str:
        """The file holding this hub's token (mode 0600, in a 0700 directory; gone once the hub is stopped)."""
        if self._token_dir is None:
            raise HubError("the hub is not started (or already stopped): it has no token file")
        return str(self._token_dir / "token")

    def alive(self) -> bool:
        """The process serving the hub runs."""
        return self._proc is not None and self._proc.poll() is None

    def bus_config(self, **overrides: Any) -> BusConfig:
        """A BusConfig for a client of this hub (``interface="remote"``, ``channel=self.url``, its token file)."""
        return BusConfig(interface="remote", channel=self.url, token_file=self.token_file, **overrides)

    def refusals(self) -> list[str]:
        """The connections the hub refused so far (``refused connection from ADDRESS (uid N): reason``), from
        its log."""
        return refusals_in(self.log_tail(1 << 20))

    def log_tail(self, n_bytes: int = 2000) -> str:
        return file_tail(self._log_path, n_bytes)


class CanHub(HubEndpoint):
    """python-can-remote's server as a child process on a free 127.0.0.1 port.

    ``start()`` (or ``with``) launches it and waits until it answers HTTP on its port, at most
    ``start_timeout`` seconds; ``stop()`` sends SIGTERM to that PID only, SIGKILL after ``stop_timeout``,
    and reaps it. ``url`` is what clients use as channel (``bus_config()`` builds their BusConfig).
    """

    def __init__(
        self,
        channel: str | None = None,
        *,
        start_timeout: float = 10.0,
        stop_timeout: float = 3.0,
        log_path: str | os.PathLike[str] | None = None,
        die_with_parent: bool = True,
        server: str = "fast",
    ) -> None:
        if server not in HUB_SERVERS:
            raise HubError(f"hub server {server!r}: expected one of {', '.join(HUB_SERVERS)}")
        self.server = server
        self.channel = channel or f"maglev-hub-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.start_timeout = start_timeout
        self.stop_timeout = stop_timeout
        self.die_with_parent = die_with_parent
        self._keep_log = log_path is not None
        self._log_path: Path | None = Path(log_path) if log_path is not None else None
        self._proc: subprocess.Popen[bytes] | None = None
        self._port: int | None = None
        self._pid: int | None = None
        self._spawner: ChildSpawner | None = None
        self._token = secrets.token_urlsafe(32)
        self._token_dir: Path | None = None

    # ------------------------------------------------------------------ properties
    @property
    def port(self) -> int:
        """The server's TCP port on 127.0.0.1 (still the last one's after ``stop()``)."""
        if self._port is None:
            raise HubError("the hub is not started")
        return self._port

    @property
    def client_url(self) -> str:
        """``url`` with the token: what a plain ``can_remote.RemoteBus`` client needs (keep it secret)."""
        return f"{self.url}{self._token}"

    @property
    def pid(self) -> int:
        """PID of the server process (still the last one's after ``stop()``, to check it is gone)."""
        if self._pid is None:
            raise HubError("the hub is not started")
        return self._pid

    @property
    def log_path(self) -> Path | None:
        return self._log_path

    def command(self, port: int) -> list[str]:
        return [
            *python_argv("-m", HUB_SERVERS[self.server]),
            "--interface", "virtual", "--channel", self.channel,
            "-H", HOST, "-p", str(port), "--token-file", self.token_file,
        ]  # fmt: skip

    @property
    def death_detail(self) -> str:
        """How the bench names this hub's death."""
        return "the CAN hub process died"

    # ------------------------------------------------------------------ lifecycle
    def start(self, attempts: int = 3) -> CanHub:
        if self._proc is not None:
            raise HubError("the hub is already started")
        if self._log_path is None:
            fd, name = tempfile.mkstemp(prefix="canhub-", suffix=".log")
            os.close(fd)
            self._log_path = Path(name)
        self._write_token()
        last: HubError | None = None
        for _ in range(attempts):  # another process may take the free port before the server binds it
            try:
                self._launch(free_port())
                return self
            except HubError as exc:
                last = exc
                self._reap()
        self._remove_log()
        if self._spawner is not None:
            self._spawner.close()
            self._spawner = None
        self._remove_token()
        assert last is not None
        raise last

    def _write_token(self) -> None:
        self._token_dir = write_token_dir(self._token)

    def _remove_token(self) -> None:
        if self._token_dir is not None:
            shutil.rmtree(self._token_dir, ignore_errors=True)
            self._token_dir = None

    def _launch(self, port: int) -> None:
        assert self._log_path is not None
        with open(self._log_path, "ab") as log:
            kwargs: dict[str, Any] = {"stdin": subprocess.DEVNULL, "stdout": log, "stderr": subprocess.STDOUT,
                                      "close_fds": True}
            if self.die_with_parent:
                # (from a thread that lives as long as this process: the hub dies with it, whichever
                # thread started it; see ChildSpawner)
                if self._spawner is None:
                    self._spawner = ChildSpawner("hub-spawner")
                self._proc = self._spawner.popen(self.command(port), **kwargs)
            else:
                self._proc = subprocess.Popen(self.command(port), **kwargs)
        self._port = port
        self._pid = self._proc.pid
        deadline = time.monotonic() + self.start_timeout
        while True:
            if self._proc.poll() is not None:
                raise HubError(
                    f"CAN hub server exited with code {self._proc.returncode} before accepting connections "
                    f"on {HOST}:{port}; its log ({self._log_path}) ends:\n{self.log_tail()}"
                )
            if self._answers(port, self._token):
                return
            if time.monotonic() > deadline:
                raise HubError(
                    f"CAN hub server (pid {self._proc.pid}) did not accept connections on {HOST}:{port} "
                    f"within {self.start_timeout} s; its log ({self._log_path}) ends:\n{self.log_tail()}"
                )
            time.sleep(0.02)

    @staticmethod
    def _answers(port: int, token: str) -> bool:
        return hub_answers(port, token)

    def stop(self) -> None:
        """Terminate the server (SIGTERM, then SIGKILL after ``stop_timeout``) and reap it. Idempotent."""
        self._reap()
        self._remove_log()
        if self._spawner is not None:
            self._spawner.close()
            self._spawner = None
        self._remove_token()

    def _reap(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        if proc.poll() is None:
            proc.terminate()  # Popen signals only its own, not yet reaped, PID
            try:
                proc.wait(self.stop_timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def _remove_log(self) -> None:
        if self._log_path is not None and not self._keep_log:
            with contextlib.suppress(OSError):
                self._log_path.unlink()
            self._log_path = None

    def __enter__(self) -> CanHub:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    def __repr__(self) -> str:
        state = f"pid {self._proc.pid}, {self.url}" if self._proc is not None else "stopped"
        return f"CanHub({self.channel!r}, {state})"
