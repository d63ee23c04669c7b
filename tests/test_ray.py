"""`orchestrate run --executor ray --address ADDR` on a Ray cluster of this machine (`ray start --head`, shared by
the module's runs as a team shares one): the smoke schedules give the local executor's keys and weights bit for
bit, independent stages overlap, a killed Ray worker is replaced and its stage resumes to the uninterrupted weights,
and what Ray cannot do is refused with one line. (A run that starts its own cluster is tests/test_search.py's and
tests/test_multinode.py's Ray test.)"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from helpers.net import free_port, wait_listening

pytest.importorskip("ray", reason="Ray is an optional extra (make setup installs it)")

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
SMOKE = [ROOT / "pipelines" / "smoke" / "sf_k.yaml", ROOT / "pipelines" / "smoke" / "sf_ds_k.yaml"]
ONE_THREAD = ["--set", "runtime.threads=1"]  # the same threads under both executors: bitwise equal weights


def env() -> dict:
    e = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "ORCHESTRATE_", "RAY_"))}
    # Ray >= 2.59 gives `ray start` clusters token authentication; a driver that does not say so is refused.
    e.update(PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1", RAY_AUTH_MODE="token")
    return e


def orchestrate(*args, ws: Path, expect: int = 0, environ: dict | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "orchestrator", *map(str, args), "--workspace", str(ws)]
    done = subprocess.run(cmd, capture_output=True, text=True, env=environ or env(), timeout=600)
    assert done.returncode == expect, f"exit {done.returncode}:\n{done.stdout}\n{done.stderr}"
    return done


def weights(ws: Path) -> dict[str, str]:
    """Stage key -> sha256 of its final.pt (None for a stage without weights)."""
    out = {}
    for record in sorted((ws / "stages").glob("*/record.json")):
        final = record.parent / "final.pt"
        out[record.parent.name] = hashlib.sha256(final.read_bytes()).hexdigest() if final.exists() else None
    return out


def pipeline_records(ws: Path) -> dict[str, dict]:
    return {p.parent.name: json.loads(p.read_text()) for p in (ws / "pipelines").glob("*/seed-0.json")}


def stage_runs(ws: Path) -> dict[tuple[str, str], tuple[int, int]]:
    """(pipeline, stage) -> (start, end) ms of its MLflow run, for the stages each pipeline ran itself."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{ws / 'mlflow.db'}")
    exp = client.get_experiment_by_name("smoke")
    runs = client.search_runs([exp.experiment_id], "tags.stage != ''")
    return {
        (r.data.tags["pipeline"], r.data.tags["stage"]): (r.info.start_time, r.info.end_time)
        for r in runs
        if "reused_from" not in r.data.tags
    }


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """`ray start --head --block` for the module, torn down by SIGTERM (its reaper takes the raylet and workers
    along); each run that joins it saves starting and stopping a cluster of its own, about 10 s here. Its own
    temp dir: `ray start` records its address there for later address-less `ray.init()` calls, and that record
    outlives a SIGTERM, so in /tmp/ray it would send the later tests' local clusters to this dead one."""
    port, logs = free_port(), tmp_path_factory.mktemp("ray-head")
    temp = tempfile.mkdtemp(prefix="ray-", dir="/tmp")  # short: Ray's socket paths must fit 107 bytes
    cmd = [str(Path(sys.executable).with_name("ray")), "start", "--head", "--block", f"--port={port}",
           "--num-cpus=2", "--include-dashboard=false", f"--temp-dir={temp}",
           "--disable-usage-stats"]  # fmt: skip
    head = subprocess.Popen(cmd, stdout=open(logs / "out", "w"), stderr=subprocess.STDOUT, env=env())
    try:
        wait_listening(port, 120, alive=lambda: head.poll() is None)
        yield ["--executor", "ray", "--address", f"127.0.0.1:{port}"]
    finally:
        head.send_signal(signal.SIGTERM)
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            head.kill()
        shutil.rmtree(temp, ignore_errors=True)


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    ws = tmp_path_factory.mktemp("local")
    orchestrate("run", *SMOKE, *ONE_THREAD, ws=ws)
    return ws


def test_smoke_schedules_on_ray_equal_the_local_executor_and_overlap(tmp_path, local_run, cluster):
    ws = tmp_path / "ray"
    done = orchestrate("run", *SMOKE, *ONE_THREAD, *cluster, ws=ws)
    assert weights(ws) == weights(local_run)  # the same keys, the same weights bit for bit
    ray_records, local_records = pipeline_records(ws), pipeline_records(local_run)
    assert {p: r["keys"] for p, r in ray_records.items()} == {p: r["keys"] for p, r in local_records.items()}
    # every stage done once: the shared `sf` ran in one pipeline and was reused by the other
    ran = [line for line in done.stdout.splitlines() if ": running " in line]
    assert len(ran) == len(weights(ws)) == 6, done.stdout
    states = sorted(s["state"] for r in ray_records.values() for s in r["stages"].values())
    assert states.count("reuse") == 1 and all(r["status"] == "FINISHED" for r in ray_records.values())
    # two independent stages (both start from sf's weights) ran at the same time on the 2-CPU cluster
    runs = stage_runs(ws)
    (a0, a1), (b0, b1) = runs[("smoke_sf_k", "k")], runs[("smoke_sf_ds_k", "ds")]
    assert a0 < b1 and b0 < a1, runs
    # compute is the task's own time, not the runner's wait for a worker: at most the span from the task's first
    # file (worker-0.json, written as it starts) to the stage record written after its result came back
    for record in ray_records.values():
        for entry in (s for s in record["stages"].values() if s["state"] == "run"):
            sd = ws / "stages" / entry["key"]
            span = (sd / "record.json").stat().st_mtime - (sd / "worker-0.json").stat().st_mtime
            assert 0 < entry["spent_s"] <= span + 0.05, (entry, span)
    # a second run has nothing to do
    again = orchestrate("run", *SMOKE, *ONE_THREAD, *cluster, ws=ws)
    assert again.stdout.count("up to date, nothing to run") == 2, again.stdout


