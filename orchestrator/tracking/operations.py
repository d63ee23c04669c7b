"""The operations a tracker performs, by name: each spooled record's ``op`` picks the function that makes its MLflow
client calls. The same functions send a record live and replay it from the spool (``replay=True``)."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

from stages import faults

from .common import DATASET_CONTEXT_TAG, LOCAL_ID_TAG, MAX_METRICS_PER_BATCH, SyncReport, chunks, is_permanent, reject
from .remote import Remote


def create_run(remote: Remote, record: dict, report: SyncReport, replay: bool):
    """Create the run of placeholder ``record["local"]`` (found by its local-id tag if an earlier replay did);
    returns its real id."""
    local = record["local"]
    real = remote.resolve(local)
    if real is not None:  # an interrupted replay already created and mapped it
        return real
    client = remote.client()
    exp_id = remote.experiment_id(record["experiment"])
    found = None
    if replay:
        found = client.search_runs([exp_id], f"tags.`{LOCAL_ID_TAG}` = '{local}'", max_results=1)
    if found:
        real = found[0].info.run_id
        report.runs_reused += 1
    else:
        tags = dict(record.get("tags") or {})
        tags[LOCAL_ID_TAG] = local
        tags.update(remote.parent_tag(record))
        run = client.create_run(exp_id, start_time=record.get("start_time"), tags=tags, run_name=record.get("run_name"))
        real = run.info.run_id
        remote.sent_max[real] = {}
        report.runs_created += 1
    try:
        remote.log_batch(real, params=record.get("params"))
    except Exception as exc:
        if not is_permanent(exc):
            raise  # spooled or retried: the run is found again by its local-id tag
        reject(remote.warnings, {"op": "params", "run": real}, exc)  # the run exists: keep its id
    if replay:
        remote.record_mapping(local, real)
    return real


def metrics(remote: Remote, record: dict, report: SyncReport, replay: bool):
    """Metric points ``[key, value, timestamp ms, step]``; steps MLflow already has are skipped."""
    from mlflow.entities import Metric

    real = remote.real(record["run"])
    steps = remote.server_steps(real)
    todo = [p for p in record.get("points", ()) if p[3] > steps.get(p[0], -math.inf)]
    report.metrics_skipped += len(record.get("points", ())) - len(todo)
    for chunk in chunks(todo, MAX_METRICS_PER_BATCH):
        remote.client().log_batch(real, metrics=[Metric(k, v, ts, s) for k, v, ts, s in chunk], synchronous=True)
        for key, _, _, step in chunk:  # log_batch is atomic: on failure none of the chunk counts as sent
            steps[key] = max(step, steps.get(key, step))
        report.metrics_sent += len(chunk)
    return True


def resume(remote: Remote, record: dict, report: SyncReport, replay: bool):
    """Set an existing run RUNNING again, with the tags and params of the pipeline run that continues it."""
    real = remote.real(record["run"])
    remote.client().update_run(real, status="RUNNING")
    tags = dict(record.get("tags") or {})
    tags.update(remote.parent_tag(record))  # the pipeline run that continues the stage
    remote.log_batch(real, params=record.get("params"), tags=tags)
    return True


def params(remote: Remote, record: dict, report: SyncReport, replay: bool):
    remote.log_batch(remote.real(record["run"]), params=record.get("params"))
    return True


def tags(remote: Remote, record: dict, report: SyncReport, replay: bool):
    remote.log_batch(remote.real(record["run"]), tags=record.get("tags"))
    return True


def end(remote: Remote, record: dict, report: SyncReport, replay: bool):
    remote.client().set_terminated(remote.real(record["run"]), status=record["status"], end_time=record.get("end_time"))
    return True


def close_orphan(remote: Remote, record: dict, report: SyncReport, replay: bool):
    """End the run if it is still RUNNING (False when it was not)."""
    real = remote.real(record["run"])
    client = remote.client()
    if client.get_run(real).info.status != "RUNNING":
        return False
    client.set_terminated(real, status=record["status"], end_time=record.get("end_time"))
    return True


def artifact(remote: Remote, record: dict, report: SyncReport, replay: bool):
    """Upload a file or a folder, which must still exist."""
    real = remote.real(record["run"])
    path = Path(record["path"])
    if path.is_dir():
        remote.client().log_artifacts(real, str(path), record.get("artifact_path"))
    elif path.is_file():
        remote.client().log_artifact(real, str(path), record.get("artifact_path"))
    else:
        raise FileNotFoundError(f"artifact {path} no longer exists")
    return True


def text(remote: Remote, record: dict, report: SyncReport, replay: bool):
    remote.client().log_text(remote.real(record["run"]), record["text"], record["artifact_file"])
    return True


def inputs(remote: Remote, record: dict, report: SyncReport, replay: bool):
    """Datasets as MLflow inputs of the run (see Tracker.log_inputs for an item's fields)."""
    from mlflow.entities import Dataset, DatasetInput, InputTag

    real = remote.real(record["run"])
    items = []
    for d in record.get("datasets", ()):
        input_tags = [InputTag(k, v) for k, v in (d.get("tags") or {}).items()]
        if d.get("context"):
            input_tags.append(InputTag(DATASET_CONTEXT_TAG, str(d["context"])))
        profile = json.dumps(d["profile"], sort_keys=True) if d.get("profile") is not None else None
        source = json.dumps({"uri": d.get("source") or ""})
        dataset = Dataset(d["name"], d["digest"], d.get("source_type") or "local", source, profile=profile)
        items.append(DatasetInput(dataset, input_tags))
    remote.client().log_inputs(real, datasets=items)
    return True


Operation = Callable[[Remote, dict, SyncReport, bool], object]
OPERATIONS: dict[str, Operation] = {
    "create_run": create_run,
    "metrics": metrics,
    "resume": resume,
    "params": params,
    "tags": tags,
    "end": end,
    "close_orphan": close_orphan,
    "artifact": artifact,
    "text": text,
    "inputs": inputs,
}


def apply(remote: Remote, record: dict, report: SyncReport, *, replay: bool):
    """Perform one operation against MLflow; raises on failure (the caller decides: spool, drop or stop)."""
    faults.point("tracking-send")
    remote.client()  # the store is opened (a fresh SQLite file created) before any operation
    operation = OPERATIONS.get(record.get("op"))
    if operation is None:
        raise ValueError(f"unknown spooled operation {record.get('op')!r}")
    return operation(remote, record, report, replay)
