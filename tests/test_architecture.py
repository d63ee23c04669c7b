"""The code's shape, read from the source with ast (nothing here imports the packages it checks):

1. no import cycles among the modules of esnet/, stages/ and orchestrator/ (top-level and function-level
   imports alike), found by Tarjan's strongly connected components and by a plain reachability search;
2. the layering: esnet imports neither stages nor orchestrator, stages not orchestrator, and neither mlflow;
3. each fact has one home: the dataset kinds, their splits and the synthetic generator's version in
   esnet/data/kinds.py, the stage kinds and their traits in stages/traits.py;
4. no module over 600 lines.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("esnet", "stages", "orchestrator")
MAX_LINES = 600

# Cycles that belong to work in progress elsewhere (issue 15): each entry is one strongly connected component.
KNOWN_CYCLES: set[frozenset[str]] = set()  # none: keep it so


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _is_package(module: str) -> bool:
    return MODULES[module].name == "__init__.py"


def _type_checking_only(tree: ast.AST) -> set[int]:
    """ids of the import nodes under `if TYPE_CHECKING:` (never run)."""
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip.update(id(n) for stmt in node.body for n in ast.walk(stmt))
    return skip


def _imports(module: str) -> set[str]:
    """Every module (of any package) that `module` imports anywhere in its body, functions included."""
    tree = ast.parse(MODULES[module].read_text(), str(MODULES[module]))
    skip = _type_checking_only(tree)
    package = module if _is_package(module) else module.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            submodules = {f"{target}.{alias.name}" for alias in node.names} & MODULES.keys()
            found |= submodules  # `from pkg import submodule` imports the submodule (pkg itself: see below)
            if len(submodules) < len(node.names):
                found.add(target)
    return found  # a package's __init__ runs before its submodules: not an edge here, as no import waits on it


GRAPH = {m: {t for t in _imports(m) if t in MODULES and t != m} for m in MODULES}


def _tarjan(graph: dict[str, set[str]]) -> list[set[str]]:
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            out.append(component)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), list(graph[start])
    while todo:
        v = todo.pop()
        if v not in seen:
            seen.add(v)
            todo.extend(graph[v])
    return seen


def _cycles() -> set[frozenset[str]]:
    return {frozenset(c) for c in _tarjan(GRAPH) if len(c) > 1}


def test_cycle_search_agrees_with_reachability():
    on_cycle = {m for m in GRAPH if m in _reachable(GRAPH, m)}
    assert on_cycle == set().union(*_cycles())
    # and on a small graph whose answer is known
    toy = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"e"} - {"e"}, "f": {"d"}}
    assert {frozenset(c) for c in _tarjan(toy) if len(c) > 1} == {frozenset("abc")}


def test_the_import_graph_is_read():
    assert "stages.base" in GRAPH["stages.registry"]
    assert "stages.kinds" in GRAPH["stages.registry"]  # a function-level import
    assert "esnet.data.kinds" in GRAPH["orchestrator.spec.schema"]


def test_no_import_cycles():
    cycles = _cycles()
    new = cycles - KNOWN_CYCLES
    assert not new, "import cycles: " + "; ".join(" <-> ".join(sorted(c)) for c in new)
    gone = KNOWN_CYCLES - cycles
    assert not gone, f"cycles listed as known that are gone (remove them from KNOWN_CYCLES): {gone}"


@pytest.mark.parametrize(
    ("layer", "forbidden"),
    [("esnet", ("stages", "orchestrator", "mlflow")), ("stages", ("orchestrator", "mlflow"))],
)
def test_layering(layer, forbidden):
    bad = [
        f"{m} imports {t}"
        for m in MODULES
        if m.split(".")[0] == layer
        for t in sorted(_imports(m))
        if t.split(".")[0] in forbidden
    ]
    assert not bad


# ------------------------------------------------------------------------------------------- one home per fact
def _literal_module(path: Path) -> dict[str, object]:
    """The module-level constants (plain literals) of a module, read without importing it."""
    out = {}
    for node in ast.parse(path.read_text()).body:
        target = node.targets[0] if isinstance(node, ast.Assign) else getattr(node, "target", None)
        value = getattr(node, "value", None)
        if isinstance(target, ast.Name) and value is not None:
            if isinstance(value, ast.Call) and ast.unparse(value.func) in ("frozenset", "tuple") and value.args:
                value = value.args[0]  # frozenset({...}), tuple((...))
            try:
                out[target.id] = ast.literal_eval(value)
            except ValueError:
                pass
    return out


DATA_KINDS = ROOT / "esnet" / "data" / "kinds.py"
TRAITS = ROOT / "stages" / "traits.py"
_kinds = _literal_module(DATA_KINDS)
DATASET_KINDS = set(_kinds["SPLITS"])
SPLIT_NAMES = {s for splits in _kinds["SPLITS"].values() for s in splits}
STAGE_KINDS = set(_literal_module(TRAITS)["STAGE_KINDS"])

# Tables keyed by dataset kind whose values are another fact with its own single home there.
PER_KIND_TABLES = {
    ROOT / "esnet" / "protocols.py": "the authors' evaluation protocol per kind (AUTHORS_GEOMETRY, AUTHORS_BATCH)",
    ROOT / "esnet" / "data" / "synthetic" / "layouts.py": "the top-level folders each kind's layout writes",
    ROOT / "esnet" / "data" / "synthetic" / "pool.py": "each kind's task lister",
    ROOT / "stages" / "schedule.py": "the training presets (named `sceneflow`, `drivingstereo`, `kitti`, `quick`)",
}
# name -> its one home
HOMES = {
    **dict.fromkeys(
        ("SPLITS", "DATASET_KINDS", "SYNTHETIC_KINDS", "DEFAULT_SIZES", "NO_GROUND_TRUTH", "SCHEDULE_TAGS"), DATA_KINDS
    ),
    "GENERATOR_VERSION": DATA_KINDS,
    **dict.fromkeys(("STAGE_KINDS", "TRAINS", "NEEDS_GROUND_TRUTH"), TRAITS),
}


def _strings(nodes) -> list[str]:
    return [n.value for n in nodes if isinstance(n, ast.Constant) and isinstance(n.value, str)]


def _collections(path: Path):
    """(line, strings) of every tuple/list/set literal and (line, keys, 'dict') of every dict literal."""
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Tuple | ast.List | ast.Set):
            yield node.lineno, _strings(node.elts), "sequence"
        elif isinstance(node, ast.Dict):
            yield node.lineno, _strings(k for k in node.keys if k is not None), "dict"


def _sources():
    return list(MODULES.values())


def _where(path: Path, line: int) -> str:
    return f"{path.relative_to(ROOT)}:{line}"


def test_lists_of_dataset_kinds_and_splits_live_in_esnet_data_kinds():
    bad = []
    for path in _sources():
        if path == DATA_KINDS:
            continue
        for line, strings, shape in _collections(path):
            kinds = [s for s in strings if s in DATASET_KINDS]
            if len(kinds) >= 2 and (shape == "sequence" or path not in PER_KIND_TABLES):
                bad.append(f"{_where(path, line)} lists dataset kinds {kinds}")
            splits = [s for s in strings if s in SPLIT_NAMES]
            if shape == "sequence" and len(splits) >= 2:
                bad.append(f"{_where(path, line)} lists splits {splits}")
    assert not bad, "import them from esnet.data.kinds instead:\n" + "\n".join(bad)


def test_lists_of_stage_kinds_live_in_stages_traits():
    bad = [
        f"{_where(path, line)} lists stage kinds {names}"
        for path in _sources()
        if path != TRAITS
        for line, strings, _shape in _collections(path)
        if len(names := [s for s in strings if s in STAGE_KINDS]) >= 2
    ]
    assert not bad, "import them from stages.traits instead:\n" + "\n".join(bad)


def test_each_fact_is_assigned_in_its_home_only():
    bad = []
    for path in _sources():
        for node in ast.walk(ast.parse(path.read_text())):
            targets = node.targets if isinstance(node, ast.Assign) else [getattr(node, "target", None)]
            if not isinstance(node, ast.Assign | ast.AnnAssign):
                continue
            for t in targets:
                if isinstance(t, ast.Name) and t.id in HOMES and path != HOMES[t.id]:
                    bad.append(f"{_where(path, node.lineno)} defines {t.id} (home: {HOMES[t.id].relative_to(ROOT)})")
    assert not bad


def test_generator_version_is_a_string_with_its_bump_note():
    assert isinstance(_kinds["GENERATOR_VERSION"], str)
    assert "Bump" in DATA_KINDS.read_text()
    assert set(_kinds["DEFAULT_SIZES"]) <= DATASET_KINDS  # SYNTHETIC_KINDS is tuple(DEFAULT_SIZES)
    assert set(_kinds["SCHEDULE_TAGS"]) == DATASET_KINDS
    assert {k for k, _split in _kinds["NO_GROUND_TRUTH"]} <= DATASET_KINDS


def test_the_homes_import_without_torch():
    code = (
        "import sys; import esnet.data.kinds, esnet.errors, stages.traits, orchestrator.cli; "
        "sys.argv = ['orchestrate', '--help']\n"
        "try:\n    orchestrator.cli.main()\nexcept SystemExit:\n    pass\n"
        "heavy = sorted(m for m in ('torch', 'cv2', 'mlflow') if m in sys.modules)\n"
        "assert not heavy, heavy"
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


def test_no_module_is_over_600_lines():
    long = {str(p.relative_to(ROOT)): n for p in _sources() if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long
