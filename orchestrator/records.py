"""The workspace's records, typed: what the store and the runner write as JSON and status, compare and the CLI read.

  StageRecord     stages/<key>/record.json: a stage's result (its checkpoint, sha256, metrics); written last
  StageEntry      one stage in a pipeline record: the key it ran under, its state, MLflow run, metrics, time
  PipelineRecord  pipelines/<name>/seed-<n>.json: the last run of a pipeline with that seed
  StageState      a stage's state in a plan and in a pipeline record (the strings on disk and in `status --json`)
  RunStatus       an MLflow run's status, as a pipeline record keeps its parent run's

`to_json()` gives the dict the store writes (keys and values as the code before these types wrote them, so a
workspace reads and writes the same bytes either way); `from_json()` reads what any version wrote, with a field
missing taken as its default, and raises ValueError for what is not a record at all.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from enum import Enum

try:
    from enum import StrEnum
except ImportError:  # Python 3.10: the same behaviour for what these enums are used for

    class StrEnum(str, Enum):  # type: ignore[no-redef]
        def __str__(self) -> str:
            return str(self.value)

        def __format__(self, spec: str) -> str:
            return format(str(self.value), spec)


from typing import Any


class StageState(StrEnum):
    DONE = "done"  # done by this pipeline run: skipped
    REUSE = "reuse"  # done by another pipeline (or an earlier run): its result is reused
    RESUME = "resume"  # training states but no result: continued from the newest
    RUN = "run"  # nothing yet
    UNKNOWN = "unknown"  # the stage key is unknown here (its dataset is absent)


class RunStatus(StrEnum):
    RUNNING = "RUNNING"
    FINISHED = "FINISHED"
    FAILED = "FAILED"
    KILLED = "KILLED"


def _mapping(data: Any, what: str) -> Mapping[str, Any]:
    if not isinstance(data, Mapping):
        raise ValueError(f"{what} is not a JSON object")
    return data


def _metrics(value: Any) -> dict[str, float]:
    return dict(value) if isinstance(value, Mapping) else {}


@dataclass(frozen=True)
class StageRecord:
    """A done stage (record.json). checkpoint: the file's name in the stage folder (None for a stage that
    trains nothing); checkpoint_path: where it was written; sha256 and size: the file's, checked before use."""

    key: str
    metrics: dict[str, float]
    kind: str | None = None
    stage: str | None = None
    pipeline: str | None = None
    run_id: str | None = None
    checkpoint: str | None = None
    checkpoint_path: str | None = None
    sha256: str | None = None
    size: int | None = None
    seconds: float = 0.0
    version: str | None = None
    finished: float | None = None

    @property
    def origin(self) -> str:
        """`pipeline:stage` that computed it."""
        return f"{self.pipeline}:{self.stage}"

    def to_json(self) -> dict[str, Any]:
        return {
            "key": self.key, "kind": self.kind, "stage": self.stage, "pipeline": self.pipeline,
            "run_id": self.run_id, "checkpoint": self.checkpoint, "checkpoint_path": self.checkpoint_path,
            "sha256": self.sha256, "size": self.size, "metrics": self.metrics, "seconds": self.seconds,
            "version": self.version, "finished": self.finished,
        }  # fmt: skip

    @classmethod
    def from_json(cls, data: Any) -> StageRecord:
        """ValueError("missing fields") when `data` is not a stage record (no key or metrics)."""
        if not isinstance(data, Mapping) or "key" not in data or "metrics" not in data:
            raise ValueError("missing fields")
        return cls(
            key=data["key"],
            metrics=_metrics(data["metrics"]),
            kind=data.get("kind"),
            stage=data.get("stage"),
            pipeline=data.get("pipeline"),
            run_id=data.get("run_id"),
            checkpoint=data.get("checkpoint"),
            checkpoint_path=data.get("checkpoint_path"),
            sha256=data.get("sha256"),
            size=data.get("size"),
            seconds=float(data.get("seconds") or 0.0),
            version=data.get("version"),
            finished=data.get("finished"),
        )


