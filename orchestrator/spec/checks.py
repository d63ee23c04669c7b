"""Cross-checks of a pipeline's parts, each a SpecError at the place to fix: names, dataset options, a stage's
config (its kind's model), its data refs (declared dataset, split, ground truth), `protocol`, `from:` /
`from_checkpoint:` (the file exists; its sha256 keys the stage), and the `from:` edges between stages.
"""

from __future__ import annotations

import difflib
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from esnet.data.kinds import NO_GROUND_TRUTH, SYNTHETIC_KINDS
from stages.config import DataRef, check_name
from stages.kinds_config import KIND_CONFIGS
from stages.schedule import ADAPTATION_FIELDS
from stages.traits import NEEDS_GROUND_TRUTH, TRAINS

from ..store import sha256_file
from .paths import _pydantic_error
from .schema import STAGE_KEYS, DatasetSpec, StageSpec, _DatasetModel
from .source import Location, SpecError, _Node, _short, did_you_mean


# ----------------------------------------------------------------------------------------------- datasets, stages
def _check_name(name: str, what: str, at: Location) -> None:
    try:
        check_name(name, what)
    except ValueError as exc:
        raise SpecError(at, str(exc)) from None


def _dataset(name: str, ds: _DatasetModel, node: _Node) -> DatasetSpec:
    _check_name(name, "dataset name", node.place)
    fields = node.value

    def at(key: str) -> Location:
        return fields[key].place if key in fields else node.place

    if ds.root is not None and ds.synthetic is not None:
        raise SpecError(
            at("synthetic"),
            f"dataset '{name}' has both `root` and `synthetic`: give exactly one "
            "(root: real data on disk; synthetic: a generated world)",
        )
    if ds.root is None and ds.synthetic is None:
        raise SpecError(
            node.place, f"dataset '{name}' needs `root: <path>` (real data) or `synthetic: {{pairs: N}}` (generated)"
        )
    if ds.synthetic is not None and ds.kind not in SYNTHETIC_KINDS:
        raise SpecError(
            at("synthetic"),
            f"dataset '{name}': there is no synthetic generator for {ds.kind} "
            f"(only for {', '.join(SYNTHETIC_KINDS)}): give `root:` instead",
        )
    if ds.synthetic is not None and ds.synthetic.floors and ds.kind != "sceneflow":
        raise SpecError(
            at("synthetic"),
            f"dataset '{name}': `floors` adds ground planes to flying scenes, which only sceneflow worlds have "
            "(road worlds have their road): remove it",
        )
    if ds.root is not None and not ds.root.strip():
        raise SpecError(at("root"), f"dataset '{name}': `root` is empty (set the variable it reads, or the path)")
    if ds.pass_ is not None and ds.kind != "sceneflow":
        raise SpecError(at("pass"), f"dataset '{name}': `pass` applies to sceneflow datasets only (remove it)")
    if ds.resolution is not None and ds.kind != "drivingstereo":
        raise SpecError(
            at("resolution"), f"dataset '{name}': `resolution` applies to drivingstereo datasets only (remove it)"
        )
    options = {}
    if ds.kind == "sceneflow":
        options["pass"] = ds.pass_ or "finalpass"
    if ds.kind == "drivingstereo":
        options["resolution"] = ds.resolution or "half"
    root = Path(os.path.expanduser(ds.root)) if ds.root is not None else None
    return DatasetSpec(name, ds.kind, root, ds.synthetic, options, node.place)


