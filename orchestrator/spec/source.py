"""The YAML front end of pipeline files: text -> a tree of values that keep their file/line/column.

Loading is safe-YAML only: the document is composed into nodes by PyYAML's SafeLoader and turned into values by
our own builder, so no tag ever constructs an object; every value keeps its file/line/column so that each problem
is reported as one line, `FILE:LINE:COL: what is wrong (the fix)`, raised as `SpecError`.

Order of work here: read (size, binary, UTF-8) -> parse (one document, plain tags, no duplicate keys, bounded
alias expansion) -> `extends` chain merged (child wins; `stage: null` drops a base stage) -> `${VAR}`
interpolation. This module knows nothing of the schema (orchestrator.spec.schema); `--set` overrides, which are
checked against it, are orchestrator.spec.paths'.
"""

from __future__ import annotations

import difflib
import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

# Limits that make hostile or accidental inputs fail fast; real pipeline files are a few hundred nodes.
MAX_FILE_BYTES = 1 << 20
MAX_NODES = 20_000
MAX_ALIASES = 1_000
MAX_DEPTH = 64
MAX_EXTENDS = 16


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
