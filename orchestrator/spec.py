"""Pipeline YAML -> validated `PipelineSpec`, before any side effect.

Loading is safe-YAML only: the document is composed into nodes by PyYAML's SafeLoader and turned into values by
our own builder, so no tag ever constructs an object; every value keeps its file/line/column so that each problem
is reported as one line, `FILE:LINE:COL: what is wrong (the fix)`, raised as `SpecError`.

Order of work: read (size, binary, UTF-8) -> parse (one document, plain tags, no duplicate keys, bounded alias
expansion) -> `extends` chain merged (child wins; `stage: null` drops a base stage) -> `--set` overrides -> `${VAR}`
interpolation -> pydantic validation of every part -> cross-checks (data refs, splits, ground truth) -> graph checks
(orchestrator.graph) -> default schedule label.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import yaml
from pydantic import BaseModel, Field, ValidationError, field_validator

from stages.config import DataRef, ModelConfig, Runtime, StageConfig, Strict, check_name
from stages.kinds_config import KIND_CONFIGS, NEEDS_GROUND_TRUTH, TRAINS
from stages.schedule import ADAPTATION_FIELDS

# Limits that make hostile or accidental inputs fail fast; real pipeline files are a few hundred nodes.
MAX_FILE_BYTES = 1 << 20
MAX_NODES = 20_000
MAX_ALIASES = 1_000
MAX_DEPTH = 64
MAX_EXTENDS = 16
MAX_SEED = 2**32 - 1  # numpy's seed range

# kind -> splits; the first is what a ref without a split (`name`) reads, as esnet.data.datasets does. The one
# list of dataset kinds above esnet (which imports torch): the schema, the CLI and `orchestrate evaluate` read it.
SPLITS: dict[str, tuple[str, ...]] = {
    "sceneflow": ("train", "test"),
    "drivingstereo": ("train", "test"),
    "kitti2015": ("train", "val", "all", "test"),
    "middlebury2014": ("all",),
    "pairs": ("all",),  # a user's own left/ right/ [disparity/] folder
}
DATASET_KINDS = tuple(SPLITS)
SYNTHETIC_KINDS = ("sceneflow", "drivingstereo", "kitti2015")
# Splits known to lack ground truth; a `pairs` folder has it only with a disparity/ folder (checked on the data).
NO_GROUND_TRUTH = {("kitti2015", "test")}
SCHEDULE_TAGS = {"sceneflow": "SF", "drivingstereo": "DS", "kitti2015": "K", "middlebury2014": "MB", "pairs": "P"}
TOP_KEYS = ("name", "experiment", "seed", "schedule", "model", "runtime", "tracking", "datasets", "stages", "extends")
DEFAULT_EXPERIMENT = "esnet"  # when neither the pipeline nor $MLFLOW_EXPERIMENT_NAME names one
STAGE_KEYS = ("kind", "from", "from_checkpoint")
# Top-level keys starting with `x-` are ignored (as in compose files), so `x-defaults: &d {...}` can hold anchors.
EXTENSION_PREFIX = "x-"


# ----------------------------------------------------------------------------------------------- errors, places
@dataclass(frozen=True)
class Location:
    """A place in a pipeline file (1-based); `note` says where a value came from when not the file (`--set ...`)."""

    file: str
    line: int
    col: int
    note: str | None = None

    def __str__(self) -> str:
        return f"{self.file}:{self.line}:{self.col}"


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


class SpecError(Exception):
    """A problem in a pipeline; `str()` is one line: `FILE:LINE:COL: what is wrong (the fix)`."""

    def __init__(self, location: Location, message: str) -> None:
        self.location = location
        self.message = _one_line(message)
        note = f"{location.note}: " if location.note else ""
        super().__init__(f"{location}: {note}{self.message}")


def did_you_mean(word: object, choices: Iterable[str]) -> str:
    """` (did you mean 'x'?)` for the closest choice, or ` (expected one of: ...)`; '' without choices."""
    choices = list(choices)
    if not choices:
        return ""
    close = difflib.get_close_matches(str(word), choices, n=1, cutoff=0.6) if isinstance(word, str) else []
    if close:
        return f" (did you mean '{close[0]}'?)"
    return f" (expected one of: {', '.join(choices)})"


def _short(value: object, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ----------------------------------------------------------------------------------------------- marked nodes
class _Node:
    """A value with its place: `value` is dict[str, _Node], list[_Node] or a scalar.

    `interp` marks string scalars of a file (`"plain"` or `"quoted"`) for ${VAR} interpolation; values from
    `--set` are None (the shell already expanded them). `synthetic` marks the path mappings built for an override.
    """

    __slots__ = ("value", "at", "key_at", "interp", "synthetic")

    def __init__(self, value, at: Location, key_at: Location | None = None, interp: str | None = None) -> None:
        self.value = value
        self.at = at
        self.key_at = key_at
        self.interp = interp
        self.synthetic = False

    @property
    def place(self) -> Location:
        """Where to point for the node as a whole: its key (the line that names it) when it has one."""
        return self.key_at or self.at


def _plain(node: _Node | None) -> Any:
    if node is None:
        return None
    if isinstance(node.value, dict):
        return {k: _plain(v) for k, v in node.value.items()}
    if isinstance(node.value, list):
        return [_plain(v) for v in node.value]
    return node.value


def _walk(root: _Node, path: Iterable) -> tuple[_Node, int]:
    """The deepest node along `path` and how many steps matched (pydantic locs may hold non-tree parts)."""
    node, n = root, 0
    for part in path:
        if isinstance(node.value, dict) and isinstance(part, str) and part in node.value:
            node = node.value[part]
        elif isinstance(node.value, list) and isinstance(part, int) and 0 <= part < len(node.value):
            node = node.value[part]
        else:
            break
        n += 1
    return node, n


# ----------------------------------------------------------------------------------------------- YAML reading
_T = "tag:yaml.org,2002:"
_SCALAR_TAGS = {_T + "str", _T + "int", _T + "float", _T + "bool", _T + "null", _T + "timestamp"}


class _Loader(yaml.SafeLoader):
    """SafeLoader used only to compose nodes; counts aliases and remembers explicitly tagged scalars."""

    def __init__(self, stream: str, file: str) -> None:
        super().__init__(stream)
        self.file = file
        self.aliases = 0

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            self.aliases += 1
            if self.aliases > MAX_ALIASES:
                mark = self.peek_event().start_mark
                raise SpecError(
                    Location(self.file, mark.line + 1, mark.column + 1),
                    f"more than {MAX_ALIASES} `*alias` references (an alias bomb?): write the values out",
                )
        return super().compose_node(parent, index)

    def compose_scalar_node(self, anchor):
        explicit = self.peek_event().tag not in (None, "!")
        node = super().compose_scalar_node(anchor)
        node.explicit_tag = explicit
        return node


# YAML 1.1 reads `off`/`no`/`yes` as booleans, which would break `amp: off` and names like `no`: booleans are
# YAML 1.2's true/false only (pydantic still reads "yes"/"off" for bool fields).
_Loader.yaml_implicit_resolvers = {
    first: [(tag, rx) for tag, rx in resolvers if tag != _T + "bool"]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver(_T + "bool", re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$"), list("tTfF"))
# YAML 1.1 reads `1e-4` as a string; pipelines write learning rates that way, so accept exponent floats.
_Loader.add_implicit_resolver(
    _T + "float", re.compile(r"^[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"), list("-+0123456789")
)


def _line_col(text: str, index: int) -> tuple[int, int]:
    line = text.count("\n", 0, index) + 1
    return line, index - (text.rfind("\n", 0, index) + 1) + 1


def _tag_name(tag: str) -> str:
    return "!!" + tag[len(_T) :] if tag.startswith(_T) else tag


class _Builder:
    """Composed YAML nodes -> `_Node` tree; expands aliases (bounded) and YAML merge keys, rejects other tags."""

    def __init__(self, loader: _Loader, file: str) -> None:
        self.loader, self.file = loader, file
        self.count = 0
        self.active: set[int] = set()
        self.top_key: Location | None = None

    def loc(self, mark) -> Location:
        return Location(self.file, mark.line + 1, mark.column + 1)

    def build(self, node, key_at: Location | None = None, depth: int = 0) -> _Node:
        self.count += 1
        at = self.loc(node.start_mark)
        if self.count > MAX_NODES:
            raise SpecError(
                self.top_key or at,
                f"the document expands to more than {MAX_NODES} values through `*alias` references "
                "(an alias bomb?): pipeline files never need this many; write the values out",
            )
        if depth > MAX_DEPTH:
            raise SpecError(at, f"values nested more than {MAX_DEPTH} levels deep: flatten the structure")
        if id(node) in self.active:
            raise SpecError(at, "recursive alias: an anchored value contains an alias of itself (remove the `*alias`)")
        if isinstance(node, yaml.ScalarNode):
            return self.scalar(node, at, key_at)
        self.active.add(id(node))
        try:
            if isinstance(node, yaml.SequenceNode):
                if node.tag != _T + "seq":
                    raise self.bad_tag(node, at)
                return _Node([self.build(item, None, depth + 1) for item in node.value], at, key_at)
            if node.tag != _T + "map":
                raise self.bad_tag(node, at)
            return _Node(self.mapping(node, depth), at, key_at)
        finally:
            self.active.discard(id(node))

    def bad_tag(self, node, at: Location) -> SpecError:
        return SpecError(
            at, f"tag '{_tag_name(node.tag)}' is not allowed: pipeline files are plain YAML data (remove it)"
        )

    def mapping(self, node, depth: int) -> dict[str, _Node]:
        explicit: dict[str, _Node] = {}
        merged: dict[str, _Node] = {}
        for key_node, value_node in node.value:
            key_at = self.loc(key_node.start_mark)
            if key_node.tag == _T + "merge":  # `<<: *defaults`: explicit keys win, earlier sources win
                sources = value_node.value if isinstance(value_node, yaml.SequenceNode) else [value_node]
                for source in sources:
                    if not isinstance(source, yaml.MappingNode):
                        raise SpecError(key_at, "`<<` merges mappings only: give `<<: *anchor` of a mapping")
                    for k, v in self.build(source, key_at, depth + 1).value.items():
                        merged.setdefault(k, v)
                continue
            if not isinstance(key_node, yaml.ScalarNode):
                raise SpecError(key_at, "mapping keys must be plain names, not lists or mappings")
            if getattr(key_node, "explicit_tag", False) and key_node.tag not in _SCALAR_TAGS:
                raise self.bad_tag(key_node, key_at)
            # Keys keep their literal text: a stage named `on` or `1` stays the string it reads as.
            key = key_node.value
            if key in explicit:
                first = explicit[key].key_at
                raise SpecError(
                    key_at,
                    f"duplicate key '{key}' (first at line {first.line}; YAML would silently keep the last: "
                    "remove one)",
                )
            if depth == 0:
                self.top_key = key_at
            explicit[key] = self.build(value_node, key_at, depth + 1)
        out = {k: v for k, v in merged.items() if k not in explicit}
        out.update(explicit)
        return out

    def scalar(self, node, at: Location, key_at: Location | None) -> _Node:
        tag = node.tag
        if tag not in _SCALAR_TAGS:
            raise self.bad_tag(node, at)
        if tag == _T + "str":
            plain = node.style is None and not getattr(node, "explicit_tag", False)
            return _Node(node.value, at, key_at, interp="plain" if plain else "quoted")
        if tag == _T + "timestamp":  # kept as written: JSON and the key hash need plain types
            return _Node(node.value, at, key_at, interp="quoted")
        try:
            value = self.loader.yaml_constructors[tag](self.loader, node)
        except (ValueError, yaml.YAMLError) as exc:
            why = str(exc).split(";")[0]
            raise SpecError(at, f"invalid {_tag_name(tag)} value {_short(node.value)}: {why}") from None
        return _Node(value, at, key_at)


def _parse(text: str, file: str) -> _Node | None:
    """One YAML document -> marked tree (None for an empty document)."""
    loader = None
    try:
        loader = _Loader(text, file)  # its reader rejects control characters right away
        node = loader.get_single_node()
        return None if node is None else _Builder(loader, file).build(node)
    except yaml.MarkedYAMLError as exc:
        raise _yaml_error(exc, file) from None
    except yaml.reader.ReaderError as exc:
        line, col = _line_col(text, exc.position)
        raise SpecError(
            Location(file, line, col),
            f"unacceptable character #x{exc.character:04x} (control characters are not allowed in YAML: remove it)",
        ) from None
    except RecursionError:
        raise SpecError(Location(file, 1, 1), "values nested too deeply: flatten the structure") from None
    finally:
        if loader is not None:
            loader.dispose()


def _yaml_error(exc: yaml.MarkedYAMLError, file: str) -> SpecError:
    mark = exc.problem_mark or exc.context_mark
    problem = exc.problem or "invalid YAML"
    context = f"{exc.context}: " if exc.context else ""
    if exc.context and exc.context_mark and exc.problem_mark and exc.context_mark.line != exc.problem_mark.line:
        context = f"{exc.context} (started at line {exc.context_mark.line + 1}): "
    if "'\\t'" in problem:
        fix = "indent with spaces: YAML does not allow tabs here"
    elif "single document" in (exc.context or ""):
        fix = "a pipeline file holds one document: remove the second `---` or split the file"
    else:
        fix = "check the indentation, colons, brackets and quotes here"
    loc = Location(file, mark.line + 1, mark.column + 1) if mark else Location(file, 1, 1)
    return SpecError(loc, f"invalid YAML: {context}{problem} ({fix})")


def _read(path: Path, shown: str, at: Location | None, written: str | None) -> str:
    """The file's text; `at`/`written`: the `extends:` that names it, and how it was written there."""
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        why = exc.strerror or str(exc)
        if at is None:
            raise SpecError(
                Location(shown, 1, 1), f"cannot read pipeline file '{shown}': {why} (check the path)"
            ) from None
        fix = "fix the `extends:` path; it is relative to this file"
        raise SpecError(at, f"cannot read base file '{written}' ({shown}): {why} ({fix})") from None
    if len(data) > MAX_FILE_BYTES:
        raise SpecError(Location(shown, 1, 1), f"file is larger than {MAX_FILE_BYTES} bytes: not a pipeline file?")
    nul = data.find(b"\0")
    if nul >= 0:
        line, col = _line_col(data.decode("latin-1"), nul)
        raise SpecError(Location(shown, line, col), "binary data (a NUL byte): this is not a YAML text file")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line, col = _line_col(data.decode("latin-1"), exc.start)
        raise SpecError(
            Location(shown, line, col),
            f"not UTF-8 text: byte 0x{data[exc.start]:02x} cannot be decoded (save the file as UTF-8)",
        ) from None


