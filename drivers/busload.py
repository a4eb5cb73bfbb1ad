"""CAN bus load of the tray rig's frame layout (``tray.dbc``), worst case, as a table.

Bits on the wire per frame (ISO 11898-1:2015 frame formats; n = data bytes; worst-case bit stuffing, one
stuff bit per 4 bits after the first of a stuffed region of L bits: floor((L - 1) / 4), the bound of Davis,
Burns, Bril, Lukkien, "Controller Area Network (CAN) schedulability analysis: Refuted, revisited and
revised", Real-Time Systems 35 (2007), eq. 2):

**Classic CAN**, base format (11-bit id)::

    bits = 8n + 47 + floor((34 + 8n - 1) / 4)

34 stuffed bits besides the data (SOF 1, id 11, RTR 1, IDE 1, r0 1, DLC 4, CRC 15) and 13 unstuffed ones
(CRC delimiter 1, ACK slot 1, ACK delimiter 1, EOF 7, intermission 3). Extended format (29-bit id):
``8n + 67 + floor((54 + 8n - 1) / 4)``. All at the nominal bit rate: 135 bits for 8 bytes.

**CAN FD** with bit-rate switch, base format. Dynamic stuffing covers SOF to the end of the data field,
``22 + 8n`` bits (SOF, id 11, RRS, IDE, FDF, res, BRS, ESI, DLC 4, data); the stuff count and the CRC are
not dynamically stuffed but carry fixed stuff bits: one before the stuff count and one after every fourth
bit of stuff count + CRC, 6 for CRC17 (n <= 16) and 7 for CRC21 (n > 16)::

    nominal bits (arbitration rate) = 17 + floor((17 - 1) / 4) + 12
        SOF 1, id 11, RRS 1, IDE 1, FDF 1, res 1, BRS 1 = 17, with at most 4 stuff bits among them;
        ACK slot 1, ACK delimiter 1, EOF 7, intermission 3 = 12
    data bits (data rate) = 1 + 4 + 8n + (floor((22 + 8n - 1) / 4) - 4) + 4 + CRC + FSB + 1
        ESI, DLC, data, the remaining dynamic stuff bits, stuff count 4 (3 Gray-coded bits + parity),
        CRC 17|21, fixed stuff bits 6|7, CRC delimiter

The phases switch at the sample points of BRS and of the CRC delimiter; counting BRS at the nominal rate
and the CRC delimiter at the data rate is the usual convention (a fraction of a bit either way). Putting as
many stuff bits as possible (4) into the slower arbitration phase makes the total the worst case. Extended
format: 36 arbitration bits (adds SRR 1, id extension 18) and a stuffed region of ``41 + 8n`` bits. Without
bit-rate switch every bit is at the nominal rate. For 48 bytes: 33 nominal + 519 data bits, 136.8 us at
1 + 5 Mbit/s.

``python -m drivers.busload [--rate-hz 1000] [--bitrate 1e6] [--data-bitrate 5e6]`` prints the table for
the layout in ``tray.dbc`` and, for comparison, the classic-CAN layout (8-byte frames).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import cantools
from cantools.database.can import Database

from drivers.codec import DBC_PATH

__all__ = [
    "FD_LENGTHS",
    "PER_PERIOD_FRAMES",
    "BusLoadReport",
    "FrameBits",
    "FrameLoad",
    "FrameSpec",
    "as_classic",
    "bus_load",
    "classic_bus_load",
    "classic_frame_bits",
    "classic_layout",
    "fd_frame_bits",
    "format_report",
    "load_of",
    "main",
    "tray_layout",
]

#: data lengths a CAN FD frame can have (DLC 0..15)
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)

#: frames sent once per control period (the rest at the rate of their DBC GenMsgCycleTime, or on demand)
PER_PERIOD_FRAMES = ("SYNC", "COIL_CMD", "GAP_LEFT", "GAP_RIGHT", "POSITION")


def _worst_stuff(n_bits: int) -> int:
    """Worst-case dynamic stuff bits in a stuffed region of ``n_bits`` bits."""
    return (n_bits - 1) // 4 if n_bits > 0 else 0


@dataclass(frozen=True)
class FrameBits:
    """Bits of one frame on the wire, split by the bit rate they are sent at (intermission included)."""

    nominal: int
    data: int = 0

    @property
    def total(self) -> int:
        return self.nominal + self.data

    def time_s(self, bitrate: float, data_bitrate: float) -> float:
        return self.nominal / bitrate + self.data / data_bitrate

    def __str__(self) -> str:
        return f"{self.nominal}+{self.data}" if self.data else str(self.nominal)


def classic_frame_bits(n_bytes: int, *, extended: bool = False, stuffing: bool = True) -> FrameBits:
    """Classic CAN data frame, worst-case stuffing (``stuffing=False``: no stuff bits at all)."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"a classic CAN frame carries 0..8 data bytes, not {n_bytes}")
    stuffed = (54 if extended else 34) + 8 * n_bytes
    fixed = 13
    return FrameBits(nominal=stuffed + fixed + (_worst_stuff(stuffed) if stuffing else 0))


