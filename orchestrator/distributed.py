"""Training stages under torchrun (the local executor's `--nproc N`), on this machine or across machines.

One machine: `torchrun --standalone`. Several (`orchestrate run --nnodes M --rdzv-endpoint HOST:PORT` on the
machine that runs the pipeline, `orchestrate join --nnodes M --rdzv-endpoint HOST:PORT` on each other one, all
over the same workspace path): for each training stage the runner publishes the stage's job in the workspace
(`rendezvous/<endpoint>.json`), its torchrun and every joined machine's meet at the c10d rendezvous (id: the
stage key), and the world is M x N ranks. The global batch is the stage's `batch_size` split across all ranks,
so the data order is the single-machine order whatever the node count. Whichever rank is 0 writes checkpoints
and result.json into the shared stage folder and logs to the runner's tracking store.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from stages import StageStopped
from stages.base import StageResult

from .context import StopFlag
from .store import StageDir, Workspace, read_json, write_json
from .worker import read_result

_POLL_S = 0.2


class RendezvousError(ValueError):
    """Rendezvous options that cannot work: bad input, exit 2."""


@dataclass(frozen=True)
class Rendezvous:
    """How the ranks of a stage find each other: one machine (nnodes 1), or `nnodes` meeting at `endpoint`."""

    nnodes: int = 1
    endpoint: str | None = None

    def __post_init__(self) -> None:
        if self.nnodes > 1 and not (self.endpoint and re.fullmatch(r"[A-Za-z0-9.\-\[\]:]+:\d{1,5}", self.endpoint)):
            raise RendezvousError(f"--nnodes {self.nnodes} needs --rdzv-endpoint HOST:PORT (got {self.endpoint!r})")

    @property
    def multinode(self) -> bool:
        return self.nnodes > 1

    def torchrun(self, job: Path, nproc: int, rdzv_id: str) -> list[str]:
        if self.multinode:
            where = [f"--nnodes={self.nnodes}", "--rdzv-backend=c10d", f"--rdzv-endpoint={self.endpoint}",
                     f"--rdzv-id={rdzv_id}"]  # fmt: skip
        else:
            where = ["--standalone"]
        return [sys.executable, "-m", "torch.distributed.run", *where, f"--nproc_per_node={nproc}",
                "-m", "orchestrator.worker", str(job)]  # fmt: skip

    def notice(self, workspace: Workspace) -> Path:
        """Where the runner announces its stages to joined machines (one file per endpoint)."""
        return workspace.root / "rendezvous" / (re.sub(r"[^A-Za-z0-9.\-]", "_", self.endpoint or "") + ".json")


def _torchrun_env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}


def _supervise(cmd: list[str], stop: StopFlag) -> int:
    """Run torchrun until it ends; a stop is passed on as SIGTERM (the ranks checkpoint and exit)."""
    proc = subprocess.Popen(cmd, env=_torchrun_env())
    while proc.poll() is None:
        if stop.is_set():
            proc.send_signal(signal.SIGTERM)
            proc.wait()
            return 130
        time.sleep(_POLL_S)
    return proc.returncode


class Announcer:
    """The runner's side: a session notice when a run starts (joined machines ignore anything older), each
    stage's launch, and the end."""

    def __init__(self, workspace: Workspace, rdzv: Rendezvous) -> None:
        self.path, self.rdzv = rdzv.notice(workspace), rdzv
        self.session, self.launches = uuid.uuid4().hex, 0

    def _write(self, **fields) -> None:
        write_json(self.path, {"session": self.session, "at": time.time(), "nnodes": self.rdzv.nnodes, **fields})

    def start(self) -> None:
        self._write(job=None)

    def launch(self, job: Path, rdzv_id: str, nproc: int) -> None:
        self.launches += 1
        self._write(job=str(job), id=rdzv_id, nproc=nproc, launch=self.launches)

    def finish(self) -> None:
        self._write(job=None, finished=True)


def run_stage(job: Path, key: str, nproc: int, rdzv: Rendezvous, announcer: Announcer | None, stop: StopFlag,
              label: str) -> StageResult:  # fmt: skip
    """The stage of `job` under torchrun; StageStopped when stopped, RuntimeError when torchrun failed."""
    if announcer is not None:
        announcer.launch(job, key, nproc)
    code = _supervise(rdzv.torchrun(job, nproc, key), stop)
    if code == 130 and stop.is_set():
        raise StageStopped(f"{label} stopped")
    result = read_result(StageDir(job.parent)) if code == 0 else None
    if result is None:
        raise RuntimeError(f"torchrun exited with status {code}")
    return result


def join(workspace: Workspace, nproc: int, rdzv: Rendezvous, out: Callable[[str], None]) -> int:
    """`orchestrate join`: take part in every training stage the runner at the same endpoint launches, until it
    announces its end (an end announced before this process started is an earlier run's, and ignored). 0 at the
    run's end, 130 when stopped (SIGINT/SIGTERM, passed on to a running torchrun)."""
    stop = StopFlag()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda s, f: stop.set(s))
    started, served = time.time(), set()
    path = rdzv.notice(workspace)
    out(f"waiting for stages announced in {path}")
    while not stop.is_set():
        try:
            notice = read_json(path)
        except ValueError:  # being replaced right now
            notice = None
        notice = notice or {}
        if notice.get("finished") and notice.get("at", 0) >= started - 1:
            out("the run has ended")
            return 0
        launch = notice.get("session"), notice.get("launch")
        job = Path(notice["job"]) if notice.get("job") else None
        # a launch left by a runner that died is of a stage done since, or one whose rendezvous times out
        if job is not None and launch not in served and not StageDir(job.parent).record_path.exists():
            served.add(launch)
            if notice["nnodes"] != rdzv.nnodes or notice["nproc"] != nproc:
                raise ValueError(
                    f"the runner runs {notice['nnodes']} nodes x {notice['nproc']} processes, this machine was "
                    f"started with --nnodes {rdzv.nnodes} --nproc {nproc}: use the runner's numbers"
                )
            out(f"joining stage {notice['id']} ({notice['job']})")
            code = _supervise(rdzv.torchrun(job, nproc, notice["id"]), stop)
            if code:
                out(f"torchrun exited with status {code}; waiting for the next stage")
        time.sleep(_POLL_S)
    return 130
