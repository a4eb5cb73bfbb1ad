"""Benchmark of the tray's frame codec: ``python -m bench.perf_codec [--number N]``.

For each per-period frame (SYNC, COIL_CMD, GAP_LEFT, POSITION, COIL_STATUS_LEFT) it times, on this machine, a
whole ``TrayCodec.encode`` (typed value -> ``can.Message``) and ``TrayCodec.decode`` (``can.Message`` ->
typed value), and the message's own ``pack``/``unpack`` (physical values <-> bytes) of the compiled fast path
(one generated function per message, drivers/codec.py) against cantools' ``Message.encode``/``decode`` (the
reference path, ``TrayCodec(fast=False)``). Figures are the best of 5 repeats of N calls, in microseconds per
call; the values are mid-range (the encoders' range checks pass).
"""

from __future__ import annotations

import argparse
import timeit
from collections.abc import Callable

from drivers.codec import Frame, TrayCodec
from drivers.frames import CoilCommand, CoilFault, CoilStatus, GapSample, PositionSample, SensorFault, Side, Sync


def _per_call_us(fn: Callable[[], object], number: int) -> float:
    return min(timeit.repeat(fn, number=number, repeat=5)) / number * 1e6


def frames() -> dict[str, Frame]:
    """One mid-range value of each per-period frame."""
    return {
        "SYNC": Sync(counter=1234, period_us=1000),
        "COIL_CMD": CoilCommand(counter=1234, currents_a=tuple(1.0 + 0.25 * k for k in range(20)), enable=True),
        "GAP_LEFT": GapSample(side=Side.LEFT, counter=1234, gaps_m=tuple(0.005 + 1e-6 * k for k in range(10)),
                              fault=SensorFault(0)),
        "POSITION": PositionSample(counter=1234, x_m=0.25, moving=True, valid=True),
        "COIL_STATUS_LEFT": CoilStatus(side=Side.LEFT, currents_a=tuple(2.0 + 0.1 * k for k in range(10)),
                                       fault=CoilFault(0), last_counter=1234),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.perf_codec", description=__doc__.splitlines()[0])
    ap.add_argument("--number", type=int, default=20_000, help="calls per repeat (default 20000)")
    args = ap.parse_args(argv)
    if args.number < 1:
        ap.error(f"--number {args.number}: expected a positive count of calls")
    fast, ref = TrayCodec(), TrayCodec(fast=False)
    print(f"{'frame':<18} {'encode':>8} {'decode':>8} {'pack':>8} {'unpack':>8} {'cantools pack':>14} "
          f"{'cantools unpack':>16}  [us per call]")
    for name, value in frames().items():
        msg = fast.encode(value)
        layout = fast._layouts[name]
        values = layout.unpack(msg.data)
        data = bytes(msg.data)
        row = [_per_call_us(lambda: fast.encode(value), args.number),  # noqa: B023
               _per_call_us(lambda: fast.decode(msg), args.number),  # noqa: B023
               _per_call_us(lambda: layout.pack(values), args.number),  # noqa: B023
               _per_call_us(lambda: layout.unpack(data), args.number),  # noqa: B023
               _per_call_us(lambda: ref._layouts[name].cantools_pack(values), max(1, args.number // 10)),  # noqa: B023
               _per_call_us(lambda: ref._layouts[name].cantools_unpack(data), max(1, args.number // 10))]  # noqa: B023
        print(f"{name:<18} {row[0]:8.2f} {row[1]:8.2f} {row[2]:8.2f} {row[3]:8.2f} {row[4]:14.2f} {row[5]:16.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
