"""Typed bench configuration, loaded from TOML and validated at the edge.

Every field carries its unit in its name (SI unless the name says ``_mm``, ``_um``, ``_ms``) and its
valid range in the field metadata (``lo``/``hi``, inclusive unless ``lo_open``/``hi_open``) or its
allowed choices (``Literal`` type; with a ``check`` too, a value the check accepts: a plugin control law); a
string field may name a ``check`` (:data:`CHECKS`: an IP address,
a readable file, a Rerun URL) that its value must pass. Checks of the machine (a file exists) run with the
rest of the validation unless ``load_config(check_environment=False)`` (a replay of an old run's
configuration). Configs are frozen: build a new one with :func:`load_config`.
"""

from __future__ import annotations

import difflib
import ipaddress
import math
import numbers
import os
import re
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal, get_args, get_origin, get_type_hints
from urllib.parse import urlsplit

from plantsim.clock import OverrunPolicy

ControllerKind = Literal["pd", "proposed", "pose", "pose-qp", "local-integrators"]
"""The shipped controller kinds (``controller.kind`` also takes a plugin law: controller.laws)."""
Level = Literal["mil", "sil", "hil"]
Interface = Literal["remote", "virtual", "socketcan", "udp_multicast"]
Clock = Literal["lockstep", "realtime"]
HubServer = Literal["auto", "hosted", "fast", "can-remote"]
TelemetryMode = Literal["peer"]
Viewer = Literal["none", "spawn", "serve", "connect"]
Rig = Literal["tray", "ems"]
"""The shipped rigs (``rig`` also takes a rig another package adds: bench.rigs)."""
EmsDesign = Literal["fl", "linear", "fl-i", "linear-i", "pid"]
EmsGains = Literal["butterworth", "explicit"]
FaultKindName = Literal["sensor-lost", "sensor-stuck", "sensor-noisy", "sensor-bias", "coil-trip", "coil-stuck",
                        "encoder-lost", "frame-drop", "frame-delay", "frame-corrupt", "bus-silent"]
FaultState = Literal["hover", "travel", "landing"]
DutKind = Literal["bench", "external"]
BusLog = Literal["blf", "candump", "none"]


def _rng(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
         hi_open: bool = False, doc: str = "") -> dict[str, Any]:
    return {"lo": lo, "hi": hi, "lo_open": lo_open, "hi_open": hi_open, "doc": doc}


@dataclass(frozen=True)
class ControllerConfig:
    """Which control law runs and its gains (docs/physics.md section 1, Controllers)."""

    kind: ControllerKind = field(default="proposed", metadata={
        "check": "control_law",        # (besides the shipped choices: a plugin law, controller.laws)
        "doc": "pd | proposed | pose | pose-qp (pose loops on an allocation within the coil limits) | "
               "local-integrators; or a control law from another package: an entry point of group "
               "maglev_bench.control_laws, or 'package.module:Class' (docs/control-laws.md)"})
    kp_a_per_m: float = field(default=1500.0,
                              metadata=_rng(0.0, 1e5, lo_open=True, doc="PD proportional gain"))
    kd_a_s_per_m: float = field(default=10.0, metadata=_rng(0.0, 1e3, doc="PD derivative gain"))
    derivative_cutoff_hz: float = field(default=150.0, metadata=_rng(1.0, 1e4, doc="derivative low-pass"))
    ki_heave_n_per_m_s: float = field(default=1.42e5,
                                      metadata=_rng(0.0, 1e8, doc="pose: height integral gain"))
    ki_roll_per_rad_s: float = field(default=484.0, metadata=_rng(0.0, 1e6, doc="pose: roll integral gain"))
    ki_pitch_n_per_rad_s: float = field(default=3.84e4,
                                        metadata=_rng(0.0, 1e8, doc="pose: pitch integral gain"))
    pose_release_s: float = field(default=0.5, metadata=_rng(0.0, 10.0, doc=(
        "pose control off: the virtual inputs ramp from the pose loops' last output to the plain allocation's "
        "over this long (bumpless; 0 steps them)")))
    ki_local_a_per_m_s: float = field(default=3.0e4,
                                      metadata=_rng(0.0, 1e8, doc="per-magnet integrator gain"))
    alpha_max: float = field(default=0.5, metadata=_rng(0.0, 0.9, doc=(
        "pose: roll split clamp |alpha| (pose-qp clamps at the geometry's wrench bound, |alpha| <= 1)")))
    fq_max_fraction: float = field(default=0.45, metadata=_rng(0.0, 0.5, doc=(
        "pose: |F_q| <= this * F (1-|alpha|) (pose-qp: |F_q| <= 1.5 F, the geometry's bound)")))
    edge_hysteresis_m: float = field(default=0.002, metadata=_rng(0.0, 0.05, doc="active-set switching band"))
    lift_duration_s: float = field(default=1.5, metadata=_rng(0.1, 10.0, doc="cosine gap ramp for lift/land"))
    trip_load_kg: float = field(default=30.0, metadata=_rng(0.0, 100.0, doc=(
        "instability trip: the heaviest load anywhere on the tray whose errors it must tolerate (the model's "
        "envelope; 0: the tightest trip, no load explained)")))
    trip_margin: float = field(default=1.25, metadata=_rng(1.0, 10.0, doc=(
        "instability trip: factor on the model's error envelope (linearisation, clipping, travel)")))
    trip_min_gap_m: float = field(default=2e-3, metadata=_rng(0.5e-3, 4.5e-3, doc=(
        "instability trip: a measured gap that, switched off now, would close below this trips, whatever the "
        "envelope (the magnet faces)")))
    qp_headroom_a: float = field(default=0.1, metadata=_rng(0.0, 10.0, doc=(
        "pose-qp: bias currents within [this, tray.current_max_a - this] (PD authority kept both ways); "
        "below half the current limit")))


@dataclass(frozen=True)
class ControlConfig:
    """Sampling of the control loop."""

    rate_hz: float = field(default=1000.0, metadata=_rng(50.0, 20000.0, doc="control and estimator rate"))
    delay_samples: int = field(default=1, metadata=_rng(0, 10, doc="periods from sample to command"))
    allow_unstable: bool = field(default=False, metadata={"doc": (
        "lift even when the stability check before energising finds the loop unstable (to watch it fail)")})


@dataclass(frozen=True)
class TrayConfig:
    """The levitated tray (docs/physics.md section 1, Parameters)."""

    mass_kg: float = field(default=60.0, metadata=_rng(1.0, 500.0, doc="tray mass"))
    k_mag_n_m2_per_a2: float = field(default=0.41e-3, metadata=_rng(0.0, 1.0, lo_open=True, doc="K_mag"))
    current_max_a: float = field(default=8.0, metadata=_rng(0.1, 100.0, doc="coil driver limit"))
    coil_bandwidth_hz: float = field(default=300.0, metadata=_rng(1.0, 1e5, doc="current loop bandwidth"))


