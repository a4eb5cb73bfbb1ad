"""``maglev-bench recover DIR``: the final record of a run whose orchestrator was killed.

A run's ``record.json`` is provisional while it runs (outcome ``INCOMPLETE``, see :mod:`bench.runner`);
if the orchestrator dies (SIGKILL, a crash of the machine's session) it stays so. ``recover`` checks that
no process of the run is left (the orchestrator and every process it registered in
``DIR/orchestrator.json``, by PID and start time), then writes what the run left as its final record:
the per-period rows (``plant.bin``, ``controller.bin``: written incrementally, so everything up to the
kill) as ``trace.parquet`` (every field of them: the journals are then removed, as the runner does,
:func:`bench.trace_file.finalize_records`), the controller's events as ``events.json``, the frames merged
into ``can.log``, and ``record.json`` with outcome ``KILLED``, the phases the provisional record holds, and
what is known of the end (the last period, bench time and state each process recorded). At ``mil`` the signals lived in
the orchestrator's memory: the record says that nothing of them remains.

An EMS run at sil (``DIR/sessions/NN-design-tag/``, each session with its processes in its own
``orchestrator.json``, checked too) gets its sessions' journals as ``trace.parquet``, one case per session,
the last as far as it got (:func:`bench.ems_records.recover_ems_records`: every journal it reproduces is
removed; a torn one stays).
"""

from __future__ import annotations

import errno
import json
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.records import (
    OWNER_NAME,
    atomic_write,
    atomic_write_json,
    describe_write_error,
    process_alive,
    read_events,
    read_owner,
    release_reserve,
)


class RecoverError(ValueError):
    """The directory cannot be recovered (not a run, a final record, a run still going); says why."""


@dataclass
class Recovered:
    out_dir: Path
    outcome: str
    description: str
    rows: dict[str, int] = field(default_factory=dict)
    written: list[str] = field(default_factory=list)
    write_errors: list[str] = field(default_factory=list)


def _load_record(run_dir: Path) -> dict[str, Any] | None:
    path = run_dir / "record.json"
    if not path.exists():
        return None
    try:
        value = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise RecoverError(f"{path}: not readable as JSON ({exc}); expected the run's record") from None
    if not isinstance(value, dict):
        raise RecoverError(f"{path}: expected a JSON object (an OpenHTF record), got {type(value).__name__}")
    return value


def survivors(run_dir: Path) -> list[str]:
    """The run's processes still running (orchestrator first; an EMS session's as ``session/name``), as
    ``name (pid N)``."""
    from bench.ems_records import session_dirs

    owner = read_owner(run_dir)
    alive = []
    if isinstance(owner.get("pid"), int) and process_alive(owner["pid"], owner.get("start_ticks")):
        alive.append(f"orchestrator (pid {owner['pid']})")
    owners = [("", owner), *((f"{d.name}/", read_owner(d)) for d in session_dirs(run_dir))]
    for where, own in owners:
        for name, proc in sorted((own.get("processes") or {}).items()):
            if isinstance(proc, dict) and isinstance(proc.get("pid"), int) and \
                    process_alive(proc["pid"], proc.get("start_ticks")):
                alive.append(f"{where}{name} (pid {proc['pid']})")
    return alive


def _controller_events(run_dir: Path) -> list[tuple[float, str]]:
    return read_events(run_dir / "controller_events.jsonl")


