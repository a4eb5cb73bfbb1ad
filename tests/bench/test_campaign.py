"""Campaigns end to end on real Dask clusters (mil, 2 workers, short levitations). One campaign serves most
tests: stopped by Ctrl-C (no process left, parquet readable), then resumed by the same command (skips what
is recorded, runs the rest; a third time runs nothing; another spec is refused); its expectation is wrong
for one gain on purpose (exit 1, listed, full artefacts kept for those runs only); a run it ran after the
resume, re-run alone, gives the same measurements; its report loads in headless Chromium. Then an
external scheduler and worker started here on 127.0.0.1, with an ERROR run recorded with its reason."""

from __future__ import annotations

import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest

from tests.browser_cdp import Browser, need_chromium
from tests.dask_cluster import dask_cluster

ROOT = Path(__file__).resolve().parents[2]
DISAGREE_SPEC = """
[campaign]
procedure = "levitation"
runs = 2
seed = 3
description = "test: the expectation is wrong for the stiff gain on purpose"
[set]
level = "mil"
"levitation.hold_s" = 0.5
[vary."controller.kp_a_per_m"]
values = [1200.0, 1300.0, 1400.0, 1700.0]
[vary."controller.kd_a_s_per_m"]
uniform = [9.0, 11.0]
[[expect.case]]
when = "controller.kp_a_per_m > 1500"
outcome = "FAIL"
[[expect.case]]
outcome = "PASS"
measurements.hover_gap_mm = [4.95, 5.05]
"""
N_RUNS = 8                     # 4 grid points x 2; runs 6 and 7 (kp 1700) disagree


def campaign(*args: str, timeout: float = 400) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "bench.cli", "campaign", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, check=False)


def rows_of(out: Path) -> list[dict[str, Any]]:
    return sorted(pq.read_table(out / "campaign.parquet").to_pylist(), key=lambda r: r["run"])


def journal_lines(out: Path) -> list[str]:
    return [line for line in (out / "results.jsonl").read_text().splitlines() if line.strip()]


# --- the module's campaign: Ctrl-C, then the same command again ------------------------------------------


def descendants(pid: int) -> set[int]:
    """Every process below ``pid`` (by the ppid of /proc/*/stat)."""
    parents: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                raw = Path(f"/proc/{entry}/stat").read_bytes()
            except OSError:
                continue
            parents[int(entry)] = int(raw[raw.rfind(b")") + 2:].split()[1])
    out: set[int] = set()
    frontier = {pid}
    while frontier:
        frontier = {p for p, pp in parents.items() if pp in frontier} - out
        out |= frontier
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_bytes()
    except OSError:
        return False
    return state[state.rfind(b")") + 2:].split()[0] not in (b"Z", b"X")


@dataclass
class Campaign:
    spec: Path
    out: Path
    interrupted: subprocess.CompletedProcess[str]     # the first command, stopped by Ctrl-C
    seen: set[int]                                    # its descendants (the cluster's processes)
    left_behind: list[int]                            # those still alive 10 s after it exited
    rows_at_stop: list[dict[str, Any]]                # its parquet, as the interrupted campaign left it
    journal_at_stop: set[int]                         # the runs its journal held
    status_at_stop: str
    report_at_stop: bool
    resumed: subprocess.CompletedProcess[str]         # the same command again


@pytest.fixture(scope="module")
def disagree(tmp_path_factory: pytest.TempPathFactory) -> Campaign:
    """Ctrl-C to the campaign's process group (as a terminal sends it) once two runs are in the journal,
    then the same command again, which resumes. (One campaign serves every test here: each embedded
    cluster costs its workers' start-up.)"""
    base = tmp_path_factory.mktemp("campaign")
    spec = base / "disagree.toml"
    spec.write_text(DISAGREE_SPEC)
    out = base / "out"
    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "campaign", str(spec), "--out", str(out),
                             "--workers", "2", "--quiet"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        seen: set[int] = set()
        while time.monotonic() < deadline:
            seen |= descendants(proc.pid)
            if (out / "results.jsonl").exists() and len(journal_lines(out)) >= 2:
                break
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.2)
        seen |= descendants(proc.pid)
        os.killpg(proc.pid, signal.SIGINT)        # as a terminal does: the whole process group
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    deadline = time.monotonic() + 10
    while any(alive(p) for p in seen) and time.monotonic() < deadline:
        time.sleep(0.1)
    interrupted = subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)
    left = [p for p in seen if alive(p)]
    rows = rows_of(out) if (out / "campaign.parquet").exists() else []
    done = {json.loads(line)["run"] for line in journal_lines(out)}
    status = json.loads((out / "campaign.json").read_text())["status"]
    report = (out / "report.html").exists()
    resumed = campaign(str(spec), "--out", str(out), "--workers", "2", "--quiet")
    return Campaign(spec, out, interrupted, seen, left, rows, done, status, report, resumed)


