"""A DDP stage across machines with the local executor: `orchestrate run --nnodes 2 --rdzv-endpoint` and
`orchestrate join` as two processes on loopback train what `--nproc 2` on one machine trains, bit for bit (the
global batch and data order do not depend on how the ranks are spread); bad rendezvous options are one line."""

from __future__ import annotations

import hashlib
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
SF_K = ROOT / "pipelines" / "smoke" / "sf_k.yaml"
ONE_THREAD = ["--set", "runtime.threads=1"]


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


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_machines_on_loopback_train_what_one_machine_with_two_processes_trains(tmp_path):
    one = tmp_path / "one"
    subprocess.run(command("run", SF_K, *ONE_THREAD, "--nproc", "2", "-w", one), env=env(), check=True,
                   capture_output=True, timeout=600)  # fmt: skip
    ws, endpoint = tmp_path / "two", f"127.0.0.1:{free_port()}"
    rendezvous = ["--nnodes", "2", "--nproc", "1", "--rdzv-endpoint", endpoint, "-w", ws]
    joined = subprocess.Popen(command("join", *rendezvous), env=env(), stdout=subprocess.PIPE, text=True)
    try:
        head = subprocess.run(command("run", SF_K, *ONE_THREAD, *rendezvous), env=env(), capture_output=True,
                              text=True, timeout=600)  # fmt: skip
        assert head.returncode == 0, head.stderr
        out, _ = joined.communicate(timeout=60)
    finally:
        if joined.poll() is None:
            joined.kill()
    assert joined.returncode == 0 and out.count("joining stage") == 2 and "the run has ended" in out, out
    assert weights(ws) == weights(one) and len(weights(one)) == 2  # sf and k, the two training stages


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