def fd_frame_bits(n_bytes: int, *, extended: bool = False, brs: bool = True, stuffing: bool = True) -> FrameBits:
    """CAN FD data frame (ISO CRC with stuff count), worst-case stuffing; see the module docstring."""
    if n_bytes not in FD_LENGTHS:
        raise ValueError(f"a CAN FD frame carries one of {FD_LENGTHS} data bytes, not {n_bytes}")
    arbitration = 36 if extended else 17           # SOF .. BRS
    control = 1 + 4                                # ESI, DLC
    stuffed = arbitration + control + 8 * n_bytes  # SOF .. end of data
    dyn = _worst_stuff(stuffed) if stuffing else 0
    arb_stuff = min(dyn, _worst_stuff(arbitration)) if stuffing else 0
    crc, fsb = (17, 6) if n_bytes <= 16 else (21, 7)
    tail = 1 + 1 + 7 + 3                           # ACK slot, ACK delimiter, EOF, intermission
    nominal = arbitration + arb_stuff + tail
    data = control + 8 * n_bytes + (dyn - arb_stuff) + 4 + crc + fsb + 1
    if not brs:
        return FrameBits(nominal=nominal + data)
    return FrameBits(nominal=nominal, data=data)


@dataclass(frozen=True)
class FrameSpec:
    """``count`` frames of ``n_bytes`` data bytes, each control period (``rate_hz`` None) or at ``rate_hz``."""

    name: str
    n_bytes: int
    fd: bool
    count: int = 1
    rate_hz: float | None = None

    def bits(self, *, stuffing: bool = True) -> FrameBits:
        if self.fd:
            return fd_frame_bits(self.n_bytes, brs=True, stuffing=stuffing)
        return classic_frame_bits(self.n_bytes, stuffing=stuffing)


@dataclass(frozen=True)
class FrameLoad:
    """One row of a report."""

    spec: FrameSpec
    bits: FrameBits
    wire_us: float          # one frame on the wire
    per_period: float       # frames per control period
    us_per_period: float


@dataclass(frozen=True)
class BusLoadReport:
    title: str
    rate_hz: float
    bitrate: float
    data_bitrate: float
    rows: tuple[FrameLoad, ...]
    stuffing: bool = True

    @property
    def period_us(self) -> float:
        return 1e6 / self.rate_hz

    @property
    def us_per_period(self) -> float:
        return sum(r.us_per_period for r in self.rows)

    @property
    def load(self) -> float:
        """Fraction of the bus time used (1.0 = saturated)."""
        return self.us_per_period / self.period_us

    @property
    def load_percent(self) -> float:
        return 100.0 * self.load

    @property
    def frames_per_period(self) -> float:
        return sum(r.per_period for r in self.rows)