def _stage(
    name: str, raw: Any, node: _Node, tree: _Node, runtime_raw: dict, datasets: dict[str, DatasetSpec]
) -> StageSpec:
    _check_name(name, "stage name", node.place)
    if not isinstance(raw, dict):
        raise SpecError(
            node.place, f"stage '{name}' must be a mapping such as {{kind: train, data: ds:train, preset: ...}}"
        )
    fields = node.value
    kinds = ", ".join(KIND_CONFIGS)
    if raw.get("kind") is None:
        raise SpecError(node.place, f"stage '{name}' has no `kind:` (one of {kinds})")
    kind = raw["kind"]
    if kind not in KIND_CONFIGS:
        close = difflib.get_close_matches(str(kind), KIND_CONFIGS, n=1, cutoff=0.6)
        hint = f"did you mean '{close[0]}'? " if close else ""
        raise SpecError(
            fields["kind"].at, f"unknown stage kind {_short(kind)} in stage '{name}' ({hint}kinds: {kinds})"
        )
    upstream = raw.get("from")
    if upstream is not None and not isinstance(upstream, str):
        raise SpecError(fields["from"].at, f"stage '{name}': `from` must name one stage (got {_short(upstream)})")
    body = {k: v for k, v in raw.items() if k not in STAGE_KEYS}
    own = body.get("runtime")
    if own is None:  # absent or null: the pipeline's runtime block (or Runtime defaults)
        body.pop("runtime", None)
        if runtime_raw:
            body["runtime"] = dict(runtime_raw)
    elif isinstance(own, dict):
        body["runtime"] = {**runtime_raw, **own}
    if kind == "pretrain" and (upstream is not None or raw.get("from_checkpoint") is not None):
        body = {**ADAPTATION_FIELDS, **body}  # adapting trained weights, not pre-training from scratch
    try:
        config = KIND_CONFIGS[kind].model_validate(body)
    except ValidationError as exc:
        raise _pydantic_error(exc, tree, ("stages", name)) from None
    for field_name in ("data", "val"):
        ref = getattr(config, field_name, None)
        if ref is not None:
            _check_ref(name, kind, field_name, ref, fields[field_name].at, datasets)
    _check_stop_at(name, config, fields)
    if getattr(config, "protocol", "devkit") == "authors":
        from esnet.protocols import AUTHORS_KINDS

        ds = datasets[config.data.dataset]
        if ds.kind not in AUTHORS_KINDS:
            raise SpecError(
                fields["data"].at,
                f"stage '{name}': `protocol: authors` is defined for {', '.join(AUTHORS_KINDS)} data only, "
                f"not {ds.kind} dataset '{ds.name}' (use `protocol: devkit`)",
            )
    from_at = fields["from"].at if upstream is not None else None
    if from_at is not None and not getattr(config, "uses_network", True):
        raise SpecError(
            from_at,
            f"stage '{name}': `method: sgbm` evaluates OpenCV's StereoSGBM, which starts from no weights "
            "(remove `from:`, or use `method: network`)",
        )
    checkpoint = sha = checkpoint_at = None
    if raw.get("from_checkpoint") is not None:
        checkpoint_at = fields["from_checkpoint"].at
        if upstream is not None:
            raise SpecError(
                checkpoint_at,
                f"stage '{name}' has both `from:` and `from_checkpoint:`: a stage starts from one set of weights "
                "(remove one of them)",
            )
        if not getattr(config, "uses_network", True):
            raise SpecError(
                checkpoint_at,
                f"stage '{name}': `method: sgbm` evaluates OpenCV's StereoSGBM, which starts from no weights "
                "(remove `from_checkpoint:`, or use `method: network`)",
            )
        checkpoint, sha = _checkpoint_file(name, fields["from_checkpoint"])
    return StageSpec(name, kind, upstream, config, node.place.line, node.place, from_at, checkpoint, sha, checkpoint_at)


def _check_stop_at(stage: str, config, fields: dict[str, _Node]) -> None:
    """`stop_at` within the stage's length, where its config alone gives the length (rounds counted in epochs are
    checked when the stage starts, against its data)."""
    stop_at = getattr(config, "stop_at", None)
    total = config.total_iterations() if stop_at is not None else None
    if total is not None and stop_at > total:
        raise SpecError(
            fields["stop_at"].at,
            f"stage '{stage}': stop_at {stop_at} is beyond the stage's {total} iterations "
            f"(give 1..{total}, or remove `stop_at` to run the whole stage)",
        )


def _checkpoint_file(stage: str, node: _Node) -> tuple[Path, str]:
    """A stage's `from_checkpoint:` file, absolute, and its sha256. A path written in a pipeline file is relative
    to that file (a base file's to the base file); one given with `--set` to the current folder."""
    value = node.value
    if not isinstance(value, str) or not value.strip():
        raise SpecError(
            node.at, f"stage '{stage}': `from_checkpoint` must be the path of a model file (got {_short(value)})"
        )
    path = Path(os.path.expanduser(value))
    if not path.is_absolute() and node.at.note is None:
        path = Path(node.at.file).parent / path
    path = Path(os.path.abspath(path))
    fix = "give the path of a model checkpoint, e.g. one written by `orchestrate import-weights`"
    if not path.exists():
        where = "the current folder" if node.at.note is not None else "this pipeline file"
        raise SpecError(
            node.at, f"stage '{stage}': from_checkpoint file '{value}' not found ({path}; relative to {where}: {fix})"
        )
    if not path.is_file():
        raise SpecError(node.at, f"stage '{stage}': from_checkpoint '{value}' ({path}) is not a file ({fix})")
    try:
        return path, sha256_file(path)
    except OSError as exc:
        why = exc.strerror or str(exc)
        raise SpecError(node.at, f"stage '{stage}': cannot read from_checkpoint file {path}: {why}") from None


