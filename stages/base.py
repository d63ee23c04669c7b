"""The stage contract: what a stage kind is, the context a stage runs in, and the result it returns.

A stage kind declares a typed config and a `run(context) -> StageResult` (stages.registry lists the kinds).
The orchestrator builds the context (tracking, atomic files, locks); `stages.local.LocalContext` is a small
in-memory one for tests and scripts.
Nothing here imports mlflow or the orchestrator.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol

from .config import DataRef, ModelConfig, StageConfig

FINAL_CHECKPOINT = "final.pt"  # the file name of a stage's final checkpoint in its folder (StageContext.final)
# A stage ended early by `stop_at` keeps its training state there (work_dir / STOP_STATE) once done: the same stage
# with a later `stop_at` (or none) continues from it instead of from the start (orchestrator.search seeds it).
STOP_STATE = "stop-state.ckpt"
# `select: best_val`: the best validation's weights so far (work_dir / BEST_CHECKPOINT); the training state names
# its step, so whoever seeds a stage with a STOP_STATE copies this file beside it.
BEST_CHECKPOINT = "best.pt"


@dataclass
class StageResult:
    """checkpoint: the stage's final self-describing checkpoint (None for kinds that train nothing).
    metrics: final metrics; seconds: compute time; artifacts: files for the tracker to attach."""

    checkpoint: Path | None
    metrics: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0
    artifacts: list[Path] = field(default_factory=list)


class StageStopped(Exception):
    """Raised by a stage after it checkpointed in answer to a stop request (SIGINT/SIGTERM)."""


class StageContext(Protocol):
    """What a running stage may use. Implemented by the orchestrator and by `stages.local.LocalContext`."""

    name: str
    config: StageConfig
    model: ModelConfig
    seed: int
    work_dir: Path
    upstream: Path | None  # the upstream stage's final checkpoint, or None to start from scratch
    final: Path  # where the stage writes its final checkpoint (work_dir / FINAL_CHECKPOINT)
    rank: int
    world_size: int

    def dataset(self, ref: DataRef) -> Any:
        """The raw dataset (esnet.data.datasets) that `ref` names."""

    def log_metrics(self, metrics: Mapping[str, float], step: int) -> None:
        """Record metrics at a global step; a step already logged before a resume is never logged again."""

    def save_checkpoint(self, state: dict, step: int) -> Path:
        """Atomically persist a training state (keeps at least the two newest)."""

    def load_checkpoint(self) -> dict | None:
        """The newest intact training state, or None when the stage starts fresh."""

    def should_stop(self) -> bool:
        """True once a stop was requested: checkpoint, then raise StageStopped."""

    def warn(self, message: str) -> None: ...


class StageKind(Protocol):
    name: ClassVar[str]
    Config: ClassVar[type[StageConfig]]
    trains: bool  # produces weights (and so a checkpoint the next stage can start from): stages.traits.TRAINS

    def run(self, ctx: StageContext) -> StageResult: ...
