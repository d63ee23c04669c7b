"""The stage graph of a pipeline: a stable topological order (edges checked by orchestrator.spec.checks) and
content-addressed stage keys.

A stage key (DESIGN section 8) hashes everything that changes the stage's result and nothing else: the stage kind,
its result-changing config (`key_fields()`, no runtime), the model config, the identity and split of every dataset
it reads, the pipeline seed, the upstream stage's key (or, for `from_checkpoint:`, the file's sha256) and the
package version. Names of stages, datasets and
pipelines are left out, so two pipelines that spell the same computation differently share its keys.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable

from esnet.data.kinds import GENERATOR_VERSION as SYNTHETIC_GENERATOR_VERSION

from .spec import DatasetSpec, PipelineSpec, order_stages

KEY_HEX = 16

DatasetIdentity = Callable[[DatasetSpec, "str | None"], "str | None"]


def _digest(payload: object) -> str:
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:KEY_HEX]


def topological_order(spec: PipelineSpec) -> list[str]:
    """Stage names in dependency order, stable with respect to YAML order; SpecError on a bad edge or cycle."""
    return order_stages(spec.stages)


def synthetic_identity(dataset: DatasetSpec) -> str:
    """Identity of a synthetic world from its parameters alone, so `plan` can key stages before generating it."""
    syn = dataset.synthetic
    if syn is None:
        raise ValueError(f"dataset '{dataset.name}' is not synthetic")
    identity = {
        "generator": SYNTHETIC_GENERATOR_VERSION,
        "kind": dataset.kind,
        "pairs": syn.pairs,
        "seed": syn.seed,
        "size": list(syn.size) if syn.size is not None else None,
        "test_pairs": syn.test_pairs,
    }
    if syn.floors:  # only when set: the worlds without floors keep their identities
        identity["floors"] = syn.floors
    return _digest(identity)


def plan_identity(dataset: DatasetSpec, split: str | None) -> str | None:
    """Identity known without touching disk: synthetic worlds only (real data: None, the key is unknown)."""
    return synthetic_identity(dataset) if dataset.synthetic is not None else None


def stage_keys(spec: PipelineSpec, dataset_identity: DatasetIdentity, version: str) -> dict[str, str | None]:
    """Stage name -> 16-hex key; None where a dataset identity is unknown, and for everything downstream.

    `dataset_identity(dataset, split)` is called with the split the stage reads (its ref's split, or the kind's
    default when the ref names none), so `sf` and `sf:train` key alike.
    """
    model = spec.model.model_dump(mode="json")
    keys: dict[str, str | None] = {}
    for name in topological_order(spec):
        stage = spec.stages[name]
        upstream = keys[stage.upstream] if stage.upstream is not None else None
        if stage.upstream is not None and upstream is None:
            keys[name] = None
            continue
        if stage.checkpoint_sha256 is not None:  # `from_checkpoint:` the file's content, not its path
            upstream = "sha256:" + stage.checkpoint_sha256
        config = stage.config.key_fields()
        # `preset: quick` brings mask_balance to every arch; it changes nothing without a mask, so those keys stay.
        if spec.model.arch != "esnet_m":
            config.pop("mask_balance", None)
        known = True
        for field_name, dataset, split in spec.stage_datasets(stage):
            identity = dataset_identity(dataset, split)
            if identity is None:
                known = False
                break
            # The dataset's content replaces its pipeline-local name.
            config[field_name] = {
                "kind": dataset.kind,
                "options": dict(dataset.options),
                "identity": identity,
                "split": split,
            }
        if not known:
            keys[name] = None
            continue
        keys[name] = _digest(
            {
                "kind": stage.kind,
                "config": config,
                "model": model if stage.uses_network else None,  # SGBM's result does not depend on the network
                "seed": spec.seed,
                "upstream": upstream,
                "version": version,
            }
        )
    return keys