@dataclass(frozen=True)
class LoadConfig:
    """Point load on the tray, position relative to the tray centre O."""

    mass_kg: float = field(default=0.0, metadata=_rng(0.0, 30.0, doc="point load mass"))
    x_m: float = field(default=0.0, metadata=_rng(-0.5, 0.5, doc="load x on tray"))
    y_m: float = field(default=0.0, metadata=_rng(-0.5, 0.5, doc="load y on tray"))


@dataclass(frozen=True)
class SensorConfig:
    """Gap and x-position sensors."""

    noise_um: float = field(default=2.0, metadata=_rng(0.0, 100.0, doc="gap noise rms"))
    bias_um: float = field(default=20.0, metadata=_rng(0.0, 200.0, doc="gap bias bound (uniform +-)"))
    seed: int = field(default=1, metadata=_rng(0, 2**32 - 1, doc="noise and bias seed"))
    x_noise_mm: float = field(default=0.1, metadata=_rng(0.0, 10.0, doc="x position noise rms"))


@dataclass(frozen=True)
class EstimatorConfig:
    """Kalman filter tuning."""

    r_um: float = field(default=5.0, metadata=_rng(0.1, 1000.0, lo_open=True, doc="measurement std"))
    observer_hz: float = field(default=60.0, metadata=_rng(1.0, 1000.0, doc="white-accel observer bandwidth"))


@dataclass(frozen=True)
class TravelConfig:
    """Minimum-jerk move of the tray centre (S2 of docs/physics.md, Scenarios)."""

    distance_m: float = field(default=0.5, metadata=_rng(-0.125, 1.625, doc=(
        "move length from x_cg = 0; the track span where every position within L/2 of the tray centre has a "
        "magnet (procedures.travel.travel_span_m)")))
    start_s: float = field(default=3.09, metadata=_rng(0.0, 600.0, doc="move start (bench time)"))
    duration_s: float = field(default=6.43, metadata=_rng(0.1, 600.0, doc="move duration"))
    lift_s: float = field(default=1.0, metadata=_rng(0.0, 600.0, doc="lift command time (bench time)"))
    settle_after_s: float = field(default=1.0, metadata=_rng(0.0, 60.0, doc="hold after the move, then land"))
    max_speed_m_s: float = field(default=1.5, metadata=_rng(0.0, 10.0, lo_open=True, doc=(
        "the travel drive's peak speed: the move's 15/8 |distance| / duration must not exceed it")))
    max_accel_m_s2: float = field(default=5.0, metadata=_rng(0.0, 100.0, lo_open=True, doc=(
        "the travel drive's peak acceleration: the move's 10/sqrt(3) |distance| / duration^2 must not exceed it")))
    pose_control: bool = field(default=False, metadata={"doc": (
        "pose kinds: pose control on from the lift (the load's tilt levelled before and during the move; "
        "travel.start_s then at least 15 s after levitation), else off")})


@dataclass(frozen=True)
class LevitationConfig:
    """Schedule of the levitation procedure (S1 of docs/physics.md, Scenarios)."""

    lift_s: float = field(default=1.0, metadata=_rng(0.0, 600.0, doc="lift command time (bench time)"))
    hold_s: float = field(default=3.0, metadata=_rng(0.5, 600.0, doc="hover time after the lift ramp"))
    settle_band_um: float = field(default=10.0, metadata=_rng(0.1, 1000.0, doc="settled: |z - z_final| band"))


@dataclass(frozen=True)
class EccentricConfig:
    """Schedule of the eccentric-load procedure (S3 of docs/physics.md, Scenarios); the load itself is [load]."""

    lift_s: float = field(default=2.0, metadata=_rng(0.0, 600.0, doc="lift command time"))
    pose_on_s: float = field(default=9.0, metadata=_rng(0.0, 600.0, doc="pose control on"))
    pose_off_s: float = field(default=38.0, metadata=_rng(0.0, 600.0, doc="pose control off"))
    land_s: float = field(default=42.0, metadata=_rng(0.0, 600.0, doc="land command"))
    end_s: float = field(default=45.0, metadata=_rng(0.0, 600.0, doc="end of the run"))


@dataclass(frozen=True)
class FaultSection:
    """The fault-injection procedure: one fault of any kind, on any channel, at any time of a bench state.

    Which channels and values a kind takes is the command plane's (``bench/command_plane.py``); the
    procedure checks them before the run."""

    kind: FaultKindName = field(default="sensor-lost", metadata={
        "doc": "the injected fault (FAULT_CMD kind): sensor-lost | sensor-stuck | sensor-noisy | sensor-bias | "
               "coil-trip | coil-stuck | encoder-lost | frame-drop | frame-delay | frame-corrupt | bus-silent"})
    channel: int = field(default=0, metadata=_rng(0, 19, doc=(
        "sensor 0-19 (L#1..L#10, R#1..R#10), coil driver side 0/1, or sample frame 0-3; ignored by kinds "
        "without a channel")))
    value: int = field(default=0, metadata=_rng(-5000, 30000, doc=(
        "the fault's value where its kind takes one (um rms, um, frames, periods or ms); 0 otherwise")))
    state: FaultState = field(default="hover", metadata={
        "doc": "bench state when the fault comes: hover | travel (during the move) | landing (during the ramp)"})
    at_s: float = field(default=0.5, metadata=_rng(0.0, 600.0, doc="seconds into that state when the fault comes"))
    hold_s: float = field(default=0.3, metadata=_rng(0.0, 60.0, doc=(
        "the fault is cleared after this long (0: never cleared)")))
    observe_s: float = field(default=3.0, metadata=_rng(0.5, 60.0, doc=(
        "observation after the fault before the bench lands a tray that is still up")))


