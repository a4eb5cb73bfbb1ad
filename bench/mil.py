"""Model-in-the-loop bench: the pure cores stepped together in one process, as fast as the CPU allows.

Per control period n (t_n = n dt): the emulated sensor nodes sample the plant at t_n, the controller node
computes a command from those samples, the emulator integrates [t_n, t_n+1] with the command computed
``delay_samples`` periods earlier (exactly the CAN bench's lockstep timing, with the same device models,
quantisation and limits; only the wire is missing), and trace row n records truth and controller outputs
at t_n.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import fields

import numpy as np

from bench.config import BenchConfig
from bench.params import controller_params, emulator_params, plant_params
from bench.trace import Trace
from controller.node import MAX_HOLD_PERIODS, ControllerNode
from controller.statemachine import State
from controller.tray_controller import ControlOutput, TrayController
from drivers.frames import SYNC_MODULO, GapSample, PositionSample, Side
from drivers.nodes import counter_age
from plantsim.emulator import Move, TrayEmulator


class MilBench:
    """Plant emulator and controller stepped together in one process, speaking typed frame values."""

    def __init__(self, cfg: BenchConfig, *, capacity_s: float = 60.0) -> None:
        self.cfg = cfg
        self.dt = 1.0 / cfg.control.rate_hz
        self.plant_params = plant_params(cfg)
        self.emulator = TrayEmulator(emulator_params(cfg))
        self.controller = TrayController(controller_params(cfg, self.plant_params))
        self.node = ControllerNode(self.controller)
        self.trace = Trace.allocate(max(2, int(capacity_s / self.dt) + 2))
        self.events: list[tuple[float, str]] = []
        self.step_index = 0
        self._prev_active: bytes | None = None
        self._gap_nom_m = self.plant_params.gap_nom_m
        self._prev_state = State.IDLE
        self.observers: list[Callable[[int], None]] = []
        self.frame_errors = 0
        self.stale_frames = 0

    @property
    def now(self) -> float:
        """Bench time [s] of the next sample."""
        return self.step_index * self.dt

    def event(self, label: str, t: float | None = None) -> None:
        self.events.append((round(self.now if t is None else t, 6), label))

    # --- commands --------------------------------------------------------------------------------------
    def levitate(self) -> None:
        self.controller.levitate(self.now)
        self.event("levitate")

    def land(self) -> None:
        self.controller.land(self.now)
        self.event("land")

    def move(self, distance_m: float, duration_s: float, start_s: float | None = None) -> Move:
        start = self.now if start_s is None else start_s
        mv = self.emulator.profile.add(start, duration_s, distance_m)
        self.controller.travel(self.now, until_s=start + duration_s)
        self.event(f"move {distance_m:+.3f} m")
        return mv

    def set_pose_control(self, on: bool) -> None:
        self.controller.set_pose_control(on)
        self.event(f"pose control {'on' if on else 'off'}")

    # --- stepping --------------------------------------------------------------------------------------
    def run_until(self, t_end: float, progress: Callable[[float], None] | None = None) -> None:
        """Step whole periods until bench time reaches t_end [s]."""
        n_end = round(t_end / self.dt)
        report_every = max(1, int(0.5 / self.dt))
        while self.step_index < n_end:
            self.step()
            if progress is not None and self.step_index % report_every == 0:
                progress(self.now)

    def step(self) -> None:
        """One control period: SYNC, samples, control, command, one period of physics."""
        n, emu = self.step_index, self.emulator
        t = n * self.dt
        counter = n % SYNC_MODULO
        sent = emu.on_sync(counter)
        got: tuple[GapSample | None, GapSample | None, PositionSample | None] = sent
        faults = emu.faults.active
        if faults:   # the fault-insertion unit on the nodes' transmit path (see FaultKind)
            got = self._through_faults(n, counter, *sent)
        node = self.node
        cmd = node.step(counter, t, *got)
        out = node.last_output
        assert out is not None
        if not faults or emu.hears():   # (no fault inserted: no bus-silent either)
            values: np.ndarray | tuple[float, ...] = emu.queue_command(cmd)
        else:
            values = cmd.currents_a
        emu.advance()   # (the truth at t_n stays in the emulator's buffers until the next period)
        self._record(n, emu, node.last_gaps, values, out)   # the readings the controller saw
        self._note_changes(t, out.active, out.state, out.fault_reason)
        self.step_index = n + 1
        for observer in self.observers:
            observer(n)

    def _through_faults(self, n: int, counter: int, left: GapSample, right: GapSample,
                        pos: PositionSample) -> tuple[GapSample | None, GapSample | None, PositionSample | None]:
        """What the controller receives this period: corrupted frames fail its decode, late ones carry an
        old counter (both counted and ignored, as the controller process does)."""
        got: dict[str, GapSample | PositionSample] = {}
        for value, corrupt in self.emulator.transmit(n, left, right, pos):
            if corrupt:
                self.frame_errors += 1
                continue
            if value.counter != counter:
                self.stale_frames += 1   # late: it stands in if no fresher one comes (as in the process)
                if not 0 < counter_age(counter, value.counter) <= MAX_HOLD_PERIODS:
                    continue
            got["pos" if isinstance(value, PositionSample) else
                ("left" if value.side is Side.LEFT else "right")] = value
        return (got.get("left"), got.get("right"), got.get("pos"))  # type: ignore[return-value]

    def _record(self, n: int, emu: TrayEmulator, gap_meas: np.ndarray, command_a: np.ndarray | tuple[float, ...],
                out: ControlOutput) -> None:
        """Trace row n: the truth at the start of the period just integrated, and the controller's side
        (``command_a``: its command's twenty set-points [A])."""
        if n >= self.trace.capacity:
            self._grow()
        tr = self.trace
        tr.t[n] = emu.start_t
        tr.x_cg[n] = emu.start_x_cg
        z, roll, pitch = emu.start_pose.tolist()
        tr.z[n], tr.roll[n], tr.pitch[n] = z, roll, pitch
        est = out.estimate
        tr.z_hat[n], tr.roll_hat[n], tr.pitch_hat[n] = est[0], est[2], est[4]
        tr.z_ref[n] = self._gap_nom_m - out.gap_ref_m
        tr.gap[n] = emu.start_gap
        tr.gap_meas[n] = gap_meas
        tr.current[n] = emu.start_currents
        tr.current_cmd[n] = command_a
        tr.force[n] = emu.period_forces()
        tr.active[n] = out.active
        virtual = out.virtual
        tr.virt_f[n], tr.virt_fq[n], tr.virt_alpha[n] = virtual.force_n, virtual.pitch_force_n, virtual.roll_split
        tr.state[n] = int(out.state)
        tr.length = n + 1

    def _note_changes(self, t: float, active: np.ndarray, state: State, fault: str | None) -> None:
        # (the active set compared as bytes: cheap, and a snapshot, whether or not the controller reuses
        # its array)
        now = active.tobytes()
        prev = self._prev_active
        if prev is not None and now != prev and state in (State.LEVITATING, State.TRAVELLING):
            for k in np.flatnonzero(active != np.frombuffer(prev, dtype=active.dtype)):
                side = "L" if k < 10 else "R"
                self.event(f"{side}#{k % 10 + 1} {'on' if active[k] else 'off'}", t)
        self._prev_active = now
        if state != self._prev_state:
            self.event(f"state {state.name}" + (f": {fault}" if state in (State.FAULT, State.LANDING) and fault
                                                else ""), t)
            self._prev_state = state

    def _grow(self) -> None:
        old = self.trace
        new = Trace.allocate(2 * old.capacity)
        for f in fields(Trace):
            if f.name != "length":
                getattr(new, f.name)[: old.length] = getattr(old, f.name)[: old.length]
        new.length = old.length
        self.trace = new
