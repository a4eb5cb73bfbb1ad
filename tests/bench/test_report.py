"""``DIR/report.html``: every run writes it; it holds the verdict with limits and margins, the figures, the
timeline, loop timing, the configuration and a link to every file, needs no network, and loads in a real
browser (headless Chromium over the DevTools protocol: tables with rows, every image decoded)."""

from __future__ import annotations

import html.parser
import os
import re
from pathlib import Path

import pytest

from bench.report import margin, write_report
from bench.runner import RunResult, run_procedure
from tests.browser_cdp import Browser, need_chromium


class _Refs(html.parser.HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.refs: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        for name, value in attrs:
            if name in ("href", "src") and value:
                self.refs.append(value)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, RunResult]:
    tmp = tmp_path_factory.mktemp("report")
    return {
        "pass": run_procedure("levitation", tmp / "pass", overrides=["level=mil", "levitation.hold_s=0.5"],
                              progress=False),
        # 500 Hz with one sample of delay goes unstable: the controller trips, the run fails
        "fail": run_procedure("levitation", tmp / "fail", overrides=["level=mil", "levitation.hold_s=0.5",
                                                                      "control.rate_hz=500",
                                                                      "control.allow_unstable=true"], progress=False),
    }


@pytest.mark.parametrize(("value", "limits", "expected"), [
    (0.022, "x <= 0.1", (0.078, 0.78)),
    (4.79, "1.0 <= x", (3.79, 3.79)),
    (5.0, "4.95 <= x <= 5.05", (0.05, 1.0)),
    (5.06, "4.95 <= x <= 5.05", (-0.01, -0.2)),
    (-161.4, "-206.6 <= x <= -137.7", (23.7, 23.7 / 34.45)),
    (0.12, "x >= 0.1", (0.02, 0.2)),
])
def test_margin_of_numeric_limits(value: float, limits: str, expected: tuple[float, float]) -> None:
    got = margin(value, limits)
    assert got is not None
    assert got[0] == pytest.approx(expected[0], abs=1e-9) and got[1] == pytest.approx(expected[1], rel=1e-6)


@pytest.mark.parametrize(("value", "limits"), [(True, "x == True"), ("none", "'x' matches /^none$/"),
                                               (None, "x <= 1"), (float("nan"), "x <= 1"), (3.0, "")])
def test_no_margin_where_the_limit_is_not_a_numeric_bound(value: object, limits: str) -> None:
    assert margin(value, limits) is None


def test_every_run_writes_a_report_that_needs_no_network(runs: dict[str, RunResult]) -> None:
    for key, result in runs.items():
        path = result.out_dir / "report.html"
        text = path.read_text()
        assert re.search(r"(?i)(https?:)?//[a-z]", text.replace("https://no-color.org", "")) is None, key
        assert "<script" not in text
        refs = _Refs()
        refs.feed(text)
        files = [r for r in refs.refs if not r.startswith("#")]
        assert files, key
        for ref in files:                                # every link and image resolves inside the run
            assert (result.out_dir / ref).is_file(), (key, ref)
        listed = {r for r in files if not r.startswith("figures/") or r.endswith(".png")}
        on_disk = {p.relative_to(result.out_dir).as_posix() for p in result.out_dir.rglob("*")
                   if p.is_file() and p.name != "report.html"}
        assert on_disk <= listed | {"report.html"}, key  # a link to every artefact


def test_the_report_of_a_failed_run_puts_the_failures_first_with_their_margin(runs: dict[str, RunResult]) -> None:
    result = runs["fail"]
    assert result.outcome == "FAIL"
    text = (result.out_dir / "report.html").read_text()
    rows = re.findall(r"<tr class=\"fail\">(.*?)</tr>", text)
    assert rows, "no failing row"
    verdict = text[text.index('id="verdict-table"'):]
    first = re.search(r"<tbody><tr( class=\"fail\")?>", verdict)
    assert first is not None and first.group(1), "the first verdict row is not a failure"
    assert re.search(r"<td class=\"num\">-[\d.]+", "".join(rows)), "a failed numeric limit shows a negative margin"


def test_write_report_from_a_run_directory_is_repeatable(runs: dict[str, RunResult]) -> None:
    out = runs["pass"].out_dir
    before = (out / "report.html").read_text()
    write_report(out)
    assert (out / "report.html").read_text() == before


def test_a_directory_without_a_record_still_gets_a_readable_report(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("x")
    text = write_report(tmp_path).read_text()
    assert "NO RECORD" in text and "notes.txt" in text


def test_the_report_loads_in_a_real_browser(runs: dict[str, RunResult], tmp_path: Path) -> None:
    need_chromium()
    shots = Path(os.environ.get("MAGLEV_SCREENSHOTS", tmp_path))
    with Browser.start() as browser:
        for key, result in runs.items():
            page = browser.open((result.out_dir / "report.html").resolve().as_uri())
            assert page.evaluate("document.readyState") == "complete"
            assert page.evaluate("document.title").startswith("levitation: ")
            rows = page.evaluate("Object.fromEntries([...document.querySelectorAll('table[id]')]"
                                 ".map(t => [t.id, t.tBodies[0].rows.length]))")
            assert rows["verdict-table"] >= 10 and rows["timeline-table"] >= 4 and rows["files-table"] >= 5, rows
            assert rows["config-table"] > 50, rows
            images = page.evaluate("Promise.all([...document.images].map(i => i.decode().then(() => "
                                   "[i.getAttribute('src'), i.naturalWidth, i.naturalHeight], () => "
                                   "[i.getAttribute('src'), 0, 0])))")
            pngs = sorted(p.name for p in (result.out_dir / "figures").glob("*.png"))
            assert sorted(src.removeprefix("figures/") for src, _, _ in images) == pngs
            assert all(w > 0 and h > 0 for _, w, h in images), images
            # (a long text in the value column, e.g. a fault's cause, wraps: no column is pushed off the page)
            assert page.evaluate("document.querySelector('#verdict-table').scrollWidth <= "
                                 "document.querySelector('#verdict-table').parentElement.clientWidth + 1")
            badge = page.evaluate("getComputedStyle(document.querySelector('h1 .badge')).backgroundColor")
            assert badge == ("rgb(26, 127, 55)" if result.outcome == "PASS" else "rgb(207, 34, 46)")
            page.screenshot(shots / f"report-{key}.png")
            assert (shots / f"report-{key}.png").stat().st_size > 20_000


def test_a_long_text_in_a_numeric_column_wraps_instead_of_widening_the_table() -> None:
    """A measured cause of 190 characters sat in the right-aligned, unwrapped value column and pushed the
    limits, margins and outcomes off the page (fault-coil-trip's report)."""
    from bench.html import LONG_CELL, table

    cause = "gap error +2.67 mm at left magnet #4: roll error -3.36 mrad beyond 3.17 mrad, the instability limit"
    html = str(table(("measurement", "value"), [("cause", cause), ("peak_current_a", "2.601 A")], numeric=[1]))
    assert len(cause) > LONG_CELL
    assert f'<td class="text">{cause}</td>' in html and '<td class="num">2.601 A</td>' in html
