"""Tracker against SQLite stores in tmp_path, and against an unreachable URI (offline spool, replay)."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers.tracking import latest_metrics, log_params, run_status, sync_workspace, workspace_with_store
from mlflow import MlflowClient

from orchestrator.tracking import LOCAL_ID_TAG, PLACEHOLDER_PREFIX, Tracker, operations, tracking_uri
from orchestrator.tracking.spool import Spool

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def workspace(tmp_path, store, monkeypatch) -> Path:
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return workspace_with_store(tmp_path / "ws", store)


def closed_port_uri() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"http://127.0.0.1:{port}"


def history(client: MlflowClient, run_id: str, key: str) -> list[tuple[int, float]]:
    return sorted((m.step, m.value) for m in client.get_metric_history(run_id, key))


def runs_named(client: MlflowClient, experiment: str, name: str):
    exp = client.get_experiment_by_name(experiment)
    return [r for r in client.search_runs([exp.experiment_id]) if r.info.run_name == name]


def test_tracking_uri_default_and_env(tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    uri = tracking_uri(tmp_path)
    assert uri == "sqlite:///" + str((tmp_path / "mlflow.db").resolve())
    assert uri.startswith("sqlite:////")  # absolute path: four slashes
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5000")
    assert tracking_uri(tmp_path) == "http://127.0.0.1:5000"


def test_http_settings_are_short(workspace):
    import mlflow.environment_variables as env

    Tracker(workspace, timeout_s=3, retries=1).open().close()
    assert env.MLFLOW_HTTP_REQUEST_MAX_RETRIES.get() == 1
    assert env.MLFLOW_HTTP_REQUEST_TIMEOUT.get() == 3
    assert env.MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR.get() == 0


def test_parent_child_metrics_artifacts_statuses(workspace):
    warnings: list[str] = []
    tr = Tracker(workspace, warn=warnings.append)
    tags = {"pipeline": "sf_ds_k", "schedule": "SF*+SF+DS+K", "model": "esnet"}
    parent = tr.start_pipeline_run("esnet", "sf_ds_k", tags, {"seed": "0"})
    child = tr.start_stage_run(parent, "esnet", "train_sf", {"stage": "train_sf"}, {"lr": 0.001, "epochs": 2})
    for step in range(250):
        tr.log_metrics(child, {"loss": 1.0 / (step + 1), "epe": 2.0 * step}, step)
    plot = workspace / "plot.txt"
    plot.write_text("epe curve")
    tr.log_artifact(child, plot, "plots")
    tr.log_text(child, "model: esnet\n", "config/resolved.yaml")
    tr.set_tags(child, {"checkpoint.sha256": "ab" * 32})
    log_params(tr, child, {"batch_size": 4})
    tr.log_metrics(parent, {"kitti/d1_all": 0.031}, 0)
    assert latest_metrics(tr, child)["epe"] == 498.0
    assert run_status(tr, child) == "RUNNING"
    tr.end_run(child, "FINISHED")
    tr.end_run(parent, "FAILED")
    assert run_status(tr, child) == "FINISHED"
    found = tr.find_runs("esnet", tags={"stage": "train_sf"})
    assert [r.run_id for r in found] == [child]
    tr.close()
    assert warnings == []
    assert not parent.startswith(PLACEHOLDER_PREFIX) and not child.startswith(PLACEHOLDER_PREFIX)

    client = MlflowClient(tracking_uri(workspace))
    c, p = client.get_run(child), client.get_run(parent)
    assert c.data.tags["mlflow.parentRunId"] == parent
    assert c.data.tags["stage"] == "train_sf" and c.data.tags["checkpoint.sha256"] == "ab" * 32
    assert c.data.params == {"lr": "0.001", "epochs": "2", "batch_size": "4"}
    assert p.data.tags["schedule"] == "SF*+SF+DS+K" and p.data.params == {"seed": "0"}
    assert (c.info.status, p.info.status) == ("FINISHED", "FAILED")
    assert history(client, child, "loss") == [(s, 1.0 / (s + 1)) for s in range(250)]
    assert history(client, child, "epe") == [(s, 2.0 * s) for s in range(250)]
    assert history(client, parent, "kitti/d1_all") == [(0, 0.031)]
    assert [a.path for a in client.list_artifacts(child, "plots")] == ["plots/plot.txt"]
    text = Path(client.download_artifacts(child, "config/resolved.yaml", str(workspace)))
    assert text.read_text() == "model: esnet\n"
    exp = client.get_experiment_by_name("esnet")
    assert exp.artifact_location.startswith((workspace / "mlartifacts").resolve().as_uri())


def test_metrics_are_batched_and_cheap(workspace):
    tr = Tracker(workspace, flush_interval_s=3600)
    run = tr.start_pipeline_run("esnet", "p", {}, {})
    client = tr.remote.client()
    calls: list[int] = []
    real_log_batch = client.log_batch

    def counting_log_batch(run_id, metrics=(), **kwargs):
        calls.append(len(metrics))
        return real_log_batch(run_id, metrics=metrics, **kwargs)

    client.log_batch = counting_log_batch
    n_calls, keys = 2000, ("loss", "epe", "d1", "lr", "bad3")
    t0 = time.perf_counter()
    for step in range(n_calls):
        tr.log_metrics(run, {k: step * 0.5 for k in keys}, step)
    per_call = (time.perf_counter() - t0) / n_calls
    t0 = time.perf_counter()
    tr.flush()
    flush_s = time.perf_counter() - t0
    tr.close()
    print(f"log_metrics {per_call * 1e6:.1f} us/call; {sum(calls)} points in {len(calls)} log_batch, {flush_s:.2f} s")
    assert sum(calls) == n_calls * len(keys)
    assert max(calls) <= 1000 and len(calls) <= 21  # 10 full batches, some split by background flushes
    assert per_call < 1e-3
    assert len(MlflowClient(tracking_uri(workspace)).get_metric_history(run, "d1")) == n_calls


def test_resume_after_kill_logs_each_step_once(workspace):
    tr1 = Tracker(workspace)
    parent = tr1.start_pipeline_run("esnet", "p", {}, {})
    child = tr1.start_stage_run(parent, "esnet", "train", {}, {"lr": "0.1"})
    for step in range(80):
        tr1.log_metrics(child, {"loss": float(step), "epe": step + 0.5}, step)
    tr1.flush()  # the runner flushes before writing the checkpoint of step 79
    for step in range(80, 100):
        tr1.log_metrics(child, {"loss": float(step), "epe": step + 0.5}, step)
    tr1.flush()  # sent, but the process dies before the next checkpoint: the run stays RUNNING
    tr1.close()

    tr2 = Tracker(workspace)
    resumed = tr2.start_stage_run(parent, "esnet", "train", {}, {"lr": "0.1"}, resume_run_id=child)
    assert resumed == child
    assert run_status(tr2, child) == "RUNNING"
    for step in range(80, 150):  # the resumed stage re-runs steps 80..99 with identical values
        tr2.log_metrics(child, {"loss": float(step), "epe": step + 0.5}, step)
    tr2.end_run(child, "FINISHED")
    tr2.close()

    client = MlflowClient(tracking_uri(workspace))
    assert history(client, child, "loss") == [(s, float(s)) for s in range(150)]
    assert history(client, child, "epe") == [(s, s + 0.5) for s in range(150)]
    assert client.get_run(child).info.status == "FINISHED"


def test_close_orphans_only_touches_running_runs(workspace):
    tr = Tracker(workspace)
    done = tr.start_pipeline_run("esnet", "done", {}, {})
    orphan = tr.start_pipeline_run("esnet", "orphan", {}, {})
    tr.end_run(done, "FINISHED")
    tr.close()
    tr = Tracker(workspace)
    assert tr.close_orphans([done, orphan]) == [orphan]
    assert (run_status(tr, done), run_status(tr, orphan)) == ("FINISHED", "KILLED")
    tr.close()


def test_missing_resume_run_starts_a_new_one(workspace):
    warnings: list[str] = []
    tr = Tracker(workspace, warn=warnings.append)
    parent = tr.start_pipeline_run("esnet", "p", {}, {})
    run = tr.start_stage_run(parent, "esnet", "train", {}, {}, resume_run_id="0123456789abcdef0123456789abcdef")
    assert run != "0123456789abcdef0123456789abcdef" and not run.startswith(PLACEHOLDER_PREFIX)
    assert run_status(tr, run) == "RUNNING" and len(warnings) == 1
    tr.close()


def offline_session(ws: Path, uri: str, warnings: list[str], steps=range(200)) -> tuple[str, str]:
    tr = Tracker(ws, uri, warn=warnings.append)
    parent = tr.start_pipeline_run("esnet", "offline-pipe", {"pipeline": "x"}, {"seed": "1"})
    child = tr.start_stage_run(parent, "esnet", "offline-stage", {"stage": "s"}, {"lr": "0.01"})
    for step in steps:
        tr.log_metrics(child, {"loss": float(step)}, step)
        if step % 50 == 49:
            tr.flush()  # several metrics records in the spool
    tr.set_tags(child, {"note": "offline"})
    tr.log_text(child, "k: v\n", "config/resolved.yaml")
    tr.end_run(child, "FINISHED")
    tr.end_run(parent, "FINISHED")
    tr.close()
    return parent, child


def test_offline_is_fast_warns_once_and_spools(tmp_path):
    ws, uri, warnings = tmp_path / "ws", closed_port_uri(), []
    t0 = time.perf_counter()
    parent, child = offline_session(ws, uri, warnings)
    elapsed = time.perf_counter() - t0
    print(f"offline: 200 log calls + 2 runs + tags/text/end in {elapsed:.2f} s")
    assert elapsed < 10
    assert len(warnings) == 1
    spool = ws / "tracking" / "spool"
    assert "unreachable" in warnings[0] and uri in warnings[0] and str(spool) in warnings[0]
    assert "orchestrate sync" in warnings[0]
    assert parent.startswith(PLACEHOLDER_PREFIX) and child.startswith(PLACEHOLDER_PREFIX)
    lines = (spool / "ops.jsonl").read_text().splitlines()
    assert [line.split('"op":"')[1].split('"')[0] for line in lines][:2] == ["create_run", "create_run"]
    assert Tracker(ws, uri, warn=warnings.append).spool.pending() == len(lines)


def test_sync_creates_runs_and_metrics_exactly_once(tmp_path, store):
    ws, warnings = tmp_path / "ws", []
    parent, child = offline_session(ws, closed_port_uri(), warnings)
    workspace_with_store(ws, store)
    uri = tracking_uri(ws)
    tr = Tracker(ws, uri, warn=warnings.append)
    report = tr.sync()
    assert (report.runs_created, report.metrics_sent, report.remaining, report.error) == (2, 200, 0, None)
    assert tr.sync().ops_replayed == 0
    assert tr.sender.online and tr.spool.pending() == 0
    # The placeholder the runner stored still names the run, e.g. as resume_run_id.
    real_child = tr.start_stage_run(parent, "esnet", "offline-stage", {}, {}, resume_run_id=child)
    assert not real_child.startswith(PLACEHOLDER_PREFIX)
    tr.end_run(child, "FINISHED")
    tr.close()
    report = sync_workspace(ws, uri, warn=warnings.append)
    assert report.ops_replayed == 0 and report.runs_created == 0

    client = MlflowClient(uri)
    [p] = runs_named(client, "esnet", "offline-pipe")
    [c] = runs_named(client, "esnet", "offline-stage")
    assert c.info.run_id == real_child
    assert c.data.tags["mlflow.parentRunId"] == p.info.run_id
    assert c.data.tags[LOCAL_ID_TAG] == child and c.data.tags["note"] == "offline"
    assert c.data.params == {"lr": "0.01"} and p.data.params == {"seed": "1"}
    assert (c.info.status, p.info.status) == ("FINISHED", "FINISHED")
    assert history(client, c.info.run_id, "loss") == [(s, float(s)) for s in range(200)]
    text = Path(client.download_artifacts(c.info.run_id, "config/resolved.yaml", str(tmp_path)))
    assert text.read_text() == "k: v\n"
    assert len(warnings) == 1  # only the outage of the offline session


def test_interrupted_replay_resumes_without_duplicates(tmp_path, store, monkeypatch):
    ws, warnings = tmp_path / "ws", []
    offline_session(ws, closed_port_uri(), warnings)
    journal = (ws / "tracking" / "spool" / "ops.jsonl").read_bytes()
    workspace_with_store(ws, store)
    uri = tracking_uri(ws)

    # 1. The target fails after three records: the replay stops there and later continues from its cursor.
    real_apply, calls = operations.apply, []

    def flaky_apply(remote, record, report, *, replay):
        calls.append(record["op"])
        if len(calls) == 4:
            raise ConnectionError("store went away")
        return real_apply(remote, record, report, replay=replay)

    monkeypatch.setattr(operations, "apply", flaky_apply)
    tr = Tracker(ws, uri, warn=warnings.append).open()  # replays on start, and fails part way
    assert not tr.sender.online and tr.spool.pending() > 0
    report = tr.sync()
    assert report.remaining == 0 and report.runs_created == 2 and report.metrics_sent == 200
    tr.close()
    monkeypatch.setattr(operations, "apply", real_apply)

    # 2. A replay killed after MLflow got everything but before its cursor and map were saved: all again.
    spool = ws / "tracking" / "spool"
    (spool / "ops.jsonl").write_bytes(journal)
    (spool / "cursor").unlink()
    (spool / "runs.jsonl").unlink()
    tr = Tracker(ws, uri, warn=warnings.append)
    report = tr.sync()
    assert (report.runs_created, report.runs_reused, report.metrics_sent) == (0, 2, 0)
    assert report.metrics_skipped == 200
    tr.close()

    client = MlflowClient(uri)
    [c] = runs_named(client, "esnet", "offline-stage")
    assert len(runs_named(client, "esnet", "offline-pipe")) == 1
    assert history(client, c.info.run_id, "loss") == [(s, float(s)) for s in range(200)]
    assert c.info.status == "FINISHED"


def test_offline_resume_uses_spooled_steps(tmp_path, store):
    ws, uri, warnings = tmp_path / "ws", closed_port_uri(), []
    tr = Tracker(ws, uri, warn=warnings.append)
    parent = tr.start_pipeline_run("esnet", "p", {}, {})
    child = tr.start_stage_run(parent, "esnet", "s", {}, {})
    for step in range(10):
        tr.log_metrics(child, {"loss": float(step)}, step)
    tr.close()  # killed without ending the run; the stage record holds the placeholder
    tr = Tracker(ws, uri, warn=warnings.append)
    assert tr.start_stage_run(parent, "esnet", "s", {}, {}, resume_run_id=child) == child
    for step in range(5, 15):
        tr.log_metrics(child, {"loss": float(step)}, step)
    tr.end_run(child, "FINISHED")
    tr.close()
    spooled_steps = [
        p[3]
        for line in (ws / "tracking" / "spool" / "ops.jsonl").read_text().splitlines()
        if '"metrics"' in line
        for p in __import__("json").loads(line)["points"]
    ]
    assert spooled_steps == list(range(15))

    workspace_with_store(ws, store)
    tr = Tracker(ws, tracking_uri(ws), warn=warnings.append)
    assert tr.sync().remaining == 0
    real = tr.start_stage_run(parent, "esnet", "s", {}, {}, resume_run_id=child)
    assert not real.startswith(PLACEHOLDER_PREFIX)
    tr.log_metrics(child, {"loss": 3.0}, 3)  # an old step under the placeholder name: dropped
    tr.end_run(real, "FINISHED")
    tr.close()
    client = MlflowClient(tracking_uri(ws))
    assert history(client, real, "loss") == [(s, float(s)) for s in range(15)]
    assert client.get_run(real).data.tags["mlflow.parentRunId"] == tr.remote.resolve(parent)


def test_outage_then_automatic_replay(workspace, monkeypatch):
    warnings: list[str] = []
    down = {"value": False}
    retries = {"failed": 0}
    real_apply = operations.apply

    def apply(remote, record, report, *, replay):
        if down["value"]:
            retries["failed"] += replay
            raise ConnectionError("connection refused")
        return real_apply(remote, record, report, replay=replay)

    monkeypatch.setattr(operations, "apply", apply)
    tr = Tracker(workspace, warn=warnings.append, flush_interval_s=0.1, retry_after_s=0.3)
    parent = tr.start_pipeline_run("esnet", "p", {}, {})
    down["value"] = True
    child = tr.start_stage_run(parent, "esnet", "s", {}, {})
    assert child.startswith(PLACEHOLDER_PREFIX)
    for step in range(30):
        tr.log_metrics(child, {"loss": float(step)}, step)
    deadline = time.monotonic() + 10
    while not retries["failed"] and time.monotonic() < deadline:  # wait for a retry, however slow the machine
        time.sleep(0.05)
    assert retries["failed"], "no replay was attempted during the outage"
    assert len(warnings) == 1 and not tr.sender.online  # the retry failed too: still one warning for this outage
    down["value"] = False
    deadline = time.monotonic() + 10
    while not tr.sender.online and time.monotonic() < deadline:
        time.sleep(0.05)
    assert tr.sender.online and tr.spool.pending() == 0
    assert len(warnings) == 2 and "reconnected" in warnings[1]
    tr.log_metrics(child, {"loss": 30.0}, 30)
    tr.end_run(child, "FINISHED")
    tr.end_run(parent, "FINISHED")
    tr.close()
    client = MlflowClient(tracking_uri(workspace))
    real = tr.remote.resolve(child)
    assert history(client, real, "loss") == [(s, float(s)) for s in range(31)]
    assert client.get_run(real).data.tags["mlflow.parentRunId"] == parent
    assert client.get_run(real).info.status == "FINISHED"


def test_torn_spool_line_costs_only_that_record(tmp_path):
    spool = Spool(tmp_path / "spool")
    spool.append({"op": "tags", "run": "a", "tags": {}})
    with open(spool.ops, "ab") as f:
        f.write(b'{"op":"ta')  # a writer killed mid-line
    spool.append({"op": "tags", "run": "b", "tags": {}})
    records = [r for _, _, r in spool.records(0)]
    assert [r and r["run"] for r in records] == ["a", None, "b"]


CREATE_STORE = """
import sys, time
from pathlib import Path
from orchestrator.tracking import ensure_store
ws, go = Path(sys.argv[1]), Path(sys.argv[2])
print("ready", flush=True)
while not go.exists():
    time.sleep(0.01)
