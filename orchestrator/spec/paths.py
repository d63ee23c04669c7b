"""Schema paths in the marked tree: the keys the schema allows at a place, pydantic errors as FILE:LINE:COL
messages at the YAML node their `loc` names, and `--set KEY.PATH=VALUE` overrides checked against the schema.
"""

from __future__ import annotations

import dataclasses
import difflib
import re
from collections.abc import Iterable
from typing import Annotated, Union, get_args, get_origin

from pydantic import BaseModel, ValidationError

from stages.config import ModelConfig, Runtime
from stages.kinds_config import KIND_CONFIGS

from .schema import STAGE_KEYS, TOP_KEYS, TrackingConfig, _DatasetModel
from .source import Location, SpecError, _merge, _Node, _parse, _short, _walk, did_you_mean


# ----------------------------------------------------------------------------------------------- allowed keys
def _as_model(annotation) -> type[BaseModel] | None:
    """The pydantic model inside `annotation` (through Annotated and Optional), if any."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    if get_origin(annotation) in (Annotated, Union) or type(annotation).__name__ == "UnionType":
        for arg in get_args(annotation):
            found = _as_model(arg)
            if found is not None:
                return found
    return None


def _element(annotation):
    """The item annotation of a list/tuple field (through Annotated and Optional), or None."""
    origin = get_origin(annotation)
    if origin in (list, tuple):
        args = [a for a in get_args(annotation) if a is not Ellipsis]
        return args[0] if args else None
    if origin in (Annotated, Union) or type(annotation).__name__ == "UnionType":
        for arg in get_args(annotation):
            found = _element(arg)
            if found is not None:
                return found
    return None


def _model_keys(cls: type[BaseModel]) -> list[str]:
    return [f.alias or name for name, f in cls.model_fields.items()]


def _model_at(cls, parts: Iterable) -> type[BaseModel] | None:
    """The model reached from `cls` along field names (and list indices), or None."""
    annotation = cls
    for part in parts:
        if isinstance(part, int):
            annotation = _element(annotation)
            continue
        model = _as_model(annotation)
        if model is None:
            return None
        fields = {f.alias or n: f for n, f in model.model_fields.items()}
        if part not in fields:
            return None
        annotation = fields[part].annotation
    return _as_model(annotation)


def _stage_kind(tree: _Node, stage: str) -> str | None:
    stages = tree.value.get("stages")
    node = stages.value.get(stage) if stages is not None and isinstance(stages.value, dict) else None
    kind = node.value.get("kind") if node is not None and isinstance(node.value, dict) else None
    return kind.value if kind is not None and isinstance(kind.value, str) else None


def _keys_at(tree: _Node, path: tuple) -> list[str] | None:
    """Keys the schema allows in the mapping at `path`: [] for a value without sub-keys (a number, a list),
    None for free names (stages, datasets) or where it cannot tell (a stage of an unknown kind)."""
    if not path:
        return list(TOP_KEYS)
    head, rest = path[0], path[1:]
    if head in ("datasets", "stages") and not rest:
        return None
    if head in ("model", "runtime", "tracking"):
        model = _model_at({"model": ModelConfig, "runtime": Runtime, "tracking": TrackingConfig}[head], rest)
    elif head == "datasets":
        model = _model_at(_DatasetModel, rest[1:])
    elif head == "stages":
        cls = KIND_CONFIGS.get(_stage_kind(tree, rest[0]))
        if cls is None:
            return list(STAGE_KEYS) if len(rest) == 1 else None
        if len(rest) == 1:
            return [*STAGE_KEYS, *_model_keys(cls)]
        if rest[1] in STAGE_KEYS:
            return []
        model = _model_at(cls, rest[1:])
    else:
        return []
    return _model_keys(model) if model is not None else []


def _describe(path: tuple) -> str:
    """`stage 'sf' field 'crop'`, `dataset 'k'`, `'model.arch'`, `the pipeline`."""
    parts = [str(p) for p in path]
    if len(parts) >= 2 and parts[0] in ("stages", "datasets"):
        what = "stage" if parts[0] == "stages" else "dataset"
        sub = ".".join(parts[2:])
        return f"{what} '{parts[1]}'" + (f" field '{sub}'" if sub else "")
    return f"'{'.'.join(parts)}'" if parts else "the pipeline"


def _unknown_key(tree: _Node, path: tuple) -> str:
    key, container = path[-1], path[:-1]
    where = _describe(container) if container else "the top level of the pipeline"
    return f"unknown key '{key}' in {where}{did_you_mean(key, _keys_at(tree, container) or [])}"


def _pydantic_error(exc: ValidationError, tree: _Node, base: tuple) -> SpecError:
    """The first pydantic error as a SpecError at the YAML node its `loc` names (or the nearest parent)."""
    err = exc.errors(include_url=False)[0]
    path = base + tuple(err["loc"])
    node, matched = _walk(tree, path)
    full = matched == len(path)
    kind, value = err["type"], err.get("input")
    scalar = not isinstance(value, dict | list | tuple)
    if kind == "extra_forbidden":
        return SpecError(node.place if full else node.at, _unknown_key(tree, path))
    if kind == "missing":
        field_name = path[-1]
        owner = _describe(path[:-1])
        if isinstance(field_name, int):
            return SpecError(
                node.place, f"{owner} needs more items: item {field_name} is missing (got {_short(value)})"
            )
        return SpecError(node.place, f"{owner} is missing required field '{field_name}' (add `{field_name}: ...`)")
    at = node.at if full and not isinstance(node.value, dict) else node.place
    if kind == "literal_error":
        choices = re.findall(r"'([^']*)'", err.get("ctx", {}).get("expected", ""))
        close = difflib.get_close_matches(str(value), choices, n=1, cutoff=0.6)
        hint = f"did you mean '{close[0]}'? " if close else ""
        return SpecError(
            at, f"{_describe(path)}: {_short(value)} is not valid ({hint}expected one of: {', '.join(choices)})"
        )
    msg = err["msg"]
    for prefix in ("Value error, ", "Assertion failed, "):
        if msg.startswith(prefix):
            msg = msg[len(prefix) :]
    msg = msg[:1].lower() + msg[1:]
    got = f" (got {_short(value)})" if scalar and kind not in ("value_error", "assertion_error") else ""
    return SpecError(at, f"{_describe(path)}: {msg}{got}")


# ----------------------------------------------------------------------------------------------- overrides
def _apply_override(tree: _Node, text: str, file: str) -> _Node:
    """`key.path=value` (value as YAML): checked against the schema, then merged like a child file."""
    note = f"--set {text}"
    path_text, eq, value_text = text.partition("=")
    parts = tuple(p.strip() for p in path_text.split("."))
    if not eq or not all(parts):
        raise SpecError(Location(file, 1, 1, note), "expected KEY.PATH=VALUE, e.g. --set stages.train.batch_size=8")
    if parts[0] == "extends":
        raise SpecError(Location(file, 1, 1, note), "`extends` cannot be set from the command line (edit the file)")
    node: _Node | None = tree
    anchor = Location(file, 1, 1)
    for i, part in enumerate(parts):
        prefix = parts[:i]
        allowed = _keys_at(tree, prefix)
        exists = node is not None and isinstance(node.value, dict) and part in node.value
        if prefix in (("stages",), ("datasets",)):
            what = "stage" if prefix == ("stages",) else "dataset"
            if not exists and i < len(parts) - 1:  # a new entry must be set whole
                names = list(node.value) if node is not None and isinstance(node.value, dict) else []
                raise SpecError(
                    dataclasses.replace(anchor, note=note), f"there is no {what} '{part}'{did_you_mean(part, names)}"
                )
        elif allowed == []:
            raise SpecError(
                dataclasses.replace(anchor, note=note),
                f"{_describe(prefix)} has no sub-keys: set the whole value (--set {'.'.join(prefix)}=...)",
            )
        elif allowed is not None and part not in allowed:
            raise SpecError(dataclasses.replace(anchor, note=note), _unknown_key(tree, parts[: i + 1]))
        node = node.value[part] if exists else None
        if node is not None:
            anchor = node.place
    where = dataclasses.replace(anchor, note=note)
    try:
        value = _parse(value_text, "--set")
    except SpecError as exc:
        raise SpecError(where, f"cannot read the value {_short(value_text)}: {exc.message}") from None
    value = _relocate(value, where) if value is not None else _Node(None, where, where)
    for part in reversed(parts):
        value.key_at = where
        value = _Node({part: value}, where)
        value.synthetic = True
    return _merge(tree, value)


def _relocate(node: _Node, where: Location) -> _Node:
    node.at, node.key_at, node.interp = where, where, None
    children = (
        node.value.values() if isinstance(node.value, dict) else node.value if isinstance(node.value, list) else ()
    )
    for child in children:
        _relocate(child, where)
    return node
