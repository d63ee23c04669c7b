"""What MLflow users expect on our runs: the experiment kind, dataset inputs, source tags, system metrics, uploaded
checkpoints, MLFLOW_EXPERIMENT_NAME and the user's HTTP settings; `orchestrate sync`'s exit status and a damaged
SQLite store (issue 14, items 1, 2 and 7)."""

from __future__ import annotations

import getpass
import hashlib
import json
import os
import re
import subprocess
import sys
from contextlib import closing
from pathlib import Path

import pytest
from click.testing import CliRunner
from helpers.tracking import workspace_with_store
from mlflow import MlflowClient

from orchestrator.cli import main
from orchestrator.tracking import (
    EXPERIMENT_KIND,
    EXPERIMENT_KIND_TAG,
    PLACEHOLDER_PREFIX,
    Tracker,
    tracking_uri,
)

PIPELINE = """\
name: meta
model: {arch: esnet, width: 0.0625}
runtime: {num_workers: 0, log_every: 1, checkpoint_every: 100, progress: false, system_metrics: true}
tracking: {log_models: true}
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8, seed: 3, size: [320, 128], test_pairs: 2}}
stages:
  k: {kind: train, data: "k:train", val: "k:val", batch_size: 1, crop: [64, 128], val_pairs: 1,
      rounds: [{weights: [1, 0, 0, 0, 0, 0, 0], iterations: 2}]}
  k_val: {kind: evaluate, from: k, data: "k:val", max_pairs: 1, visualize: 0}
"""


def git(*args, cwd: Path) -> str:
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True).stdout.strip()


def head_of(folder: Path) -> str | None:
    try:
        return git("rev-parse", "HEAD", cwd=folder)
    except (subprocess.CalledProcessError, OSError):
        return None


@pytest.fixture(scope="module")
def finished(tmp_path_factory, store):
    """One tiny pipeline run that names no experiment, with MLFLOW_EXPERIMENT_NAME set, in its own git checkout."""
    import torch

    repo = tmp_path_factory.mktemp("repo")
    (repo / "meta.yaml").write_text(PIPELINE)
    git("init", "-q", cwd=repo)
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "--allow-empty", "-m", "x", cwd=repo)
    ws = workspace_with_store(tmp_path_factory.mktemp("ws"), store)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.delenv("MLFLOW_TRACKING_URI", raising=False)
            mp.setenv("MLFLOW_EXPERIMENT_NAME", "from-the-env")
            mp.setenv("MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL", "0.2")
            result = CliRunner().invoke(main, ["run", str(repo / "meta.yaml"), "--workspace", str(ws)])
    finally:
        torch.set_num_threads(threads)
    assert result.exit_code == 0, result.output
    client = MlflowClient(tracking_uri(ws))
    exp = client.get_experiment_by_name("from-the-env")
    assert exp is not None, [e.name for e in client.search_experiments()]
    runs = client.search_runs([exp.experiment_id])
    parent = next(r for r in runs if "mlflow.parentRunId" not in r.data.tags)
    stages = {r.data.tags["stage"]: r for r in runs if "stage" in r.data.tags}
    return client, exp, parent, stages, repo


def test_experiment_from_env_carries_the_model_training_kind(finished):
    client, exp, parent, stages, _ = finished
    assert exp.tags[EXPERIMENT_KIND_TAG] == EXPERIMENT_KIND == "custom_model_development"
    assert client.get_experiment_by_name("esnet") is None  # the default was not used
    assert sorted(stages) == ["k", "k_val"] and parent.info.status == "FINISHED"


def test_runs_log_their_datasets_as_inputs(finished):
    client, _, _, stages, repo = finished
    from orchestrator.graph import synthetic_identity
    from orchestrator.spec import load_pipeline

    spec = load_pipeline(repo / "meta.yaml")
    digest = synthetic_identity(spec.datasets["k"])  # the fingerprint in the stage key
    seen = {}
    for stage, run in stages.items():
        for item in client.get_run(run.info.run_id).inputs.dataset_inputs:
            tags = {t.key: t.value for t in item.tags}
            seen[(stage, item.dataset.name)] = (item.dataset.digest, json.loads(item.dataset.source), tags)
    assert sorted(seen) == [("k", "k:train"), ("k", "k:val"), ("k_val", "k:val")]
    for (_, name), (got_digest, source, tags) in seen.items():
        assert got_digest == digest
        assert source["uri"].endswith(f"data/{digest}") and Path(source["uri"]).is_dir()
        assert tags["split"] == name.split(":")[1]
    assert seen[("k", "k:train")][2]["mlflow.data.context"] == "training"
    assert seen[("k", "k:val")][2]["mlflow.data.context"] == "validation"
    assert seen[("k_val", "k:val")][2]["mlflow.data.context"] == "evaluation"


