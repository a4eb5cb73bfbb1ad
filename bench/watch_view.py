"""What ``maglev-bench watch`` shows: the latest values of a running bench, from its telemetry.

:class:`Watcher` keeps the newest row of every batch topic, the node status and the last events (fed by
the plane's subscriber callback, pure otherwise). Two displays of it:

* :func:`panel`: a live in-place panel (rich) for a terminal: state, bench time, the pose (truth and
  estimate) in um / mrad, x, gaps, the valid-sensor count and mask, the active set, the 20 coil currents,
  the loop timing, faults (the controller's reason, nodes reporting a fault) and the last events;
* :func:`line`: one plain line (for logs, or when stdout is not a terminal).

Units: the plane carries SI (``heave_m``, ``roll_rad``); this module shows heave in um, roll and pitch in
mrad, x in m, gaps in mm, currents in A, timing in ms.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import Any

import numpy as np
import numpy.typing as npt

from bench.telemetry_schema import BATCH_TOPICS, PayloadError, decode_batch, decode_json
from controller.statemachine import State

N_EVENTS = 8
SIDE_NAMES = ("L", "R")


class Watcher:
    """Latest values of a running bench (thread-safe: the subscriber's thread feeds it, the display reads)."""

    def __init__(self, n_events: int = N_EVENTS) -> None:
        self.latest: dict[str, npt.NDArray[np.float64]] = {}
        self.nodes: dict[str, Any] = {}
        self.recent: deque[str] = deque(maxlen=n_events)
        self.events: list[str] = []          # not yet printed (the plain mode prints each once)
        self.faults: deque[str] = deque(maxlen=3)
        self.messages = 0
        self.bad = 0
        self.last_message_s: float | None = None      # time.monotonic() of the newest message
        self._lock = threading.Lock()

    def on_sample(self, node_topic: str, payload: bytes) -> None:
        try:
            if node_topic in BATCH_TOPICS:
                m = decode_batch(payload, len(BATCH_TOPICS[node_topic]))
                if m.shape[0]:
                    with self._lock:
                        self.latest[node_topic] = m[-1].copy()
            elif node_topic.endswith("/events"):
                e = decode_json(payload)
                text = (f"{_num(e.get('t_s')):9.3f} s  {e.get('source', '?'):<10} [{e.get('kind', '')}] "
                        f"{e.get('text', '')}")
                with self._lock:
                    self.events.append(text)
                    self.recent.append(text)
                    if e.get("kind") == "fault":
                        self.faults.append(text)
            elif node_topic == "nodes/status":
                status = decode_json(payload)
                with self._lock:
                    self.nodes = dict(status.get("nodes", {}))
            with self._lock:
                self.messages += 1
                self.last_message_s = time.monotonic()
        except PayloadError:
            self.bad += 1

    def take_events(self) -> list[str]:
        with self._lock:
            out, self.events = self.events, []
        return out

    def snapshot(self) -> dict[str, Any]:
        """What the displays show, in display units (a missing value is None)."""
        with self._lock:
            latest = dict(self.latest)
            nodes = dict(self.nodes)
            recent = list(self.recent)
            faults = list(self.faults)
        pose, est = latest.get("plant/pose"), latest.get("controller/estimate")
        state_row, timing = latest.get("controller/state"), latest.get("controller/timing")
        gap_true, gap_sensor = latest.get("plant/gap"), latest.get("sensors/gap")
        current = latest.get("plant/current")
        command, active = latest.get("controller/command"), latest.get("controller/active")
        position = latest.get("sensors/position")
        t = next((float(v[0]) for v in (pose, est, state_row, gap_sensor, command) if v is not None), None)
        snap: dict[str, Any] = {"t_s": t, "state": None, "truth": None, "estimate": None, "heave_ref_um": None,
                                "x_m": None, "gap_mm": None, "valid": None, "active": None, "current_a": None,
                                "current_is": None, "timing_ms": None, "nodes": nodes, "events": recent,
                                "faults": faults}
        if state_row is not None and math.isfinite(state_row[1]):
            snap["state"] = State(int(state_row[1])).name
        if pose is not None:
            snap["truth"] = (pose[2] * 1e6, pose[3] * 1e3, pose[4] * 1e3)
            snap["x_m"] = float(pose[1])
        if est is not None:
            snap["estimate"] = (est[1] * 1e6, est[2] * 1e3, est[3] * 1e3)
            snap["heave_ref_um"] = est[4] * 1e6
        if position is not None and math.isfinite(position[1]):
            snap["x_m"] = float(position[1]) if snap["x_m"] is None else snap["x_m"]
            snap["x_encoder_m"] = float(position[1])
        gap = gap_true if gap_true is not None else gap_sensor
        if gap is not None and np.isfinite(gap[1:]).any():
            snap["gap_mm"] = (float(np.nanmin(gap[1:])) * 1e3, float(np.nanmax(gap[1:])) * 1e3)
        if gap_sensor is not None:
            snap["valid"] = np.isfinite(gap_sensor[1:])
        if active is not None:
            snap["active"] = active[1:] > 0.5
        if current is not None:
            snap["current_a"], snap["current_is"] = current[1:], "actual"
        elif command is not None:
            snap["current_a"], snap["current_is"] = command[1:], "set-point"
        if timing is not None:
            snap["timing_ms"] = (timing[1] * 1e3, timing[2] * 1e3, int(timing[3]))
        return snap


def _num(v: Any) -> float:
    return float(v) if isinstance(v, int | float) else math.nan


def mask_text(flags: npt.NDArray[np.bool_] | None, on: str = "#", off: str = ".") -> str:
    """``L ##########  R ####......`` (magnets 1-10 of each side)."""
    if flags is None:
        return "-"
    return "  ".join(f"{side} " + "".join(on if f else off for f in flags[10 * k:10 * k + 10])
                     for k, side in enumerate(SIDE_NAMES))


def _f(v: float, fmt: str) -> str:
    """A value, or ``-`` padded to the same width where it is NaN (no value: e.g. no estimate while IDLE)."""
    text = format(v, fmt)
    return text if math.isfinite(v) else "-".rjust(len(text))


def _pose_text(p: tuple[float, float, float] | None) -> str:
    if p is None:
        return "-"
    return f"heave {_f(p[0], '+9.1f')} um  roll {_f(p[1], '+8.3f')} mrad  pitch {_f(p[2], '+8.3f')} mrad"


def node_faults(nodes: dict[str, Any]) -> list[str]:
    """The nodes whose status reports a fault or a state other than OPERATIONAL."""
    out = []
    for name, st in sorted(nodes.items()):
        if not isinstance(st, dict):
            continue
        if st.get("fault") or st.get("state") not in (None, "OPERATIONAL"):
            out.append(f"{name} {st.get('state', '?')} fault {st.get('fault', 0)}")
    return out


def line(w: Watcher) -> str:
    """One plain line of the latest values (or ``waiting for telemetry...``)."""
    s = w.snapshot()
    if s["t_s"] is None:
        return "waiting for telemetry..."
    parts = [f"t {s['t_s']:8.3f} s", f"{s['state'] or '?':<10}"]
    if s["truth"] is not None or s["estimate"] is not None:
        parts.append(_pose_text(s["truth"] if s["truth"] is not None else s["estimate"]))
    if s["x_m"] is not None:
        parts.append(f"x {s['x_m']:+.4f} m")
    if s["gap_mm"] is not None:
        parts.append(f"gap {s['gap_mm'][0]:5.3f}-{s['gap_mm'][1]:5.3f} mm")
    if s["valid"] is not None:
        parts.append(f"sensors {int(s['valid'].sum())}/20 valid [{mask_text(s['valid'])}]")
    if s["current_a"] is not None and np.isfinite(s["current_a"]).any():
        parts.append(f"I max {np.nanmax(s['current_a']):5.2f} A")
    if s["timing_ms"] is not None:
        parts.append(f"latency {s['timing_ms'][1]:5.2f} ms")
    faults = node_faults(s["nodes"])
    if faults:
        parts.append("faults: " + ", ".join(faults))
    return "  ".join(parts)


def panel(w: Watcher, title: str, note: str = "") -> Any:
    """The live panel (a rich renderable)."""
    from rich.console import Group
    from rich.panel import Panel
    from rich.table import Table
    from rich.text import Text

    s = w.snapshot()
    if s["t_s"] is None:
        return Panel(Text("waiting for telemetry..." + (f"  {note}" if note else "")), title=title)
    state = s["state"] or "?"
    colour = {"FAULT": "bold red", "LEVITATING": "bold green", "TRAVELLING": "bold green",
              "LIFTING": "bold yellow", "LANDING": "bold yellow"}.get(state, "bold")
    head = Text.assemble(("bench time ", "dim"), f"{s['t_s']:9.3f} s   ", (state, colour))
    if note:
        head.append(f"   {note}", style="dim")
    grid = Table.grid(padding=(0, 2))
    grid.add_column(style="cyan", no_wrap=True)
    grid.add_column()
    grid.add_row("pose, truth", _pose_text(s["truth"]))
    est = _pose_text(s["estimate"])
    if s["estimate"] is not None and s["heave_ref_um"] is not None:
        est += f"   (heave reference {s['heave_ref_um']:+.1f} um)"
    grid.add_row("pose, estimate", est)
    x = "-" if s["x_m"] is None else f"{s['x_m']:+.4f} m"
    if s.get("x_encoder_m") is not None:
        x += f"   (encoder {s['x_encoder_m']:+.4f} m)"
    grid.add_row("x", x)
    gap = "-" if s["gap_mm"] is None else f"{s['gap_mm'][0]:.3f} .. {s['gap_mm'][1]:.3f} mm"
    grid.add_row("gaps", gap)
    valid = s["valid"]
    grid.add_row("gap sensors", "-" if valid is None else f"{int(valid.sum()):2d}/20 valid   {mask_text(valid)}")
    active = s["active"]
    grid.add_row("active magnets", "-" if active is None else f"{int(active.sum()):2d}/20        {mask_text(active)}")
    if s["timing_ms"] is not None:
        period, latency, missing = s["timing_ms"]
        grid.add_row("loop", f"period {period:6.3f} ms   SYNC-to-command {latency:6.3f} ms   missing {missing}")
    faults = node_faults(s["nodes"]) + list(s["faults"])
    grid.add_row("faults", Text("\n".join(faults), style="red") if faults else Text("none", style="green"))

    currents = Table(title=f"coil currents [A] ({s['current_is'] or '-'})", title_justify="left", box=None,
                     padding=(0, 1), show_edge=False)
    currents.add_column("")
    for k in range(10):
        currents.add_column(f"#{k + 1}", justify="right")
    cur = s["current_a"]
    for side, name in enumerate(SIDE_NAMES):
        vals = ["-" if cur is None or not math.isfinite(cur[10 * side + k]) else f"{cur[10 * side + k]:.2f}"
                for k in range(10)]
        currents.add_row(name, *vals)
    events = Text("\n".join(s["events"]) if s["events"] else "none yet", style="dim" if not s["events"] else "")
    return Panel(Group(head, grid, Text(""), currents, Text(""), Text("last events", style="cyan"), events),
                 title=title)