def load_of(frames: Iterable[FrameSpec], rate_hz: float, bitrate: float, data_bitrate: float, *,
            title: str = "", stuffing: bool = True) -> BusLoadReport:
    """The bus load of ``frames`` at control rate ``rate_hz``."""
    if not (rate_hz > 0 and bitrate > 0 and data_bitrate > 0):
        raise ValueError("rate and bit rates must be positive")
    rows = []
    for spec in frames:
        bits = spec.bits(stuffing=stuffing)
        wire_us = 1e6 * bits.time_s(bitrate, data_bitrate)
        per_period = spec.count * (1.0 if spec.rate_hz is None else spec.rate_hz / rate_hz)
        rows.append(FrameLoad(spec=spec, bits=bits, wire_us=wire_us, per_period=per_period,
                              us_per_period=wire_us * per_period))
    return BusLoadReport(title=title, rate_hz=rate_hz, bitrate=bitrate, data_bitrate=data_bitrate,
                         rows=tuple(rows), stuffing=stuffing)


def _database(db: Database | str | Path | None) -> Database:
    if isinstance(db, Database):
        return db
    loaded = cantools.database.load_file(str(db if db is not None else DBC_PATH), database_format="dbc")
    assert isinstance(loaded, Database)
    return loaded


def tray_layout(db: Database | str | Path | None = None) -> list[FrameSpec]:
    """The periodic frames of ``tray.dbc``: :data:`PER_PERIOD_FRAMES` at the control rate, the others at
    1000 / GenMsgCycleTime Hz. Frames without a cycle time (BENCH_CMD, DRIVE_CMD, LOAD_CMD) are sent on
    demand and not counted."""
    database = _database(db)
    specs = [FrameSpec(m.name, m.length, bool(m.is_fd)) for name in PER_PERIOD_FRAMES
             for m in [database.get_message_by_name(name)]]
    for m in sorted(database.messages, key=lambda m: m.frame_id):
        if m.name not in PER_PERIOD_FRAMES and m.cycle_time:
            specs.append(FrameSpec(m.name, m.length, bool(m.is_fd), rate_hz=1000.0 / m.cycle_time))
    return specs


def on_demand_frames(db: Database | str | Path | None = None) -> list[str]:
    database = _database(db)
    return [m.name for m in sorted(database.messages, key=lambda m: m.frame_id)
            if m.name not in PER_PERIOD_FRAMES and not m.cycle_time]


def classic_layout(low_rate: Sequence[FrameSpec] = ()) -> list[FrameSpec]:
    """The classic-CAN layout the bench does not use: every per-period frame at most 8 bytes, each sample and
    command frame carrying the 16-bit SYNC counter and three 16-bit values (densest packing that keeps the
    counter), so 20 gaps and 20 currents take 7 + 7 frames; plus a 4-byte SYNC and an 8-byte POSITION."""
    per_frame = 3
    n = math.ceil(20 / per_frame)
    return [
        FrameSpec("SYNC", 4, False),
        FrameSpec(f"COIL_CMD_k (x{n})", 8, False, count=n),
        FrameSpec(f"GAP_k (x{n})", 8, False, count=n),
        FrameSpec("POSITION", 8, False),
        *low_rate,
    ]


def as_classic(frames: Iterable[FrameSpec], names: Iterable[str]) -> list[FrameSpec]:
    """``frames`` with those named sent as classic CAN frames (all must be <= 8 bytes)."""
    chosen = set(names)
    return [replace(f, fd=False) if f.name in chosen else f for f in frames]


def bus_load(rate_hz: float = 1000.0, bitrate: float = 1e6, data_bitrate: float = 5e6, *,
             db: Database | str | Path | None = None, stuffing: bool = True) -> BusLoadReport:
    """Worst-case load of the ``tray.dbc`` layout: per-period frames at ``rate_hz`` plus the 10 Hz
    status and heartbeat frames."""
    return load_of(tray_layout(db), rate_hz, bitrate, data_bitrate, stuffing=stuffing,
                   title="tray.dbc layout (CAN FD, bit-rate switch)")


