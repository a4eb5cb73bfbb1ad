"""Small, dependency-free HTML helpers for the bench's offline reports (run report, compare, campaign).

Everything a page needs is inline (one ``<style>``, no script, no font or CDN): a report opens from the
run directory in any browser without a network. Images are linked relatively (``figures/pose.png``), so
the page stays small and works as long as it sits in its run directory.

* :func:`page` wraps a body in a complete document with the shared stylesheet :data:`CSS`;
* :func:`table` renders rows (cells are escaped unless passed as :class:`Raw`), with an optional class per
  row (``pass``/``fail``/``other``: coloured like the outcome badges);
* :func:`badge` is an outcome (PASS, FAIL, ERROR, ABORTED, ...) as a coloured label;
* :func:`esc` escapes text; :func:`link` and :func:`figure` the usual elements.
"""

from __future__ import annotations

import html
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

__all__ = ["CSS", "Raw", "badge", "esc", "figure", "link", "outcome_class", "page", "section", "table"]

CSS = """
:root { --pass: #1a7f37; --fail: #cf222e; --other: #9a6700; --muted: #57606a; --line: #d0d7de; }
* { box-sizing: border-box; }
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, "DejaVu Sans", sans-serif; color: #1f2328;
       margin: 0 auto; max-width: 1280px; padding: 16px 24px 48px; }
h1 { font-size: 22px; margin: 8px 0 4px; }
h2 { font-size: 17px; margin: 28px 0 8px; border-bottom: 1px solid var(--line); padding-bottom: 4px; }
p.meta, .muted { color: var(--muted); }
nav a { margin-right: 14px; }
table { border-collapse: collapse; width: 100%; margin: 6px 0 12px; font-size: 13px; }
table.compact { width: auto; min-width: 40%; }
th, td { border-bottom: 1px solid var(--line); padding: 4px 8px; text-align: left; vertical-align: top; }
th { background: #f6f8fa; position: sticky; top: 0; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
td.text { max-width: 32em; overflow-wrap: anywhere; }
tr.fail td { background: #ffebe9; }
tr.other td { background: #fff8c5; }
.badge { display: inline-block; padding: 1px 8px; border-radius: 10px; color: #fff; font-weight: 600;
         font-size: 12px; letter-spacing: .02em; }
.badge.pass { background: var(--pass); } .badge.fail { background: var(--fail); }
.badge.other { background: var(--other); }
h1 .badge { font-size: 15px; vertical-align: middle; }
figure { margin: 10px 0 18px; }
figure img { max-width: 100%; height: auto; border: 1px solid var(--line); }
figcaption { color: var(--muted); font-size: 12px; }
.figures { display: grid; grid-template-columns: repeat(auto-fill, minmax(560px, 1fr)); gap: 8px 16px; }
code, pre { font: 12px/1.4 ui-monospace, SFMono-Regular, Menlo, Consolas, "DejaVu Sans Mono", monospace; }
pre { background: #f6f8fa; padding: 8px; overflow-x: auto; }
details > summary { cursor: pointer; color: var(--muted); }
"""


@dataclass(frozen=True)
class Raw:
    """HTML that is inserted as it is (already escaped or built by these helpers)."""

    html: str

    def __str__(self) -> str:
        return self.html


def esc(value: object) -> str:
    """``value`` as escaped text (a :class:`Raw` passes through)."""
    return value.html if isinstance(value, Raw) else html.escape(str(value), quote=True)


def outcome_class(outcome: str) -> str:
    """``pass`` for PASS, ``fail`` for FAIL and ERROR, ``other`` for the rest (ABORTED, TIMEOUT, ...)."""
    o = outcome.upper()
    return "pass" if o == "PASS" else "fail" if o in ("FAIL", "ERROR") else "other"


def badge(outcome: str) -> Raw:
    return Raw(f'<span class="badge {outcome_class(outcome)}">{esc(outcome)}</span>')


def link(href: str, text: object | None = None) -> Raw:
    return Raw(f'<a href="{esc(href)}">{esc(href if text is None else text)}</a>')


def figure(src: str, caption: str, *, alt: str | None = None) -> Raw:
    return Raw(f'<figure><a href="{esc(src)}"><img src="{esc(src)}" alt="{esc(alt or caption)}" loading="eager">'
               f'</a><figcaption>{esc(caption)}</figcaption></figure>')


def section(anchor: str, title: str, *parts: object) -> Raw:
    body = "\n".join(esc(p) for p in parts)
    return Raw(f'<section id="{esc(anchor)}"><h2>{esc(title)}</h2>\n{body}\n</section>')


LONG_CELL = 32
"""A numeric column's cell longer than this [characters] is a text: it wraps (see :func:`table`)."""


def table(header: Sequence[str], rows: Iterable[Sequence[object]], *, row_classes: Iterable[str] | None = None,
          numeric: Iterable[int] = (), table_id: str | None = None, compact: bool = False) -> Raw:
    """A table; ``numeric`` column indices are right-aligned and kept on one line, unless a cell holds a
    text longer than :data:`LONG_CELL` characters (a measured cause, a message), which wraps left-aligned
    instead of pushing every other column off the page; ``row_classes`` one class per row ("" none);
    ``compact``: as wide as its content, not the page."""
    nums = set(numeric)
    classes = list(row_classes) if row_classes is not None else None
    head = "".join(f"<th>{esc(h)}</th>" for h in header)
    body = []
    for i, row in enumerate(rows):
        cls = classes[i] if classes is not None and i < len(classes) else ""
        cells = "".join(f'<td class="{"text" if len(str(c)) > LONG_CELL else "num"}">{esc(c)}</td>' if j in nums
                        else f"<td>{esc(c)}</td>" for j, c in enumerate(row))
        body.append(f'<tr class="{esc(cls)}">{cells}</tr>' if cls else f"<tr>{cells}</tr>")
    ident = f' id="{esc(table_id)}"' if table_id else ""
    ident += ' class="compact"' if compact else ""
    return Raw(f"<table{ident}><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>")


def page(title: str, *parts: object) -> str:
    """A complete, self-contained HTML document."""
    body = "\n".join(esc(p) for p in parts)
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>{esc(title)}</title><style>{CSS}</style></head>\n<body>\n{body}\n</body></html>\n")
