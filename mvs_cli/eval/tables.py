"""Plain-text tables of the evaluation commands."""

from __future__ import annotations


def align_columns(rows: list[list[str]]) -> str:
    """Rows of cells as text, each column left-aligned to its widest cell."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows)