ensure_store(ws)
from mlflow import MlflowClient
from orchestrator.tracking import tracking_uri
client = MlflowClient(tracking_uri(ws))
client.create_run(client.get_experiment_by_name("Default").experiment_id)
"""


def test_concurrent_store_creation(tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    ws, go = tmp_path / "ws", tmp_path / "go"
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", CREATE_STORE, str(ws), str(go)],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(4)
    ]
    try:
        for p in procs:
            assert p.stdout.readline().strip() == "ready"
        go.touch()  # all four open the fresh store at the same moment
        results = [p.communicate(timeout=120) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    for p, (_, err) in zip(procs, results, strict=True):
        assert p.returncode == 0, err[-2000:]
    client = MlflowClient(tracking_uri(ws))
    assert len(client.search_runs(["0"])) == 4


def test_replay_drops_records_that_can_never_succeed(tmp_path, store):
    ws, warnings = tmp_path / "ws", []
    tr = Tracker(ws, closed_port_uri(), warn=warnings.append)
    run = tr.start_pipeline_run("esnet", "p", {}, {"lr": "0.1"})
    log_params(tr, run, {"lr": "0.2"})  # MLflow refuses to change a logged param
    gone = ws / "gone.png"
    gone.write_bytes(b"x")
    tr.log_artifact(run, gone)
    gone.unlink()  # deleted before the replay
    tr.log_metrics(run, {"loss": 1.0}, 0)
    tr.end_run(run, "FINISHED")
    tr.close()
    workspace_with_store(ws, store)
    tr = Tracker(ws, tracking_uri(ws), warn=warnings.append)
    report = tr.sync()
    tr.close()
    assert (report.ops_dropped, report.remaining, report.metrics_sent) == (2, 0, 1)
    assert sum("dropped" in w for w in warnings) == 2
    client = MlflowClient(tracking_uri(ws))
    [r] = runs_named(client, "esnet", "p")
    assert r.data.params == {"lr": "0.1"} and r.info.status == "FINISHED"
