"""Reliability of `orchestrate run` on the smoke pipeline under faults (docs/reliability.md): SIGKILL at named
points (stages.faults) and at random moments, SIGTERM, damaged checkpoints and records, a full disk, a dead
tracking server, and concurrent runs. Each ends with weights bitwise equal to an uninterrupted run, and MLflow
holding exactly the runs and metric points of an uninterrupted run."""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from stages.checkpoint import decode

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
SF_K = ROOT / "pipelines" / "smoke" / "sf_k.yaml"
SF_DS_K = ROOT / "pipelines" / "smoke" / "sf_ds_k.yaml"
KILLED = -signal.SIGKILL


def env(**extra) -> dict:
    e = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "ORCHESTRATE_"))}
    # One thread: a 2-core machine shared with other jobs is several times slower with torch's default threads,
    # and every run of a comparison must use the same count for bitwise equal weights.
    e.update(PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    e.update(extra)
    return e


class Run:
    """`orchestrate ARGS` in a background process; its stdout and stderr in files next to `log`."""

    def __init__(self, log: Path) -> None:
        self.out, self.err = log.with_suffix(".out"), log.with_suffix(".err")

    def wait_for(self, pattern: str, timeout: float = 120) -> None:
        deadline = time.monotonic() + timeout
        while not (self.out.exists() and re.search(pattern, self.stdout)):
            assert self.poll() is None, f"ended ({self.poll()}) before {pattern!r}:\n{self.text}"
            assert time.monotonic() < deadline, f"no {pattern!r} in time:\n{self.text}"
            time.sleep(0.02)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    @property
    def stdout(self) -> str:
        return self.out.read_text()

    @property
    def stderr(self) -> str:
        return self.err.read_text()

    @property
    def text(self) -> str:
        return f"--- stdout\n{self.stdout}--- stderr\n{self.stderr}"


class Subprocess(Run):
    """A fresh interpreter, as a user starts it."""

    def __init__(self, log: Path, *args, **extra_env) -> None:
        super().__init__(log)
        cmd = [sys.executable, "-m", "orchestrator.cli", *map(str, args)]
        with open(self.out, "w") as out, open(self.err, "w") as err:
            self.proc = subprocess.Popen(cmd, env=env(**extra_env), stdout=out, stderr=err)
        self.pid = self.proc.pid

    def poll(self) -> int | None:
        return self.proc.poll()

    def wait(self, timeout: float = 300) -> int:
        return self.proc.wait(timeout=timeout)

    def send_signal(self, sig: int) -> None:
        self.proc.send_signal(sig)


class Zygote:
    """tests/helpers/zygote.py: forks `orchestrate` processes from one interpreter that imported everything."""

    def __init__(self) -> None:
        self.proc = subprocess.Popen([sys.executable, str(ROOT / "tests" / "helpers" / "zygote.py")], env=env(),
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)  # fmt: skip
        assert self.proc.stdout.readline().strip() == "ready"

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


class Forked(Run):
    def __init__(self, zygote: Zygote, log: Path, *args, **extra_env) -> None:
        super().__init__(log)
        self.log = str(log)
        for suffix in (".pid", ".rc"):
            Path(self.log + suffix).unlink(missing_ok=True)
        request = {"args": [str(a) for a in args], "env": env(**extra_env), "cwd": os.getcwd(), "log": self.log}
        zygote.proc.stdin.write(json.dumps(request) + "\n")
        zygote.proc.stdin.flush()
        pid_file = Path(self.log + ".pid")
        while not pid_file.exists():
            assert zygote.proc.poll() is None, "the fork server died"
            time.sleep(0.005)
        self.pid = int(pid_file.read_text())

    def poll(self) -> int | None:
        rc = Path(self.log + ".rc")
        return int(rc.read_text()) if rc.exists() else None

    def wait(self, timeout: float = 300) -> int:
        deadline = time.monotonic() + timeout
        while (rc := self.poll()) is None:
            if time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(self.log, timeout)
            time.sleep(0.01)
        return rc

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)


