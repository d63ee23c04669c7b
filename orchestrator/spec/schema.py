"""The schema of a pipeline: the pydantic models its parts are validated with, and the validated spec.

`_PipelineModel` and `_DatasetModel` check the document's shape (each stage's body is its kind's KIND_CONFIGS model,
validated in orchestrator.spec.checks); `PipelineSpec`, `DatasetSpec` and `StageSpec` are what the rest of the
orchestrator reads.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator

from esnet.data.kinds import DATASET_KINDS, SPLITS
from stages.config import DataRef, ModelConfig, Runtime, StageConfig, Strict
from stages.traits import TRAINS

from .source import Location, SpecError

MAX_SEED = 2**32 - 1  # numpy's seed range

TOP_KEYS = ("name", "experiment", "seed", "schedule", "model", "runtime", "tracking", "datasets", "stages", "extends")
DEFAULT_EXPERIMENT = "esnet"  # when neither the pipeline nor $MLFLOW_EXPERIMENT_NAME names one
STAGE_KEYS = ("kind", "from", "from_checkpoint")
# Top-level keys starting with `x-` are ignored (as in compose files), so `x-defaults: &d {...}` can hold anchors.
EXTENSION_PREFIX = "x-"


# ----------------------------------------------------------------------------------------------- document models
class SyntheticSpec(Strict):
    """A generated world (esnet.data.synthetic): `size` is [W, H]; `test_pairs` defaults to the generator's."""

    pairs: Annotated[int, Field(ge=1, le=100_000)]
    seed: Annotated[int, Field(ge=0, le=MAX_SEED)] = 0
    size: tuple[Annotated[int, Field(gt=0, le=8192)], Annotated[int, Field(gt=0, le=8192)]] | None = None
    test_pairs: Annotated[int, Field(ge=0, le=100_000)] | None = None
    # sceneflow: the share of flying training scenes given a ground plane (0: the world as before the option).
    floors: Annotated[float, Field(ge=0, le=1)] = 0.0


class _DatasetModel(Strict):
    kind: Literal[DATASET_KINDS]
    root: str | None = None
    synthetic: SyntheticSpec | None = None
    # Default finalpass, on purpose: the authors' lists all read frames_cleanpass (`pass: cleanpass` gives theirs),
    # but finalpass's blur, defocus and per-view photometric differences are what real cameras add.
    pass_: Literal["finalpass", "cleanpass"] | None = Field(None, alias="pass")
    resolution: Literal["half", "full"] | None = None


class TrackingConfig(Strict):
    """What the pipeline's MLflow runs carry beyond metrics; never part of a stage key."""

    log_models: bool = False  # upload each training stage's final checkpoint as an artifact (remote servers)


class _PipelineModel(Strict):
    name: str
    experiment: str | None = None  # default: $MLFLOW_EXPERIMENT_NAME, else DEFAULT_EXPERIMENT
    seed: Annotated[int, Field(ge=0, le=MAX_SEED)] = 0
    schedule: str | None = None
    model: ModelConfig = ModelConfig()
    runtime: Runtime = Runtime()
    tracking: TrackingConfig = TrackingConfig()
    datasets: dict[str, _DatasetModel] = {}
    stages: dict[str, Any]

    @field_validator("seed", mode="before")
    @classmethod
    def _no_bool(cls, value):
        if isinstance(value, bool):  # pydantic would read `seed: true` as 1
            raise ValueError("expected an integer, got a boolean")
        return value

    @field_validator("experiment", "schedule")
    @classmethod
    def _printable(cls, value: str | None) -> str | None:
        if value is not None and (not value.strip() or not value.isprintable() or len(value) > 200):
            raise ValueError("must be 1-200 printable characters")
        return value


# ----------------------------------------------------------------------------------------------- the validated spec
@dataclass(frozen=True)
class DatasetSpec:
    """A dataset of the pipeline: real data under `root`, or a `synthetic` world (root None; the workspace
    decides where it is generated). `options` are the kind's options with defaults filled in (`pass` for
    sceneflow, `resolution` for drivingstereo), as written in YAML."""

    name: str
    kind: str
    root: Path | None
    synthetic: SyntheticSpec | None
    options: dict[str, str]
    at: Location

    @property
    def splits(self) -> tuple[str, ...]:
        return SPLITS[self.kind]

    def split(self, split: str | None) -> str:
        """The split a ref reads: its own, or the kind's default when written without one."""
        return split if split is not None else SPLITS[self.kind][0]

    def build_kwargs(self) -> dict[str, str]:
        """Options as keyword arguments of esnet.data.datasets.build_dataset (`pass` is a Python keyword)."""
        return {("pass_" if k == "pass" else k): v for k, v in self.options.items()}


@dataclass(frozen=True)
class StageSpec:
    """A stage: `upstream` is the stage it starts from (`from:`); `config` is the typed KIND_CONFIGS model with
    the pipeline runtime merged under the stage's; `line`/`at` place the stage's name, `from_at` its `from:`.
    `from_checkpoint` is the model file it starts from instead (`from_checkpoint:`, absolute), `checkpoint_sha256`
    that file's sha256 when the pipeline was read (it keys the stage), `checkpoint_at` the place that names it."""

    name: str
    kind: str
    upstream: str | None
    config: StageConfig
    line: int
    at: Location
    from_at: Location | None = None
    from_checkpoint: Path | None = None
    checkpoint_sha256: str | None = None
    checkpoint_at: Location | None = None

    @property
    def trains(self) -> bool:
        return self.kind in TRAINS

    @property
    def uses_network(self) -> bool:
        """False for a stage that runs no network (an `evaluate` stage with `method: sgbm`)."""
        return getattr(self.config, "uses_network", True)

    def data_refs(self) -> list[DataRef]:
        return [r for r in (getattr(self.config, "data", None), getattr(self.config, "val", None)) if r is not None]


@dataclass(frozen=True)
class PipelineSpec:
    """A validated pipeline. `stages` is in YAML order; `resolved` is the merged, overridden and interpolated
    document (plain data, no `extends`) that reloads to the same spec."""

    path: Path
    name: str
    experiment: str
    seed: int
    schedule: str
    model: ModelConfig
    runtime: Runtime
    datasets: dict[str, DatasetSpec]
    stages: dict[str, StageSpec]
    resolved: dict[str, Any] = field(repr=False)
    seed_at: Location = field(repr=False, compare=False, default=Location("<pipeline>", 1, 1))
    tracking: TrackingConfig = field(default_factory=TrackingConfig)

    @property
    def model_label(self) -> str:
        """The `model` shown by compare and tagged on the parent run: the network's arch, or `sgbm` for a pipeline
        whose stages run no network."""
        return self.model.arch if any(s.uses_network for s in self.stages.values()) else "sgbm"

    def stage_datasets(self, stage: StageSpec) -> list[tuple[str, DatasetSpec, str | None]]:
        """(field, dataset, split) of each dataset the stage reads: `data`, then `val`; the split is the ref's, or
        the kind's default when the ref names none."""
        out = []
        for field_name in ("data", "val"):
            ref = getattr(stage.config, field_name, None)
            if ref is not None:
                dataset = self.datasets[ref.dataset]
                out.append((field_name, dataset, dataset.split(ref.split)))
        return out

    def with_seed(self, seed: int) -> PipelineSpec:
        """A copy with another seed (the CLI's repeated `--seed`)."""
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
            raise SpecError(
                dataclasses.replace(self.seed_at, note=f"--seed {seed}"), f"seed must be an integer in 0..{MAX_SEED}"
            )
        return dataclasses.replace(self, seed=seed, resolved={**self.resolved, "seed": seed})
