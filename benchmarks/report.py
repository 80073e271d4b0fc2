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