@dataclass(frozen=True)
class StageEntry:
    """A stage as a pipeline run recorded it: spent_s is the compute it took in this run, saved_s the compute
    reuse saved."""

    key: str | None
    state: StageState
    run_id: str | None = None
    metrics: dict[str, float] = field(default_factory=dict)
    spent_s: float = 0.0
    saved_s: float = 0.0
    kind: str | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "key": self.key, "state": self.state.value, "run_id": self.run_id, "metrics": self.metrics,
            "spent_s": self.spent_s, "saved_s": self.saved_s, "kind": self.kind,
        }  # fmt: skip

    @classmethod
    def from_json(cls, data: Any) -> StageEntry:
        data = _mapping(data, "a stage of a pipeline record")
        return cls(
            key=data.get("key"),
            state=StageState(data.get("state", StageState.RUN)),
            run_id=data.get("run_id"),
            metrics=_metrics(data.get("metrics")),
            spent_s=float(data.get("spent_s") or 0.0),
            saved_s=float(data.get("saved_s") or 0.0),
            kind=data.get("kind"),
        )


@dataclass(frozen=True)
class PipelineRecord:
    """A pipeline run (one seed): its MLflow parent run and status, each stage's key and entry; metrics (the
    parent run's final metrics) once the run ended."""

    pipeline: str = ""
    seed: int = 0
    status: RunStatus = RunStatus.RUNNING
    path: str = ""
    schedule: str = ""
    model: dict[str, Any] = field(default_factory=dict)
    experiment: str = ""
    parent_run_id: str | None = None
    keys: dict[str, str | None] = field(default_factory=dict)
    stages: dict[str, StageEntry] = field(default_factory=dict)
    started: float | None = None
    metrics: dict[str, float] | None = None

    @property
    def finished(self) -> bool:
        return self.status == RunStatus.FINISHED

    def entry(self, stage: str, key: str | None = None) -> StageEntry | None:
        """The stage's entry; with `key`, only if the stage ran under that key."""
        entry = self.stages.get(stage)
        return entry if entry is not None and (key is None or entry.key == key) else None

    def done_here(self, stage: str, key: str | None) -> bool:
        """This pipeline run recorded the stage done under `key` (with its MLflow run)."""
        entry = self.entry(stage, key)
        return entry is not None and key is not None and bool(entry.run_id)

    def with_stage(self, stage: str, entry: StageEntry) -> PipelineRecord:
        return replace(self, stages={**self.stages, stage: entry})

    def to_json(self) -> dict[str, Any]:
        out = {
            "pipeline": self.pipeline, "path": self.path, "schedule": self.schedule, "model": self.model,
            "seed": self.seed, "experiment": self.experiment, "parent_run_id": self.parent_run_id,
            "status": self.status.value, "keys": self.keys,
            "stages": {name: e.to_json() for name, e in self.stages.items()}, "started": self.started,
        }  # fmt: skip
        if self.metrics is not None:  # a run that has not ended has none yet
            out["metrics"] = self.metrics
        return out

    @classmethod
    def from_json(cls, data: Any) -> PipelineRecord:
        data = _mapping(data, "the pipeline record")
        stages = _mapping(data.get("stages") or {}, "`stages`")
        try:
            return cls._read(data, stages)
        except (TypeError, AttributeError) as exc:  # a field of the wrong type
            raise ValueError(f"unreadable ({exc})") from None

    @classmethod
    def _read(cls, data: Mapping[str, Any], stages: Mapping[str, Any]) -> PipelineRecord:
        return cls(
            pipeline=data.get("pipeline", ""),
            seed=int(data.get("seed", 0)),
            status=RunStatus(data.get("status", RunStatus.RUNNING)),
            path=data.get("path", ""),
            schedule=data.get("schedule", ""),
            model=dict(data.get("model") or {}),
            experiment=data.get("experiment", ""),
            parent_run_id=data.get("parent_run_id"),
            keys=dict(data.get("keys") or {}),
            stages={name: StageEntry.from_json(e) for name, e in stages.items()},
            started=data.get("started"),
            metrics=_metrics(data["metrics"]) if "metrics" in data else None,
        )