@pytest.fixture(scope="module")
def zygote():
    z = Zygote()
    yield z
    z.close()


@pytest.fixture
def cli(zygote):
    """cli(log, *args, **env) starts `orchestrate ARGS` (forked); cli.run(log, *args, expect=0, **env) waits."""

    def start(log: Path, *args, **extra_env) -> Forked:
        return Forked(zygote, log, *args, **extra_env)

    def run(log: Path, *args, expect: int = 0, **extra_env) -> Forked:
        r = start(log, *args, **extra_env)
        rc = r.wait()
        assert rc == expect, f"exit {rc}, expected {expect}:\n{r.text}"
        return r

    start.run = run
    return start


def record(ws: Path, pipeline: str = "smoke_sf_k") -> dict:
    return json.loads((ws / "pipelines" / pipeline / "seed-0.json").read_text())


def final_weights(ws: Path, stage: str, pipeline: str = "smoke_sf_k") -> dict:
    key = record(ws, pipeline)["keys"][stage]
    return torch.load(ws / "stages" / key / "final.pt", weights_only=True)["state_dict"]


def assert_same_weights(ws: Path, ref: Path, stages=("sf", "k")) -> None:
    for stage in stages:
        a, b = final_weights(ref, stage), final_weights(ws, stage)
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), f"{stage} weights differ"


def client(ws_or_uri):
    from mlflow import MlflowClient

    uri = ws_or_uri if isinstance(ws_or_uri, str) else f"sqlite:///{ws_or_uri / 'mlflow.db'}"
    return MlflowClient(tracking_uri=uri)


def all_runs(c, experiment: str = "smoke"):
    exp = c.get_experiment_by_name(experiment)
    return c.search_runs([exp.experiment_id], max_results=1000) if exp else []


def histories(c, run) -> dict[str, list[tuple[int, float]]]:
    """Every metric of a run as [(step, value)] in logging order; timings (it_per_s, val/seconds) are left out."""
    out = {}
    for key in run.data.metrics:
        points = [(m.step, m.value) for m in c.get_metric_history(run.info.run_id, key)]
        steps = [s for s, _ in points]
        assert len(steps) == len(set(steps)), f"{run.data.tags.get('stage')}: {key} has duplicated steps {steps}"
        if not key.endswith(("it_per_s", "seconds")):
            out[key] = sorted(points)
    return out


def mlflow_view(ws_or_uri, pipeline: str = "smoke_sf_k") -> dict:
    """The pipeline's one parent run and its children: {stage: metric histories}, checked clean on the way."""
    c = client(ws_or_uri)
    runs = all_runs(c)
    running = [r.data.tags.get("stage", "parent") for r in runs if r.info.status == "RUNNING"]
    assert not running, f"runs left RUNNING: {running}"
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags and r.data.tags["pipeline"] == pipeline]
    assert len(parents) == 1, f"{len(parents)} parent runs for {pipeline}"
    parent = parents[0]
    assert parent.info.status == "FINISHED"
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert all(r.info.status == "FINISHED" for r in children)
    view = {r.data.tags["stage"]: histories(c, r) for r in children}
    assert sorted(r.data.tags["stage"] for r in children) == sorted(view), "more than one run for a stage"
    view["parent"] = sorted(histories(c, parent))  # compute times differ from run to run: only the keys
    return view


def fresh_workspace(path: Path, template: Path) -> Path:
    """A workspace holding a migrated, empty MLflow store (migrating one takes ~5 s) and the smoke worlds."""
    path.mkdir(parents=True)
    shutil.copy(template / "mlflow.db", path / "mlflow.db")
    shutil.copytree(template / "data", path / "data")
    return path


