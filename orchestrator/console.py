"""Messages to the person running `orchestrate`: warnings on stderr (the runner, the stage context, data checks)."""

from __future__ import annotations

import sys


def warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr, flush=True)