def recover(run_dir: Path) -> Recovered:
    """Write the final record of a killed run in ``run_dir`` (RecoverError if it is not one)."""
    from controller.statemachine import State

    if not run_dir.is_dir():
        raise RecoverError(f"{run_dir}: not a directory; expected the run directory of a killed run")
    record = _load_record(run_dir)
    owner = read_owner(run_dir)
    if record is None and not owner:
        raise RecoverError(f"{run_dir}: no record.json or {OWNER_NAME}; expected the run directory of a run")
    if record is not None and record.get("outcome") != "INCOMPLETE":
        raise RecoverError(f"{run_dir / 'record.json'} is final (outcome {record.get('outcome')!r}): nothing to "
                           f"recover")
    alive = survivors(run_dir)
    if alive:
        raise RecoverError(f"{run_dir}: the run is not over: still running: {', '.join(alive)}")
    record = record or {"outcome": "INCOMPLETE", "phases": [], "metadata": {"procedure": owner.get("procedure")},
                        "provisional": {"running": "start-up"}}
    provisional = record.get("provisional") or {}
    running = provisional.get("running", "?")
    pid = owner.get("pid", provisional.get("orchestrator_pid", "?"))
    result = Recovered(run_dir, "KILLED", "")
    from bench.ems_records import session_dirs

    if session_dirs(run_dir):
        return _recover_ems(run_dir, record, result, running, pid)

    from bench.trace_file import TRACE_FILE, finalize_records, run_rows

    # (the journals, or the rows trace.parquet holds if the run got as far as removing them)
    plant, ctrl = run_rows(run_dir, "plant"), run_rows(run_dir, "controller")
    result.rows = {"plant.bin": int(plant.shape[0]), "controller.bin": int(ctrl.shape[0])}
    known = []
    if ctrl.shape[0]:
        last = ctrl[-1]
        known.append(f"the controller's last row: period {int(last['n'])} at t = {float(last['t']):.3f} s, state "
                     f"{State(int(last['state'])).name}")
    if plant.shape[0]:
        known.append(f"the plant's last row: period {int(plant[-1]['n'])} at t = {float(plant[-1]['t']):.3f} s, "
                     f"heave {float(plant[-1]['pose'][0]) * 1e3:+.3f} mm")
    if not known:
        level = (record.get("metadata") or {}).get("level", owner.get("level"))
        known.append("no per-period rows: " + ("at mil the signals were in the orchestrator's memory, nothing of "
                                               "them remains" if level == "mil" else "none had been written"))
    result.description = (f"the orchestrator (pid {pid}) was killed while {running!r} ran (its last provisional "
                          f"record: {provisional.get('written_unix_s', '?')}); " + "; ".join(known)
                          + "; record rebuilt by `maglev-bench recover` from what the run left")

    save = _saver(run_dir, result)

    if ctrl.shape[0]:
        level = str((record.get("metadata") or {}).get("level", owner.get("level", "?")))
        save(TRACE_FILE, lambda: finalize_records(run_dir, meta={"level": level, "recovered": "yes"}))
    events = [*_controller_events(run_dir), (float(ctrl["t"][-1]) if ctrl.shape[0] else 0.0,
                                             f"orchestrator killed while {running!r} ran (recovered)")]
    save("events.json", lambda: atomic_write_json(run_dir / "events.json",
                                                  [{"t_s": round(t, 6), "event": e} for t, e in events], reserve=True))
    if (run_dir / "frames.bin").exists():
        from bench.framelog import BLF_NAME, BUS_LOG_FORMATS, CANDUMP_NAME, finish_bus_log

        bus = ((record.get("metadata") or {}).get("bench_config") or {}).get("bus") or {}
        fmt = bus.get("log", "blf") if isinstance(bus, dict) and bus.get("log") in BUS_LOG_FORMATS else "blf"
        save(BLF_NAME if fmt == "blf" else CANDUMP_NAME, lambda: finish_bus_log(run_dir, fmt))
    return _final(run_dir, record, result, save)


