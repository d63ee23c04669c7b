"""A search file (`orchestrate search SEARCH.yaml`): candidate schedules, the metric that ranks them and a budget
ladder, validated before anything runs; every problem is one SpecError line at its place, FILE:LINE:COL.

    name: demo                   # the search: search/<name>/ in the workspace, the prefix of its pipelines' names
    metric: eval/d1_all          # a final metric of the candidates' pipeline runs (as `compare` shows them)
    mode: min                    # min (default): lower is better; max: higher is
    eta: 2                       # each rung keeps the best ceil(n / eta) candidates
    budgets: [0.25, 0.5, 1.0]    # fractions of every training stage's iterations, increasing, the last 1.0
    seeds: [0, 1]                # optional: every candidate once per seed (default: each pipeline's own seed)
    candidates:                  # pipeline files, relative to this file, or mappings with a name and --set values
      - ../demo/sf_k.yaml
      - {pipeline: ../demo/sf_k.yaml, name: sf_k_fast_k, set: ["stages.k.lr=1e-3"]}

A budget b gives each training stage `stop_at: ceil(b x its iterations)` (none at 1.0, so the last rung's stages
have the keys of the candidate run whole). Candidates must count their rounds in iterations (`iterations`,
`iterations_per_round`), so that a budget is a length the spec alone knows.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, ValidationError, field_validator

from stages.config import Strict, check_name

from .load import load_pipeline
from .schema import MAX_SEED, PipelineSpec
from .source import Location, SpecError, _Node, _parse, _plain, _read, _short, _walk, did_you_mean

SEARCH_KEYS = ("name", "metric", "mode", "eta", "budgets", "seeds", "candidates")
CANDIDATE_KEYS = ("pipeline", "name", "set")
MAX_NAME = 64  # stages.config.NAME_RE: pipeline names become folder and run names


class _CandidateModel(Strict):
    pipeline: str
    name: str | None = None
    set: list[str] = []


class _SearchModel(Strict):
    name: str
    metric: str
    mode: Literal["min", "max"] = "min"
    eta: Annotated[int, Field(ge=2, le=1000)] = 2
    budgets: list[Annotated[float, Field(gt=0, le=1)]]
    seeds: list[Annotated[int, Field(ge=0, le=MAX_SEED)]] | None = None
    candidates: list[Any]

    @field_validator("metric")
    @classmethod
    def _metric(cls, value: str) -> str:
        prefix, _, name = value.partition("/")
        if not prefix or not name or "/" in name:
            raise ValueError(f"expected `<evaluate stage or eval>/<metric>`, e.g. eval/d1_all (got {value!r})")
        return value

    @field_validator("budgets")
    @classmethod
    def _ladder(cls, budgets: list[float]) -> list[float]:
        if len(budgets) < 2:
            raise ValueError("a ladder needs at least two budgets, e.g. [0.25, 0.5, 1.0]")
        if any(b <= a for a, b in zip(budgets, budgets[1:], strict=False)):
            raise ValueError(f"budgets must increase, e.g. [0.25, 0.5, 1.0] (got {budgets})")
        if budgets[-1] != 1.0:
            raise ValueError(f"the last budget must be 1.0 (the whole schedule names the winner; got {budgets[-1]})")
        return budgets

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, seeds: list[int] | None) -> list[int] | None:
        if seeds is not None and (not seeds or len(set(seeds)) != len(seeds)):
            raise ValueError(f"give distinct seeds, at least one (got {seeds})")
        return seeds

    @field_validator("candidates")
    @classmethod
    def _two(cls, candidates: list[Any]) -> list[Any]:
        if len(candidates) < 2:
            raise ValueError("a search needs at least two candidates")
        return candidates


@dataclass(frozen=True)
class Candidate:
    """A candidate schedule: its pipeline file with `overrides` (--set values) and `seed` (None: the file's), and
    `spec`, that pipeline at the full budget."""

    name: str
    path: Path
    overrides: tuple[str, ...]
    seed: int | None
    at: Location
    spec: PipelineSpec

    def stop_ats(self, budget: float) -> dict[str, int]:
        """Training stage -> `stop_at` at `budget`: ceil(budget x iterations), at least 1; absent where that is the
        whole stage (so budget 1.0 gives the candidate's own keys)."""
        out = {}
        for st in self.spec.stages.values():
            if st.trains:
                total = st.config.total_iterations()
                n = max(1, math.ceil(round(budget * total, 9)))
                if n < total:
                    out[st.name] = n
        return out

    def overrides_at(self, budget: float, name: str) -> list[str]:
        return [*self.overrides, f"name={name}", *(f"stages.{s}.stop_at={n}" for s, n in self.stop_ats(budget).items())]


@dataclass(frozen=True)
class SearchSpec:
    path: Path
    name: str
    metric: str
    mode: str
    eta: int
    budgets: tuple[float, ...]
    candidates: tuple[Candidate, ...]
    metric_at: Location

    def pipeline_name(self, candidate: Candidate, rung: int | None) -> str:
        """The derived pipeline's name at `rung` (None: the full-budget run of `--full`)."""
        return f"{self.name}.{candidate.name}." + ("full" if rung is None else f"r{rung}")

    def derive(self, candidate: Candidate, budget: float, rung: int | None) -> PipelineSpec:
        """The candidate at `budget` under its derived name (validated as any pipeline is)."""
        spec = load_pipeline(candidate.path, candidate.overrides_at(budget, self.pipeline_name(candidate, rung)))
        return spec if candidate.seed is None else spec.with_seed(candidate.seed)

    def survivors(self, n: int) -> int:
        return math.ceil(n / self.eta)

    def rank_value(self, value: float | None) -> float:
        """Sort key of a metric value: the best first, a missing or NaN value last."""
        if value is None or math.isnan(value):
            return math.inf
        return value if self.mode == "min" else -value


def load_search(path: str | os.PathLike) -> SearchSpec:
    """Read and validate a search file and every candidate pipeline in it; SpecError (one line) on any problem."""
    shown = os.fspath(path)
    tree = _parse(_read(Path(shown), shown, None, None), shown)
    top_at = Location(shown, 1, 1)
    if tree is None or not isinstance(tree.value, dict):
        raise SpecError(top_at, "a search file is a mapping with `name:`, `metric:`, `budgets:` and `candidates:`")
    doc = _plain(tree)
    for key in ("name", "metric", "budgets", "candidates"):
        if doc.get(key) is None:
            unknown = [k for k in doc if k not in SEARCH_KEYS]
            if unknown:  # a misspelt key is better reported as the unknown key it is
                raise SpecError(tree.value[unknown[0]].place, _unknown(unknown[0], "the search file", SEARCH_KEYS))
            raise SpecError(top_at, f"the search file has no `{key}:` (see `orchestrate search --help`)")
    try:
        top = _SearchModel.model_validate(doc)
    except ValidationError as exc:
        raise _error(exc, tree, (), SEARCH_KEYS) from None
    try:
        check_name(top.name, "search name")
    except ValueError as exc:
        raise SpecError(tree.value["name"].at, str(exc)) from None
    metric_at = tree.value["metric"].at
    candidates: list[Candidate] = []
    for i, (raw, node) in enumerate(zip(top.candidates, tree.value["candidates"].value, strict=True)):
        for seed in top.seeds or [None]:
            cand = _candidate(raw, node, i, shown, seed, top.seeds is not None)
            _check_candidate(cand, top, metric_at)
            clash = next((c for c in candidates if c.name == cand.name), None)
            if clash is not None:
                raise SpecError(cand.at, f"candidate name '{cand.name}' is used twice (give one of them `name:`)")
            candidates.append(cand)
    return SearchSpec(Path(shown), top.name, top.metric, top.mode, top.eta, tuple(top.budgets), tuple(candidates),
                      metric_at)  # fmt: skip


def _candidate(raw: Any, node: _Node, index: int, shown: str, seed: int | None, seeded: bool) -> Candidate:
    if isinstance(raw, str):
        raw = {"pipeline": raw}
        value_node = node
    elif isinstance(raw, dict):
        try:
            _CandidateModel.model_validate(raw)
        except ValidationError as exc:
            raise _error(exc, node, (), CANDIDATE_KEYS, f"candidate {index + 1}") from None
        value_node = node.value["pipeline"]
    else:
        raise SpecError(
            node.at, f"candidate {index + 1}: expected a pipeline file or {{pipeline: FILE, name: NAME, set: [...]}}"
        )
    model = _CandidateModel.model_validate(raw)
    at = value_node.at
    file = Path(shown).parent / model.pipeline
    if not file.is_file():
        raise SpecError(
            at, f"candidate pipeline '{model.pipeline}' not found ({file}; paths are relative to this file)"
        )
    try:
        spec = load_pipeline(os.path.normpath(file), model.set)
    except SpecError as exc:  # its own place first: the pipeline, or the --set value of this search file
        raise SpecError(exc.location, f"{exc.message} (candidate {index + 1} of {shown}:{at.line})") from None
    name = model.name or spec.name
    if seeded:
        name = f"{name}.s{seed}"
        spec = spec.with_seed(seed)
    try:
        check_name(name, "candidate name")
    except ValueError as exc:
        raise SpecError(node.value["name"].at if model.name else at, str(exc)) from None
    return Candidate(name, Path(os.path.normpath(file)), tuple(model.set), seed, at, spec)


def _check_candidate(cand: Candidate, top: _SearchModel, metric_at: Location) -> None:
    longest = f"{top.name}.{cand.name}.r{len(top.budgets) - 1}"
    if len(longest) > MAX_NAME or len(f"{top.name}.{cand.name}.full") > MAX_NAME:
        raise SpecError(
            cand.at,
            f"candidate '{cand.name}': its pipelines' names ('{longest}') pass {MAX_NAME} characters "
            "(give a shorter `name:` to the candidate or the search)",
        )
    trained = [st for st in cand.spec.stages.values() if st.trains]
    if not trained:
        raise SpecError(cand.at, f"candidate '{cand.name}' trains nothing: a budget has nothing to shorten")
    for st in trained:
        if st.config.stop_at is not None:
            raise SpecError(
                cand.at,
                f"candidate '{cand.name}': stage '{st.name}' sets `stop_at`; the search sets it per rung (remove it)",
            )
        if st.config.total_iterations() is None:
            raise SpecError(
                cand.at,
                f"candidate '{cand.name}': stage '{st.name}' counts its rounds in epochs; a budget needs iterations "
                "(set `iterations_per_round`, or `iterations` in each round)",
            )
    evals = [st.name for st in cand.spec.stages.values() if st.kind == "evaluate"]
    prefix = top.metric.partition("/")[0]
    wanted = ["eval"] if len(evals) == 1 else evals
    if prefix not in wanted:
        what = "no evaluate stage" if not evals else f"evaluate stages {', '.join(evals)}"
        raise SpecError(
            metric_at,
            f"metric '{top.metric}': candidate '{cand.name}' has {what}, so its metrics are named "
            + (f"{', '.join(w + '/...' for w in wanted)}" if evals else "nothing to rank by (add an evaluate stage)"),
        )


def _unknown(key: str, where: str, allowed: tuple[str, ...]) -> str:
    return f"unknown key '{key}' in {where}{did_you_mean(key, allowed)}"


def _error(exc: ValidationError, tree: _Node, base: tuple, allowed: tuple[str, ...], where: str = "") -> SpecError:
    """The first pydantic error (an unknown key first) as a SpecError at the YAML node its `loc` names (or the
    nearest parent)."""
    errors = exc.errors(include_url=False)
    err = next((e for e in errors if e["type"] == "extra_forbidden"), errors[0])  # a misspelt key over "missing"
    path = base + tuple(err["loc"])
    node, matched = _walk(tree, path)
    full = matched == len(path)
    owner = where or "the search file"
    if err["type"] == "extra_forbidden":
        return SpecError(node.place if full else node.at, _unknown(str(path[-1]), owner, allowed))
    if err["type"] == "missing":
        return SpecError(node.place, f"{owner} is missing `{path[-1]}:` (add it)")
    label = ".".join(str(p) for p in path)
    msg = err["msg"]
    for prefix in ("Value error, ", "Assertion failed, "):
        msg = msg.removeprefix(prefix)
    value = err.get("input")
    scalar = not isinstance(value, dict | list | tuple)
    got = f" (got {_short(value)})" if scalar and err["type"] != "value_error" else ""
    at = node.at if full and not isinstance(node.value, dict) else node.place
    return SpecError(at, f"{(where + ' ') if where else ''}'{label}': {msg[:1].lower() + msg[1:]}{got}")
