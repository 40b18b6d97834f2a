"""Printing tables and listings so that nothing in them is cut.

rich lays a table out for 80 columns when stdout is not a terminal (a pipe, a file, CI) and ellipsises what
does not fit, so a sample token reads ``ef29bc48407b315780a…`` and cannot be copied. Here a table printed
anywhere but a terminal gets the width it needs; on a terminal it fits the terminal, folding long cells
rather than cutting them. A ``Listing`` is the rows behind a table, so the same rows are also ``--json``.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from rich.console import Console
from rich.measure import Measurement
from rich.table import Table

_UNBOUNDED = 1_000_000  # the width a table is measured in: wide enough for any row


def print_table(console: Console, table) -> None:
    """``table`` (any rich renderable) on ``console``, never truncated."""
    if console.is_terminal:
        for col in getattr(table, "columns", ()):
            if col.overflow == "ellipsis":
                col.overflow = "fold"
        console.print(table)
        return
    need = Measurement.get(console, console.options.update(width=_UNBOUNDED), table).maximum
    before = console.width
    console.width = max(need, before)
    try:
        console.print(table)
    finally:
        console.width = before


def print_markdown(console: Console, text: str) -> None:
    """Markdown rendered on a terminal; elsewhere its source as is (whole lines, tables readable and pasteable),
    since rendered tables are fitted to 80 columns there and cut."""
    if console.is_terminal:
        from rich.markdown import Markdown

        console.print(Markdown(text))
    else:
        console.print(text, soft_wrap=True, markup=False, highlight=False)


def pct(v) -> str:
    """A fraction as a percent with one decimal; '-' for an undefined figure (None or NaN)."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{100 * v:.1f}"


@dataclass
class Column:
    """One column of a listing: the row key it shows, its heading and how a value is written."""

    key: str
    heading: str | None = None
    fmt: Callable[[Any], str] = str
    right: bool = False  # numbers: right-justified
    cell: Callable[[dict], str] | None = None  # a cell made from the whole row (instead of fmt of its value)

    def show(self, row: dict) -> str:
        return self.cell(row) if self.cell is not None else self.fmt(row.get(self.key))


@dataclass
class Listing:
    """Rows (dicts of plain values) and the columns that show them: one source for a table and its JSON."""

    title: str
    columns: list[Column]
    rows: list[dict] = field(default_factory=list)
    caption: str | None = None
    box: Any = None  # a rich.box style; None: rich's default

    def table(self) -> Table:
        kw = {"box": self.box} if self.box is not None else {}
        t = Table(title=self.title, caption=self.caption, **kw)
        for c in self.columns:
            t.add_column(c.heading or c.key, justify="right" if c.right else "left")
        for r in self.rows:
            t.add_row(*(c.show(r) for c in self.columns))
        return t

    def to_json(self) -> dict:
        return {"title": self.title, "rows": [{k: _clean(v) for k, v in r.items()} for r in self.rows]}


def _clean(v):
    if isinstance(v, float) and math.isnan(v):
        return None
    return v


def write_json(doc: dict, target: str | Path) -> None:
    """``doc`` as JSON to ``target``: '-' is stdout, anything else a file written atomically."""
    text = json.dumps(doc, indent=2) + "\n"
    if str(target) == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    from occmodel.runtime import atomic

    atomic.write_text(Path(target), text)


def count(n: int, word: str, plural: str | None = None) -> str:
    """'1 keyframe', '2 keyframes' (``plural`` for words that do not take an s)."""
    return f"{n} {word if n == 1 else plural or word + 's'}"


def rate(frames: int, seconds: float) -> str:
    """How long ``frames`` took and the frame rate that makes: '12.3 s, 1.6 frames/s'."""
    if seconds <= 0 or frames <= 0:
        return f"{max(seconds, 0.0):.1f} s"
    return f"{seconds:.1f} s, {frames / seconds:.2g} frames/s" if frames / seconds < 10 else f"{seconds:.1f} s, {frames / seconds:.0f} frames/s"
