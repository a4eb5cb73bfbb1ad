"""The processes and threads of one CAN bench run, and the supervisor's watch over them.

:class:`Child` is one process the bench started (its log, its go on stdin, its stop, ended only by its own
PID); :class:`ProcessSet` holds every process and thread of a run (the nodes, the recorder, the CAN hub, the
loops of ``bus.interface = "virtual"``), polls them every :data:`WATCH_PERIOD_S` and keeps each one's first
death (:class:`Death`), the hub's named as the cause of the deaths it brings. The orchestrator
(:class:`bench.orchestrator.CanBench`) composes it with the recording and the supervisor node.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import can

from bench.errors import BenchError, BenchProcessError, BenchStartError
from bench.records import register_process
from drivers.hosted_hub import HostedHub
from drivers.hub import CanHub, ChildSpawner, HubError

START_TIMEOUT_S = 60.0             # a cold start compiles the numba kernels; a loaded machine is slow
WATCH_PERIOD_S = 0.02              # the supervisor polls every process it started this often


@dataclass(frozen=True)
class Death:
    """A process of the bench that died: which, how, and when the supervisor noticed."""

    name: str
    detail: str
    t_s: float            # bench time when noticed
    wall_s: float         # time.monotonic() when noticed
    expected: bool = False  # provoked on purpose (a crash test)
    after_hub: bool = False   # a consequence: died after the CAN hub did (its connection was reset), or the
    #                           hosted hub itself, which dies of its host's death


class Child:
    """A process this orchestrator started (ended only by its own PID)."""

    def __init__(self, name: str, argv: list[str], log_path: Path, env: dict[str, str] | None = None,
                 *, wait_go: bool = False, spawner: ChildSpawner | None = None,
                 pass_fds: tuple[int, ...] = ()) -> None:
        self.name = name
        self.log_path = log_path
        self._log: IO[bytes] = log_path.open("wb")
        # SIGTERM to the child when this process dies, whichever thread started it (a SIGKILLed
        # orchestrator leaves nothing running: see ChildSpawner). wait_go: started before its
        # configuration exists, it imports and then waits for go() on stdin.
        self._own_spawner = spawner is None
        self._spawner = spawner if spawner is not None else ChildSpawner(f"{name}-spawner")
        try:
            self.proc = self._spawner.popen([*argv, "--wait-go"] if wait_go else argv, stdout=self._log,
                                            stderr=subprocess.STDOUT,
                                            stdin=subprocess.PIPE if wait_go else subprocess.DEVNULL, env=env,
                                            pass_fds=pass_fds)
        except BaseException:
            self._log.close()
            if self._own_spawner:
                self._spawner.close()
            raise
        self.went = not wait_go

    def go(self) -> None:
        """The configuration is written: go on (a child that already died is reported by check_alive)."""
        stdin = self.proc.stdin
        if stdin is None:
            return
        self.proc.stdin = None
        self.went = True
        with contextlib.suppress(OSError):    # (BrokenPipeError: it died; the supervisor names it)
            stdin.write(b"go\n")
            stdin.close()

    def check(self) -> None:
        code = self.proc.poll()
        if code is not None:
            raise BenchProcessError(f"{self.name} process (pid {self.proc.pid}) exited with code {code}: "
                                    f"{self.tail()}")

    def tail(self, n: int = 600) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n:].strip() or "(no output)"
        except OSError:
            return "(no log)"

    def terminate(self) -> None:
        """SIGTERM (it finishes cleanly); one that never went gets end of input and ends at once."""
        if self.proc.stdin is not None:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
            self.proc.stdin = None
        if self.proc.poll() is None:
            self.proc.terminate()

    def stop(self, timeout_s: float = 3.0) -> int | None:
        """terminate, reap (SIGKILL after ``timeout_s``), close the log; returns the exit code."""
        self.terminate()
        if self.proc.poll() is None:
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        self._log.close()
        if self._own_spawner:
            self._spawner.close()
        return self.proc.returncode


def _exit_detail(child: Child, code: int) -> str:
    return f"{child.name} process (pid {child.proc.pid}) exited with code {code}"


class ProcessSet:
    """Every process and thread one bench run started, and the watch that notices their deaths.

    ``clock`` gives the bench time [s] a death is noticed at; ``event(label, kind=...)`` records the bench's
    events (each death is one). The nodes are in :attr:`children`, the recorder in :attr:`recorder`
    (its death loses only the telemetry recording), the CAN hub in :attr:`hub`."""

    def __init__(self, out_dir: Path, clock: Callable[[], float], event: Callable[..., None]) -> None:
        self.out_dir = out_dir
        self._clock = clock
        self._event = event
        self.children: list[Child] = []          # the nodes' processes (plant-emulator, controller)
        self.recorder: Child | None = None       # (None again once it died or was reaped)
        self.hub: CanHub | HostedHub | None = None
        self.threads: list[threading.Thread] = []           # the loops of bus.interface = "virtual"
        self.thread_errors: list[BaseException] = []
        self.stop_threads = threading.Event()
        self.local_buses: list[can.BusABC] = []             # the threads' bus connections
        self.exit_codes: dict[str, int | None] = {}         # of the children, once stopped
        self.deaths: dict[str, Death] = {}       # every death noticed, by process name (the first of each)
        self.expect_death: set[str] = set()
        self._deaths_lock = threading.Lock()
        self._spawner: ChildSpawner | None = None
        self._watcher: threading.Thread | None = None
        self._watch_stop = threading.Event()

    # --- starting ------------------------------------------------------------------------------------
    def spawn(self, name: str, argv: list[str], log_path: Path, env: dict[str, str] | None = None,
              *, hosted_hub: HostedHub | None = None) -> Child:
        """A process of the run, started so that it dies with this one, registered in DIR/orchestrator.json
        (it waits for its go; a node's is added to :attr:`children` by the caller). ``hosted_hub``: it hosts
        that hub (its socket handed over, :attr:`hub` from now on)."""
        if self._spawner is None:
            self._spawner = ChildSpawner("bench-spawner")
        if hosted_hub is not None:
            self.hub = hosted_hub          # (closed by close_hub even if the start fails)
            argv = [*argv, *hosted_hub.node_args()]
        child = Child(name, argv, log_path, env, wait_go=True, spawner=self._spawner,
                      pass_fds=hosted_hub.pass_fds if hosted_hub is not None else ())
        if hosted_hub is not None:
            hosted_hub.attach(child.proc, log_path)
        register_process(self.out_dir, name, child.proc.pid)
        return child

    def wait_hosted_hub(self, timeout_s: float, check: Callable[[], None]) -> None:
        """Until the hub a node of the set hosts (:meth:`spawn` with ``hosted_hub``) answers; ``check`` raises
        for a death meanwhile. BenchStartError naming the host's log when it exits or never serves."""
        if not isinstance(self.hub, HostedHub):
            return
        try:
            self.hub.wait_up(timeout_s, check)
        except HubError as exc:
            raise BenchStartError(str(exc)) from None

    def start_hub(self, log_path: Path, server: str) -> CanHub:
        """The embedded CAN hub, registered in DIR/orchestrator.json."""
        self.hub = CanHub(log_path=log_path, server=server)
        self.hub.__enter__()
        register_process(self.out_dir, "hub", self.hub.pid)
        return self.hub

    def start_thread(self, name: str, target: Callable[[], None]) -> None:
        """A loop of this process (``virtual``), its failure kept for :meth:`check_threads`, never silent."""
        def body() -> None:
            try:
                target()
            except BaseException as exc:  # reported to the orchestrator, never silent
                self.thread_errors.append(exc)
        th = threading.Thread(target=body, name=name, daemon=True)
        th.start()
        self.threads.append(th)

    def go(self) -> None:
        """Every node's process goes on (their configuration is written)."""
        for child in self.children:
            child.go()

    # --- supervision: every process polled continuously, not only when a request is made --------------
    def start_watch(self, tick: Callable[[], None]) -> None:
        """Polls each process every WATCH_PERIOD_S and records the first death of each (the plug's next
        call then raises, see :meth:`check`); ``tick`` runs after each poll (the free-space watch)."""
        def watch() -> None:
            while not self._watch_stop.wait(WATCH_PERIOD_S):
                for name, detail in self.poll_deaths():
                    self.note_death(name, detail)
                tick()
        self._watcher = threading.Thread(target=watch, name="bench-watch", daemon=True)
        self._watcher.start()

    def stop_watch(self) -> None:
        """Before STOP: the processes are about to end on purpose, not die (the watcher is joined later)."""
        self._watch_stop.set()

    def poll_deaths(self) -> list[tuple[str, str]]:
        dead = []
        for child in list(self.children):
            code = child.proc.poll()
            if code is not None:
                dead.append((child.name, _exit_detail(child, code)))
        if self.hub is not None and not self.hub.alive():
            dead.append(("hub", self.hub.death_detail))
        rec = self.recorder
        if rec is not None and rec.proc.poll() is not None:
            dead.append(("recorder", f"recorder process (pid {rec.proc.pid}) exited with code {rec.proc.poll()}"))
        for th in self.threads:
            if not th.is_alive() and not self.stop_threads.is_set():
                dead.append((th.name, f"bench thread {th.name} ended"))
        return dead

    def note_death(self, name: str, detail: str) -> None:
        """Records the first death of ``name`` (and the hub's before it, if the hub is what killed it)."""
        hub = self.hub
        host = hub.host_name if isinstance(hub, HostedHub) else None   # (the process a hosted hub lives in)
        if isinstance(hub, HostedHub) and name != host and host not in self.deaths and not hub.alive():
            # A hosted hub dies of its host's death: that one is the cause, noted first (with the hub's).
            child = next((c for c in self.children if c.name == host), None)
            code = child.proc.poll() if child is not None else None
            if child is not None and code is not None:
                self.note_death(child.name, _exit_detail(child, code))
        with self._deaths_lock:
            if name in self.deaths:
                return
            after_hub = name != "hub" and name != host and "hub" in self.deaths
            if name == "hub" and host is not None:
                after_hub = True          # (a hosted hub dies of its host's death: that is the cause)
            elif name == host:
                pass                      # (its own death is the cause; the hub's is noted after it, below)
            elif after_hub:
                detail += f" after the {self.deaths['hub'].detail.removeprefix('the ')}"
            elif name != "hub" and self.hub is not None and not self.hub.alive():
                # (the hub's own death is polled after the processes': theirs may be noticed first)
                hub_detail = self.hub.death_detail
                self.deaths["hub"] = Death("hub", hub_detail, self._clock(), time.monotonic(),
                                           expected="hub" in self.expect_death)
                self._event(f"process death: {hub_detail}" + (" (provoked)" if "hub" in self.expect_death else ""),
                            kind="fault")
                after_hub = True
                detail += f" after {hub_detail}"
            expected = name in self.expect_death or (name == "hub" and host in self.expect_death)
            death = Death(name, detail, self._clock(), time.monotonic(), expected=expected, after_hub=after_hub)
            self.deaths[name] = death
        if name == "recorder":
            self.recorder = None
        self._event(f"process death: {detail}" + (" (provoked)" if death.expected else ""), kind="fault")
        if name == host and hub is not None:
            self.note_death("hub", hub.death_detail)

    def first_death(self) -> Death | None:
        """The first unexpected death of a process the procedure needs (the recorder is not one). After a
        death of the hub every process loses its bus: the hub's death is the one named (a provoked hub
        death still aborts, through the deaths it causes, which say so)."""
        deaths = [d for d in self.deaths.values() if not d.expected and d.name != "recorder"]
        if not deaths:
            return None
        causes = [d for d in deaths if not d.after_hub]
        return min(causes or deaths, key=lambda d: d.wall_s)

    def hub_lost(self) -> Death | None:
        """The CAN hub's death, if it died (nothing can then reach the nodes)."""
        if "hub" not in self.deaths and self.hub is not None and not self.hub.alive():
            self.note_death("hub", self.hub.death_detail)
        return self.deaths.get("hub")

    def check(self) -> None:
        """Polls now; BenchProcessError for the first death of a process the procedure needs."""
        for name, detail in self.poll_deaths():
            self.note_death(name, detail)
        death = self.first_death()
        if death is not None:
            raise BenchProcessError(death.detail + self._tail_of(death.name))

    def check_threads(self) -> None:
        """BenchProcessError for the first failure of a loop of this process."""
        if self.thread_errors:
            exc = self.thread_errors[0]
            raise BenchProcessError(f"a bench thread failed: {type(exc).__name__}: {exc}") from exc

    def _tail_of(self, name: str) -> str:
        for child in self.children:
            if child.name == name:
                return f": {child.tail()}"
        return ""

    def tails(self, n: int) -> str:
        """The last ``n`` characters of each node's log (for a start that failed)."""
        return "; ".join(f"{c.name} log: {c.tail(n)}" for c in self.children)

    def alive(self, name: str) -> bool:
        """No process or thread of that name ended."""
        return all(c.proc.poll() is None for c in self.children if c.name == name) and not any(
            th.name == name and not th.is_alive() for th in self.threads)

    def kill(self, name: str, sig: int = signal.SIGKILL, timeout_s: float = 5.0) -> float:
        """Kill one process this bench started (by its PID; ``plant-emulator``, ``controller``,
        ``recorder`` or ``hub``), on purpose; returns the seconds until the supervisor noticed."""
        self.expect_death.add(name)
        if name == "hub":
            if self.hub is None:
                raise BenchError("this bench has no hub process")
            if isinstance(self.hub, HostedHub):
                raise BenchError(f"this bench's CAN hub is hosted by the {self.hub.host_name} process "
                                 f"(bus.hub_server = hosted): kill that one, or run with bus.hub_server = fast")
            pid = self.hub.pid
        else:
            procs = [c for c in [*self.children, self.recorder] if c is not None and c.name == name]
            if not procs:
                raise BenchError(f"no process {name!r} to kill: expected one of plant-emulator, controller, "
                                 f"recorder, hub")
            pid = procs[0].proc.pid
        t0 = time.monotonic()
        os.kill(pid, sig)
        while name not in self.deaths:
            if time.monotonic() - t0 > timeout_s:
                raise BenchError(f"the supervisor did not notice the death of {name} within {timeout_s:.0f} s")
            time.sleep(0.001)
        return self.deaths[name].wall_s - t0

    # --- stopping ------------------------------------------------------------------------------------
    def stop(self) -> None:
        """The threads, the watcher and the nodes' processes (in reverse order of start; their exit codes
        into :attr:`exit_codes`). The recorder and the hub stop later (:meth:`reap_recorder`,
        :meth:`close_hub`)."""
        self.stop_threads.set()
        if self._watcher is not None:
            self._watcher.join(1.0)
            self._watcher = None
        for th in self.threads:
            th.join(3.0)
        self.threads.clear()
        for child in reversed(self.children):
            self.exit_codes[child.name] = child.stop()
        self.children.clear()

    def close_local_buses(self) -> None:
        for b in self.local_buses:
            b.shutdown()
        self.local_buses.clear()

    def reap_recorder(self) -> None:
        if self.recorder is not None:
            self.recorder.stop(timeout_s=5.0)
            self.recorder = None

    def close_hub(self) -> None:
        """The hub (its refusals, someone without the token trying the bus, are events), then the spawner
        (after every child is reaped). Safe to call twice."""
        if self.hub is not None:
            for refused in self.hub.refusals():
                self._event(f"CAN hub {refused}", kind="fault")
            self.hub.__exit__(None, None, None)
            self.hub = None
        if self._spawner is not None:
            self._spawner.close()
            self._spawner = None
