"""The orchestrator's StageContext: the workspace's stage folder, MLflow through the Tracker, and a stop flag;
`build_context`, the one way the runner and the DDP worker make it (checking the checkpoint it starts from)."""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from stages.config import DataRef, ModelConfig, StageConfig

from .console import warn
from .data import Datasets
from .spec import PipelineSpec, SpecError, StageSpec
from .store import StageDir, Workspace, sha256_file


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

    @property
    def final(self) -> Path:
        return StageDir(self.work_dir).final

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


def build_context(
    spec: PipelineSpec,
    stage: str,
    workspace: Workspace,
    datasets: Datasets,
    keys: Mapping[str, str | None],
    *,
    tracker: object | None,
    run_id: str | None,
    stop: StopFlag,
    rank: int = 0,
    world_size: int = 1,
    checkpoint_sha256: str | None = None,
) -> OrchestratorContext:
    """The context of `stage` of `spec` in its key's folder (`keys`: the pipeline's stage keys). The checkpoint
    it starts from is checked first: an upstream stage's against the sha256 in its done record, a
    `from_checkpoint:` file against `checkpoint_sha256` (default: the sha256 the spec was keyed by); a
    mismatch raises (ValueError or SpecError) before anything runs."""
    st = spec.stages[stage]
    return OrchestratorContext(
        name=st.name, config=st.config, model=spec.model, seed=spec.seed, work_dir=workspace.stage(keys[stage]).root,
        upstream=upstream_checkpoint(st, workspace, keys, checkpoint_sha256), spec=spec, datasets=datasets,
        tracker=tracker, run_id=run_id, stop=stop, rank=rank, world_size=world_size,
    )  # fmt: skip


def upstream_checkpoint(
    st: StageSpec, workspace: Workspace, keys: Mapping[str, str | None], checkpoint_sha256: str | None = None
) -> Path | None:
    """The checked checkpoint the stage starts from, or None when it starts from scratch."""
    if st.upstream is not None:
        up = workspace.stage(keys[st.upstream])
        if up.record(verify=True) is None:  # a damaged hand-over must not start a stage from wrong weights
            raise ValueError(f"stage {st.name}: its upstream stage {st.upstream} has no done record in {up.root}")
        return up.final
    if st.from_checkpoint is not None:
        checkpoint_unchanged(st, checkpoint_sha256 or st.checkpoint_sha256)
        return st.from_checkpoint
    return None


def checkpoint_unchanged(st: StageSpec, expected: str) -> None:
    """The stage's `from_checkpoint:` file still has the sha256 its key was computed from (SpecError if not)."""
    try:
        now = sha256_file(st.from_checkpoint)
    except OSError as exc:
        raise SpecError(
            st.checkpoint_at,
            f"stage '{st.name}': cannot read from_checkpoint file {st.from_checkpoint}: {exc.strerror or exc}",
        ) from None
    if now != expected:
        raise SpecError(
            st.checkpoint_at,
            f"stage '{st.name}': from_checkpoint file {st.from_checkpoint} changed since the pipeline was read "
            f"(sha256 {now[:16]}..., keyed by {expected[:16]}...): run again to key the stage by the "
            "file as it is now",
        )
