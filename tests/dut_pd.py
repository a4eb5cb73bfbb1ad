#!/usr/bin/env python3
"""An external controller for the maglev-bench tray rig, written against ``drivers/tray.dbc`` alone.

It imports nothing of the project (only python-can, cantools and the standard library; a test checks its
imports), so it is what any device under test would be: a node on the bus that reads the DBC's frames
and answers them (the contract: ``docs/dut.md``). The control law is a decentralised PD, one per magnet on
its own gap error, with a gravity bias (the weight shared equally by the magnets whose sensors read):

    i_k = r sqrt(m g / (n K)) + Kp e_k + Kd de_k/dt,   e_k = gap_k - r,   f = K (i / gap)^2

with the reference r on a cosine ramp from the landed gap to the nominal one (LEVITATE) and back (LAND),
then a coil-off ramp. Every period it answers the two gap frames of a SYNC counter with that counter's
COIL_CMD; it answers every BENCH_CMD with CONTROLLER_STATUS, sends CONTROLLER_STATUS when its state changes
and at 10 Hz, and HEARTBEAT_CONTROLLER at 10 Hz. STOP: coils off, and exit.

    python tests/dut_pd.py --dbc drivers/tray.dbc --interface remote --channel ws://127.0.0.1:PORT/

``--die-after-s T``: at bench time T it stops answering altogether (no frame at all, then it exits);
``--mute-after-s T``: it stops sending COIL_CMD but goes on heartbeating: the bench's watchdog tests.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import sys
import time
from collections.abc import Mapping

import can
import cantools

HEARTBEAT_S = 0.1
STATUS_S = 0.1


class PdDut:
    """The node: frames in, frames out; time is the bench's (the SYNC counter of the samples)."""

    def __init__(self, db: cantools.database.can.Database, args: argparse.Namespace) -> None:
        self.db = db
        self.args = args
        self.msg = {m.name: m for m in db.messages}
        bench: Mapping[int, object] = self.msg["BENCH_CMD"].get_signal_by_name("command").choices or {}
        self.command = {str(name): int(value) for value, name in bench.items()}
        states: Mapping[int, object] = self.msg["CONTROLLER_STATUS"].get_signal_by_name("state").choices or {}
        self.state_code = {str(name): int(value) for value, name in states.items()}
        beat: Mapping[int, object] = self.msg["HEARTBEAT_CONTROLLER"].get_signal_by_name("state").choices or {}
        self.node_state = {str(name): int(value) for value, name in beat.items()}
        self.ids = {m.frame_id: m for m in db.messages}
        self.n_magnets = sum(1 for s in self.msg["COIL_CMD"].signals if s.name.startswith("current_"))
        self.per_side = sum(1 for s in self.msg["GAP_LEFT"].signals if s.name.startswith("gap_"))
        self.state = "IDLE"
        self.since_s = 0.0
        self.ref_from_m = args.gap_landed_m
        self.request_id = 0
        self.counter = 0
        self.n_abs: int | None = None
        self.dt = 1.0 / args.rate_hz
        self.pending_left: tuple[int, dict[str, float]] | None = None
        self.pending_right: tuple[int, dict[str, float]] | None = None
        self.e_prev = [0.0] * self.n_magnets
        self.d = [0.0] * self.n_magnets
        self.was_active = [False] * self.n_magnets
        self.beta = -math.expm1(-2 * math.pi * args.cutoff_hz * self.dt)
        self.sequence = 0
        self.stop = False

    # --- time and state -----------------------------------------------------------------------------
    def bench_time(self, counter: int) -> float:
        """Absolute bench time of a 16-bit SYNC counter (unwrapped against the last one)."""
        if self.n_abs is None:
            self.n_abs = counter
        else:
            delta = (counter - self.n_abs) % 65536
            self.n_abs += delta - 65536 if delta >= 32768 else delta
        return self.n_abs * self.dt

    def reference(self, t: float) -> float:
        a = self.args
        if self.state == "LIFTING" or self.state == "LANDING":
            s = min(1.0, max(0.0, (t - self.since_s) / a.lift_s))
            target = a.gap_nom_m if self.state == "LIFTING" else a.gap_landed_m
            return self.ref_from_m + (target - self.ref_from_m) * (1 - math.cos(math.pi * s)) / 2
        return a.gap_nom_m if self.state == "LEVITATING" else a.gap_landed_m

    def set_state(self, bus: can.BusABC, state: str, t: float) -> None:
        if state != self.state:
            self.state = state
            self.since_s = t
            self.send_status(bus)

    def advance_state(self, bus: can.BusABC, t: float) -> None:
        a = self.args
        if self.state == "LIFTING" and t >= self.since_s + a.lift_s:
            self.set_state(bus, "LEVITATING", t)
        elif self.state == "LANDING" and t >= self.since_s + a.lift_s + a.coil_off_s:
            self.set_state(bus, "IDLE", t)

    def coil_scale(self, t: float) -> float:
        a = self.args
        if self.state != "LANDING":
            return 1.0
        return 1.0 - min(1.0, max(0.0, (t - self.since_s - a.lift_s) / a.coil_off_s))

    # --- frames ------------------------------------------------------------------------------------
    def send(self, bus: can.BusABC, name: str, signals: dict[str, float], *, strict: bool = True) -> None:
        m = self.msg[name]
        data = m.encode(signals, strict=strict)
        bus.send(can.Message(arbitration_id=m.frame_id, data=data, is_extended_id=False, is_fd=bool(m.is_fd),
                             bitrate_switch=bool(m.is_fd)))

    def send_status(self, bus: can.BusABC) -> None:
        self.send(bus, "CONTROLLER_STATUS", {"state": self.state_code[self.state], "fault_code": 0,
                                             "counter": self.counter, "request_id": self.request_id,
                                             "deadline_misses": 0})

    def send_heartbeat(self, bus: can.BusABC) -> None:
        self.sequence = (self.sequence + 1) % 256
        self.send(bus, "HEARTBEAT_CONTROLLER", {"state": self.node_state["OPERATIONAL"], "fault_bits": 0,
                                                "sequence": self.sequence})

    def on_frame(self, bus: can.BusABC, frame: can.Message) -> None:
        m = self.ids.get(frame.arbitration_id)
        if m is None or frame.is_extended_id:
            return
        if m.name == "SYNC":
            self.dt = self.decode(m, frame)["period_us"] * 1e-6 or self.dt
        elif m.name in ("GAP_LEFT", "GAP_RIGHT"):
            values = self.decode(m, frame)
            entry = (int(values["counter"]), values)
            if m.name == "GAP_LEFT":
                self.pending_left = entry
            else:
                self.pending_right = entry
            left, right = self.pending_left, self.pending_right
            if left is not None and right is not None and left[0] == right[0]:
                self.pending_left = self.pending_right = None
                self.control(bus, left[0], left[1], right[1])
        elif m.name == "BENCH_CMD":
            self.on_request(bus, self.decode(m, frame))

    @staticmethod
    def decode(m: cantools.database.can.Message, frame: can.Message) -> dict[str, float]:
        return m.decode(bytes(frame.data), decode_choices=False, scaling=True)  # type: ignore[return-value]

    def on_request(self, bus: can.BusABC, values: dict[str, float]) -> None:
        command = int(values["command"])
        self.request_id = int(values["request_id"])
        t = (self.n_abs + 1) * self.dt if self.n_abs is not None else 0.0     # takes effect from the next period
        if command == self.command["LEVITATE"] and self.state == "IDLE":
            self.ref_from_m = self.args.gap_landed_m
            self.set_state(bus, "LIFTING", t)
        elif command == self.command["LAND"] and self.state in ("LIFTING", "LEVITATING"):
            self.ref_from_m = self.reference(t)
            self.set_state(bus, "LANDING", t)
        elif command == self.command["STOP"]:
            self.send(bus, "COIL_CMD", {"counter": self.counter, "enable": 0,
                                        **{f"current_{k:02d}": 0.0 for k in range(self.n_magnets)}})
            self.state = "IDLE"
            self.stop = True
        self.send_status(bus)

    def control(self, bus: can.BusABC, counter: int, left: dict[str, float], right: dict[str, float]) -> None:
        a = self.args
        t = self.bench_time(counter)
        if a.die_after_s is not None and t >= a.die_after_s:
            print(f"dut: dying at bench time {t:.3f} s (--die-after-s)", file=sys.stderr, flush=True)
            os._exit(0)
        if a.mute_after_s is not None and t >= a.mute_after_s:
            return                   # (alive, heartbeats and all, but no more commands)
        self.counter = counter
        self.advance_state(bus, t)
        gaps: list[float | None] = []
        for side in (left, right):
            mask = int(side["valid_mask"])
            gaps += [side[f"gap_{j}"] if mask >> j & 1 else None for j in range(self.per_side)]
        energised = self.state in ("LIFTING", "LEVITATING", "LANDING")
        currents = [0.0] * self.n_magnets
        active = [g is not None for g in gaps]
        n_active = sum(active)
        if energised and n_active:
            r = self.reference(t)
            bias = r * math.sqrt(a.mass_kg * a.gravity_m_s2 / (n_active * a.k_mag))
            scale = self.coil_scale(t)
            for k, g in enumerate(gaps):
                if g is None:
                    self.was_active[k] = False
                    self.d[k] = 0.0
                    continue
                e = g - r
                if not self.was_active[k]:
                    self.e_prev[k] = e
                self.d[k] += self.beta * ((e - self.e_prev[k]) / self.dt - self.d[k])
                self.e_prev[k] = e
                self.was_active[k] = True
                i = (bias + a.kp * e + a.kd * self.d[k]) * scale
                currents[k] = min(a.current_max_a, max(0.0, i))
        else:
            self.was_active = [False] * self.n_magnets
            self.d = [0.0] * self.n_magnets
        # (strict range checks cost more than the rest of the period's work; the currents are clamped above)
        self.send(bus, "COIL_CMD", {"counter": counter, "enable": 1 if energised else 0,
                                    **{f"current_{k:02d}": currents[k] for k in range(self.n_magnets)}}, strict=False)

    # --- the loop -----------------------------------------------------------------------------------
    def run(self, bus: can.BusABC) -> int:
        next_beat = next_status = time.monotonic()
        while not self.stop:
            now = time.monotonic()
            if now >= next_beat:
                next_beat = now + HEARTBEAT_S
                self.send_heartbeat(bus)
            if now >= next_status:
                next_status = now + STATUS_S
                self.send_status(bus)
            try:
                frame = bus.recv(timeout=min(next_beat, next_status) - now)
            except can.CanError as exc:
                print(f"dut: the bus is gone: {exc}", file=sys.stderr, flush=True)
                return 0
            if frame is not None:
                self.on_frame(bus, frame)
        return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dbc", required=True, help="the rig's DBC (drivers/tray.dbc)")
    p.add_argument("--interface", required=True, help="python-can interface: remote, socketcan, ...")
    p.add_argument("--channel", required=True, help="ws://127.0.0.1:PORT/ (remote), can0 (socketcan), ...")
    p.add_argument("--rate-hz", type=float, default=1000.0, help="control rate until the first SYNC says it")
    p.add_argument("--mass-kg", type=float, default=60.0)
    p.add_argument("--gravity-m-s2", type=float, default=9.81)
    p.add_argument("--k-mag", type=float, default=0.41e-3, help="magnet constant K [N m^2/A^2], f = K (i/gap)^2")
    p.add_argument("--gap-nom-m", type=float, default=5e-3)
    p.add_argument("--gap-landed-m", type=float, default=10e-3)
    p.add_argument("--lift-s", type=float, default=1.5, help="cosine ramp of LEVITATE and LAND")
    p.add_argument("--coil-off-s", type=float, default=0.2, help="coil-off ramp at the end of LAND")
    p.add_argument("--kp", type=float, default=1500.0, help="A/m")
    p.add_argument("--kd", type=float, default=10.0, help="A s/m")
    p.add_argument("--cutoff-hz", type=float, default=150.0, help="derivative low-pass")
    p.add_argument("--current-max-a", type=float, default=8.0)
    p.add_argument("--sched-fifo", type=int, default=0, help="SCHED_FIFO priority (0: the default policy)")
    p.add_argument("--die-after-s", type=float, default=None, help="stop answering at this bench time")
    p.add_argument("--mute-after-s", type=float, default=None, help="stop sending COIL_CMD at this bench time "
                   "(heartbeats go on)")
    args = p.parse_args(argv)
    db = cantools.database.load_file(args.dbc)
    assert isinstance(db, cantools.database.can.Database)
    bus = can.Bus(interface=args.interface, channel=args.channel, fd=True, receive_own_messages=False)
    print(f"dut: up on {args.interface} {args.channel}", file=sys.stderr, flush=True)
    if args.sched_fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.sched_fifo))
        except (OSError, AttributeError) as exc:
            print(f"dut: SCHED_FIFO refused ({exc}); the default policy", file=sys.stderr, flush=True)
    gc.collect()
    gc.freeze()
    gc.disable()          # (a control loop: no collector pauses; the per-period work makes no cycles)
    try:
        return PdDut(db, args).run(bus)
    finally:
        bus.shutdown()


if __name__ == "__main__":
    sys.exit(main())
