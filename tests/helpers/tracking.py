"""Test-only helpers around orchestrator.tracking: reads and operations the product never needs."""

from __future__ import annotations

import shutil
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from orchestrator.tracking import SyncReport, Tracker, print_to_stderr
from orchestrator.tracking.common import MAX_PARAM_VAL_LENGTH, clean_map


def sync_workspace(
    workspace: Path, uri: str | None = None, *, warn: Callable[[str], None] = print_to_stderr
) -> SyncReport:
    """Replay a workspace's spool to ``uri`` (default: its tracking URI), as `orchestrate sync` does."""
    tracker = Tracker(workspace, uri, warn=warn)
    try:
        return tracker.sync()
    finally:
        tracker.close()


def log_params(tracker: Tracker, run_id: str, params: Mapping[str, Any]) -> None:
    """Log params on a run after its creation (sent now, or spooled), as a "params" operation."""
    tracker.open()
    tracker.sender.send({"op": "params", "run": run_id, "params": clean_map(params, MAX_PARAM_VAL_LENGTH)})


def run_status(tracker: Tracker, run_id: str) -> str:
    """MLflow's status of the run (a placeholder resolved to its real id)."""
    return tracker.remote.client().get_run(tracker.remote.real(run_id)).info.status


def latest_metrics(tracker: Tracker, run_id: str) -> dict[str, float]:
    """MLflow's latest value per key, after sending what the tracker still buffers."""
    tracker.flush()
    return dict(tracker.remote.client().get_run(tracker.remote.real(run_id)).data.metrics)


def workspace_with_store(path: Path, store: Path) -> Path:
    """A workspace folder at `path` holding a copy of the migrated `store` (conftest's `store` fixture)."""
    path.mkdir(parents=True, exist_ok=True)
    shutil.copy(store, path / "mlflow.db")
    return path
