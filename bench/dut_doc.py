"""The frame tables of ``docs/dut.md``, generated from ``drivers/tray.dbc`` with cantools.

``python -m bench.dut_doc`` rewrites the generated part of docs/dut.md (between the two marker comments);
``--check`` exits 1 if it differs from the DBC (a test does the same, so the contract cannot drift from
the DBC). The DBC gives ids, lengths, FD flags, senders, cycle times, signal layouts, ranges, units,
comments and enumerations; :data:`ROLES` says what the device under test does with each frame (a DBC
message without a role is an error: a new frame needs its place in the contract).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType

import cantools
from cantools.database.can import Database, Message

DBC = Path(__file__).resolve().parents[1] / "drivers" / "tray.dbc"
DOC = Path(__file__).resolve().parents[1] / "docs" / "dut.md"
BEGIN = "<!-- BEGIN generated from drivers/tray.dbc by `python -m bench.dut_doc`: do not edit by hand -->"
END = "<!-- END generated -->"

#: What the external controller (DBC node CONTROLLER) does with each frame of the DBC.
ROLES: Mapping[str, str] = MappingProxyType({
    "SYNC": "reads (optional): the bench is the time master in this mode and sends it",
    "COIL_CMD": "**sends**, one per period, answering that period's gap frames",
    "GAP_LEFT": "**reads**: answer with COIL_CMD of the same counter",
    "GAP_RIGHT": "**reads**: answer with COIL_CMD of the same counter",
    "POSITION": "reads (optional: travel, allocation by position)",
    "COIL_STATUS_LEFT": "reads (optional: measured currents, coil faults)",
    "COIL_STATUS_RIGHT": "reads (optional: measured currents, coil faults)",
    "BENCH_CMD": "**reads**: honour LEVITATE, LAND, STOP; answer every one with CONTROLLER_STATUS",
    "CONTROLLER_STATUS": "**sends**: after every BENCH_CMD, on every state change, and at 10 Hz",
    "DRIVE_CMD": "reads (optional: the travel procedure's moves; LEVITATING -> TRAVELLING)",
    "LOAD_CMD": "ignores (emulator only)",
    "FAULT_CMD": "ignores (emulator only)",
    "HEARTBEAT_CONTROLLER": "**sends** at 10 Hz, always (the bench's liveness check)",
    "HEARTBEAT_GAP_LEFT": "reads (optional)",
    "HEARTBEAT_GAP_RIGHT": "reads (optional)",
    "HEARTBEAT_COIL_LEFT": "reads (optional)",
    "HEARTBEAT_COIL_RIGHT": "reads (optional)",
    "HEARTBEAT_TRAVEL_DRIVE": "reads (optional)",
    "HEARTBEAT_LOAD_ACTUATOR": "ignores (emulator only)",
})
#: The frames whose every signal the contract lists (the ones a DUT must read or write).
DETAILED = ("GAP_LEFT", "COIL_CMD", "BENCH_CMD", "CONTROLLER_STATUS", "HEARTBEAT_CONTROLLER", "SYNC", "POSITION")


class DocError(ValueError):
    """The DBC and the contract disagree (the message says which frame)."""


def load_dbc(path: Path = DBC) -> Database:
    db = cantools.database.load_file(str(path))
    if not isinstance(db, Database):
        raise DocError(f"{path}: expected a DBC database, got {type(db).__name__}")
    return db


def _cycle(m: Message) -> str:
    cycle = m.cycle_time
    return "per period" if cycle == 1 else (f"{1000 / cycle:g} Hz" if cycle else "on demand")


def _num(x: float | None) -> str:
    return "" if x is None else f"{x:.10g}"


def frame_table(db: Database) -> str:
    unknown = sorted(m.name for m in db.messages if m.name not in ROLES)
    if unknown:
        raise DocError(f"DBC frames without a role in the DUT contract (bench.dut_doc.ROLES): {', '.join(unknown)}")
    rows = ["| frame | id | bytes | CAN FD (BRS) | DBC sender | cycle (DBC) | the DUT |",
            "|---|---|---|---|---|---|---|"]
    for m in sorted(db.messages, key=lambda m: m.frame_id):
        senders = ", ".join(m.senders) or "-"
        rows.append(f"| {m.name} | 0x{m.frame_id:03X} | {m.length} | {'yes' if m.is_fd else 'no'} | {senders} "
                    f"| {_cycle(m)} | {ROLES[m.name]} |")
    return "\n".join(rows)


def signal_table(m: Message) -> str:
    rows = [f"#### {m.name} (0x{m.frame_id:03X}, {m.length} bytes)", "", (m.comment or "").strip(), "",
            "| signal | start bit | bits | signed | scale | offset | min | max | unit | meaning |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for s in m.signals:
        meaning = (s.comment or "").replace("|", "/")
        if s.choices:
            meaning += " — " + ", ".join(f"{int(v)} {n}" for v, n in s.choices.items())
        rows.append(f"| {s.name} | {s.start} | {s.length} | {'yes' if s.is_signed else 'no'} | {_num(s.scale)} "
                    f"| {_num(s.offset)} | {_num(s.minimum)} | {_num(s.maximum)} | {s.unit or ''} | {meaning} |")
    return "\n".join(rows)


def render(db: Database | None = None) -> str:
    """The generated part of docs/dut.md, markers included."""
    db = db if db is not None else load_dbc()
    bus = (db.dbc.attributes["BusType"].value if db.dbc is not None and "BusType" in db.dbc.attributes else "?")
    parts = [BEGIN, "", f"Bus: {bus}; {len(db.messages)} frames; all signals little-endian (Intel).", "",
             "### Frames", "", frame_table(db), "", "### Signals of the frames a DUT reads or writes", ""]
    names = {m.name: m for m in db.messages}
    for name in DETAILED:
        if name not in names:
            raise DocError(f"frame {name} of the DUT contract is not in the DBC")
        parts += [signal_table(names[name]), ""]
    parts += ["GAP_RIGHT has GAP_LEFT's layout (right side). Its gaps and COIL_CMD's currents 10..19 are the "
              "right side's magnets.", "", END]
    return "\n".join(parts)


def generated_part(text: str) -> str:
    """The part of a document between the markers (markers included)."""
    try:
        start = text.index(BEGIN)
        end = text.index(END, start) + len(END)
    except ValueError:
        raise DocError(f"the document has no generated part (expected the markers {BEGIN!r} ... {END!r})") \
            from None
    return text[start:end]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.dut_doc", description=__doc__.split("\n\n")[0])
    p.add_argument("doc", nargs="?", default=str(DOC), help="the document to update (default docs/dut.md)")
    p.add_argument("--check", action="store_true", help="only compare: exit 1 if the tables differ from the DBC")
    args = p.parse_args(argv)
    path = Path(args.doc)
    try:
        text = path.read_text()
        old = generated_part(text)
        new = render()
    except (OSError, DocError) as exc:
        print(f"python -m bench.dut_doc: {exc}", file=sys.stderr)
        return 2
    if args.check:
        if old != new:
            print(f"{path}: the frame tables differ from drivers/tray.dbc; run python -m bench.dut_doc",
                  file=sys.stderr)
            return 1
        return 0
    if old != new:
        path.write_text(text.replace(old, new))
    return 0


if __name__ == "__main__":
    sys.exit(main())