@dataclass(frozen=True)
class BusSection:
    """The CAN transport and the clock of the CAN levels (``sil``, ``hil``)."""

    interface: Interface = field(default="remote", metadata={
        "check": "can_interface",      # (besides the bench's own transports: any python-can interface)
        "doc": "remote (embedded hub) | virtual (one process) | socketcan | udp_multicast (tests) | any python-can "
               "interface: pcan, kvaser, vector, slcan, socketcand, gs_usb, ..."})
    channel: str = field(default="", metadata={"doc": "hub URL (empty: the bench starts one), vcan0, ..."})
    clock: Clock = field(default="lockstep", metadata={"doc": "lockstep (deterministic) | realtime"})
    log: BusLog = field(default="blf", metadata={"doc": (
        "the run's CAN log, every frame of the bus: blf (DIR/can.blf, compressed) | candump (DIR/can.log, text) "
        "| none; maglev-bench replay reads either")})
    hub_server: HubServer = field(default="auto", metadata={
        "doc": "embedded hub: auto (hosted at sil, fast at hil) | hosted (in the plant emulator's process, sil "
               "only: each exchange wakes two processes, not four) | fast (a process of its own, one-thread server "
               "of python-can-remote's protocol) | can-remote (python-can-remote's own server)"})
    hub_token_file: str = field(default="", metadata={
        "doc": "remote: file holding the hub's client token (mode 0600); the bench writes it for its embedded hub, "
               "set it for a hub of your own in bus.channel"})
    step_timeout_s: float = field(default=2.0, metadata=_rng(0.01, 60.0, doc="lockstep: max wait for a frame"))
    fd: bool = field(default=True, metadata={"doc": "CAN FD (python-can interfaces: passed to can.Bus)"})
    bitrate: int = field(default=1_000_000, metadata=_rng(10_000, 1_000_000, doc=(
        "python-can interfaces: the nominal bitrate [bit/s], passed to can.Bus")))
    data_bitrate: int = field(default=5_000_000, metadata=_rng(10_000, 12_000_000, doc=(
        "python-can interfaces: the CAN FD data bitrate [bit/s], passed to can.Bus")))
    timing: str = field(default="", metadata={"check": "can_timing", "doc": (
        "python-can interfaces: bit timing, f_clock=..,brp=..,tseg1=..,tseg2=..,sjw=.. (CAN 2.0) or f_clock, "
        "nom_brp, nom_tseg1, nom_tseg2, nom_sjw, data_brp, data_tseg1, data_tseg2, data_sjw (CAN FD); empty: the "
        "bitrates")})


@dataclass(frozen=True)
class DutSection:
    """The controller under test: the bench's own controller process, or an external node on the bus that
    speaks ``drivers/tray.dbc`` (another process, another language, a microcontroller; ``docs/dut.md``)."""

    kind: DutKind = field(default="bench", metadata={
        "doc": "bench (the bench's controller process) | external (any node on the bus: docs/dut.md)"})
    name: str = field(default="", metadata={"check": "dut_name", "doc": (
        "external: the controller's identity, recorded as the record's dut_id (letters, digits, . _ - :)")})
    heartbeat_timeout_s: float = field(default=10.0, metadata=_rng(0.1, 600.0, doc=(
        "external: the bench's start waits this long for HEARTBEAT_CONTROLLER")))
    answer_timeout_s: float = field(default=2.0, metadata=_rng(0.001, 60.0, doc=(
        "external, lockstep: wall time the bench waits for a period's COIL_CMD (then: a missed period)")))
    lost_after_s: float = field(default=0.5, metadata=_rng(0.05, 60.0, doc=(
        "external: no heartbeat (or, in real time, no COIL_CMD) for this long = stopped answering")))


@dataclass(frozen=True)
class RealtimeSection:
    """Scheduling of the bench's processes in ``bus.clock = "realtime"`` (``bench/rt.py``): SCHED_FIFO and
    CPU affinity where the kernel permits them (refused: a note in the process's log, the run goes on)."""

    sched_fifo: bool = field(default=True, metadata={
        "doc": "realtime clock: controller, emulator and hub under SCHED_FIFO (needs CAP_SYS_NICE or root)"})
    priority: int = field(default=50, metadata=_rng(1, 98, doc="SCHED_FIFO priority of the loops (hub: one less)"))
    controller_cpu: int = field(default=0, metadata=_rng(-1, 1023, doc="CPU for the controller (-1: any)"))
    plant_cpu: int = field(default=1, metadata=_rng(-1, 1023, doc="CPU for the plant emulator (-1: any)"))
    hub_cpu: int = field(default=-1, metadata=_rng(-1, 1023, doc=(
        "CPU for an embedded hub in a process of its own, bus.hub_server = fast | can-remote (-1: any; a hosted "
        "hub runs on the emulator's)")))
    lockstep: bool = field(default=False, metadata={"doc": "apply the same policy in lockstep runs too"})
    hub_fifo: bool = field(default=True, metadata={"doc": "with sched_fifo: the hub under SCHED_FIFO too"})
    spin_s: float = field(default=0.2e-3, metadata=_rng(0.0, 1e-3, doc=(
        "realtime clock: the controller busy-waits this last part before each SYNC (sleeps before it)")))
    emulator_overrun: OverrunPolicy = field(default="pause", metadata={"doc": (
        "realtime clock: when the plant emulator was not scheduled for more than overrun_periods, pause (the "
        "plant time waits, as a fixed-step real-time simulator's does) | run-on (integrate through the gap); "
        "counted either way in DIR/plant_overruns.json")})
    overrun_periods: float = field(default=3.0, metadata=_rng(1.5, 1000.0, doc=(
        "realtime clock: an emulator loop gap longer than this many control periods is an overrun")))


