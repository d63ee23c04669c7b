"""A DDP stage across processes placed elsewhere: `orchestrate run --nnodes 2 --rdzv-endpoint` and `orchestrate
join` as two processes on loopback, and `--nproc 2` under Ray (a placement group), train what `--nproc 2` on one
machine trains, bit for bit (the global batch and data order do not depend on where the ranks run); bad
rendezvous options are one line."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from helpers.net import free_port

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
SF_K = ROOT / "pipelines" / "smoke" / "sf_k.yaml"
ONE_THREAD = ["--set", "runtime.threads=1"]
SF = """\
extends: {base}
name: ddp_sf
stages:
  sf: {{kind: train, data: "sf:train", batch_size: 2, crop: [64, 128],
       rounds: [{{weights: [0.6, 0.3, 0.1, 0, 0, 0, 0], iterations: 6}},
                {{weights: [1, 0, 0, 0, 0, 0, 0], iterations: 4}}]}}
"""


def env() -> dict:
    e = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "ORCHESTRATE_"))}
    e.update(PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return e


def command(*args) -> list[str]:
    return [sys.executable, "-m", "orchestrator", *map(str, args)]


def weights(ws: Path) -> dict[str, str]:
    return {
        p.parent.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted((ws / "stages").glob("*/final.pt"))
    }


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("pipeline") / "sf.yaml"
    path.write_text(SF.format(base=ROOT / "pipelines" / "base" / "smoke.yaml"))
    return path


@pytest.fixture(scope="module")
def two_processes(pipeline, tmp_path_factory) -> dict[str, str]:
    """The stage's weights trained by torchrun's two processes on one machine."""
    ws = tmp_path_factory.mktemp("one")
    subprocess.run(command("run", pipeline, *ONE_THREAD, "--nproc", "2", "-w", ws), env=env(), check=True,
                   capture_output=True, timeout=600)  # fmt: skip
    return weights(ws)


def test_two_machines_on_loopback_train_what_one_machine_with_two_processes_trains(tmp_path, pipeline, two_processes):
    ws, endpoint = tmp_path / "two", f"127.0.0.1:{free_port()}"
    rendezvous = ["--nnodes", "2", "--nproc", "1", "--rdzv-endpoint", endpoint, "-w", ws]
    joined = subprocess.Popen(command("join", *rendezvous), env=env(), stdout=subprocess.PIPE, text=True)
    try:
        head = subprocess.run(command("run", pipeline, *ONE_THREAD, *rendezvous), env=env(), capture_output=True,
                              text=True, timeout=600)  # fmt: skip
        assert head.returncode == 0, head.stderr
        out, _ = joined.communicate(timeout=60)
    finally:
        if joined.poll() is None:
            joined.kill()
    assert joined.returncode == 0 and out.count("joining stage") == 1 and "the run has ended" in out, out
    assert weights(ws) == two_processes and len(two_processes) == 1


def test_a_ddp_stage_on_ray_is_the_torchrun_stage(tmp_path, pipeline, two_processes):
    """--nproc 2 under Ray: two rank tasks in a placement group (gloo over loopback) train what torchrun's two
    processes train, bit for bit."""
    pytest.importorskip("ray", reason="Ray is an optional extra (make setup installs it)")
    ws = tmp_path / "ray"
    subprocess.run(command("run", pipeline, *ONE_THREAD, "--nproc", "2", "--executor", "ray", "-w", ws), env=env(),
                   check=True, capture_output=True, timeout=600)  # fmt: skip
    assert weights(ws) == two_processes
    assert {json.loads(p.read_text())["rank"] for p in ws.glob("stages/*/worker-*.json")} == {0, 1}


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["run", SF_K, "--nnodes", "2"], "error: --nnodes 2 needs --rdzv-endpoint HOST:PORT (got None)"),
        (["run", SF_K, "--nnodes", "2", "--rdzv-endpoint", "127.0.0.1:1", "--executor", "ray"],
         "error: --nnodes is for the local executor: under Ray, --nproc ranks are placed across nodes"),
        (["join", "--rdzv-endpoint", "127.0.0.1:1"],
         "error: orchestrate join takes part in a run across machines: give --nnodes (2 or more)"),
    ],
)  # fmt: skip
def test_bad_rendezvous_options_are_one_line_and_exit_2(tmp_path, args, message):
    done = subprocess.run(command(*args, "-w", tmp_path / "ws"), env=env(), capture_output=True, text=True)
    assert (done.returncode, done.stderr.strip()) == (2, message)
    assert not (tmp_path / "ws").exists()