@pytest.fixture(scope="module")
def reference(tmp_path_factory, zygote):
    """An uninterrupted run of the smoke SF+K pipeline (workspace, wall time, MLflow view), and the template of a
    fresh workspace: an empty migrated MLflow store and the smoke worlds."""
    from orchestrator.data import Datasets
    from orchestrator.spec import load_pipeline
    from orchestrator.store import Workspace
    from orchestrator.tracking import ensure_store

    tmp = tmp_path_factory.mktemp("reference")
    template = tmp / "template"
    datasets = Datasets(Workspace(template).create())
    for path in (SF_K, SF_DS_K):
        for ds in load_pipeline(path).datasets.values():
            datasets.root(ds)
    ensure_store(template, "sqlite:///" + str(template / "mlflow.db"))
    ws = fresh_workspace(tmp / "ws", template)
    started = time.perf_counter()
    run = Forked(zygote, tmp / "run", "run", SF_K, "--workspace", ws)
    assert run.wait() == 0, run.text
    elapsed = time.perf_counter() - started
    return {"ws": ws, "seconds": elapsed, "mlflow": mlflow_view(ws), "template": template}


def assert_like_reference(ws_or_uri, reference, ws: Path) -> None:
    assert_same_weights(ws, reference["ws"])
    assert mlflow_view(ws_or_uri) == reference["mlflow"]


def stage_dir(ws: Path, stage: str) -> Path:
    return ws / "stages" / record(ws)["keys"][stage]


def error_lines(run: Run) -> list[str]:
    assert "Traceback" not in run.stderr, run.text
    return [line for line in run.stderr.splitlines() if line.startswith("error:")]


# ------------------------------------------------------------------------------------------------ kill anywhere

# Each item is one `orchestrate run` that dies: at a named fault point (stages.faults: killed the n-th time the
# process reaches it) or by a SIGKILL at a random moment (after launch, or after a line appears). The counts come
# from a trace of the pipeline so that each process dies at the moment in the comment; whatever a random kill hit,
# every later point is still reached (each process asserts it died).
KILLS = [
    ((None, 0.6), "at a random moment of the start (store, parent run, data, sf's set-up or first iterations)"),
    ("record-write:1", "the parent run is created, the pipeline record not yet written"),
    ("record-write:2", "sf's MLflow run is created, its run.json not yet written"),
    ("checkpoint-write:1", "during sf's first checkpoint write (temp file complete, not renamed)"),
    ("checkpoint-write:3", "sf has checkpoints 4 and 6; during the write of 8"),
    ("tracking-send:3", "sf resumed at 6; sending the metrics flushed before checkpoint 8"),
    ("handover:1", "sf's done record written; its run not ended; k not started"),
    ("checkpoint-write:2", "during k's second checkpoint write"),
    ((r"\[2/3\] k: resuming", 0.25), "at a random moment of the rest of k"),
    ("handover:1", "k's done record written"),
    ("record-write:5", "k_val evaluated, its done record not yet written"),
    ("handover:1", "k_val's done record written"),
    ("record-write:5", "the parent run ended FINISHED, the pipeline record not yet updated"),
]


def test_sigkill_anywhere_then_rerun_gives_the_uninterrupted_result(tmp_path, reference, cli):
    ws = fresh_workspace(tmp_path / "ws", reference["template"])
    rng = random.Random(6)
    stale_lock_warnings = 0
    for i, (fault, moment) in enumerate(KILLS):
        log = tmp_path / f"kill{i}"
        if isinstance(fault, str):
            run = cli(log, "run", SF_K, "--workspace", ws, ORCHESTRATE_FAULT=fault)
        else:
            run = cli(log, "run", SF_K, "--workspace", ws)
            if fault[0]:
                run.wait_for(fault[0])
            time.sleep(rng.uniform(0, fault[1]))
            run.kill()
        rc = run.wait()
        if rc == 0 and i >= 10 and "done; compare with" in run.stdout:
            break  # a random kill came later than usual on a fast machine: nothing is left to kill
        assert rc == KILLED, f"kill {i} ({fault}: {moment}) did not happen, exit {rc}:\n{run.text}"
        assert "Traceback" not in run.stderr, run.text
        stale_lock_warnings += "taking over the lock left by dead process" in run.stderr
    assert i >= 10, "fewer than 10 kills"
    last = cli.run(tmp_path / "last", "run", SF_K, "--workspace", ws)
    assert "done; compare with" in last.stdout
    assert stale_lock_warnings >= i - 1  # the restarts said they took a dead process's lock (R0 may have held none)
    assert_like_reference(ws, reference, ws)
    assert not list(ws.glob("stages/*/checkpoints/*")), "training states or temp files left after the stages finished"
    again = cli.run(tmp_path / "again", "run", SF_K, "--workspace", ws)
    assert "up to date" in again.stdout