@dataclass(frozen=True)
class TelemetryConfig:
    """Zenoh telemetry and command plane, and the Rerun recorder (docs/telemetry.md; README "Telemetry")."""

    enabled: bool = field(default=True, metadata={
        "doc": "CAN levels: publish telemetry, serve commands over Zenoh, record DIR/telemetry.rrd"})
    bench_id: str = field(default="bench1", metadata={
        "doc": "the <bench-id> of the key expressions maglev/<bench-id>/<node>/<topic>",
        "pattern": r"[A-Za-z0-9_-]{1,32}"})
    mode: TelemetryMode = field(default="peer", metadata={
        "doc": "peer: the bench is a Zenoh peer, its processes and tools are its clients (the only mode; join a "
               "lab's router with telemetry.connect)"})
    listen_host: str = field(default="127.0.0.1", metadata={
        "doc": "address the bench's Zenoh endpoint listens on (loopback unless a lab network needs it)",
        "check": "ip_address"})
    listen_port: int = field(default=0, metadata=_rng(0, 65535, doc=(
        "bench endpoint port; 0: any free one for a run (see DIR/telemetry.json), 7457 for `up`")))
    connect: str = field(default="", metadata={
        "doc": "router endpoint for multi-machine use, tcp/HOST:PORT or tls/HOST:PORT (with tls_root_ca_file; "
               "needed with authentication); empty: none",
        "pattern": r"|(tcp|tls)/[A-Za-z0-9.:\[\]-]+:[0-9]{1,5}"})
    batch_s: float = field(default=0.05, metadata=_rng(0.005, 1.0, doc="high-rate topics: one message per"))
    record: bool = field(default=True, metadata={"doc": "run the recorder: DIR/telemetry.rrd"})
    viewer: Viewer = field(default="none", metadata={"doc": "none | spawn (native) | serve (gRPC + web) | connect"})
    viewer_url: str = field(default="", metadata={
        "doc": "viewer=connect: the viewer's gRPC URL, e.g. rerun+http://127.0.0.1:9876/proxy", "check": "rerun_url"})
    viewer_port: int = field(default=9876, metadata=_rng(1, 65535, doc="viewer=spawn|serve: the viewer's gRPC port"))
    web_viewer_port: int = field(default=9090, metadata=_rng(1, 65535, doc="viewer=serve: the web viewer's port"))
    scene_rate_hz: float = field(default=50.0, metadata=_rng(1.0, 1000.0, doc="3D view update rate"))
    viewer_rate_hz: float = field(default=50.0, metadata=_rng(1.0, 1000.0, doc=(
        "live viewer: scalar samples per second it gets")))
    record_rate_hz: float = field(default=100.0, metadata=_rng(1.0, 100000.0, doc=(
        "DIR/telemetry.rrd: scalar samples per second of the per-period signals (at or above the control rate: "
        "every period; events, status, loop timing and the scene stay whole; trace.parquet keeps every "
        "period, `maglev-bench export DIR --format rrd` makes a full-rate recording of it)")))
    viewer_linger_s: float = field(default=-1.0, metadata=_rng(-1.0, 86400.0, doc=(
        "`run`/`up --viewer serve`: keep serving this long after the bench stopped (-1: until Ctrl-C, 0: stop "
        "with it)")))
    auth_user: str = field(default="", metadata={
        "doc": "Zenoh user/password authentication: this bench's user name (empty: authentication off)",
        "pattern": r"|[A-Za-z0-9_.-]{1,64}"})
    auth_password_file: str = field(default="", metadata={
        "doc": "file holding this bench's Zenoh password (one line, mode 0600; keep it out of the config and the "
               "record)"})
    auth_dictionary_file: str = field(default="", metadata={
        "doc": "Zenoh credentials the bench accepts, one user:password per line (the bench endpoint refuses "
               "any client without a matching pair; readable by its owner only)"})
    acl_readonly_users: str = field(default="", metadata={
        "doc": "with auth_dictionary_file: comma-separated users that may only watch (their commands are denied); "
               "every other user of the dictionary may command, under its own name",
        "pattern": r"|[A-Za-z0-9_.,-]{1,512}"})
    tls_root_ca_file: str = field(default="", metadata={
        "doc": "PEM file of the CA that signed the certificate of a tls/ endpoint this connects to (a router)"})
    tls_cert_file: str = field(default="", metadata={
        "doc": "python -m bench.router on a tls/ endpoint: its certificate (PEM, signed by that CA)"})
    tls_key_file: str = field(default="", metadata={
        "doc": "python -m bench.router on a tls/ endpoint: its private key (PEM, readable by its owner only)"})


@dataclass(frozen=True)
class EmsConfig:
    """The single EMS magnet rig (docs/physics.md section 2): plant, design and scenario values."""

    design: EmsDesign = field(default="fl", metadata={
        "doc": "fl (feedback linearization) | linear (same law linearised at z0, I0) | fl-i | linear-i "
               "(integral variants) | pid (gap-only PID to voltage)"})
    mass_kg: float = field(default=4.39, metadata=_rng(0.1, 100.0, doc="nominal magnet+load mass"))
    resistance_ohm: float = field(default=7.0, metadata=_rng(0.0, 1e3, lo_open=True, doc="coil resistance R"))
    inductance_nom_h: float = field(default=0.1, metadata=_rng(0.0, 10.0, lo_open=True, doc="L0 = L(z0)"))
    current_nom_a: float = field(default=5.0, metadata=_rng(0.0, 100.0, lo_open=True, doc="I0 at z0"))
    supply_limited: bool = field(default=False, metadata={"doc": "clip the coil voltage to +-supply_v"})
    supply_v: float = field(default=42.0, metadata=_rng(0.0, 1e4, lo_open=True, doc="driver supply voltage"))
    gains: EmsGains = field(default="butterworth", metadata={
        "doc": "butterworth (poles at pole_radius_rad_per_s) | explicit (explicit_k* below)"})
    pole_radius_rad_per_s: float = field(default=60.0, metadata=_rng(1.0, 2000.0, doc="Butterworth radius"))
    explicit_kp: float = field(default=216000.0, metadata=_rng(doc="explicit gains: kP [1/s^3]"))
    explicit_kv: float = field(default=7200.0, metadata=_rng(doc="explicit gains: kV [1/s^2]"))
    explicit_ka: float = field(default=120.0, metadata=_rng(doc="explicit gains: kA [1/s]"))
    explicit_ki: float = field(default=0.0, metadata=_rng(doc="explicit gains: kI [1/s^4] (integral designs)"))
    observer_rad_per_s: float = field(default=300.0, metadata=_rng(1.0, 5000.0, doc="velocity observer poles"))
    gap_noise_um: float = field(default=0.0, metadata=_rng(0.0, 100.0, doc="gap sensor noise rms"))
    current_noise_ma: float = field(default=0.0, metadata=_rng(0.0, 1000.0, doc="current sensor noise rms"))
    mass_after_kg: float = field(default=6.43, metadata=_rng(0.1, 100.0, doc="ems-mass-step: mass after"))
    mass_step_s: float = field(default=0.1, metadata=_rng(0.0, 60.0, doc="ems-mass-step: step time"))
    bump_mm: float = field(default=0.5, metadata=_rng(0.0, 5.0, doc="ems-rail-bump: rail protrusion"))
    bump_start_s: float = field(default=0.20, metadata=_rng(0.0, 60.0, doc="ems-rail-bump: start"))
    bump_end_s: float = field(default=0.24, metadata=_rng(0.0, 60.0, doc="ems-rail-bump: end"))
    run_s: float = field(default=1.0, metadata=_rng(0.05, 60.0, doc="length of each scenario run"))
    settle_band_um: float = field(default=10.0, metadata=_rng(0.1, 1000.0, doc="settled: |z - z0| band"))
    roa_min_mm: float = field(default=-24.0, metadata=_rng(-27.0, 0.0, doc="region of attraction: lowest offset"))
    roa_max_mm: float = field(default=10.0, metadata=_rng(0.0, 10.9, doc="region of attraction: highest offset"))
    roa_step_mm: float = field(default=1.0, metadata=_rng(0.1, 20.0, doc="region of attraction: grid step"))
    roa_run_s: float = field(default=1.0, metadata=_rng(0.05, 10.0, doc="region of attraction: run per point"))
    release_offset_mm: float = field(default=6.0, metadata=_rng(-27.0, 10.9, doc=(
        "ems-release: the initial offset from z0 the magnet is released at (negative: nearer the rail)")))


