"""JUnit XML from an OpenHTF test record: one test case per phase, measurements as properties."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any


def _value(m: Any) -> str:
    return repr(m.measured_value.value) if m.measured_value.is_value_set else "<unset>"


def junit_tree(record: Any, *, suite: str) -> ET.ElementTree:
    phases = list(record.phases)
    failures = sum(1 for p in phases if p.outcome is not None and p.outcome.name == "FAIL")
    errors = sum(1 for p in phases if p.outcome is not None and p.outcome.name == "ERROR")
    skipped = sum(1 for p in phases if p.outcome is not None and p.outcome.name == "SKIP")
    total_s = max(0.0, (record.end_time_millis - record.start_time_millis) / 1000.0)
    root = ET.Element("testsuites", name="maglev-bench")
    ts = ET.SubElement(root, "testsuite", name=suite, tests=str(len(phases)), failures=str(failures),
                       errors=str(errors), skipped=str(skipped), time=f"{total_s:.3f}")
    props = ET.SubElement(ts, "properties")
    ET.SubElement(props, "property", name="outcome", value=record.outcome.name if record.outcome else "?")
    ET.SubElement(props, "property", name="dut_id", value=str(record.dut_id))
    for phase in phases:
        secs = max(0.0, (phase.end_time_millis - phase.start_time_millis) / 1000.0)
        case = ET.SubElement(ts, "testcase", classname=f"{suite}", name=phase.name, time=f"{secs:.3f}")
        cprops = ET.SubElement(case, "properties")
        bad = []
        for m in phase.measurements.values():
            ET.SubElement(cprops, "property", name=m.name, value=_value(m))
            if m.outcome is not None and m.outcome.name != "PASS":
                limits = "; ".join(str(v) for v in m.validators) or "set"
                bad.append(f"{m.name} = {_value(m)} (expected {limits})")
        outcome = phase.outcome.name if phase.outcome is not None else "?"
        if outcome == "FAIL":
            el = ET.SubElement(case, "failure", message="; ".join(bad) or "phase failed", type="measurement")
            el.text = "\n".join(bad)
        elif outcome == "ERROR":
            details = "; ".join(f"{d.code}: {d.description}" for d in record.outcome_details) or "phase error"
            ET.SubElement(case, "error", message=details, type="error")
        elif outcome == "SKIP":
            ET.SubElement(case, "skipped")
    ET.indent(root)
    return ET.ElementTree(root)


def write_junit(path: Path, record: Any, *, suite: str) -> None:
    """``path`` atomically (:func:`bench.records.atomic_write`)."""
    from bench.records import atomic_write

    tree = junit_tree(record, suite=suite)
    atomic_write(path, lambda f: tree.write(f, encoding="utf-8", xml_declaration=True), reserve=True)
