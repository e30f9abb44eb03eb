"""The one Markdown table writer of the reports."""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["fmt", "markdown_table"]


def fmt(x: float | None, spec: str = ".4g", missing: str = "—") -> str:
    """A number in ``spec``, or ``missing`` for None."""
    return missing if x is None else format(x, spec)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[object]],
                   width: int | None = None) -> list[str]:
    """Lines of a Markdown table; cells are ``str`` of each value, with ``|`` escaped.

    ``width`` cuts longer cells to that many characters (with "...").
    """
    def cell(x: object) -> str:
        text = str(x).replace("|", "/")
        if width is not None and len(text) > width:
            text = text[:width - 3] + "..."
        return text

    lines = ["| " + " | ".join(map(cell, header)) + " |", "|" + "---|" * len(header)]
    for r in rows:
        if len(r) != len(header):
            raise ValueError(f"a table row must have {len(header)} cells, but got {len(r)}")
        lines.append("| " + " | ".join(map(cell, r)) + " |")
    return lines
