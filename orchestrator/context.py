"""The orchestrator's StageContext: the workspace's stage folder, MLflow through the Tracker, and a stop flag."""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from stages.config import DataRef, ModelConfig, StageConfig

from .console import warn
from .data import Datasets
from .spec import PipelineSpec
from .store import StageDir


class StopFlag:
    """Set by SIGINT/SIGTERM; read by the training loop between iterations."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.signal: int | None = None

    def set(self, signum: int | None = None) -> None:
        self.signal = signum
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()


@dataclass
class OrchestratorContext:
    name: str
    config: StageConfig
    model: ModelConfig
    seed: int
    work_dir: Path
    upstream: Path | None
    spec: PipelineSpec
    datasets: Datasets
    tracker: object | None  # orchestrator.tracking.Tracker, or None on non-zero DDP ranks
    run_id: str | None
    stop: StopFlag
    rank: int = 0
    world_size: int = 1
    warnings: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        from stages.checkpoint import CheckpointStore

        self.checkpoints = CheckpointStore(StageDir(self.work_dir).checkpoints, warn=self.warn)

    def dataset(self, ref: DataRef):
        return self.datasets.build(self.spec.datasets[ref.dataset], ref.split)

    def log_metrics(self, metrics: Mapping[str, float], step: int) -> None:
        if self.tracker is not None and self.rank == 0:
            self.tracker.log_metrics(self.run_id, metrics, step)

    def save_checkpoint(self, state: dict, step: int) -> Path:
        # Metrics still in the tracker's memory would be lost by a kill after this checkpoint: a resume only
        # re-logs the steps after it. Send (or spool) them first.
        if self.tracker is not None and self.rank == 0:
            self.tracker.flush()
        state = {**state, "mlflow_run_id": self.run_id or ""}
        return self.checkpoints.save(state, step)

    def load_checkpoint(self) -> dict | None:
        return self.checkpoints.load_latest()

    def should_stop(self) -> bool:
        return self.stop.is_set()

    def warn(self, message: str) -> None:
        self.warnings.append(message)
        warn(f"stage {self.name}: {message}")