# ----------------------------------------------------------------------------------------------- extends, merge
def _merge(base: _Node, child: _Node, path: tuple = ()) -> _Node:
    """Deep-merge `child` over `base`: mappings merge, anything else is replaced; a null removes the key
    (back to its default), and a null stage or dataset drops it from the base (an error if the base has none)."""
    if not (isinstance(base.value, dict) and isinstance(child.value, dict)):
        return child
    out = dict(base.value)
    for key, node in child.value.items():
        if node.value is None:
            if path in (("stages",), ("datasets",)):
                what = "stage" if path == ("stages",) else "dataset"
                if key not in out:
                    raise SpecError(
                        node.place, f"cannot drop {what} '{key}': there is no such {what}{did_you_mean(key, out)}"
                    )
                del out[key]
                continue
            if key in out:
                del out[key]
                continue
        out[key] = _merge(out[key], node, path + (key,)) if key in out else node
    keep = base if child.synthetic else child  # an override keeps the file's places for the mappings it walks
    merged = _Node(out, keep.at, keep.key_at or base.key_at)
    return merged


def _load_tree(
    path: Path, shown: str, env: Mapping[str, str], chain: tuple[str, ...], at: Location | None, written: str | None
) -> _Node:
    real = os.path.realpath(path)
    if real in chain:
        names = [os.path.basename(p) for p in (*chain, real)]
        raise SpecError(at, f"extends cycle: {' -> '.join(names)} (remove one of these `extends:`)")
    if len(chain) > MAX_EXTENDS:
        raise SpecError(at, f"`extends` chain longer than {MAX_EXTENDS} files: flatten it")
    root = _parse(_read(path, shown, at, written), shown)
    if root is None:
        raise SpecError(
            Location(shown, 1, 1),
            "the file is empty (or only comments): a pipeline is a mapping with at least `name:` and `stages:`",
        )
    if not isinstance(root.value, dict):
        kind = "list" if isinstance(root.value, list) else f"single value {_short(root.value)}"
        raise SpecError(
            root.at, f"the document is a {kind}, not a mapping (a pipeline is a mapping with `name:`, `stages:`, ...)"
        )
    ext = root.value.pop("extends", None)
    if ext is None or ext.value is None:
        return root
    if ext.interp is not None:
        _interpolate(ext, env)
    if not isinstance(ext.value, str) or not ext.value.strip():
        raise SpecError(ext.at, "`extends` must name one base file (a path relative to this file)")
    base_shown = os.path.join(os.path.dirname(shown), ext.value)
    base_path = Path(path).parent / ext.value
    base = _load_tree(base_path, base_shown, env, (*chain, real), ext.at, ext.value)
    return _merge(base, root)