def test_ctrl_c_stops_cleanly(disagree: Campaign) -> None:
    """Exit 1, no process left, the parquet readable with exactly the journal's runs, status interrupted,
    the report written."""
    c = disagree
    assert c.interrupted.returncode == 1, c.interrupted.stderr[-3000:]
    assert "Ctrl-C: no new runs" in c.interrupted.stderr
    assert "interrupted" in c.interrupted.stdout
    assert len(c.seen) >= 2, "the campaign's worker processes were not seen"
    assert not c.left_behind, "processes left behind"
    assert 2 <= len(c.rows_at_stop) < N_RUNS and {r["run"] for r in c.rows_at_stop} == c.journal_at_stop
    assert c.status_at_stop == "interrupted"
    assert c.report_at_stop


def test_the_same_command_resumes_runs_only_the_missing_ones(disagree: Campaign) -> None:
    c = disagree
    n = len(c.rows_at_stop)
    assert f"resuming {c.out}: {n} of {N_RUNS} runs recorded, {N_RUNS - n} to run" in c.resumed.stderr
    after = rows_of(c.out)
    assert [r["run"] for r in after] == list(range(N_RUNS))
    assert {r["run"]: (r["m.hover_gap_mm"], r["started"]) for r in after if r["run"] in c.journal_at_stop} == \
        {r["run"]: (r["m.hover_gap_mm"], r["started"]) for r in c.rows_at_stop}      # not run again
    assert json.loads((c.out / "campaign.json").read_text())["status"] == "complete"
    n_dirs = len(list((c.out / "runs").iterdir()))
    res = campaign(str(c.spec), "--out", str(c.out), "--workers", "2", "--quiet")
    assert res.returncode == 1 and f"{N_RUNS} of {N_RUNS} runs recorded, 0 to run" in res.stderr
    assert len(list((c.out / "runs").iterdir())) == n_dirs


def test_runs_that_disagree_exit_1_are_listed_and_keep_their_artefacts(disagree: Campaign) -> None:
    out, res = disagree.out, disagree.resumed
    assert res.returncode == 1, res.stderr[-3000:]
    rows = rows_of(out)
    assert [r["run"] for r in rows] == list(range(N_RUNS))
    assert all(r["outcome"] == "PASS" for r in rows), [r["reason"] for r in rows]
    assert [r["agrees"] for r in rows] == [True] * 6 + [False] * 2
    assert [r["expected"] for r in rows[6:]] == ["FAIL", "FAIL"]
    assert rows[0]["expected"] == "PASS; 4.95 <= hover_gap_mm <= 5.05"
    assert all(4.95 <= r["m.hover_gap_mm"] <= 5.05 for r in rows)
    for r in rows[6:]:          # (listed by the resumed command too, whichever command ran them)
        assert f"run {r['run']} (controller.kp_a_per_m=1700" in res.stdout
        assert r["rerun"] in res.stdout
        assert "expected FAIL, got PASS" in r["why"]
        assert r["kept"]
        assert (Path(r["run_dir"]) / "trace.parquet").exists()
        assert list((Path(r["run_dir"]) / "figures").glob("*.png"))
    for r in rows[:6]:
        assert not r["kept"]
        names = {p.name for p in Path(r["run_dir"]).iterdir()}
        assert {"record.json", "junit.xml", "events.json"} <= names and "trace.parquet" not in names
    meta = json.loads((out / "campaign.json").read_text())
    assert meta["status"] == "complete" and meta["disagree"] == 2 and len(meta["plan"]) == N_RUNS
    assert len({r["worker"] for r in rows}) >= 2 and all(r["worker_run"] >= 1 for r in rows)


def test_a_run_rerun_alone_gives_the_same_measurements(disagree: Campaign, tmp_path: Path) -> None:
    """A run the resumed command ran: its re-run line alone gives it bit for bit (so a resumed campaign's
    runs are the ones an uninterrupted campaign would have run)."""
    row = next(r for r in rows_of(disagree.out) if r["run"] not in disagree.journal_at_stop)
    argv = shlex.split(row["rerun"])
    argv[argv.index("--out") + 1] = str(tmp_path / "alone")
    res = subprocess.run([sys.executable, "-m", "bench.cli", *argv[1:], "--no-figures", "--quiet"],
                         capture_output=True, text=True, timeout=300, cwd=ROOT, check=False)
    assert res.returncode == 0, res.stderr[-2000:]
    record = json.loads((tmp_path / "alone" / "record.json").read_text())
    alone = {name: m.get("measured_value") for phase in record["phases"]
             for name, m in phase["measurements"].items()}
    campaign_values = {k[2:]: v for k, v in row.items() if k.startswith("m.")}
    assert campaign_values.keys() == alone.keys()
    for name, value in campaign_values.items():
        assert alone[name] == value, name             # bit for bit: the same seed and configuration
    assert record["metadata"]["bench_config"]["sensors"]["seed"] == row["seed"]


