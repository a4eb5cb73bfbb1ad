"""The README is a user's manual that stands alone: short, its two commands first, every relative link
resolving inside the repository, and nothing pointing outside it (issue 15)."""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
MAX_README_LINES = 320

INSTALL_RUN = ("python3 -m venv .venv && .venv/bin/pip install -q -c constraints.txt . && "
               ".venv/bin/maglev-bench run eccentric-load --out runs/eccentric-load")
INSTALL_TEST = ("python3 -m venv .venv && .venv/bin/pip install -q -c constraints.txt -e '.[dev]' && "
                ".venv/bin/python -m pytest")

# [text](target) and ![alt](target); a target ends at whitespace or ')' (an optional "title" follows)
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^\s*(```|~~~)")


def _prose(text: str) -> str:
    """The text outside fenced code blocks (a link inside a code sample is not a link)."""
    out, fenced = [], False
    for line in text.splitlines():
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            out.append(line)
    return "\n".join(out)


def relative_links(path: Path) -> list[str]:
    targets = LINK.findall(_prose(path.read_text(encoding="utf-8")))
    return [t for t in targets if not re.match(r"^[a-z][a-z0-9+.-]*:", t, re.IGNORECASE) and not t.startswith("#")]


def test_readme_is_at_most_320_lines() -> None:
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= MAX_README_LINES, f"README.md has {n} lines, expected at most {MAX_README_LINES}: move detail to docs/"


def test_readme_starts_with_the_two_commands() -> None:
    lines = README.read_text(encoding="utf-8").splitlines()
    first_prose = next(i for i, line in enumerate(lines) if line.strip() and not line.startswith(("#", "    ")))
    indented = [line for line in lines[:first_prose] if line.startswith("    ")]
    assert indented == ["    " + INSTALL_RUN, "    " + INSTALL_TEST], (
        f"README.md must open with the two indented commands (install and run; install and test), got {indented}")


def test_ci_finds_the_test_command() -> None:
    """`.ci/run` greps the first indented `python3 -m venv .venv ... pytest` line and runs it."""
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    pattern = re.search(r"grep -m1 -E '([^']+)' README.md", ci)
    assert pattern, ".ci/run no longer greps README.md for the test command"
    found = [line for line in README.read_text(encoding="utf-8").splitlines() if re.search(pattern.group(1), line)]
    assert found and found[0].strip() == INSTALL_TEST, f".ci/run would run {found[:1]}, expected {INSTALL_TEST!r}"


def broken_links(doc: Path, root: Path = ROOT) -> list[str]:
    """Relative links of ``doc`` whose file does not exist or lies outside ``root``."""
    broken = []
    for target in relative_links(doc):
        file_part = unquote(target.split("#", 1)[0])
        resolved = (doc.parent / file_part).resolve()
        if not resolved.exists():
            broken.append(f"{target} (-> {resolved})")
        elif not resolved.is_relative_to(root):
            broken.append(f"{target} (outside the repository: {resolved})")
    return broken


@pytest.mark.parametrize("doc", [README, *DOCS], ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(doc: Path) -> None:
    broken = broken_links(doc)
    assert not broken, f"{doc.relative_to(ROOT)}: links to missing files: {broken}"


def test_the_link_checker_finds_broken_links(tmp_path: Path) -> None:
    """The checker itself: it must see the README's links to docs/, and flag a missing or outside target."""
    assert any(link.startswith("docs/") for link in relative_links(README)), relative_links(README)
    (tmp_path / "repo" / "docs").mkdir(parents=True)
    (tmp_path / "repo" / "docs" / "there.md").write_text("x")
    (tmp_path / "outside.md").write_text("x")
    doc = tmp_path / "repo" / "README.md"
    doc.write_text("[ok](docs/there.md#a) [gone](docs/gone.md) ![img](docs/none.png) [out](../outside.md)\n"
                   "[web](https://example.org/x.md) [anchor](#here)\n```\n[in code](docs/code.md)\n```\n")
    got = [b.split(" ", 1)[0] for b in broken_links(doc, root=tmp_path / "repo")]
    assert got == ["docs/gone.md", "docs/none.png", "../outside.md"], got


@pytest.mark.parametrize("doc", [README, *DOCS], ids=lambda p: str(p.relative_to(ROOT)))
def test_no_reference_outside_the_repository(doc: Path) -> None:
    text = doc.read_text(encoding="utf-8")
    for needle in ("../shared", "/work/shared", "SPEC.md"):
        assert needle not in text, f"{doc.relative_to(ROOT)} refers to {needle!r}, which users do not have"


SOURCES = sorted(p for pkg in ("bench", "controller", "plantsim", "drivers", "procedures")
                 for p in (ROOT / pkg).rglob("*.py"))
SPEC_CITATION = re.compile(r"\bSPEC(?:'s)?\b(?! ?\.toml| ?=)")


def test_the_code_cites_the_repositorys_docs_not_a_spec_users_do_not_have() -> None:
    """Docstrings cite docs/physics.md (the corrected equations), not the project-internal SPEC; the word in
    ``campaign SPEC.toml`` (a command's argument) is not a citation."""
    cited = [f"{p.relative_to(ROOT)}:{n}" for p in SOURCES
             for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
             if SPEC_CITATION.search(line)]
    assert not cited, cited