# ------------------------------------------------------------------------------------------------ SIGTERM


def test_sigterm_checkpoints_exits_130_marks_killed_and_the_next_run_continues(tmp_path, reference, cli):
    ws = fresh_workspace(tmp_path / "ws", reference["template"])
    # At a hand-over (between two stages): the next stage does not start.
    first = cli.run(tmp_path / "handover", "run", SF_K, "--workspace", ws, expect=130,
                    ORCHESTRATE_FAULT="handover:1:term")  # fmt: skip
    assert "[2/3]" not in first.stdout
    assert error_lines(first) == [f"error: smoke_sf_k (seed 0, SF+K): stopped; continue with: orchestrate run {SF_K} "
                                  f"--workspace {ws}"]  # fmt: skip
    # In the middle of a training stage, from outside, to a fresh interpreter (its exit is timed).
    run = Subprocess(tmp_path / "term", "run", SF_K, "--workspace", ws)
    run.wait_for(r"\[2/3\] k: running")
    k_checkpoints = stage_dir(ws, "k") / "checkpoints"
    deadline = time.monotonic() + 60
    while not list(k_checkpoints.glob("state-*.ckpt")):
        assert run.poll() is None and time.monotonic() < deadline, run.text
        time.sleep(0.01)
    sent = time.perf_counter()
    run.send_signal(signal.SIGTERM)
    while "error:" not in run.stderr:
        assert run.poll() is None or "error:" in run.stderr, run.text
        time.sleep(0.005)
    stopped_s = time.perf_counter() - sent  # checkpoint written, runs ended, the message printed
    rc = run.wait(timeout=60)
    exit_s = time.perf_counter() - sent  # and the interpreter gone
    print(f"SIGTERM: stopped in {stopped_s:.2f} s, process exited after {exit_s:.2f} s")
    assert rc == 130, run.text
    # Generous bounds (a loaded machine is slow); that the stage stopped early, not at its end, is the step check below.
    assert stopped_s < 30 and exit_s < 60, (stopped_s, exit_s)
    assert "SIGTERM: checkpointing and stopping" in run.stderr and len(error_lines(run)) == 1
    steps = [int(p.name[6:16]) for p in k_checkpoints.glob("state-*.ckpt")]
    assert steps and max(steps) < 9, "k had finished: the signal came too late to test anything"
    status = {r.data.tags.get("stage", "parent"): r.info.status for r in all_runs(client(ws))}
    assert status == {"parent": "KILLED", "sf": "FINISHED", "k": "KILLED"}, status
    last = cli.run(tmp_path / "last", "run", SF_K, "--workspace", ws)
    assert "k: resuming" in last.stdout
    assert_like_reference(ws, reference, ws)


# ------------------------------------------------------------------------------------------- disk full, damaged