def _check_ref(
    stage: str, kind: str, field_name: str, ref: DataRef, at: Location, datasets: dict[str, DatasetSpec]
) -> None:
    where = f"stage '{stage}' field '{field_name}'"
    ds = datasets.get(ref.dataset)
    if ds is None:
        declared = f"declared: {', '.join(datasets)}" if datasets else "no datasets are declared"
        close = difflib.get_close_matches(ref.dataset, datasets, n=1, cutoff=0.6)
        hint = f"did you mean '{close[0]}'? " if close else ""
        raise SpecError(at, f"{where}: unknown dataset '{ref.dataset}' ({hint}{declared}; add it under `datasets:`)")
    split = ds.split(ref.split)
    if split not in ds.splits:
        close = difflib.get_close_matches(split, ds.splits, n=1, cutoff=0.5)
        hint = f"did you mean '{ds.name}:{close[0]}'? " if close else ""
        raise SpecError(
            at,
            f"{where}: '{split}' is not a split of {ds.kind} dataset '{ds.name}' "
            f"({hint}splits: {', '.join(ds.splits)})",
        )
    needs = field_name == "val" or kind in NEEDS_GROUND_TRUTH
    if needs and (ds.kind, split) in NO_GROUND_TRUTH:
        use = ", ".join(f"{ds.name}:{s}" for s in ds.splits if (ds.kind, s) not in NO_GROUND_TRUTH)
        why = "validation reports errors against it" if field_name == "val" else f"a {kind} stage needs it"
        raise SpecError(at, f"{where}: {ds.kind} split '{split}' has no ground truth, and {why} (use {use})")


# ----------------------------------------------------------------------------------------------- stage edges
def _check_edges(stages: Mapping[str, StageSpec]) -> None:
    """Every `from:` names an existing stage that produces weights, and the `from:` chains have no cycle."""
    for stage in stages.values():
        up = stage.upstream
        if up is None:
            continue
        if up not in stages:
            others = [n for n in stages if n != stage.name]
            raise SpecError(
                stage.from_at or stage.at,
                f"stage '{stage.name}' starts from unknown stage '{up}'{did_you_mean(up, others)}",
            )
        if stages[up].kind not in TRAINS and up != stage.name:
            trainers = [n for n, s in stages.items() if s.kind in TRAINS and n != stage.name]
            fix = f"start from one of: {', '.join(trainers)}" if trainers else "remove `from:`"
            article = "an" if stages[up].kind[0] in "aeiou" else "a"
            raise SpecError(
                stage.from_at or stage.at,
                f"stage '{stage.name}' starts from '{up}', {article} {stages[up].kind} stage that produces no weights "
                f"({fix})",
            )
    done: set[str] = set()
    for name in stages:  # each stage has at most one upstream: follow the chain, a repeat is a cycle
        path: list[str] = []
        node: str | None = name
        while node is not None and node not in done:
            if node in path:
                cycle = path[path.index(node) :]
                first = min(cycle, key=list(stages).index)  # report from the stage written first
                turn = cycle.index(first)
                cycle = cycle[turn:] + cycle[:turn]
                raise SpecError(
                    stages[first].from_at or stages[first].at,
                    f"cycle: {' -> '.join([*cycle, first])} (read 'a -> b' as 'a starts from b'; "
                    "remove one of these `from:`)",
                )
            path.append(node)
            node = stages[node].upstream
        done.update(path)


def order_stages(stages: Mapping[str, StageSpec]) -> list[str]:
    """Checked, stable topological order of `stages`: YAML order wherever the `from:` edges allow."""
    _check_edges(stages)
    order: list[str] = []
    placed: set[str] = set()
    pending = list(stages)
    while pending:  # O(n^2) is nothing for pipeline sizes and keeps the order obvious
        ready = next(n for n in pending if stages[n].upstream is None or stages[n].upstream in placed)
        pending.remove(ready)
        placed.add(ready)
        order.append(ready)
    return order