def test_parent_run_carries_mlflows_source_tags(finished):
    _, _, parent, stages, repo = finished
    tags = parent.data.tags
    assert tags["mlflow.user"] == getpass.getuser()
    assert tags["mlflow.source.name"] and tags["mlflow.source.type"] == "LOCAL"
    commit = tags["mlflow.source.git.commit"]
    assert re.fullmatch(r"[0-9a-f]{40}", commit)
    # MLflow's registry takes the checkout of the entry point; ours falls back to the pipeline file's.
    assert commit in {head_of(Path(sys.argv[0]).resolve().parent), head_of(repo)}
    assert "mlflow.source.git.commit" not in stages["k"].data.tags  # the parent names the source, once


def test_log_models_uploads_the_final_checkpoint(finished, tmp_path):
    client, _, _, stages, _ = finished
    run = stages["k"]
    assert [a.path for a in client.list_artifacts(run.info.run_id, "checkpoints")] == ["checkpoints/final.pt"]
    # Into tmp_path only: MLflow returns dst/final.pt (the file's name, not its artifact path) for one file.
    local = Path(client.download_artifacts(run.info.run_id, "checkpoints/final.pt", str(tmp_path)))
    assert local.is_file() and local.resolve().is_relative_to(tmp_path.resolve())
    assert hashlib.sha256(local.read_bytes()).hexdigest() == run.data.tags["checkpoint_sha256"]
    assert not client.list_artifacts(stages["k_val"].info.run_id, "checkpoints")  # no checkpoint, nothing uploaded


def test_system_metrics_are_sampled(finished):
    client, _, _, stages, _ = finished
    for run in stages.values():
        metrics = client.get_run(run.info.run_id).data.metrics
        assert "system/cpu_utilization_percentage" in metrics and "system/system_memory_usage_megabytes" in metrics
        steps = [m.step for m in client.get_metric_history(run.info.run_id, "system/cpu_utilization_percentage")]
        assert len(steps) >= 2 and steps == sorted(set(steps))  # start and stop at least, each step once


def test_tracking_and_system_metrics_change_no_stage_key(tmp_path):
    from orchestrator.graph import stage_keys
    from orchestrator.spec import load_pipeline

    plain = tmp_path / "plain.yaml"
    plain.write_text(PIPELINE.replace("tracking: {log_models: true}\n", "").replace(", system_metrics: true", ""))
    full = tmp_path / "full.yaml"
    full.write_text(PIPELINE)
    a, b = load_pipeline(plain, env={}), load_pipeline(full, env={})
    assert b.tracking.log_models and not a.tracking.log_models
    assert b.stages["k"].config.runtime.system_metrics
    assert stage_keys(a, lambda ds, split: "x", "v") == stage_keys(b, lambda ds, split: "x", "v")
    assert (a.experiment, load_pipeline(plain, env={"MLFLOW_EXPERIMENT_NAME": "e2"}).experiment) == ("esnet", "e2")
    named = tmp_path / "named.yaml"
    named.write_text("experiment: mine\n" + PIPELINE)
    assert load_pipeline(named, env={"MLFLOW_EXPERIMENT_NAME": "e2"}).experiment == "mine"  # the file wins


# ------------------------------------------------------------------------------------------ tracker level
@pytest.fixture
def workspace(tmp_path, store, monkeypatch) -> Path:
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return workspace_with_store(tmp_path / "ws", store)


def test_existing_experiment_without_the_kind_gets_it(workspace):
    client = MlflowClient(tracking_uri(workspace))
    old = client.create_experiment("older")
    theirs = client.create_experiment("theirs", tags={EXPERIMENT_KIND_TAG: "genai_development"})
    with closing(Tracker(workspace)) as tr:
        for name in ("older", "theirs"):
            tr.end_run(tr.start_pipeline_run(name, "p", {}, {}), "FINISHED")
    assert client.get_experiment(old).tags[EXPERIMENT_KIND_TAG] == EXPERIMENT_KIND
    assert client.get_experiment(theirs).tags[EXPERIMENT_KIND_TAG] == "genai_development"  # a user's kind stays


def test_users_http_settings_are_kept(workspace, monkeypatch):
    import mlflow.environment_variables as env

    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_TIMEOUT", "42")
    monkeypatch.delenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", raising=False)
    Tracker(workspace, timeout_s=3, retries=2).open().close()
    assert env.MLFLOW_HTTP_REQUEST_TIMEOUT.get() == 42  # the user's
    assert env.MLFLOW_HTTP_REQUEST_MAX_RETRIES.get() == 2  # ours, where the user set none
    Tracker(workspace, timeout_s=3, retries=1).open().close()
    assert env.MLFLOW_HTTP_REQUEST_MAX_RETRIES.get() == 1  # a default we set may change


