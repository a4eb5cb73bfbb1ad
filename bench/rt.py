"""Real-time scheduling of a bench process: SCHED_FIFO and CPU affinity, when the kernel permits them.

``apply_policy(cfg, role)`` is called once at start-up by each bench process (controller, plant emulator)
and by the orchestrator for the hub it started, only with ``bus.clock = "realtime"`` and
``rt.sched_fifo``. It never fails the run: what was refused (no CAP_SYS_NICE, a CPU that does not
exist, a container without RT budget) comes back as a note, which the process prints to its log and the
controller records as an event. Lockstep runs keep the default policy (they are paced by the frames,
and FIFO processes that busy-wait would only take the CPU from the ones they wait for).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Literal

from bench.config import BenchConfig

Role = Literal["controller", "plant", "hub"]


@dataclass(frozen=True)
class PolicyResult:
    """What was asked and what the kernel granted (``note`` says it in one line for the log)."""

    fifo: bool
    priority: int
    cpus: tuple[int, ...] | None
    note: str


def _cpu_for(cfg: BenchConfig, role: Role) -> int:
    return {"controller": cfg.rt.controller_cpu, "plant": cfg.rt.plant_cpu, "hub": cfg.rt.hub_cpu}[role]


def apply_policy(cfg: BenchConfig, role: Role, pid: int = 0) -> PolicyResult | None:
    """Set SCHED_FIFO (priority ``rt.priority``, one less for the hub) and the role's CPU on ``pid``
    (0: this process). None when the configuration asks for nothing (lockstep without ``rt.lockstep``, or
    ``rt.sched_fifo`` off)."""
    if (cfg.bus.clock != "realtime" and not cfg.rt.lockstep) or not cfg.rt.sched_fifo \
            or (role == "hub" and not cfg.rt.hub_fifo):
        return None
    notes: list[str] = []
    priority = cfg.rt.priority - (1 if role == "hub" else 0)
    fifo = False
    try:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(priority))
        fifo = True
        notes.append(f"SCHED_FIFO priority {priority}")
    except (OSError, AttributeError) as exc:
        notes.append(f"SCHED_FIFO refused ({type(exc).__name__}: {exc}; needs CAP_SYS_NICE or root, and RT "
                     f"budget in a container), running under the default policy")
    cpus: tuple[int, ...] | None = None
    cpu = _cpu_for(cfg, role)
    if cpu >= 0:
        try:
            available = os.sched_getaffinity(pid)
            if cpu not in available:
                notes.append(f"CPU {cpu} not available (have {sorted(available)}), affinity left as is")
            else:
                os.sched_setaffinity(pid, {cpu})
                cpus = (cpu,)
                notes.append(f"pinned to CPU {cpu}")
        except (OSError, AttributeError) as exc:
            notes.append(f"CPU affinity refused ({type(exc).__name__}: {exc})")
    return PolicyResult(fifo, priority, cpus, f"{role}: " + "; ".join(notes))


# ------------------------------------------------------------------------------------------------------
# The machine beside a real-time result: how late it wakes a bare sleeper, and what the hypervisor took.


def steal_seconds() -> float:
    """CPU time [s] the hypervisor has taken from this machine so far (``steal`` of /proc/stat, all CPUs;
    NaN where there is no such figure)."""
    import math

    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return math.nan


@dataclass(frozen=True)
class CpuProbe:
    """One CPU's probe: how late a thread sleeping to periodic deadlines woke [s] (``late_s``: p50, p99,
    p99.9, max), how many wake-ups it had, how many were over 10 ms late, and whether SCHED_FIFO was granted."""

    cpu: int
    fifo: bool
    wakeups: int
    late_s: tuple[float, float, float, float]
    over_10ms: int

    def describe(self) -> str:
        p50, p99, p999, mx = (v * 1e3 for v in self.late_s)
        return (f"CPU {self.cpu} ({'SCHED_FIFO' if self.fifo else 'SCHED_OTHER: FIFO refused'}): wake-up late by "
                f"p50/p99/p99.9/max {p50:.3f}/{p99:.3f}/{p999:.3f}/{mx:.3f} ms over {self.wakeups} wake-ups, "
                f"{self.over_10ms} over 10 ms")


_PROBE = """
import json, os, sys, time
cpu, seconds, period, prio = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
try:
    os.sched_setaffinity(0, {cpu})
except OSError:
    pass
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio)); fifo = True
except OSError:
    fifo = False
late, nxt = [], time.monotonic()
end = nxt + seconds
while True:
    nxt += period
    d = nxt - time.monotonic()
    if d > 0:
        time.sleep(d)
    now = time.monotonic()
    late.append(now - nxt)
    if now > end:
        break
    nxt = max(nxt, now - period / 2)
print(json.dumps({"fifo": fifo, "late": late}))
"""


def scheduling_probe(seconds: float = 2.0, period_s: float = 1e-3, priority: int = 1,
                     cpus: tuple[int, ...] | None = None) -> list[CpuProbe]:
    """How late this machine wakes a thread that does nothing but sleep to ``period_s`` deadlines for
    ``seconds``, one probe process per CPU at once (``cpus``, default every CPU this process may use), under
    SCHED_FIFO at ``priority`` where the kernel permits it (a small cyclictest): what no bench code can do
    better than. Each probe sleeps almost all the time (about 1 % of a CPU)."""
    import json
    import subprocess

    import numpy as np

    if seconds <= 0 or period_s <= 0:
        raise ValueError(f"a scheduling probe needs positive seconds and period, got {seconds}, {period_s}")
    chosen = tuple(sorted(os.sched_getaffinity(0))) if cpus is None else cpus
    from drivers.hub import python_argv  # (-P: a json.py where the bench runs cannot shadow the stdlib's)

    procs = [subprocess.Popen(python_argv("-c", _PROBE, str(cpu), repr(seconds), repr(period_s), str(priority)),
                              stdout=subprocess.PIPE, text=True) for cpu in chosen]
    out: list[CpuProbe] = []
    try:
        for cpu, proc in zip(chosen, procs, strict=True):
            text, _ = proc.communicate(timeout=seconds + 60)
            r = json.loads(text)
            late = np.asarray(r["late"], dtype=np.float64)
            q = np.percentile(late, [50.0, 99.0, 99.9, 100.0])
            out.append(CpuProbe(cpu=cpu, fifo=bool(r["fifo"]), wakeups=int(late.size),
                                late_s=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
                                over_10ms=int(np.count_nonzero(late > 10e-3))))
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return out
