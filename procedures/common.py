"""Pieces every tray procedure shares: validators, the landing phase with its safety limits."""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import openhtf as htf
from openhtf.util import units

from bench.config import BenchConfig
from bench.params import plant_params
from bench.rt import scheduling_probe, steal_seconds
from bench.trace import Trace
from controller.statemachine import State
from procedures.plug import BenchPlug
from procedures.rig_plug import RigPlug

LANDED_TOLERANCE_M = 0.3e-3
MIN_SAFE_GAP_MM = 1.0
CONTROLLED_LANDING_SPEED_MM_S = 20.0


class ProcedureError(ValueError):
    """A procedure's parameters are inconsistent (e.g. a schedule out of order)."""


class ListValidator:
    """A named validator for list measurements (OpenHTF records its ``str``)."""

    def __init__(self, description: str, check: Callable[[Sequence[Any]], bool]) -> None:
        self.description = description
        self._check = check

    def __call__(self, value: Sequence[Any]) -> bool:
        try:
            return bool(self._check(value))
        except (TypeError, ValueError):
            return False

    def __str__(self) -> str:
        return self.description


def times_near(expected: Sequence[float], tolerance_s: float) -> ListValidator:
    """The list has len(expected) times, each within tolerance_s of its expected value."""
    exp = [round(x, 3) for x in expected]

    def check(values: Sequence[Any]) -> bool:
        if len(values) != len(exp):
            return False
        return all(abs(float(v) - e) <= tolerance_s for v, e in zip(values, exp, strict=True))

    return ListValidator(f"{len(exp)} times within {tolerance_s} s of {exp}", check)


def check_schedule(name: str, times: Sequence[tuple[str, float]]) -> None:
    """Raise ProcedureError unless the named times are strictly increasing."""
    for (a, ta), (b, tb) in itertools.pairwise(times):
        if not ta < tb:
            raise ProcedureError(f"{name}: {a}={ta} s must come before {b}={tb} s")


def pad_floor_z(cfg: BenchConfig) -> float:
    """Heave [m] at which the pads touch the floor (landed gap minus nominal gap, negative)."""
    plant = plant_params(cfg)
    return -(plant.gap_landed_m - plant.gap_nom_m)


def corner_heights(tr: Trace, cfg: BenchConfig) -> np.ndarray:
    """Heave [m] of the four pad corners (+-L/2, +-W/2) per period, shape (n, 4)."""
    plant = plant_params(cfg)
    xs = np.array([1, 1, -1, -1]) * plant.length_m / 2
    ys = np.array([1, -1, 1, -1]) * plant.width_m / 2
    return tr.z[:, None] + tr.roll[:, None] * ys[None, :] - tr.pitch[:, None] * xs[None, :]


def touchdown_speed(tr: Trace, cfg: BenchConfig, after: np.ndarray | None = None) -> float:
    """Largest downward speed [m/s] of any of the four pad corners while within 0.5 mm above the floor
    (over the periods where ``after``, else the whole trace): a tilted tray touches down with one corner
    first, faster than its centre."""
    corners = corner_heights(tr, cfg)
    vz = np.gradient(corners, tr.t, axis=0) if tr.length > 1 else np.zeros_like(corners)
    near = corners < pad_floor_z(cfg) + 0.5e-3
    if after is not None:
        near &= after[:, None]
    return float(max(0.0, -np.min(np.where(near, vz, 0.0))))


class Below:
    """A validator for number measurements: strictly below a bound."""

    def __init__(self, bound: float) -> None:
        self.bound = bound

    def __call__(self, value: Any) -> bool:
        return isinstance(value, int | float) and value < self.bound

    def __str__(self) -> str:
        return f"< {self.bound:g}"


def make_stability_phase(cfg: BenchConfig) -> Any:
    """The stability check before energising, recorded: the sampled-data closed loop of the configured
    controller about hover with the configured load (``controller.stability``; its docstring says what is
    in the linear loop). A radius of 1 or more fails the run (the lift itself is refused unless
    ``control.allow_unstable``)."""

    @htf.measures(
        htf.Measurement("spectral_radius").with_validator(Below(1.0))
        .doc("largest |eigenvalue| of the closed loop over one control period about hover (stable below 1)"),
        htf.Measurement("delay_margin_samples").with_units(units.NONE)
        .doc("extra command delay, in control periods, the loop tolerates before its radius reaches 1"),
        htf.Measurement("gain_margin_up").with_units(units.NONE)
        .doc("factor on Kp and Kd above which the loop is unstable"),
        htf.Measurement("gain_margin_down").with_units(units.NONE)
        .doc("factor on Kp and Kd below which the loop is unstable (the magnets' negative stiffness)"),
        htf.Measurement("stability_mode").doc("the slowest-decaying mode: pose axis and frequency"),
    )
    def stability(test: Any) -> None:
        from bench.params import loop_spec
        from controller.stability import StabilityError, analyse

        try:
            report = analyse(loop_spec(cfg))
        except StabilityError as exc:
            test.logger.error("stability check: %s", exc)
            return
        test.measurements.spectral_radius = report.spectral_radius
        test.measurements.delay_margin_samples = report.delay_margin_samples
        test.measurements.gain_margin_up = report.gain_margin_up
        test.measurements.gain_margin_down = report.gain_margin_down
        test.measurements.stability_mode = f"{report.mode_axis}, {report.mode_hz:.1f} Hz"

    return stability