# ----------------------------------------------------------------------------------------------- interpolation
_EXPR = re.compile(r"\$\$\{|\$\{([^{}]*)\}|\$\{")
_BODY = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)(?::-(.*))?", re.DOTALL)
_SCALAR_LOADER = _Loader("", "<scalar>")


def _interpolate(node: _Node, env: Mapping[str, str]) -> None:
    """Expand `${VAR}` / `${VAR:-default}` (default when unset or empty) in a file's string scalar; `$${` is a
    literal `${`. A plain (unquoted) scalar that is exactly one expression is re-read as a YAML scalar."""
    text = node.value
    if "${" not in text:
        return
    out: list[str] = []
    pos = 0
    exact = False
    for m in _EXPR.finditer(text):
        out.append(text[pos : m.start()])
        pos = m.end()
        if m.group(0) == "$${":
            out.append("${")
            continue
        body = m.group(1)
        parsed = _BODY.fullmatch(body) if body is not None else None
        if parsed is None:
            raise SpecError(
                node.at,
                f"malformed {_short(text[m.start() :], 40)} expression "
                "(write ${VAR} or ${VAR:-default}; $${ for a literal ${)",
            )
        name, default = parsed.group(1), parsed.group(2)
        value = env.get(name)
        if default is not None and not value:
            value = default
        if value is None:
            raise SpecError(
                node.at, f"environment variable {name} is not set (set {name} or write ${{{name}:-default}})"
            )
        out.append(value)
        exact = m.start() == 0 and m.end() == len(text)
    out.append(text[pos:])
    node.value = "".join(out)
    if exact and node.interp == "plain":
        tag = _SCALAR_LOADER.resolve(yaml.ScalarNode, node.value, (True, False))
        if tag in _SCALAR_TAGS - {_T + "str", _T + "timestamp"}:
            try:
                node.value = _SCALAR_LOADER.yaml_constructors[tag](_SCALAR_LOADER, yaml.ScalarNode(tag, node.value))
            except ValueError:
                pass  # stays a string; validation names the field if it needed a number
    node.interp = None