@dataclass(frozen=True)
class BenchConfig:
    """The whole bench."""

    level: Level = field(default="sil", metadata={"doc": "mil (in-process) | sil (emulator over CAN) | hil"})
    rig: Rig = field(default="tray", metadata={
        "check": "rig",                # (besides the shipped rigs: one an entry point adds, bench.rigs)
        "doc": "tray (Ahn) | ems (Seo's single magnet; EMS procedures select it themselves); or a rig from "
               "another package: an entry point of group maglev_bench.rigs (docs/architecture.md)"})
    bus: BusSection = field(default_factory=BusSection)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    tray: TrayConfig = field(default_factory=TrayConfig)
    load: LoadConfig = field(default_factory=LoadConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    travel: TravelConfig = field(default_factory=TravelConfig)
    levitation: LevitationConfig = field(default_factory=LevitationConfig)
    eccentric: EccentricConfig = field(default_factory=EccentricConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    rt: RealtimeSection = field(default_factory=RealtimeSection)
    ems: EmsConfig = field(default_factory=EmsConfig)
    fault: FaultSection = field(default_factory=FaultSection)
    dut: DutSection = field(default_factory=DutSection)


# --------------------------------------------------------------------------------------------------
# Loader: defaults < base < TOML file < "dotted.key=VALUE" overrides, validated against the dataclasses.
# Everything below is pure: the schema is derived from the dataclasses on each call, nothing is cached.
# --------------------------------------------------------------------------------------------------


def _ip_address(value: str) -> str | None:
    if value == "localhost":
        return None
    try:
        ipaddress.ip_address(value)
    except ValueError:
        return "expected an IP address (e.g. 127.0.0.1, 10.0.0.5, ::1) or 'localhost'"
    return None


def _readable_file(value: str) -> str | None:
    if not value:
        return None
    path = Path(value).expanduser()
    if not path.exists():
        return "no such file; expected the path of a readable file"
    if not path.is_file():
        return "not a regular file; expected the path of a readable file"
    if not os.access(path, os.R_OK):
        return "not readable (permission denied); expected the path of a readable file"
    return None


def _rerun_url(value: str) -> str | None:
    if not value:
        return None
    expected = "expected a Rerun gRPC URL such as rerun+http://127.0.0.1:9876/proxy"
    try:
        url = urlsplit(value)
        port = url.port
    except ValueError:
        return expected
    if url.scheme not in ("rerun", "rerun+http", "rerun+https") or not url.hostname or port is None or port == 0:
        return expected
    return None


@dataclass(frozen=True)
class Check:
    """A named check of a string value: returns what is wrong or None; ``environment``: it asks the machine."""

    test: Callable[[str], str | None]
    environment: bool = False


def _dut_name(value: str) -> str | None:
    if value == "" or re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._:-]{0,63}", value):
        return None
    return "expected 1-64 letters, digits, '.', '_', '-' or ':' starting with a letter or digit (e.g. 'stm32-pd-v1')"


def _can_interface(value: str) -> str | None:
    from drivers.transport import python_can_interfaces  # (python-can's list: only off the bench's own)

    if value in python_can_interfaces():
        return None
    return (f"expected remote, virtual, socketcan, udp_multicast or a python-can interface "
            f"({', '.join(python_can_interfaces())})")


def _can_timing(value: str) -> str | None:
    if not value:
        return None
    from drivers.transport import parse_timing

    try:
        parse_timing(value)
    except ValueError as exc:
        return str(exc)
    return None


def _control_law(value: str) -> str | None:
    from controller.laws import kind_problem  # (light: no numba; a plugin law is imported to check it)

    return kind_problem(value)


def _rig(value: str) -> str | None:
    from bench.rigs import rig_problem  # (light: the registry; a plugin rig's light module is imported)

    return rig_problem(value)


#: The checks a string field can name in its metadata (``"check": NAME``).
CHECKS: Mapping[str, Check] = MappingProxyType({
    "ip_address": Check(_ip_address),
    "readable_file": Check(_readable_file, environment=True),
    "rerun_url": Check(_rerun_url),
    "dut_name": Check(_dut_name),
    "control_law": Check(_control_law),
    "rig": Check(_rig),
    "can_interface": Check(_can_interface),
    "can_timing": Check(_can_timing),
})


class ConfigError(ValueError):
    """Invalid bench configuration.

    ``str(err)`` lists every problem, one per line; each names the dotted key, the offending value and
    what was expected. The individual lines are also available as :attr:`problems`.
    """

    def __init__(self, problems: str | Sequence[str]) -> None:
        self.problems: tuple[str, ...] = (problems,) if isinstance(problems, str) else tuple(problems)
        super().__init__("\n".join(self.problems))


_UNIT_TOKENS: dict[str, str] = {
    "m": "m", "mm": "mm", "um": "µm", "m2": "m²",
    "s": "s", "ms": "ms", "hz": "Hz",
    "kg": "kg", "n": "N", "a": "A", "a2": "A²", "rad": "rad",
    "samples": "samples", "v": "V", "ohm": "Ω", "h": "H",
}


def _split_unit(name: str) -> tuple[str, list[str]]:
    """``kp_a_per_m`` -> ``("kp", ["a", "per", "m"])``; the first part is never taken as a unit."""
    parts = name.split("_")
    tail: list[str] = []
    seen_per = False
    for part in reversed(parts[1:]):
        if part in _UNIT_TOKENS:
            tail.insert(0, part)
        elif part == "per" and tail and not seen_per:
            tail.insert(0, part)
            seen_per = True
        else:
            break
    return "_".join(parts[: len(parts) - len(tail)]), tail


def _unit_of(name: str) -> str:
    """Unit text from a field name's suffix.

    ``kp_a_per_m`` -> ``A/m``, ``ki_roll_per_rad_s`` -> ``1/(rad·s)``, ``alpha_max`` -> ``""``.
    """
    tail = _split_unit(name)[1]
    if not tail:
        return ""
    if "per" in tail:
        i = tail.index("per")
        num, den = tail[:i], tail[i + 1:]
    else:
        num, den = tail, []
    num_text = "·".join(_UNIT_TOKENS[t] for t in num) or "1"
    if not den:
        return num_text
    den_text = "·".join(_UNIT_TOKENS[t] for t in den)
    return f"{num_text}/({den_text})" if len(den) > 1 else f"{num_text}/{den_text}"


def _closest(word: str, names: Sequence[str]) -> str | None:
    """Closest known name to ``word`` (difflib), also matching against the name without its unit suffix."""
    best, best_score = None, 0.0
    for name in names:
        for candidate in {name, _split_unit(name)[0]}:
            score = difflib.SequenceMatcher(None, word.lower(), candidate.lower()).ratio()
            if score > best_score:
                best, best_score = name, score
    return best if best_score >= 0.6 else None


@dataclass(frozen=True)
class _Leaf:
    """One scalar field of the schema."""

    key: str  # dotted
    type: Any  # float, int, bool, str, or a Literal[...] type
    default: Any
    lo: float | None
    hi: float | None
    lo_open: bool
    hi_open: bool
    doc: str
    pattern: str | None = None   # str fields: the value must match this regular expression whole
    check: str | None = None     # str fields: the name of a check in CHECKS

    @property
    def choices(self) -> tuple[Any, ...] | None:
        return get_args(self.type) if get_origin(self.type) is Literal else None

    @property
    def unit(self) -> str:
        return _unit_of(self.key.rsplit(".", 1)[-1])

    def expected(self) -> str:
        """What a valid value looks like, e.g. ``float in (0, 100000] A/m`` or ``one of 'pd', 'pose'``."""
        choices = self.choices
        if choices is not None:
            more = {"control_law": ", or a control law (docs/control-laws.md)",
                    "rig": ", or a rig an entry point adds (docs/architecture.md)"}.get(self.check or "", "")
            return "one of " + ", ".join(repr(c) for c in choices) + more
        text = self.type.__name__
        if self.pattern is not None:
            return f"{self.doc or 'a string'} (matching {self.pattern!r})"
        if self.check is not None:
            return f"{self.doc or 'a string'} (checked: {self.check.replace('_', ' ')})"
        if self.type in (int, float) and (self.lo is not None or self.hi is not None):
            lo = "-inf" if self.lo is None else _fmt_num(self.lo)
            hi = "inf" if self.hi is None else _fmt_num(self.hi)
            left = "(" if self.lo_open or self.lo is None else "["
            right = ")" if self.hi_open or self.hi is None else "]"
            text += f" in {left}{lo}, {hi}{right}"
        unit = self.unit
        return f"{text} {unit}" if unit and self.type in (int, float) else text


# A schema node is either a leaf or a mapping of field name -> node (one per nested dataclass).
_Node = _Leaf | dict[str, "_Node"]


def _fmt_num(x: float) -> str:
    if isinstance(x, int):
        return str(x)
    if math.isfinite(x) and x.is_integer() and abs(x) < 1e7:
        return str(int(x))
    return f"{x:.12g}"


def _schema(cls: type = BenchConfig, prefix: str = "") -> dict[str, _Node]:
    hints = get_type_hints(cls)
    node: dict[str, _Node] = {}
    for f in fields(cls):
        tp = hints[f.name]
        key = prefix + f.name
        if isinstance(tp, type) and is_dataclass(tp):
            node[f.name] = _schema(tp, key + ".")
            continue
        if f.default is not MISSING:
            default = f.default
        elif f.default_factory is not MISSING:
            default = f.default_factory()
        else:  # pragma: no cover - every bench field has a default
            raise TypeError(f"{key} has no default")
        md = f.metadata
        node[f.name] = _Leaf(key, tp, default, md.get("lo"), md.get("hi"), bool(md.get("lo_open", False)),
                             bool(md.get("hi_open", False)), str(md.get("doc", "")),
                             md.get("pattern"), md.get("check"))
    return node


def _leaves(node: Mapping[str, _Node]) -> list[_Leaf]:
    out: list[_Leaf] = []
    for child in node.values():
        out.extend(_leaves(child) if isinstance(child, dict) else [child])
    return out


def _check_leaf(leaf: _Leaf, value: Any) -> tuple[Any, str | None]:
    """Return ``(converted value, None)`` or ``(None, what was expected / what is wrong)``."""
    expected = leaf.expected()
    choices = leaf.choices
    if choices is not None:
        if isinstance(value, str) and value in choices:
            return value, None
        if isinstance(value, str) and leaf.check is not None and not CHECKS[leaf.check].environment:
            # choices open to more (controller.kind: a plugin law), which the check accepts or explains
            wrong = CHECKS[leaf.check].test(value)
            return (value, None) if wrong is None else (None, wrong)
        hint = ""
        if isinstance(value, str):
            close = difflib.get_close_matches(value, [str(c) for c in choices], n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
        return None, f"expected {expected}{hint}"
    if leaf.type is bool:
        return (value, None) if isinstance(value, bool) else (None, f"expected {expected}")
    if leaf.type is str:
        if not isinstance(value, str):
            return None, f"expected {expected}"
        pattern = leaf.pattern
        if pattern is not None and re.fullmatch(pattern, value) is None:
            return None, f"expected {expected}"
        check = CHECKS[leaf.check] if leaf.check is not None else None
        if check is not None and not check.environment:
            wrong = check.test(value)
            if wrong is not None:
                return None, wrong
        return value, None
    if leaf.type not in (int, float):  # pragma: no cover - schema uses only the types above
        raise TypeError(f"{leaf.key}: unsupported field type {leaf.type!r}")

    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return None, f"expected {expected}, got {type(value).__name__}"
    if isinstance(value, numbers.Integral):
        num: int | float = int(value)
    else:
        num = float(value)
        if not math.isfinite(num):
            return None, f"expected a finite {expected}"
    if leaf.type is int:
        if isinstance(num, float):
            if not num.is_integer():
                return None, f"expected {expected}, got non-integral float"
            num = int(num)
    else:
        try:
            num = float(num)
        except OverflowError:
            return None, f"expected {expected}, got an integer too large for a float"
    below = leaf.lo is not None and (num <= leaf.lo if leaf.lo_open else num < leaf.lo)
    above = leaf.hi is not None and (num >= leaf.hi if leaf.hi_open else num > leaf.hi)
    if below or above:
        return None, f"out of range: expected {expected}"
    return num, None


def _fmt_value(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


class _Collector:
    """Walks raw layers against the schema, keeping the last valid value per leaf and every problem."""

    def __init__(self, schema: dict[str, _Node]) -> None:
        self.schema = schema
        self.values: dict[str, Any] = {}
        self.sources: dict[str, str] = {}
        self.problems: list[str] = []

    def problem(self, key: str, value: Any, msg: str, source: str) -> None:
        self.problems.append(f"{key or '<top level>'} = {_fmt_value(value)}: {msg} ({source})")

    def problem_keys(self) -> set[str]:
        return {p.split(" = ", 1)[0] for p in self.problems}

    def apply_mapping(self, node: dict[str, _Node], prefix: str, data: Mapping[Any, Any], source: str,
                      split_dots: bool) -> None:
        for raw_key, value in data.items():
            if not isinstance(raw_key, str):
                self.problem(prefix + repr(raw_key), value, "expected a string key", source)
                continue
            parts = raw_key.split(".") if split_dots else [raw_key]
            self.apply(node, prefix, parts, value, source, split_dots)

    def apply(self, node: dict[str, _Node], prefix: str, parts: Sequence[str], value: Any, source: str,
              split_dots: bool) -> None:
        """Set ``prefix + '.'.join(parts)`` to ``value``; ``node`` is the schema table at ``prefix``."""
        for i, part in enumerate(parts):
            key = prefix + ".".join(parts[: i + 1])
            if part == "":
                self.problem(key, value, "empty key segment", source)
                return
            if part not in node:
                self.problem(prefix + ".".join(parts), value,
                             _unknown_key_msg(part, node, prefix + ".".join(parts[:i])), source)
                return
            child = node[part]
            if isinstance(child, _Leaf):
                if i < len(parts) - 1:
                    self.problem(prefix + ".".join(parts), value,
                                 f"{key!r} is a value ({child.expected()}), not a table", source)
                    return
                if isinstance(value, Mapping):
                    self.problem(key, value, f"expected a value ({child.expected()}), got a table", source)
                    return
                converted, err = _check_leaf(child, value)
                if err is not None:
                    self.problem(key, value, err, source)
                else:
                    self.values[key] = converted
                    self.sources[key] = source
                return
            node = child
        key = prefix + ".".join(parts)
        if not isinstance(value, Mapping):
            self.problem(key, value, f"expected a table with keys {', '.join(node)}, got a value", source)
            return
        self.apply_mapping(node, key + ".", value, source, split_dots)


def _unknown_key_msg(part: str, node: Mapping[str, _Node], table: str) -> str:
    where = f"[{table}]" if table else "the top level"
    msg = f"unknown key {part!r}; known keys at {where}: {', '.join(node)}"
    close = _closest(part, list(node))
    return msg + (f"; did you mean {close!r}?" if close else "")


def _parse_override_value(text: str) -> Any:
    """A TOML value (``10``, ``1e-3``, ``true``, ``"pd"``, ``[1, 2]``, ``{a = 1}``), else the bare string."""
    try:
        doc = tomllib.loads(f"v = {text}")
    except tomllib.TOMLDecodeError:
        return text
    return doc["v"] if set(doc) == {"v"} else text


def _build(cls: type, node: Mapping[str, _Node], values: Mapping[str, Any]) -> Any:
    kwargs: dict[str, Any] = {}
    for name, child in node.items():
        if isinstance(child, dict):
            kwargs[name] = _build(get_type_hints(cls)[name], child, values)
        elif child.key in values:
            kwargs[name] = values[child.key]
    return cls(**kwargs)


def load_config(path: str | os.PathLike[str] | None = None, overrides: Sequence[str] = (),
                base: Mapping[str, Any] | None = None, *, check_environment: bool = True) -> BenchConfig:
    """Build a validated :class:`BenchConfig`.

    Precedence, lowest first: dataclass defaults, ``base`` (nested dict and/or flat dotted keys, e.g. a
    procedure's own defaults), the TOML file at ``path``, then ``overrides`` (``"dotted.key=VALUE"``,
    VALUE parsed as a TOML value, or taken as a bare string if it is not one). All problems are
    collected and raised together as one :class:`ConfigError`. ``check_environment``: also the checks
    that ask the machine (a named file exists and is readable), on the final values.
    """
    if isinstance(overrides, str):  # a lone "a.b=1" would otherwise be iterated character by character
        overrides = (overrides,)
    schema = _schema()
    col = _Collector(schema)
    if base is not None:
        if isinstance(base, Mapping):
            col.apply_mapping(schema, "", base, "base", split_dots=True)
        else:
            col.problem("", base, f"expected a mapping for base, got {type(base).__name__}", "base")
    if path is not None:
        fname = os.fspath(path)
        try:
            with open(fname, "rb") as fh:
                data = tomllib.load(fh)
        except FileNotFoundError:
            col.problems.append(f"config file not found: {fname}")
        except tomllib.TOMLDecodeError as exc:
            col.problems.append(f"{fname}: TOML syntax error: {exc}")
        except UnicodeDecodeError as exc:
            col.problems.append(f"{fname}: not valid UTF-8 TOML: {exc}")
        except OSError as exc:
            col.problems.append(f"cannot read config file {fname}: {exc.strerror or exc}; expected a TOML file")
        else:
            col.apply_mapping(schema, "", data, fname, split_dots=False)
    for item in overrides:
        if not isinstance(item, str) or "=" not in item:
            col.problems.append(f"override {item!r}: expected 'dotted.key=VALUE' (no '=' found)")
            continue
        raw_key, raw_value = item.split("=", 1)
        key = raw_key.strip()
        if not key or "" in key.split("."):
            col.problems.append(f"override {item!r}: empty key or key segment, expected 'dotted.key=VALUE'")
            continue
        col.apply(schema, "", key.split("."), _parse_override_value(raw_value.strip()),
                  f"override {item!r}", split_dots=True)
    if check_environment:
        for leaf in _leaves(schema):
            check = CHECKS[leaf.check] if leaf.check is not None else None
            if check is None or not check.environment or leaf.key in col.problem_keys():
                continue
            value = col.values.get(leaf.key, leaf.default)
            wrong = check.test(value)
            if wrong is not None:
                col.problem(leaf.key, value, wrong, col.sources.get(leaf.key, "default"))
    if col.problems:
        raise ConfigError(col.problems)
    cfg: BenchConfig = _build(BenchConfig, schema, col.values)
    problems = [*_cross_field_problems(cfg, col.sources), *_security_problems(cfg, check_environment)]
    if problems:
        raise ConfigError(problems)
    return cfg


def _cross_field_problems(cfg: BenchConfig, sources: Mapping[str, str]) -> list[str]:
    """What no single key can say wrong on its own."""
    out = []
    tc = cfg.telemetry
    if tc.viewer == "connect" and not tc.viewer_url:
        out.append(f"telemetry.viewer_url = '': telemetry.viewer = 'connect' needs the viewer's URL; expected e.g. "
                   f"rerun+http://127.0.0.1:9876/proxy ({sources.get('telemetry.viewer', 'default')})")
    if cfg.bus.hub_server == "hosted" and cfg.level != "sil":
        out.append(f"bus.hub_server = 'hosted' with level = {cfg.level!r}: refused: the plant emulator hosts that hub "
                   f"and only level 'sil' runs one; expected bus.hub_server = 'auto' or 'fast' "
                   f"({sources.get('bus.hub_server', 'default')})")
    return out + _dut_problems(cfg, sources)


def _dut_problems(cfg: BenchConfig, sources: Mapping[str, str]) -> list[str]:
    """An external controller needs a bus the bench and it share, and the tray rig's emulator on it."""
    if cfg.dut.kind != "external":
        return []
    src = sources.get("dut.kind", "default")
    # (the bench's level, rig and transport that cannot carry an external controller, and why)
    refusals = {
        ("level", "mil"): "level 'mil' runs everything in one process: there is no bus for an external "
                          "controller to join; expected level = 'sil' (the emulated rig on a CAN bus)",
        ("level", "hil"): "level 'hil' has no emulator and the bench would run nothing of the rig; expected "
                          "level = 'sil' (the emulated rig on a CAN bus, e.g. bus.interface = 'socketcan')",
        ("bus.interface", "virtual"): "the 'virtual' bus lives inside the bench's process; expected remote, "
                                      "socketcan or udp_multicast, a bus another process or device can reach",
    }
    values = {"level": cfg.level, "bus.interface": cfg.bus.interface}
    out = [f"dut.kind = 'external' with {key} = {value!r}: refused: {why} ({src})"
           for (key, value), why in refusals.items() if values[key] == value]
    from bench.rigs import RigError, get_rig

    try:
        external = get_rig(cfg.rig).external_dut
    except RigError:                # (refused as an unknown rig already)
        external = True
    if not external:
        out.insert(sum(1 for (key, value) in refusals if key == "level" and values[key] == value),
                   f"dut.kind = 'external' with rig = {cfg.rig!r}: refused: the external-controller contract "
                   f"(docs/dut.md) is the tray rig's; expected rig = 'tray' ({src})")
    if not cfg.dut.name:
        out.append(f"dut.name = '': dut.kind = 'external' needs the controller's identity (it names the controller "
                   f"under test in the record); expected e.g. dut.name = 'stm32-pd-v1' ({src})")
    return out


_LOOPBACK = ("127.0.0.1", "::1", "localhost")


def _secret_file_problem(key: str, path: str) -> str | None:
    """A secret (password, dictionary, token, private key) must exist and be readable by its owner only."""
    from drivers.hub_token import private_file_problem

    problem = _readable_file(path) or private_file_problem(path)
    return None if problem is None else f"{key} = {path!r}: {problem}"


def _security_problems(cfg: BenchConfig, check_environment: bool = True) -> list[str]:
    """What the telemetry and bus keys say together (docs/telemetry.md "Security"): files that must exist
    (and be private; asked of the machine, so only with ``check_environment``: a replay of an old run reads
    a configuration whose per-run hub token is long gone), and combinations the bench would only fail on
    later or, worse, accept without the protection they seem to promise."""
    t, problems = cfg.telemetry, []
    secrets = [] if not check_environment else [("telemetry.auth_password_file", t.auth_password_file),
               ("telemetry.auth_dictionary_file", t.auth_dictionary_file), ("telemetry.tls_key_file", t.tls_key_file),
               ("bus.hub_token_file", cfg.bus.hub_token_file)]
    problems += [p for key, path in secrets if path and (p := _secret_file_problem(key, path)) is not None]
    for key, path in (("telemetry.tls_root_ca_file", t.tls_root_ca_file), ("telemetry.tls_cert_file", t.tls_cert_file)):
        if path and check_environment and not os.path.isfile(path):
            problems.append(f"{key} = {path!r}: no such file: expected a PEM certificate")
    if t.auth_user and not t.auth_password_file:
        problems.append(f"telemetry.auth_user = {t.auth_user!r}: expected telemetry.auth_password_file too (the file "
                        f"holding that user's password)")
    if t.auth_password_file and not t.auth_user:
        problems.append(f"telemetry.auth_password_file = {t.auth_password_file!r}: expected telemetry.auth_user too")
    if t.acl_readonly_users and not t.auth_dictionary_file:
        problems.append(f"telemetry.acl_readonly_users = {t.acl_readonly_users!r}: read-only users need "
                        f"authentication: expected telemetry.auth_dictionary_file too")
    if t.auth_user and t.auth_user in [u.strip() for u in t.acl_readonly_users.split(",")]:
        problems.append(f"telemetry.acl_readonly_users = {t.acl_readonly_users!r}: the bench's own user "
                        f"{t.auth_user!r} cannot be read-only (its processes publish and its plug commands)")
    if t.enabled and t.listen_host not in _LOOPBACK and not t.auth_dictionary_file:
        problems.append(f"telemetry.listen_host = {t.listen_host!r} without authentication: anyone on that network "
                        f"could command the bench; expected telemetry.auth_dictionary_file (and auth_user) too, or "
                        f"a loopback address")
    if t.auth_dictionary_file and t.viewer in ("spawn", "serve"):
        ports = f"gRPC port {t.viewer_port}" + (f" and web port {t.web_viewer_port}" if t.viewer == "serve" else "")
        problems.append(f"telemetry.viewer = {t.viewer!r} with authentication on: the Rerun viewer's {ports} would "
                        f"listen without authentication (anyone on this machine could read the telemetry); expected "
                        f"telemetry.viewer = 'none' (maglev-bench watch, or open telemetry.rrd afterwards) or "
                        f"'connect' (telemetry.viewer_url: a viewer you run)")
    if t.connect.startswith("tls/") and not t.tls_root_ca_file:
        problems.append(f"telemetry.connect = {t.connect!r}: a tls/ endpoint needs telemetry.tls_root_ca_file (the CA "
                        f"that signed the router's certificate)")
    if t.connect.startswith("tcp/") and t.auth_dictionary_file:
        problems.append(f"telemetry.connect = {t.connect!r} with authentication on: over tcp the bench cannot tell its "
                        f"router from anyone else (Zenoh's user/password authenticates only the connecting side); "
                        f"expected tls/HOST:PORT with telemetry.tls_root_ca_file")
    return problems


def config_to_dict(cfg: BenchConfig) -> dict[str, Any]:
    """Nested plain dict of ``cfg`` (tables for the sub-configs), suitable for a run record or TOML."""
    return asdict(cfg)


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}, "c": 2}`` -> ``{"a.b": 1, "c": 2}``."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def describe_keys() -> list[tuple[str, str, Any, str]]:
    """``(dotted key, type/choices/range text, default, doc)`` for every leaf, in declaration order."""
    return [(leaf.key, leaf.expected(), leaf.default, leaf.doc) for leaf in _leaves(_schema())]


def config_keys() -> tuple[str, ...]:
    """Every dotted configuration key, in declaration order."""
    return tuple(leaf.key for leaf in _leaves(_schema()))


def check_value(key: str, value: Any) -> Any:
    """``value`` converted for the dotted ``key`` (as a TOML file or ``--set`` would), or ConfigError naming
    the key, the value and what was expected (an unknown key with the closest known one)."""
    col = _Collector(_schema())
    col.apply(col.schema, "", key.split("."), value, "campaign spec", split_dots=True)
    if col.problems:
        raise ConfigError(col.problems)
    return col.values[key]


def key_expected(key: str) -> str:
    """What a valid value of ``key`` looks like (``float in [0, 30] kg``, ``one of 'pd', ...``)."""
    for leaf in _leaves(_schema()):
        if leaf.key == key:
            return leaf.expected()
    raise ConfigError(f"unknown configuration key {key!r}")


def key_type(key: str) -> Any:
    """The Python type of ``key`` (float, int, bool, str) or its Literal type (choices)."""
    for leaf in _leaves(_schema()):
        if leaf.key == key:
            return leaf.type
    raise ConfigError(f"unknown configuration key {key!r}")


def closest_key(word: str) -> str | None:
    """The known dotted key closest to ``word`` (for 'did you mean' hints), or None."""
    return _closest(word, list(config_keys()))
