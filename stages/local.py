"""A small in-process StageContext: for tests, notebooks and scripts that run one stage without the orchestrator."""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .base import FINAL_CHECKPOINT
from .checkpoint import CheckpointStore
from .config import DataRef, ModelConfig, StageConfig


@dataclass
class LocalContext:
    """datasets: name -> a dataset, or a callable(split) -> dataset. Metrics are kept in `self.metrics` as
    (step, name, value); a (name, step) seen before is dropped, as the orchestrator's tracker does."""

    name: str
    config: StageConfig
    model: ModelConfig
    work_dir: Path
    datasets: Mapping[str, Any]
    seed: int = 0
    upstream: Path | None = None
    rank: int = 0
    world_size: int = 1
    stop: Callable[[], bool] = lambda: False
    metrics: list[tuple[int, str, float]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.work_dir = Path(self.work_dir)
        self.work_dir.mkdir(parents=True, exist_ok=True)
        self.checkpoints = CheckpointStore(self.work_dir / "checkpoints", warn=self.warn)
        self._logged: dict[str, int] = {}

    @property
    def final(self) -> Path:
        return self.work_dir / FINAL_CHECKPOINT

    def dataset(self, ref: DataRef):
        entry = self.datasets[ref.dataset]
        return entry(ref.split) if callable(entry) else entry

    def log_metrics(self, metrics: Mapping[str, float], step: int) -> None:
        for k, v in metrics.items():
            if self._logged.get(k, -1) < step:
                self._logged[k] = step
                self.metrics.append((step, k, float(v)))

    def save_checkpoint(self, state: dict, step: int) -> Path:
        return self.checkpoints.save(state, step)

    def load_checkpoint(self) -> dict | None:
        return self.checkpoints.load_latest()

    def should_stop(self) -> bool:
        return self.stop()

    def warn(self, message: str) -> None:
        self.warnings.append(message)
        print(f"warning: {message}", file=sys.stderr)