def _recover_ems(run_dir: Path, record: dict[str, Any], result: Recovered, running: Any, pid: Any) -> Recovered:
    """An EMS run's sessions: their journals as trace.parquet (one case each), the events, the record."""
    from bench.ems_records import JOURNALS, recover_ems_records, session_dirs, session_journals
    from bench.trace_file import TRACE_FILE

    known, bench_s = [], 0.0
    for d in session_dirs(run_dir):
        plant, ctrl = session_journals(d)
        for name, rows in zip(JOURNALS, (plant, ctrl), strict=True):
            result.rows[f"{d.name}/{name}"] = int(rows.shape[0])
        if ctrl.shape[0]:
            bench_s += float(ctrl["t"][-1])
            known = [f"the last session, {d.name}: the controller's last row period {int(ctrl[-1]['n'])} at "
                     f"t = {float(ctrl[-1]['t']):.3f} s" + (f", the plant's period {int(plant[-1]['n'])}, gap "
                                                            f"{float(plant[-1]['gap']) * 1e3:.3f} mm"
                                                            if plant.shape[0] else "")]
    if not known:
        known = ["no per-period rows: no session had written any"]
    result.description = (f"the orchestrator (pid {pid}) was killed while {running!r} ran (its last provisional "
                          f"record: {(record.get('provisional') or {}).get('written_unix_s', '?')}); "
                          + "; ".join(known) + "; record rebuilt by `maglev-bench recover` from what the run left")

    save = _saver(run_dir, result)

    def fold() -> None:
        meta = {"level": str((record.get("metadata") or {}).get("level", "sil")), "rig": "ems", "recovered": "yes"}
        try:
            recover_ems_records(run_dir, meta=meta)
        except (ValueError, TypeError) as exc:       # (an unreadable file: the journals stay)
            raise OSError(errno.EIO, f"{type(exc).__name__}: {exc}; the journals stay") from exc

    if any(result.rows.values()):
        save(TRACE_FILE, fold)
    events = [(round(bench_s, 6), f"orchestrator killed while {running!r} ran (recovered)")]
    save("events.json", lambda: atomic_write_json(run_dir / "events.json",
                                                  [{"t_s": t, "event": e} for t, e in events], reserve=True))
    return _final(run_dir, record, result, save)


def _saver(run_dir: Path, result: Recovered) -> Callable[[str, Callable[[], object]], None]:
    """``save(name, write)``: run ``write``; the file written goes to ``result.written``, an OSError to its
    ``write_errors``."""

    def save(name: str, write: Callable[[], object]) -> None:
        try:
            write()
            result.written.append(name)
        except OSError as exc:
            result.write_errors.append(describe_write_error(run_dir / name, exc))

    return save


def _final(run_dir: Path, record: dict[str, Any], result: Recovered,
           save: Callable[[str, Callable[[], object]], None]) -> Recovered:
    """record.json (outcome KILLED) and junit.xml; the space reserve released."""
    now_ms = int(time.time() * 1000)
    final = {**record, "outcome": "KILLED", "end_time_millis": now_ms,
             "outcome_details": [{"code": "KILLED", "description": result.description}],
             "recovered": {"rows": result.rows, "written": list(result.written), "write_errors": result.write_errors,
                           "recovered_unix_s": round(now_ms / 1000, 3)}}
    final.pop("provisional", None)
    save("record.json", lambda: atomic_write_json(run_dir / "record.json", final, indent=2, reserve=True))
    save("junit.xml", lambda: _write_junit(run_dir / "junit.xml", final))
    release_reserve(run_dir)
    return result


def _write_junit(path: Path, record: dict[str, Any]) -> None:
    """One test case per phase the record holds, and an error case for the kill."""
    phases = [p for p in record.get("phases", []) if isinstance(p, dict)]
    suite = str((record.get("metadata") or {}).get("procedure", "run"))
    root = ET.Element("testsuites", name="maglev-bench")
    bad = sum(1 for p in phases if p.get("outcome") in ("FAIL", "ERROR"))
    ts = ET.SubElement(root, "testsuite", name=suite, tests=str(len(phases) + 1), failures=str(bad), errors="1")
    for p in phases:
        case = ET.SubElement(ts, "testcase", classname=suite, name=str(p.get("name")))
        if p.get("outcome") == "FAIL":
            ET.SubElement(case, "failure", message="phase failed", type="measurement")
        elif p.get("outcome") == "ERROR":
            ET.SubElement(case, "error", message="phase error", type="error")
    killed = ET.SubElement(ts, "testcase", classname=suite, name="killed")
    ET.SubElement(killed, "error", message=record["outcome_details"][0]["description"], type="KILLED")
    ET.indent(root)
    tree = ET.ElementTree(root)
    atomic_write(path, lambda f: tree.write(f, encoding="utf-8", xml_declaration=True), reserve=True)
