"""Benchmark (not a test): wall time of one control period of the tray controller core.

``python -m bench.perf_controller_step [--periods N] [--repeats R] [--kind pose] [--load M,X,Y]`` synthesises a
sample sequence once (the plant emulator closed around a controller: lift, a 10 kg eccentric load or
``--load``, pose control on, hover; the trip level relaxed to 5 mm so a heavy load lifts), then replays
it open loop into fresh controllers, the kernel path (:class:`TrayController`) and the numpy/filterpy
reference (:class:`ReferenceTrayController`), and prints the median and p90 in microseconds of

* :meth:`controller.tray_controller.TrayController.step` (one :class:`SensorFrame` in, commands out), and
* :meth:`controller.node.ControllerNode.step` (frame values in, a quantised :class:`CoilCommand` out),

over the ``--periods`` periods of pose-controlled hover after the warm-up (the controller is fed the
warm-up periods first, untimed, so it is in the same state as in the closed loop). The paths are run
interleaved ``--repeats`` times; the figures are medians over all timed periods of all repeats.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from controller.node import ControllerNode
from controller.tray_controller import ControllerParams, ReferenceTrayController, SensorFrame, TrayController
from drivers.frames import GapSample, LoadCommand, PositionSample
from drivers.nodes import gaps_from_samples

LIFT_AT = 100          # periods
POSE_ON_AT = 2000      # periods


@dataclass(frozen=True)
class Recording:
    """The samples of every period (frame values and the SensorFrame the node builds from them)."""

    params: ControllerParams
    samples: list[tuple[int, float, GapSample, GapSample, PositionSample]]
    frames: list[SensorFrame]
    warmup: int
    pose: bool


def record(kind: str = "pose", *, warmup_s: float = 4.0, periods: int = 3000,
           load: tuple[float, float, float] = (10.0, 0.25, 0.25)) -> Recording:
    """Close the emulator around a kernel-path controller and keep what it was fed."""
    from bench.config import load_config
    from bench.params import controller_params, emulator_params, plant_params
    from plantsim.emulator import TrayEmulator

    cfg = load_config(overrides=[f"controller.kind={kind}"])
    emu = TrayEmulator(emulator_params(cfg))
    emu.on_load_command(LoadCommand(*load))
    params = controller_params(cfg, plant_params(cfg))
    node = ControllerNode(TrayController(params))
    pose = kind in ("pose", "pose-qp")
    warmup = round(warmup_s / params.dt)
    samples, frames = [], []
    for n in range(warmup + periods):
        t = n * params.dt
        _operate(node.controller, n, t, pose)
        left, right, pos = emu.on_sync(n)
        samples.append((n, t, left, right, pos))
        frames.append(SensorFrame(t=t, gap_m=gaps_from_samples(left, right), x_m=pos.x_m, x_valid=pos.valid))
        emu.queue_command(node.step(n, t, left, right, pos))
        emu.advance_period()
    state = node.controller.state.name
    if state != "LEVITATING":
        raise RuntimeError(f"the synthesised hover ended in state {state}, expected LEVITATING")
    return Recording(params, samples, frames, warmup, pose)


def _operate(ctrl: TrayController, n: int, t: float, pose: bool) -> None:
    if n == LIFT_AT:
        ctrl.levitate(t)
    if n == POSE_ON_AT and pose:
        ctrl.set_pose_control(True)


def time_core(rec: Recording, controller: type[TrayController]) -> list[float]:
    """Microseconds per ``controller.step`` (TrayController or ReferenceTrayController) over the timed periods."""
    ctrl = controller(rec.params)
    out: list[float] = []
    clock = time.perf_counter_ns
    for n, frame in enumerate(rec.frames):
        _operate(ctrl, n, frame.t, rec.pose)
        t0 = clock()
        ctrl.step(frame)
        t1 = clock()
        if n >= rec.warmup:
            out.append((t1 - t0) * 1e-3)
    return out


def time_node(rec: Recording, controller: type[TrayController]) -> list[float]:
    """Microseconds per ControllerNode.step around a ``controller`` over the timed periods."""
    node = ControllerNode(controller(rec.params))
    out: list[float] = []
    clock = time.perf_counter_ns
    for n, t, left, right, pos in rec.samples:
        _operate(node.controller, n, t, rec.pose)
        t0 = clock()
        node.step(n, t, left, right, pos)
        t1 = clock()
        if n >= rec.warmup:
            out.append((t1 - t0) * 1e-3)
    return out


def _stats(us: Sequence[float]) -> str:
    a = np.asarray(us)
    return f"median {statistics.median(us):7.2f} us   p90 {float(np.percentile(a, 90)):7.2f} us"


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=int, default=3000, help="timed periods of hover (default 3000)")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved repeats of each path (default 3)")
    ap.add_argument("--kind", default="pose", help="controller kind (default pose)")
    ap.add_argument("--load", default="10,0.25,0.25", help="point load MASS,X,Y [kg, m, m] (default 10,0.25,0.25; "
                    "30,0.45,0.45 makes pose-qp's QP work: the paper's family cannot carry it)")
    ap.add_argument("--no-reference", action="store_true", help="time only the kernel path")
    args = ap.parse_args(argv)
    try:
        mass, x, y = (float(v) for v in args.load.split(","))
    except ValueError:
        ap.error(f"--load {args.load!r}: expected MASS,X,Y (three numbers)")
    rec = record(args.kind, periods=args.periods, load=(mass, x, y))
    paths: list[type[TrayController]] = [TrayController] if args.no_reference else [TrayController,
                                                                                     ReferenceTrayController]
    results: dict[tuple[str, type[TrayController]], list[float]] = {}
    for _ in range(args.repeats):
        for controller in paths:
            results.setdefault(("core", controller), []).extend(time_core(rec, controller))
            results.setdefault(("node", controller), []).extend(time_node(rec, controller))
    print(f"{args.kind}: {args.periods} periods of hover x {args.repeats} repeats (pose control "
          f"{'on' if rec.pose else 'off'}, 10 kg eccentric load)")
    for (what, controller), us in results.items():
        name = {"core": "TrayController.step", "node": "ControllerNode.step"}[what]
        print(f"  {name:20s} {'reference' if controller is ReferenceTrayController else 'kernel   '}  {_stats(us)}")


if __name__ == "__main__":
    main()