def test_another_spec_into_a_campaign_directory_is_refused(disagree: Campaign, tmp_path: Path) -> None:
    out = disagree.out
    other = tmp_path / "other.toml"
    other.write_text(DISAGREE_SPEC.replace("runs = 2", "runs = 3"))
    meta = (out / "campaign.json").read_bytes()
    journal = (out / "results.jsonl").read_bytes()
    res = campaign(str(other), "--out", str(out), "--workers", "2")
    assert res.returncode == 2
    assert "holds another campaign" in res.stderr
    assert (out / "campaign.json").read_bytes() == meta and (out / "results.jsonl").read_bytes() == journal


def test_report_in_headless_chromium(disagree: Campaign, tmp_path: Path) -> None:
    need_chromium()
    out = disagree.out
    with Browser.start() as browser:
        page = browser.open((out / "report.html").as_uri())
        counts = page.evaluate("document.querySelectorAll('#counts tbody tr').length")
        disagreeing = page.evaluate("Array.from(document.querySelectorAll('#disagree tbody tr'))"
                                    ".map(r => r.cells[0].textContent)")
        runs = page.evaluate("document.querySelectorAll('#runs tbody tr').length")
        reruns = page.evaluate("Array.from(document.querySelectorAll('#reruns pre')).map(p => p.textContent)")
        images = page.images()
        links = page.evaluate("Array.from(document.querySelectorAll('#disagree a')).map(a => a.href)")
        shot = page.screenshot(tmp_path / "report.png")
    assert counts == 2                      # PASS, and the total line
    assert disagreeing == ["6", "7"]
    assert runs == N_RUNS
    assert reruns == [r["rerun"] for r in rows_of(out)[6:]]
    assert {i["id"] for i in images} == {"verdict-map", "histograms"}
    assert all(i["complete"] and i["width"] > 0 and i["height"] > 0 for i in images), images
    assert links and all(Path(link.removeprefix("file://")).exists() for link in links if link.endswith(".json"))
    assert page_resources_offline(out)
    assert shot.stat().st_size > 20_000
    shutil.copy(shot, Path(os.environ.get("CAMPAIGN_SCREENSHOT_DIR", tmp_path)) / "campaign-report.png")


def page_resources_offline(out: Path) -> bool:
    """The report references nothing outside itself but its own run directories (no CDN, no script)."""
    text = (out / "report.html").read_text()
    return "http://" not in text and "https://" not in text and "<script" not in text


# --- an external scheduler and worker ---------------------------------------------------------------------


EXTERNAL_SPEC = """
[campaign]
procedure = "levitation"
seed = 11
[set]
"levitation.hold_s" = 0.5
"bus.interface" = "socketcan"
"bus.channel" = "vcan-campaign-none"
[vary.level]
values = ["mil", "sil"]
[[expect.case]]
when = "level == 'sil'"
outcome = "ERROR"
reason = "no network interface"
[[expect.case]]
outcome = "PASS"
"""


def test_external_scheduler_runs_the_campaign_and_records_an_error_run(tmp_path: Path) -> None:
    """A scheduler and a worker started here on 127.0.0.1 (free ports), stopped by PID afterwards. The sil
    run cannot open its bus: an ERROR with its reason, which this spec expects (exit 0)."""
    with dask_cluster(tmp_path, workers=1) as address:
        spec = tmp_path / "external.toml"
        spec.write_text(EXTERNAL_SPEC)
        out = tmp_path / "out"
        res = campaign(str(spec), "--out", str(out), "--scheduler", address, "--quiet")
        assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
        rows = rows_of(out)
        assert [(r["outcome"], r["agrees"]) for r in rows] == [("PASS", True), ("ERROR", True)]
        assert "no network interface 'vcan-campaign-none'" in rows[1]["reason"]
        assert {r["worker"] for r in rows} == {rows[0]["worker"]} and rows[0]["worker"].startswith("tcp://127.0.0.1:")


def test_a_lean_run_that_is_not_kept_loses_its_heavy_files_and_its_sessions(tmp_path: Path) -> None:
    """Lean mode: what a report of the run would be drawn from goes, the tray's files and each EMS session's
    (its journals, recording and CAN log); the record, the events and the logs stay."""
    from types import SimpleNamespace

    from bench.campaign_worker import _finish_artefacts

    run = tmp_path / "run"
    session = run / "sessions" / "00-fl-p6mm"
    session.mkdir(parents=True)
    for name in ("session.json", "ems_plant.bin", "ems_controller.bin", "telemetry.rrd", "can.blf", "ems_plant.log"):
        (session / name).write_text("x")
    for name in ("trace.parquet", "record.json", "events.json", "roa.json"):
        (run / name).write_text("x")
    _finish_artefacts(SimpleNamespace(out_dir=run), None, False, False, None)
    assert sorted(p.name for p in run.iterdir()) == ["events.json", "record.json", "roa.json", "sessions"]
    assert sorted(p.name for p in session.iterdir()) == ["ems_plant.log", "session.json"]