def safety_measurements(cfg: BenchConfig) -> list[htf.Measurement]:
    return [
        htf.Measurement("landed").equals(True).doc("tray on its pads with the coils off at the end"),
        htf.Measurement("min_gap_mm").with_units(units.MILLIMETRE).in_range(minimum=MIN_SAFE_GAP_MM)
        .doc("smallest true gap of any covered magnet over the run (no magnet contact)"),
        htf.Measurement("run_peak_current_a").with_units(units.AMPERE)
        .in_range(maximum=cfg.tray.current_max_a).doc("largest coil current over the run"),
        htf.Measurement("landing_speed_mm_s").with_units(units.Unit("mm/s"))
        .in_range(maximum=CONTROLLED_LANDING_SPEED_MM_S)
        .doc("largest downward speed of a pad corner within 0.5 mm above the floor (touch-down), over the run"),
        htf.Measurement("fault").equals("none").doc("controller fault latched during the run"),
    ]


def make_land_phase(cfg: BenchConfig, *, land_at_s: float | None = None) -> Any:
    """Land (at land_at_s, or now) and judge the safe end of the run."""
    ramp = cfg.controller.lift_duration_s

    @htf.measures(*safety_measurements(cfg))
    @htf.plug(bench=BenchPlug)
    def land(test: Any, bench: BenchPlug) -> None:
        if land_at_s is not None:
            bench.run_until(land_at_s)
        t_land = bench.now
        if bench.state in (State.LEVITATING, State.TRAVELLING, State.LIFTING):
            bench.land()
        bench.run_until(t_land + ramp + 0.2 + 0.8)
        record_safe_end(test, bench)

    return land


def record_safe_end(test: Any, bench: BenchPlug) -> None:
    """Fill the safety measurements from the whole trace."""
    tr = bench.trace
    z_floor = pad_floor_z(bench.config)
    test.measurements.landed = bool(bench.state is State.IDLE and abs(float(tr.z[-1]) - z_floor)
                                    < LANDED_TOLERANCE_M and float(np.nanmax(tr.current[-1])) < 0.05)
    test.measurements.min_gap_mm = float(np.nanmin(tr.gap)) * 1e3
    test.measurements.run_peak_current_a = float(np.nanmax(tr.current))
    speed = touchdown_speed(tr, bench.config)
    test.measurements.landing_speed_mm_s = speed * 1e3
    test.measurements.fault = bench.fault_reason or "none"


MACHINE_PROBE_S = 2.0
"""Real-time runs: how long the loop-timing phase probes the machine's wake-ups (bench.rt.scheduling_probe)."""


def make_loop_timing_phase(cfg: BenchConfig) -> Any:
    """CAN levels: the controller loop's timing over the run, recorded as measured (no pass/fail limit:
    what a machine can hold is a property of the machine; the procedure's limits judge the physics)."""
    names = ["periods", "deadline_misses", "loop_period_p50_ms", "loop_period_p99_ms", "loop_period_p999_ms",
             "loop_period_max_ms", "latency_p50_ms", "latency_p99_ms", "latency_p999_ms", "latency_max_ms"]
    ms = units.MILLISECOND

    realtime = cfg.bus.clock == "realtime"
    period_s = 1.0 / cfg.control.rate_hz
    extra = [htf.Measurement("latency_under_one_period").doc(
        f"p99 sensor-to-command latency below one period ({period_s * 1e3:.3g} ms)"),
        htf.Measurement("machine_wakeup_late_p99_ms").with_units(ms).doc(
            f"the machine beside the result: how late it woke a bare sleeper ({MACHINE_PROBE_S:g} s of "
            f"{period_s * 1e3:.3g} ms deadlines per CPU, SCHED_FIFO below the loops where permitted, the bench "
            "idling on its pads), p99 of the worst CPU"),
        htf.Measurement("machine_wakeup_late_max_ms").with_units(ms).doc("the same probe: its latest wake-up"),
        htf.Measurement("machine_probe").doc("the same probe, per CPU"),
        htf.Measurement("steal_s").with_units(units.SECOND).doc(
            "CPU time the hypervisor took from this machine during the run (all CPUs; NaN: not reported)"),
    ] if realtime else []
    steal0 = steal_seconds()        # (the phases are made as the run starts)

    @htf.measures(*[htf.Measurement(n).with_units(ms if n.endswith("_ms") else units.NONE) for n in names], *extra)
    @htf.plug(bench=RigPlug)
    def loop_timing(test: Any, bench: RigPlug) -> None:
        """Lockstep waits for every frame, so its latency is wall time per period, not a deadline. In real
        time the record also says what the machine did (a result is read with its machine): the steal over
        the run and a scheduling probe, taken now (bench.rt.scheduling_probe)."""
        stats = bench.loop_stats()
        for n in names:
            setattr(test.measurements, n, int(stats[n]) if n in ("periods", "deadline_misses") else stats[n])
        if realtime:
            test.measurements.latency_under_one_period = bool(stats["latency_p99_ms"] < period_s * 1e3)
            test.measurements.steal_s = steal_seconds() - steal0
            probes = scheduling_probe(MACHINE_PROBE_S, period_s, priority=max(1, cfg.rt.priority - 2))
            test.measurements.machine_wakeup_late_p99_ms = max(p.late_s[1] for p in probes) * 1e3
            test.measurements.machine_wakeup_late_max_ms = max(p.late_s[3] for p in probes) * 1e3
            test.measurements.machine_probe = "; ".join(p.describe() for p in probes)

    return loop_timing

