"""What the person running `orchestrate` reads: warnings on stderr (the runner, the stage context, data checks) and
plain-text tables (plan, status, compare)."""

from __future__ import annotations

import sys


def warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr, flush=True)


def table(rows: list[list[str]], indent: str = "") -> str:
    """Left-aligned columns, a dashed rule under the first row (the header)."""
    widths = [max(len(str(r[i])) for r in rows) for i in range(len(rows[0]))]
    lines = []
    for j, r in enumerate(rows):
        lines.append(indent + "  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
        if j == 0:
            lines.append(indent + "  ".join("-" * w for w in widths))
    return "\n".join(lines)
