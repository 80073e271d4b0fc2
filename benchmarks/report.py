"""docs/benchmarks.md is written in sections, one per benchmark, each between
its own start and end markers, so each benchmark rewrites only its own."""

from __future__ import annotations

from pathlib import Path


def write_section(path, body: str, start: str, end: str) -> None:
    """Replace the section between ``start`` and ``end`` (append it if absent)."""
    path = Path(path)
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    section = f"{start}\n{body}\n{end}"
    if start in text and end in text:
        text = text[: text.index(start)] + section + text[text.index(end) + len(end):]
    else:
        text = text.rstrip() + "\n\n" + section + "\n"
    path.write_text(text)


def table(head: list[str], rows: list[list[str]], numeric_from: int | None = 1) -> list[str]:
    """A Markdown table's lines: ``head``, the alignment row (columns from
    ``numeric_from`` on right-aligned, as numbers read best; None: none) and
    ``rows``, each a list of already formatted cells."""
    first = len(head) if numeric_from is None else numeric_from
    align = ["---" if i < first else "---:" for i in range(len(head))]

    def line(cells):
        return "|" + "|".join(f" {c} " if c else " " for c in cells) + "|"

    return [line(head), "|" + "|".join(align) + "|", *(line(row) for row in rows)]
