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