def test_disk_full_then_a_damaged_newest_checkpoint_then_a_stale_lock(tmp_path, reference, cli):
    ws = fresh_workspace(tmp_path / "ws", reference["template"])
    # No space left while writing sf's second checkpoint (step 6): the stage fails in one line, step 4 is intact.
    full = cli.run(tmp_path / "full", "run", SF_K, "--workspace", ws, expect=1,
                   ORCHESTRATE_FAULT="checkpoint-write:2:enospc")  # fmt: skip
    [error] = error_lines(full)
    assert "no space left on device" in error and "state-0000000006.ckpt" in error, error
    assert "earlier files are intact" in error and "rerun once space is free" in error
    ckpts = stage_dir(ws, "sf") / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == ["state-0000000004.ckpt"]  # and no temp file
    assert decode((ckpts / "state-0000000004.ckpt").read_bytes(), ckpts)["position"]["step"] == 4
    status = {r.data.tags.get("stage", "parent"): r.info.status for r in all_runs(client(ws))}
    assert status == {"parent": "FAILED", "sf": "FAILED"}
    # Space is back: the stage resumes from step 4; it is killed while writing step 8 (so 4 and 6 exist).
    cli.run(tmp_path / "kill", "run", SF_K, "--workspace", ws, expect=KILLED, ORCHESTRATE_FAULT="checkpoint-write:2")
    assert sorted(p.name for p in ckpts.glob("state-*")) == ["state-0000000004.ckpt", "state-0000000006.ckpt"]
    newest = ckpts / "state-0000000006.ckpt"
    newest.write_bytes(newest.read_bytes()[: newest.stat().st_size // 2])  # truncated
    run = cli.run(tmp_path / "rerun", "run", SF_K, "--workspace", ws)
    assert "sf: resuming" in run.stdout
    assert "taking over the lock left by dead process" in run.stderr
    assert "state-0000000006.ckpt is damaged" in run.stderr and "falling back to step 4" in run.stderr
    assert_like_reference(ws, reference, ws)


def _mount_tmpfs(path: Path, size: str, remount: bool = False) -> bool:
    options = f"remount,size={size}" if remount else f"size={size}"
    cmd = ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)]
    return subprocess.run(cmd, capture_output=True).returncode == 0


def test_real_disk_full_on_a_tiny_tmpfs(tmp_path, reference, cli):
    """The same as the fault hook's ENOSPC, from the kernel: sf's checkpoint folder on a 7 MiB tmpfs holds one
    ~5 MB training state, not two (only where this process may mount file systems, e.g. as root)."""
    ws = fresh_workspace(tmp_path / "ws", reference["template"])
    ckpts = ws / "stages" / record(reference["ws"])["keys"]["sf"] / "checkpoints"
    ckpts.mkdir(parents=True)
    if os.geteuid() != 0 or not _mount_tmpfs(ckpts, "7m"):
        pytest.skip("cannot mount a tmpfs here")
    try:
        full = cli.run(tmp_path / "full", "run", SF_K, "--workspace", ws, expect=1)
        [error] = error_lines(full)
        assert "no space left on device" in error and "state-0000000006.ckpt" in error, error
        assert sorted(p.name for p in ckpts.iterdir()) == ["state-0000000004.ckpt"]
        assert decode((ckpts / "state-0000000004.ckpt").read_bytes(), ckpts)["position"]["step"] == 4
        assert _mount_tmpfs(ckpts, "64m", remount=True)  # space is back; the checkpoint stays
        again = cli.run(tmp_path / "again", "run", SF_K, "--workspace", ws)
        assert "sf: resuming" in again.stdout
        assert_like_reference(ws, reference, ws)
    finally:
        subprocess.run(["umount", str(ckpts)], capture_output=True)


def test_damaged_records_are_detected_and_redone_with_warnings(tmp_path, reference, cli):
    ws = tmp_path / "ws"
    shutil.copytree(reference["ws"], ws)
    pipeline_record = ws / "pipelines" / "smoke_sf_k" / "seed-0.json"
    pipeline_record.write_text(pipeline_record.read_text()[:100])
    run = cli.run(tmp_path / "pipeline", "run", SF_K, "--workspace", ws)
    assert "seed-0.json is damaged" in run.stderr and "starting a new pipeline run" in run.stderr
    assert run.stdout.count(": reused") == 3  # nothing trained again: every stage's own record is intact
    assert_same_weights(ws, reference["ws"])

    sf_record = stage_dir(ws, "sf") / "record.json"
    sf_record.write_bytes(b'{"key": "')
    run = cli.run(tmp_path / "stage", "run", SF_K, "--workspace", ws)
    assert "record.json is damaged" in run.stderr
    assert "redoing the stage from the start (no checkpoint is left)" in run.stderr  # said, not silent
    assert "sf: running train" in run.stdout and "k: done" in run.stdout
    assert json.loads(sf_record.read_text())["sha256"]
    assert_same_weights(ws, reference["ws"])
    c = client(ws)
    trained_sf = [r for r in all_runs(c) if r.data.tags.get("stage") == "sf" and "reused_from" not in r.data.tags]
    assert len(trained_sf) == 2 and all(r.info.status == "FINISHED" for r in trained_sf)  # the redo has its own
    assert histories(c, trained_sf[0]) == histories(c, trained_sf[1]) == reference["mlflow"]["sf"]