def closed_port_uri() -> str:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"http://127.0.0.1:{s.getsockname()[1]}"


def offline_inputs(ws: Path) -> str:
    tr = Tracker(ws, closed_port_uri(), warn=lambda _: None)
    run = tr.start_pipeline_run("offline-inputs", "p", {}, {})
    tr.log_inputs(run, [{"name": "k:train", "digest": "0123456789abcdef", "source": "/data/k", "context": "training",
                         "tags": {"split": "train"}}])  # fmt: skip
    tr.end_run(run, "FINISHED")
    tr.close()
    assert run.startswith(PLACEHOLDER_PREFIX)
    return run


def test_dataset_inputs_replay_after_an_outage(tmp_path, store, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    ws = tmp_path / "ws"
    offline_inputs(ws)
    assert '"op":"inputs"' in (ws / "tracking" / "spool" / "ops.jsonl").read_text()
    workspace_with_store(ws, store)
    with closing(Tracker(ws)) as tr:
        report = tr.sync()
    assert report.remaining == 0 and report.ops_dropped == 0
    client = MlflowClient(tracking_uri(ws))
    exp = client.get_experiment_by_name("offline-inputs")
    assert exp.tags[EXPERIMENT_KIND_TAG] == EXPERIMENT_KIND
    [run] = client.search_runs([exp.experiment_id])
    [item] = run.inputs.dataset_inputs
    assert (item.dataset.name, item.dataset.digest, json.loads(item.dataset.source)) == (
        "k:train", "0123456789abcdef", {"uri": "/data/k"},
    )  # fmt: skip
    assert {t.key: t.value for t in item.tags} == {"split": "train", "mlflow.data.context": "training"}


# ------------------------------------------------------------------------------- sync status, damaged store
def test_sync_exits_non_zero_while_spooled_and_zero_after_replay(tmp_path, store, monkeypatch):
    ws = tmp_path / "ws"
    offline_inputs(ws)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", closed_port_uri())
    result = CliRunner().invoke(main, ["sync", "--workspace", str(ws)])
    assert result.exit_code == 1, result.output
    assert "still spooled" in result.output and "orchestrate sync" in result.output.splitlines()[-1]
    monkeypatch.delenv("MLFLOW_TRACKING_URI")
    workspace_with_store(ws, store)
    result = CliRunner().invoke(main, ["sync", "--workspace", str(ws)])
    assert result.exit_code == 0, result.output
    assert "0 still spooled" in result.output


def truncate(db: Path) -> None:
    size = db.stat().st_size
    with open(db, "r+b") as f:
        f.truncate(size // 3)


def test_truncated_store_gives_one_clear_line(tmp_path, store, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    ws = workspace_with_store(tmp_path / "ws", store)
    db = (ws / "mlflow.db").resolve()
    with closing(Tracker(ws)) as tr:  # a store in use, then damaged
        tr.end_run(tr.start_pipeline_run("esnet", "before", {}, {}), "FINISHED")
    truncate(db)

    result = CliRunner().invoke(main, ["sync", "--workspace", str(ws)])
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1, result.output
    assert str(db) in lines[0] and "damaged" in lines[0] and f"mv {db} {db}.damaged" in lines[0]
    assert "orchestrate sync" in lines[0]

    # `run` goes on (training never waits on tracking) but says so, naming the file and the fix.
    warnings: list[str] = []
    tr = Tracker(ws, warn=warnings.append)
    run = tr.start_pipeline_run("esnet", "after", {}, {})
    tr.end_run(run, "FINISHED")
    tr.close()
    assert run.startswith(PLACEHOLDER_PREFIX)
    assert len(warnings) == 1 and "damaged" in warnings[0] and str(db) in warnings[0], warnings
    assert "unreachable" not in warnings[0]

    # The documented recovery: move it aside, sync into a fresh store (a new process: MLflow keeps this one's
    # engine on the old file).
    os.replace(db, db.with_name("mlflow.db.damaged"))
    env = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")}
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1])
    cmd = [sys.executable, "-m", "orchestrator.cli", "sync", "--workspace", str(ws)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "1 runs created" in out.stdout
    import sqlite3  # not MlflowClient: this process's MLflow still holds an engine on the moved file

    with sqlite3.connect(db) as con:
        assert con.execute("SELECT name, status FROM runs").fetchall() == [("after", "FINISHED")]
