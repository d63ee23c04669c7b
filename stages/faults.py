"""Fault injection for the reliability tests (docs/reliability.md): fail at a named point, the n-th time it is hit.

    ORCHESTRATE_FAULT=<point>:<n>[:<action>][,<point>:<n>[:<action>]...]

Points: `checkpoint-write` (a training state is written to its temp file, not yet renamed), `record-write` (just
before a workspace JSON record, stage done-record or run.json is written), `handover` (a stage's done-record is
written; its MLflow run is not ended and the next stage has not started), `tracking-send` (just before an operation
is sent to MLflow). Actions: `kill` (default: SIGKILL this process), `term` (SIGTERM this process, as a scheduler
pre-empting it would), `enospc` (raise OSError(ENOSPC), a full disk). Counting is per process.

Unset, a point costs one dict lookup. The variable is read once, at import.
"""

from __future__ import annotations

import errno
import os
import signal

POINTS = ("checkpoint-write", "record-write", "handover", "tracking-send")
_ACTIONS = ("kill", "term", "enospc")


def _parse(text: str) -> dict[str, list]:
    plan: dict[str, list] = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        name, _, rest = item.partition(":")
        count, _, action = rest.partition(":")
        action = action or "kill"
        if name not in POINTS or not count.isdigit() or int(count) < 1 or action not in _ACTIONS:
            raise ValueError(
                f"ORCHESTRATE_FAULT item {item!r}: expected <point>:<n>[:<action>] with point one of "
                f"{', '.join(POINTS)}, n >= 1 and action one of {', '.join(_ACTIONS)}"
            )
        plan[name] = [int(count), action]
    return plan


_PLAN = _parse(os.environ.get("ORCHESTRATE_FAULT", ""))


def point(name: str) -> None:
    """Mark that execution reached `name`; fails as ORCHESTRATE_FAULT asks the n-th time (nothing when unset)."""
    if name in _PLAN:
        _hit(name)


def _hit(name: str) -> None:
    entry = _PLAN[name]
    entry[0] -= 1
    if entry[0] != 0:
        return
    action = entry[1]
    if action == "enospc":
        raise OSError(errno.ENOSPC, f"No space left on device (ORCHESTRATE_FAULT at {name})")
    os.kill(os.getpid(), signal.SIGKILL if action == "kill" else signal.SIGTERM)
