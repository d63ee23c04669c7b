"""Pipeline YAML -> validated `PipelineSpec`, before any side effect; every problem is one `SpecError` line,
`FILE:LINE:COL: what is wrong (the fix)`.

Layers, each importing only the ones above it:
- `source`: the YAML front end (marked values, `Location`, `SpecError`, `extends`, `${VAR}`), no schema;
- `schema`: the pydantic models of the document and the validated `PipelineSpec`,
  `DatasetSpec`, `StageSpec`;
- `paths`: schema paths in the marked tree (allowed keys, pydantic errors at their place, `--set` overrides);
- `checks`: cross-checks of datasets and stages, data refs, `from:` / `from_checkpoint:`, `from:` edges;
- `load`: `load_pipeline`, in that order, and the default schedule label.
"""

from esnet.data.kinds import DATASET_KINDS, NO_GROUND_TRUTH, SCHEDULE_TAGS, SPLITS, SYNTHETIC_KINDS  # their home

from .checks import order_stages
from .load import load_pipeline, load_pipelines, schedule_label
from .schema import (
    DEFAULT_EXPERIMENT,
    EXTENSION_PREFIX,
    MAX_SEED,
    STAGE_KEYS,
    TOP_KEYS,
    DatasetSpec,
    PipelineSpec,
    StageSpec,
    SyntheticSpec,
    TrackingConfig,
)
from .source import (
    MAX_ALIASES,
    MAX_DEPTH,
    MAX_EXTENDS,
    MAX_FILE_BYTES,
    MAX_NODES,
    Location,
    SpecError,
    did_you_mean,
)

__all__ = [
    "DATASET_KINDS",
    "DEFAULT_EXPERIMENT",
    "EXTENSION_PREFIX",
    "MAX_ALIASES",
    "MAX_DEPTH",
    "MAX_EXTENDS",
    "MAX_FILE_BYTES",
    "MAX_NODES",
    "MAX_SEED",
    "NO_GROUND_TRUTH",
    "SCHEDULE_TAGS",
    "SPLITS",
    "STAGE_KEYS",
    "SYNTHETIC_KINDS",
    "TOP_KEYS",
    "DatasetSpec",
    "Location",
    "PipelineSpec",
    "SpecError",
    "StageSpec",
    "SyntheticSpec",
    "TrackingConfig",
    "did_you_mean",
    "load_pipeline",
    "load_pipelines",
    "order_stages",
    "schedule_label",
]