def classic_bus_load(rate_hz: float = 1000.0, bitrate: float = 1e6, *,
                     db: Database | str | Path | None = None) -> BusLoadReport:
    """Worst-case load of :func:`classic_layout` (with the same low-rate frames, all classic)."""
    low = [f for f in tray_layout(db) if f.rate_hz is not None]
    low = as_classic([replace(f, n_bytes=min(f.n_bytes, 8)) for f in low], [f.name for f in low])
    return load_of(classic_layout(low), rate_hz, bitrate, bitrate,
                   title="classic CAN only, 8-byte frames (counter + 3 values each)")


def _rate(bps: float) -> str:
    return f"{bps / 1e6:g} Mbit/s" if bps >= 1e6 else f"{bps / 1e3:g} kbit/s"


def format_report(report: BusLoadReport, *, details: bool = True) -> str:
    """A text table: frame, bytes, kind, bits (nominal+data), us on the wire, frames and us per period."""
    lines = []
    rates = _rate(report.bitrate)
    if report.data_bitrate != report.bitrate:
        rates += f" / data {_rate(report.data_bitrate)}"
    stuffing = "worst-case stuffing" if report.stuffing else "no stuff bits"
    lines.append(f"{report.title}: {report.rate_hz:g} Hz control rate, {rates}, {stuffing}")
    if details:
        head = (f"  {'frame':<26} {'bytes':>5} {'kind':<6} {'bits':>8} {'us/frame':>9} {'per period':>10} "
                f"{'us/period':>9}")
        lines.append(head)
        lines.append("  " + "-" * (len(head) - 2))
        for r in report.rows:
            kind = "FD+BRS" if r.spec.fd else "CAN"
            lines.append(f"  {r.spec.name:<26} {r.spec.n_bytes:>5} {kind:<6} {r.bits!s:>8} {r.wire_us:>9.1f} "
                         f"{r.per_period:>10.3g} {r.us_per_period:>9.1f}")
        lines.append("  " + "-" * (len(head) - 2))
    lines.append(f"  total {report.us_per_period:.1f} us of {report.period_us:.1f} us per period "
                 f"({report.frames_per_period:.3g} frames): bus load {report.load_percent:.1f} %")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m drivers.busload", description=__doc__.split("\n")[0])
    parser.add_argument("--rate-hz", type=float, default=1000.0, help="control rate (default 1000)")
    parser.add_argument("--bitrate", type=float, default=1e6, help="nominal (arbitration) bit rate, bit/s")
    parser.add_argument("--data-bitrate", type=float, default=5e6, help="CAN FD data-phase bit rate, bit/s")
    args = parser.parse_args(argv)
    for flag, value in (("--rate-hz", args.rate_hz), ("--bitrate", args.bitrate),
                        ("--data-bitrate", args.data_bitrate)):
        if not (math.isfinite(value) and value > 0):
            parser.error(f"argument {flag}: {value!r}: expected a finite number > 0")
    ours = bus_load(args.rate_hz, args.bitrate, args.data_bitrate)
    print(format_report(ours))
    unstuffed = bus_load(args.rate_hz, args.bitrate, args.data_bitrate, stuffing=False)
    print(f"  (no stuff bits at all: {unstuffed.load_percent:.1f} %; "
          f"not counted, sent on demand: {', '.join(on_demand_frames())})")
    print()
    variant = load_of(as_classic(tray_layout(), ["SYNC", "POSITION"]), args.rate_hz, args.bitrate,
                      args.data_bitrate, title="for comparison: same, SYNC and POSITION as classic CAN frames")
    print(format_report(variant, details=False))
    print()
    print(format_report(classic_bus_load(args.rate_hz, args.bitrate)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