# ------------------------------------------------------------------------------------------------ tracking outage


def test_dead_tracking_server_costs_little_and_sync_completes_the_runs(tmp_path, reference, cli):
    ws = fresh_workspace(tmp_path / "ws", reference["template"])
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        dead = f"http://127.0.0.1:{s.getsockname()[1]}"
    started = time.perf_counter()
    run = cli(tmp_path / "offline", "run", SF_K, "--workspace", ws, MLFLOW_TRACKING_URI=dead)
    assert run.wait() == 0, run.text
    elapsed = time.perf_counter() - started
    print(f"smoke run with tracking down: {elapsed:.1f} s; with tracking: {reference['seconds']:.1f} s")
    assert elapsed < 2 * reference["seconds"] + 30  # an outage costs seconds (timeouts), never a blocked stage
    assert run.stderr.count("tracking server unreachable") == 1
    assert_same_weights(ws, reference["ws"])
    assert not all_runs(client(ws))  # nothing reached any store: it is all in the spool
    # Replay into a live store: here the workspace's own SQLite one (no URI); the replay to a restarted MLflow
    # server is test_tracking_server.py::test_server_killed_mid_run_then_sync.
    sync = cli.run(tmp_path / "sync", "sync", "--workspace", ws)
    assert "0 dropped; 0 still spooled" in sync.stdout, sync.text
    assert mlflow_view(ws) == reference["mlflow"]
    again = cli.run(tmp_path / "again", "sync", "--workspace", ws)
    assert "replayed 0 operations" in again.stdout and mlflow_view(ws) == reference["mlflow"]  # idempotent


# ------------------------------------------------------------------------------------------------ concurrency


def test_concurrent_runs_are_refused_or_wait_and_never_train_a_stage_twice(tmp_path, reference, cli):
    ws = tmp_path / "ws"  # fresh: the racing processes create the SQLite store and the worlds
    a = cli(tmp_path / "a", "run", SF_K, "--workspace", ws, "--wait")
    b = cli(tmp_path / "b", "run", SF_DS_K, "--workspace", ws, "--wait")  # shares stage sf with a
    a.wait_for(r"smoke_sf_k \(seed 0")  # a holds its pipeline's lock
    busy = cli.run(tmp_path / "c", "run", SF_K, "--workspace", ws, expect=3)
    [error] = error_lines(busy)
    assert f"pid {a.pid}" in error and "--wait" in error, error
    d = cli(tmp_path / "d", "run", SF_K, "--workspace", ws, "--wait")
    for r in (a, b, d):
        assert r.wait() == 0, r.text
    assert "up to date" in d.stdout
    assert ("sf: reused" in a.stdout) != ("sf: reused" in b.stdout), a.text + b.text
    c = client(ws)
    runs = all_runs(c)
    assert not [r for r in runs if r.info.status != "FINISHED"]
    trained = [r for r in runs if r.data.tags.get("stage") == "sf" and "reused_from" not in r.data.tags]
    assert len(trained) == 1  # sf was trained once, by one of the two
    assert histories(c, trained[0]) == reference["mlflow"]["sf"]
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    assert sorted(r.data.tags["pipeline"] for r in parents) == ["smoke_sf_ds_k", "smoke_sf_k"]
    for p in parents:
        stages = [r.data.tags["stage"] for r in runs if r.data.tags.get("mlflow.parentRunId") == p.info.run_id]
        assert sorted(stages) == sorted(record(ws, p.data.tags["pipeline"])["keys"])  # one run per stage
    assert_same_weights(ws, reference["ws"])
