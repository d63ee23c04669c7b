"""`orchestrate status`: what the workspace knows about each pipeline's stages."""

from __future__ import annotations

from .data import Datasets
from .records import PipelineRecord, StageState
from .runner import StagePlan, plan
from .spec import load_pipelines
from .store import Workspace, workspace_path

_STATE = {
    StageState.DONE: "done",
    StageState.REUSE: "done (reusable)",
    StageState.RESUME: "interrupted",
    StageState.RUN: "pending",
    StageState.UNKNOWN: "unknown",
}


def collect(pipelines, workspace, overrides, seeds) -> list[dict]:
    """One row per (pipeline, seed, stage): pipeline, seed, stage, key, state, checkpoint, run_id, metrics."""
    ws = Workspace(workspace_path(workspace))
    rows = []
    if pipelines:
        for spec in load_pipelines(pipelines, overrides, seeds):
            record = (ws.pipeline_record(spec.name, spec.seed) if ws.exists else None) or PipelineRecord()
            for p in plan(spec, ws if ws.exists else None, Datasets(None), strict_data=False):
                rows.append(_row(ws, spec.name, spec.seed, p.name, p.key, _state(ws, p), record))
        return rows
    if not ws.exists:
        return rows
    for folder in sorted((ws.root / "pipelines").iterdir()):
        for record in ws.pipeline_records(folder.name):
            for name, entry in record.stages.items():
                state = "done" if entry.key and ws.stage(entry.key).record_path.exists() else "interrupted"
                rows.append(_row(ws, record.pipeline, record.seed, name, entry.key, state, record))
    return rows


def _state(ws: Workspace, p: StagePlan) -> str:
    running = p.state in (StageState.RESUME, StageState.RUN)
    if p.key is not None and ws.exists and running and ws.stage(p.key).lock().held():
        return "running"
    return _STATE[p.state]


def _row(ws: Workspace, pipeline: str, seed: int, stage: str, key, state: str, record: PipelineRecord) -> dict:
    entry = record.entry(stage) if record.keys.get(stage) == key else None
    checkpoint = None
    if key is not None and ws.exists:
        final = ws.stage(key).final
        checkpoint = str(final) if final.exists() else None
    return {
        "pipeline": pipeline,
        "seed": seed,
        "stage": stage,
        "key": key,
        "state": state,
        "checkpoint": checkpoint,
        "run_id": entry.run_id if entry else None,
        "metrics": entry.metrics if entry else {},
    }