def _interpolate_tree(node: _Node, env: Mapping[str, str]) -> None:
    if isinstance(node.value, dict):
        for child in node.value.values():
            _interpolate_tree(child, env)
    elif isinstance(node.value, list):
        for child in node.value:
            _interpolate_tree(child, env)
    elif node.interp is not None and isinstance(node.value, str):
        _interpolate(node, env)


# ----------------------------------------------------------------------------------------------- schema
class SyntheticSpec(Strict):
    """A generated world (esnet.data.synthetic): `size` is [W, H]; `test_pairs` defaults to the generator's."""

    pairs: Annotated[int, Field(ge=1, le=100_000)]
    seed: Annotated[int, Field(ge=0, le=MAX_SEED)] = 0
    size: tuple[Annotated[int, Field(gt=0, le=8192)], Annotated[int, Field(gt=0, le=8192)]] | None = None
    test_pairs: Annotated[int, Field(ge=0, le=100_000)] | None = None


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


# ----------------------------------------------------------------------------------------------- the spec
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

    def with_seed(self, seed: int) -> PipelineSpec:
        """A copy with another seed (the CLI's repeated `--seed`)."""
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
            raise SpecError(
                dataclasses.replace(self.seed_at, note=f"--seed {seed}"), f"seed must be an integer in 0..{MAX_SEED}"
            )
        return dataclasses.replace(self, seed=seed, resolved={**self.resolved, "seed": seed})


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

    from orchestrator.graph import order_stages  # graph imports this module; one place checks the edges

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
        return path, _sha256(path)
    except OSError as exc:
        why = exc.strerror or str(exc)
        raise SpecError(node.at, f"stage '{stage}': cannot read from_checkpoint file {path}: {why}") from None


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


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
