"""`orchestrate search`: successive halving over candidate schedules (a search file, orchestrator.spec.search),
built from ordinary Runner calls.

Rung r runs every surviving candidate with each training stage cut to `stop_at` = budgets[r] x its iterations, as a
pipeline of its own (`<search>.<candidate>.r<r>`, written to `search/<name>/rung-<r>/<candidate>.yaml` in the
workspace, so `orchestrate compare` reads any rung and `orchestrate run` reruns one), ranks them by the metric and
keeps the best ceil(n / eta). Stage keys do the rest: a prefix two candidates share is computed once, a rerun after
a kill continues where it stopped (every step is an idempotent runner call), and the last rung (budget 1.0: no
`stop_at`) has the keys of the candidates run whole, so `--full` reuses what the last rung computed.

Extension, not retraining: a stage cut by `stop_at` keeps its training state at that step (stages.base.STOP_STATE).
Before rung r+1, every training stage of a survivor whose inputs are the same as at rung r (the same config but
for `stop_at`, the same upstream key: the first training stage of a chain, or one that starts from a file) gets that
state as its first checkpoint (a hard link; `seeded.json` beside it says from where), and the runner's ordinary
resume continues it from that step: bitwise what the longer budget computes from scratch, for the extra iterations
only. A stage downstream of an extended one starts from weights that changed, so it trains again from its new
upstream: for a chain, that is all that extending can honestly mean.

Compute is counted from the stage records (a stage's own seconds, less what its seed state had already spent),
each key once: the search's against every candidate run whole (measured by `--full`, else estimated from the rungs:
a stage not run whole is its longest cut's seconds scaled by iterations).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from esnet.fileio import atomic_write_bytes

from . import __version__
from .console import table
from .data import Datasets
from .graph import stage_keys, topological_order
from .records import PipelineRecord
from .spec import PipelineSpec, SpecError, StageSpec, load_pipeline
from .spec.search import Candidate, SearchSpec
from .store import LockHeld, Workspace, read_json, write_json

SEEDED = "seeded.json"  # in a stage folder seeded from a shorter budget: {"from": key, "step": S, "seconds": s}
SEARCH_DIR = "search"  # <workspace>/search/<name>/rung-<r>/<candidate>.yaml, .../full/<candidate>.yaml


@dataclass
class Row:
    candidate: Candidate
    spec: PipelineSpec
    record: PipelineRecord
    value: float | None
    spent_s: float = 0.0  # compute first spent here (keys no earlier row of the search holds)
    extended: list[str] = field(default_factory=list)  # "sf from 50": stages continued from a shorter budget
    verdict: str = ""


@dataclass
class Rung:
    index: int | None  # None: the full-budget runs of --full
    budget: float
    rows: list[Row]

    @property
    def label(self) -> str:
        return "full" if self.index is None else f"rung-{self.index}"


@dataclass
class SearchReport:
    rungs: list[Rung]
    winner: Row
    spent_s: float  # the search's compute, every stage key once
    full_s: float  # every candidate run whole
    full_measured: bool
    full: Rung | None = None
    full_winner: Row | None = None

    @property
    def saved(self) -> float:
        return 1.0 - self.spent_s / self.full_s if self.full_s > 0 else 0.0


def run_search(
    search: SearchSpec,
    workspace: Workspace,
    make_runner: Callable[[], object],
    make_tracker: Callable[[], object] | None,
    full: bool = False,
    out: Callable[[str], None] = print,
) -> SearchReport:
    """Successive halving over `search`'s candidates in `workspace`; `make_runner()` gives an orchestrator Runner
    (its executor is the caller's choice), `make_tracker()` the tracker that tags the parent runs (None: none)."""
    datasets = Datasets(workspace)
    order = {c.name: i for i, c in enumerate(search.candidates)}
    alive = list(search.candidates)
    rungs: list[Rung] = []
    seen: set[str] = set()
    direction = "lower" if search.mode == "min" else "higher"
    out(
        f"search {search.name}: {len(alive)} candidates, {search.metric} ({direction} is better), eta {search.eta}, "
        f"budgets {', '.join(f'{b:g}' for b in search.budgets)}"
    )
    previous: dict[str, Row] = {}
    for r, budget in enumerate(search.budgets):
        out(f"rung {r}, budget {budget:g}: {len(alive)} candidates")
        specs = [_write(workspace, search, c, budget, r) for c in alive]
        for c, spec in zip(alive, specs, strict=True):
            if c.name in previous:
                seed_extensions(workspace, previous[c.name].spec, previous[c.name].record.keys, spec,
                                stage_keys(spec, datasets.identity, __version__))  # fmt: skip
        rung = _run_rung(search, workspace, make_runner, make_tracker, alive, specs, r, budget, seen)
        rungs.append(rung)
        ranked = sorted(rung.rows, key=lambda row: (search.rank_value(row.value), order[row.candidate.name]))
        last = r == len(search.budgets) - 1
        keep = 1 if last else search.survivors(len(ranked))
        for i, row in enumerate(ranked):
            row.verdict = ("winner" if last else "kept") if i < keep else "out"
        rung.rows = ranked
        out(_rung_table(search, rung, workspace))
        alive = [row.candidate for row in ranked[:keep]]
        previous = {row.candidate.name: row for row in ranked[:keep]}
    winner = rungs[-1].rows[0]
    spent = sum(row.spent_s for rung in rungs for row in rung.rows)
    report = SearchReport(rungs, winner, spent, 0.0, False)
    if full:
        specs = [_write(workspace, search, c, 1.0, None) for c in search.candidates]
        report.full = _run_rung(search, workspace, make_runner, make_tracker, list(search.candidates), specs, None,
                                1.0, set(seen))  # fmt: skip
        report.full.rows.sort(key=lambda row: (search.rank_value(row.value), order[row.candidate.name]))
        report.full_winner = report.full.rows[0]
        for i, row in enumerate(report.full.rows):
            row.verdict = "winner" if i == 0 else ""
        out(_rung_table(search, report.full, workspace))
        keys = {k for row in report.full.rows for k in row.record.keys.values() if k}
        report.full_s, report.full_measured = sum(_seconds(workspace, k) for k in keys), True
    else:
        report.full_s = _estimate_full(search, workspace, datasets, rungs)
    out(_summary(search, report))
    return report


def search_command(search_file, workspace, full: bool, wait: bool, skip_data_check: bool, executor: str,
                   address: str | None, echo: Callable[[str], None]) -> SearchReport:  # fmt: skip
    """`orchestrate search`: validate the search file and every first-rung pipeline, check real data, then run."""
    import sys

    from .data import check_real_data, record_checks
    from .runner import Runner, plan
    from .spec.search import load_search
    from .store import workspace_path

    search = load_search(search_file)
    first = [search.derive(c, search.budgets[0], 0) for c in search.candidates]
    root = workspace_path(workspace)
    for spec in first:  # real data must be readable before anything is created
        plan(spec, None, Datasets(None), strict_data=True)
    checked = [] if skip_data_check else check_real_data(first, Workspace(root), out=echo)
    ws = Workspace(root).create()
    record_checks(checked)

    def make_tracker():
        from .tracking import Tracker

        return Tracker(ws.root).open()

    extra: dict = {"executor": executor} if executor != "local" else {}  # the Runner's defaults otherwise
    if address is not None:
        extra["address"] = address

    def make_runner():
        return Runner(ws, make_tracker, ["orchestrate", *sys.argv[1:]], wait=wait, out=echo, **extra)

    return run_search(search, ws, make_runner, make_tracker, full=full, out=echo)


# ------------------------------------------------------------------------------------------------ one rung
def _write(ws: Workspace, search: SearchSpec, cand: Candidate, budget: float, rung: int | None) -> PipelineSpec:
    """The candidate at `budget` as a resolved pipeline file in the workspace, and that file loaded."""
    import yaml

    spec = search.derive(cand, budget, rung)
    folder = ws.root / SEARCH_DIR / search.name / ("full" if rung is None else f"rung-{rung}")
    path = folder / f"{cand.name}.yaml"  # both names checked (stages.config.check_name) when the search was read
    where = "the full budget (--full)" if rung is None else f"rung {rung}, budget {budget:g}"
    text = (
        f"# Written by `orchestrate search {search.path}`: candidate {cand.name} ({cand.path}) at {where}.\n"
        + yaml.safe_dump(spec.resolved, sort_keys=False)
    )
    if not path.is_file() or path.read_text() != text:
        atomic_write_bytes(path, text.encode())
    return load_pipeline(path)


def _run_rung(search, ws, make_runner, make_tracker, cands, specs, r, budget, seen: set[str]) -> Rung:
    records = make_runner().run(specs)
    if make_tracker is not None:
        tracker = make_tracker()
        try:
            for cand, rec in zip(cands, records, strict=True):
                if rec.parent_run_id:
                    tags = {"search": search.name, "candidate": cand.name, "rung": "full" if r is None else str(r),
                            "budget": f"{budget:g}", "search_file": str(search.path)}  # fmt: skip
                    tracker.set_tags(rec.parent_run_id, tags)
            tracker.flush()
        finally:
            tracker.close()
    rows = []
    for cand, spec, rec in zip(cands, specs, records, strict=True):
        metrics = rec.metrics or {}
        if search.metric not in metrics:
            named = ", ".join(k for k in metrics if "/" in k) or "none"
            raise SpecError(
                search.metric_at,
                f"metric '{search.metric}' is not among the final metrics of {spec.name} ({named}): name one of them",
            )
        row = Row(cand, spec, rec, float(metrics[search.metric]))
        for name in topological_order(spec):
            key = rec.keys.get(name)
            if not key:
                continue
            seeded = _seeded(ws, key)
            if seeded:
                row.extended.append(f"{name} from {seeded.get('step')}")
            if key not in seen:
                seen.add(key)
                row.spent_s += _own_seconds(ws, key)
        rows.append(row)
    return Rung(r, budget, rows)


# ------------------------------------------------------------------------------------------------ extension
def _without_stop(st: StageSpec) -> dict:
    return {k: v for k, v in st.config.key_fields().items() if k != "stop_at"}


def _upstream(st: StageSpec, keys) -> str | None:
    if st.upstream is not None:
        return keys.get(st.upstream)
    return "sha256:" + st.checkpoint_sha256 if st.checkpoint_sha256 else None


def seed_extensions(ws: Workspace, before: PipelineSpec, before_keys, spec: PipelineSpec, keys) -> list[str]:
    """Give each training stage of `spec` that continues a stage of `before` (the same candidate at a shorter
    budget: the same config but a later or no `stop_at`, the same upstream key) that stage's state at its
    `stop_at` as its first checkpoint. Returns the stages seeded now; skips stages already done, started,
    locked by another process, or whose shorter run left no state."""
    from stages.base import BEST_CHECKPOINT, STOP_STATE
    from stages.checkpoint import CheckpointStore, decode, keep_copy

    seeded = []
    if before.seed != spec.seed or before.model != spec.model:
        return seeded
    for name in topological_order(spec):
        st, old = spec.stages[name], before.stages.get(name)
        if not st.trains or old is None or old.kind != st.kind or old.config.stop_at is None:
            continue
        step = old.config.stop_at
        if (st.config.stop_at is not None and st.config.stop_at <= step) or _without_stop(old) != _without_stop(st):
            continue
        if (
            keys.get(name) is None
            or before_keys.get(name) is None
            or _upstream(old, before_keys) != _upstream(st, keys)
        ):
            continue
        src, dst = ws.stage(before_keys[name]), ws.stage(keys[name])
        state = src.root / STOP_STATE
        if not state.is_file() or dst.record_path.exists() or dst.has_checkpoints():
            continue
        dst.root.mkdir(parents=True, exist_ok=True)
        try:
            lock = dst.lock().acquire()
        except LockHeld:  # another process runs the stage: it either seeded it or trains it
            continue
        with lock:
            if dst.record_path.exists() or dst.has_checkpoints():
                continue
            done = float(decode(state.read_bytes(), state).get("seconds", 0.0))
            write_json(dst.root / SEEDED, {"from": before_keys[name], "step": step, "seconds": done})
            if (src.root / BEST_CHECKPOINT).is_file():
                keep_copy(src.root / BEST_CHECKPOINT, dst.root / BEST_CHECKPOINT)
            dst.checkpoints.mkdir(parents=True, exist_ok=True)
            keep_copy(state, CheckpointStore(dst.checkpoints).path(step))  # last: it makes the stage resume
        seeded.append(name)
    return seeded


# ------------------------------------------------------------------------------------------------ compute
def _record(ws: Workspace, key: str):
    try:
        return ws.stage(key).record()
    except ValueError:
        return None


def _seeded(ws: Workspace, key: str) -> dict:
    try:
        return read_json(ws.stage(key).root / SEEDED) or {}
    except ValueError:
        return {}


def _seconds(ws: Workspace, key: str) -> float:
    """The stage's compute as if run from its start (an extended stage's state carries its prefix's seconds)."""
    rec = _record(ws, key)
    return float(rec.seconds) if rec is not None else 0.0


def _own_seconds(ws: Workspace, key: str) -> float:
    """What computing the stage cost here: less the seconds of the state it was seeded with."""
    return max(0.0, _seconds(ws, key) - float(_seeded(ws, key).get("seconds", 0.0)))


def _estimate_full(search: SearchSpec, ws: Workspace, datasets: Datasets, rungs: list[Rung]) -> float:
    """Every candidate run whole, each stage key once: measured where the workspace holds the key, else the
    candidate's longest cut of that stage scaled by its iterations."""
    last: dict[str, Row] = {}
    for rung in rungs:
        for row in rung.rows:
            last[row.candidate.name] = row
    counted: set[str] = set()
    total = 0.0
    for cand in search.candidates:
        keys = stage_keys(cand.spec, datasets.identity, __version__)
        row = last[cand.name]
        for name, key in keys.items():
            if not key or key in counted:
                continue
            counted.add(key)
            if _record(ws, key) is not None:
                total += _seconds(ws, key)
                continue
            cut = row.spec.stages[name]
            seconds = _seconds(ws, row.record.keys[name])
            stop = getattr(cut.config, "stop_at", None)
            total += seconds * cut.config.total_iterations() / stop if stop else seconds
    return total


# ------------------------------------------------------------------------------------------------ output
def _fmt(value: float | None) -> str:
    return "-" if value is None or math.isnan(value) else f"{value:.4g}"


def _rung_table(search: SearchSpec, rung: Rung, ws: Workspace) -> str:
    what = "full budget (--full)" if rung.index is None else f"rung {rung.index}, budget {rung.budget:g}"
    rows = [["rank", "candidate", "schedule", "seed", search.metric, "continued", "compute s", ""]]
    for i, row in enumerate(rung.rows, 1):
        rows.append([str(i), row.candidate.name, row.spec.schedule, str(row.spec.seed), _fmt(row.value),
                     ", ".join(row.extended) or "-", f"{row.spent_s:.1f}", row.verdict])  # fmt: skip
    files = ws.root / SEARCH_DIR / search.name / rung.label
    spent = sum(row.spent_s for row in rung.rows)
    return (
        f"{what}, ranked by {search.metric}:\n{table(rows, indent='  ')}\n"
        f"  compute {spent:.1f} s; compare: orchestrate compare {files}/*.yaml --workspace {ws.root}"
    )


def _summary(search: SearchSpec, report: SearchReport) -> str:
    w = report.winner
    how = "measured: --full" if report.full_measured else "estimated from the rungs; --full measures it"
    lines = [
        f"winner: {w.candidate.name} ({w.spec.schedule}, seed {w.spec.seed}): {search.metric} {_fmt(w.value)} "
        "at the full budget",
        f"compute: the search {report.spent_s:.1f} s; every candidate at the full budget {report.full_s:.1f} s "
        f"({how}): {100 * report.saved:.0f} % saved",
    ]
    if report.full_winner is not None:
        fw = report.full_winner
        same = "the same as the search's" if fw.candidate.name == w.candidate.name else "NOT the search's"
        lines.append(f"full budget: the winner is {fw.candidate.name} ({search.metric} {_fmt(fw.value)}): {same}")
    return "\n".join(lines)
