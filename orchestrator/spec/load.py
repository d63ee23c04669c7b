"""`load_pipeline`: a pipeline file -> validated `PipelineSpec`, before any side effect.

Order of work: read, parse, `extends` (orchestrator.spec.source) -> `--set` overrides (.paths) -> `${VAR}`
interpolation (.source) -> pydantic validation of every part (.schema) -> cross-checks (data refs, splits, ground
truth) and `from:` edge checks (.checks) -> default schedule label.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from pathlib import Path

from pydantic import ValidationError

from esnet.data.kinds import SCHEDULE_TAGS

from .checks import _check_name, _dataset, _stage, order_stages
from .paths import _apply_override, _pydantic_error, _unknown_key
from .schema import (
    DEFAULT_EXPERIMENT,
    EXTENSION_PREFIX,
    TOP_KEYS,
    DatasetSpec,
    PipelineSpec,
    StageSpec,
    _PipelineModel,
)
from .source import Location, SpecError, _interpolate_tree, _load_tree, _Node, _plain


def load_pipeline(
    path: str | os.PathLike, overrides: Iterable[str] = (), env: Mapping[str, str] | None = None
) -> PipelineSpec:
    """Read, merge, override, interpolate and validate a pipeline file; raises SpecError (one line) on any problem."""
    shown = os.fspath(path)
    env = os.environ if env is None else env
    tree = _load_tree(Path(shown), shown, env, (), None, None)
    for text in overrides:
        tree = _apply_override(tree, text, shown)
    for key in [k for k in tree.value if k.startswith(EXTENSION_PREFIX)]:
        del tree.value[key]  # anchor holders: their aliases are already expanded where used
    _interpolate_tree(tree, env)
    return _validate(tree, Path(shown), shown, env)


def _validate(tree: _Node, path: Path, shown: str, env: Mapping[str, str] | None = None) -> PipelineSpec:
    doc = _plain(tree)
    top_at = Location(shown, 1, 1)
    for key, required in (("name", "`name: my_pipeline`"), ("stages", "`stages:` with at least one stage")):
        if key not in doc or doc[key] is None:
            unknown = [k for k in doc if k not in TOP_KEYS]
            if unknown:  # a misspelt `stages:` is better reported as the unknown key it is
                raise SpecError(tree.value[unknown[0]].place, _unknown_key(tree, (unknown[0],)))
            raise SpecError(top_at, f"the pipeline has no `{key}:` (add {required})")
    try:
        top = _PipelineModel.model_validate(doc)
    except ValidationError as exc:
        raise _pydantic_error(exc, tree, ()) from None
    experiment = top.experiment
    if experiment is None:  # as MLflow does: $MLFLOW_EXPERIMENT_NAME where the pipeline names none
        named = str((env or {}).get("MLFLOW_EXPERIMENT_NAME") or "").strip()
        experiment = named if named and named.isprintable() and len(named) <= 200 else DEFAULT_EXPERIMENT
        if named:
            doc["experiment"] = experiment  # the resolved document reloads to the same spec anywhere
    name_node = tree.value["name"]
    _check_name(top.name, "pipeline name", name_node.at)
    if not top.stages:
        raise SpecError(tree.value["stages"].place, "`stages:` is empty (add at least one stage)")

    datasets = {}
    ds_tree = tree.value.get("datasets")
    for name, ds in top.datasets.items():
        datasets[name] = _dataset(name, ds, ds_tree.value[name])

    runtime_raw = doc.get("runtime") or {}
    stages = {}
    stages_tree = tree.value["stages"]
    for name, raw in top.stages.items():
        stages[name] = _stage(name, raw, stages_tree.value[name], tree, runtime_raw, datasets)
        if stages[name].from_checkpoint is not None:  # the resolved document reloads to the same file anywhere
            doc["stages"][name]["from_checkpoint"] = str(stages[name].from_checkpoint)

    order = order_stages(stages)
    seed_node = tree.value.get("seed")
    return PipelineSpec(
        path=path,
        name=top.name,
        experiment=experiment,
        seed=top.seed,
        schedule=top.schedule or schedule_label(stages, datasets, order),
        model=top.model,
        runtime=top.runtime,
        datasets=datasets,
        stages=stages,
        resolved=doc,
        seed_at=seed_node.at if seed_node is not None else top_at,
        tracking=top.tracking,
    )


def load_pipelines(paths, overrides=(), seeds=()) -> list[PipelineSpec]:
    """Every pipeline x seed, validated before anything is created. Seed-major: a long study stopped early has
    every schedule for its first seeds rather than every seed of its first schedules."""
    specs = [load_pipeline(path, overrides) for path in paths]
    if not seeds:
        return specs
    return [spec.with_seed(s) for s in seeds for spec in specs]


def schedule_label(stages: Mapping[str, StageSpec], datasets: Mapping[str, DatasetSpec], order: list[str]) -> str:
    """`SF*+SF+DS+K`: the dataset tags of the chain of trained stages ending at the last training stage
    (`*` marks unsupervised pre-training), `ckpt+...` when that chain starts from a model file
    (`from_checkpoint:`); when no stage trains: `ckpt` if a stage runs a network from a file, `untrained` if
    networks run from scratch only, `SGBM` when no stage runs a network (only the classical baseline)."""
    trained = [n for n in order if stages[n].trains]
    if not trained:
        if any(s.from_checkpoint is not None for s in stages.values()):
            return "ckpt"
        return "untrained" if any(s.uses_network for s in stages.values()) else "SGBM"
    chain = []
    name: str | None = trained[-1]
    while name is not None:
        stage = stages[name]
        if stage.trains:
            tag = SCHEDULE_TAGS[datasets[stage.config.data.dataset].kind]
            chain.append(tag + "*" if stage.kind == "pretrain" else tag)
        if stage.from_checkpoint is not None:
            chain.append("ckpt")
        name = stage.upstream
    return "+".join(reversed(chain))