LONG = """\
extends: {base}
name: ray_long
runtime: {{checkpoint_every: 10, threads: 1}}
stages:
  sf: {{kind: train, data: "sf:train", batch_size: 2, crop: [64, 128],
       rounds: [{{weights: [1, 0, 0, 0, 0, 0, 0], iterations: 150}}]}}
"""


@pytest.fixture(scope="module")
def long_stage(tmp_path_factory) -> tuple[Path, dict[str, str]]:
    """A one-stage pipeline long enough to interrupt, and its weights run uninterrupted by the local executor."""
    tmp = tmp_path_factory.mktemp("long")
    pipeline = tmp / "long.yaml"
    pipeline.write_text(LONG.format(base=ROOT / "pipelines" / "base" / "smoke.yaml"))
    orchestrate("run", pipeline, ws=tmp / "reference")
    return pipeline, weights(tmp / "reference")


def start_on_ray(pipeline: Path, ws: Path, logs: Path, cluster: list[str]) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "orchestrator", "run", str(pipeline), *cluster, "--workspace", str(ws)]
    return subprocess.Popen(cmd, stdout=open(logs / "out", "w"), stderr=open(logs / "err", "w"), env=env())


def first_checkpoint(proc: subprocess.Popen, ws: Path, logs: Path) -> Path:
    """The stage folder, once its Ray worker has written a checkpoint: the moment to interrupt it."""
    deadline = time.monotonic() + 300
    while True:
        assert proc.poll() is None, (logs / "err").read_text()
        assert time.monotonic() < deadline, "no checkpoint in time"
        workers = list((ws / "stages").glob("*/worker-0.json")) if (ws / "stages").is_dir() else []
        if workers and list(workers[0].parent.glob("checkpoints/state-*.ckpt")):
            return workers[0].parent
        time.sleep(0.05)


def test_a_killed_ray_worker_is_replaced_and_its_stage_resumes_to_the_same_weights(tmp_path, long_stage, cluster):
    pipeline, reference = long_stage
    ws = tmp_path / "ray"
    proc = start_on_ray(pipeline, ws, tmp_path, cluster)
    try:
        stage = first_checkpoint(proc, ws, tmp_path)
        killed = json.loads((stage / "worker-0.json").read_text())
        os.kill(killed["pid"], signal.SIGKILL)
        assert proc.wait(timeout=600) == 0, (tmp_path / "err").read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
    err = (tmp_path / "err").read_text()
    assert "Ray worker lost" in err and "attempt 2 of 3" in err, err
    replaced = json.loads((stage / "worker-0.json").read_text())
    assert replaced["attempt"] == 2 and replaced["pid"] != killed["pid"]
    assert weights(ws) == reference


def test_sigterm_to_the_runner_checkpoints_the_ray_stage_and_the_same_command_continues(tmp_path, long_stage, cluster):
    pipeline, reference = long_stage
    ws = tmp_path / "ray"
    proc = start_on_ray(pipeline, ws, tmp_path, cluster)
    try:
        stage = first_checkpoint(proc, ws, tmp_path)
        proc.send_signal(signal.SIGTERM)  # Ray's own SIGTERM handler must not take the runner's place
        assert proc.wait(timeout=300) == 130, (tmp_path / "err").read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "error: stopped; continue with: orchestrate run" in (tmp_path / "err").read_text()
    assert not (stage / "record.json").exists() and not (stage / "stop").exists()
    assert list(stage.glob("checkpoints/state-*.ckpt"))
    again = orchestrate("run", pipeline, *cluster, ws=ws)
    assert "resuming train" in again.stdout
    assert weights(ws) == reference


def test_what_ray_cannot_do_is_one_line_and_exit_2(tmp_path, cluster):
    ws = tmp_path / "ws"
    done = orchestrate("run", SMOKE[0], "--address", "127.0.0.1:1", ws=ws, expect=2)
    assert done.stderr.strip() == "error: --address names a Ray cluster: use it with --executor ray"
    done = orchestrate("run", SMOKE[0], *cluster, "--set", "runtime.threads=64", ws=ws, expect=2)
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith("error: stage sf of smoke_sf_k asks for 64 CPU(s)") and "runtime.threads" in last, last
    assert not list((ws / "stages").glob("*/record.json")) and not list((ws / "pipelines").glob("*/*.json"))
    without_token = {k: v for k, v in env().items() if k != "RAY_AUTH_MODE"}
    done = orchestrate("run", SMOKE[0], *cluster, ws=ws, expect=2, environ=without_token)
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith("error: cannot start Ray at 127.0.0.1:") and "export RAY_AUTH_MODE=token" in last, last
