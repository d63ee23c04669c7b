"""Stages as Ray tasks: `orchestrate run --executor ray [--address ADDR]`.

The runner does for Ray what it does locally (plan, stage keys, locks, records, MLflow runs; all in the
workspace, a path every node mounts) and hands only the computation of a stage to Ray: one task, or for a
training stage under `--nproc N` one task per rank in a placement group (a gloo or NCCL process group; the ranks
may sit on different nodes), with the resources the stage asks for (CPUs: `runtime.threads`, 1 when unset; one GPU
per rank where the stage runs on CUDA). A task runs the stage from its job file exactly as a DDP worker does
(orchestrator.worker.run_job), so keys, checkpoints and weights are those of the local executor with the same
`runtime.threads`.

A worker lost mid-stage (its process or node died) is not Ray's to retry blindly: the runner starts the stage
again, which resumes from its newest checkpoint with the bitwise guarantee of any resume (ATTEMPTS in all). An
error raised by the stage itself is not retried. A stop (Ctrl-C, SIGTERM) reaches the task as a file in the
stage's folder (a signal cannot cross nodes): it checkpoints and stops as it would locally.

Ray is imported here only, and only when this executor is asked for.
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

from stages import StageStopped
from stages.base import StageResult

from .console import warn
from .context import StopFlag
from .store import StageDir
from .worker import STOP, FileStop, read_result, run_job

ATTEMPTS = 3  # tries of a stage whose worker was lost, the first included
_POLL_S = 0.5
_GRACE_S = 10.0  # after one rank fails, how long the others get to fail or finish before they are cancelled


class ExecutorError(Exception):
    """Ray is missing, unreachable, or cannot ever place a stage: bad input, exit 2."""


def _rendezvous() -> tuple[str, int]:
    """Run in rank 0's bundle: the address the other ranks reach it at (its node's address on Ray's network, which
    the ranks on other nodes need; a port free there now)."""
    import ray

    ip = ray.util.get_node_ip_address()
    with socket.socket() as s:
        s.bind((ip, 0))
        return ip, s.getsockname()[1]


def _stage_task(job_path: str, rank: int, world: int, master: tuple[str, int] | None, threads: int, attempt: int):
    """One rank of a stage, in a Ray worker process. 0 done, 130 stopped; a stage error raises."""
    import torch

    job_file = Path(job_path)
    job = json.loads(job_file.read_text())
    info = {"pid": os.getpid(), "host": socket.gethostname(), "rank": rank, "attempt": attempt}
    (job_file.parent / f"worker-{rank}.json").write_text(json.dumps(info))  # where it runs: for people and tests
    torch.set_num_threads(threads)
    stop = FileStop(job_file.parent / STOP)
    if world == 1:
        return run_job(job, rank=0, world=1, stop=stop, sample_system=True)
    import torch.distributed as dist

    backend = "nccl" if torch.cuda.is_available() else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(0)  # Ray gives each rank its own GPU as device 0
    dist.init_process_group(backend, init_method=f"tcp://{master[0]}:{master[1]}", rank=rank, world_size=world)
    try:
        return run_job(job, rank=rank, world=world, stop=stop, sample_system=rank == 0)
    finally:
        dist.destroy_process_group()


def _auth_hint(exc: BaseException | None) -> str:
    """Ray >= 2.59 starts `ray start` clusters with token authentication, and a driver must then say so too."""
    while exc is not None:
        if "AuthToken" in str(exc) or type(exc).__name__ == "AuthenticationError":
            return (
                " (the cluster wants a token: export RAY_AUTH_MODE=token where orchestrate runs, with the cluster's"
                " token in ~/.ray/auth_token or $RAY_AUTH_TOKEN)"
            )
        exc = exc.__cause__ or exc.__context__
    return ""


class RayExecutor:
    """Connects to Ray (`address`: an existing cluster, 'auto', or None to start one on this machine) and runs
    stages there; `run_stage` blocks its calling thread, so the runner runs independent stages in threads."""

    def __init__(self, address: str | None = None) -> None:
        self.address = address
        self._ray = None

    def start(self) -> RayExecutor:
        try:
            import ray
        except ImportError:
            raise ExecutorError(
                "--executor ray needs Ray: `pip install 'esnet-orchestrator[ray]'` (make setup installs it)"
            ) from None
        if ray.is_initialized():  # by the data check of this run
            self._ray = ray
            return self
        import signal
        import sys

        if not sys.stderr.isatty():  # workers' lines reach the driver's log: no colour codes in a file
            os.environ.setdefault("RAY_COLOR_PREFIX", "0")
        # Ray's core installs its own SIGTERM handler (it logs and dies): the runner's, which checkpoints and
        # stops, must stay the one that runs.
        handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:  # ERROR: Ray's start-up notices are noise on the runner's console
            ray.init(address=self.address, include_dashboard=False, logging_level="ERROR")
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = self.address or "a new local cluster"
            raise ExecutorError(f"cannot start Ray at {where}: {str(exc).splitlines()[0]}{_auth_hint(exc)}") from None
        finally:
            for sig, handler in handlers.items():
                if handler is not None:
                    signal.signal(sig, handler)
        self._ray = ray
        return self

    def stop(self) -> None:
        if self._ray is not None:
            self._ray.shutdown()
            self._ray = None

    def uses_gpu(self, device: str) -> bool:
        if device == "cuda":
            return True
        return device == "auto" and self._ray.cluster_resources().get("GPU", 0) >= 1

    def check_fits(self, label: str, cpus: int, gpus: int) -> None:
        """A stage no node can hold would wait forever: refuse it instead."""
        nodes = [n["Resources"] for n in self._ray.nodes() if n.get("Alive")]
        if not any(r.get("CPU", 0) >= cpus and r.get("GPU", 0) >= gpus for r in nodes):
            most = max((r.get("CPU", 0) for r in nodes), default=0)
            raise ExecutorError(
                f"{label} asks for {cpus} CPU(s) and {gpus} GPU(s) per rank, more than any Ray node has (the "
                f"largest has {most:g} CPUs): lower its runtime.threads or add a larger node"
            )

    def run_stage(self, job: Path, *, ranks: int, cpus: int, gpus: int, stop: StopFlag, label: str) -> StageResult:
        """Run the stage of `job` (its folder is the stage's) until done; retried from its newest checkpoint when
        a worker is lost. Raises StageStopped when stopped, the stage's own exception when it failed."""
        sd = job.parent
        (sd / STOP).unlink(missing_ok=True)
        for attempt in range(1, ATTEMPTS + 1):
            lost = self._attempt(job, ranks, cpus, gpus, stop, attempt)
            if lost is None:
                break
            if attempt == ATTEMPTS:
                raise RuntimeError(f"Ray lost the stage's worker {ATTEMPTS} times, the last: {lost}")
            warn(f"{label}: Ray worker lost ({lost}); starting it again from its newest checkpoint "
                 f"(attempt {attempt + 1} of {ATTEMPTS})")  # fmt: skip
        if (sd / STOP).exists():
            (sd / STOP).unlink(missing_ok=True)
            raise StageStopped(f"{label} stopped")
        result = read_result(StageDir(sd))
        if result is None:
            raise RuntimeError(f"the Ray task of {label} ended without a result in {sd}")
        return result

    def _attempt(self, job: Path, ranks: int, cpus: int, gpus: int, stop: StopFlag, attempt: int) -> str | None:
        """One try: None when every rank ended (done or stopped), else why a worker was lost."""
        ray = self._ray
        from ray.util.placement_group import placement_group, remove_placement_group
        from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

        bundle = {"CPU": cpus, **({"GPU": gpus} if gpus else {})}
        task = ray.remote(_stage_task)
        resources = {"num_cpus": cpus, "num_gpus": gpus, "max_retries": 0}  # a retry is ours: see run_stage
        group = None
        try:
            if ranks == 1:
                refs = [task.options(**resources).remote(str(job), 0, 1, None, cpus, attempt)]
            else:
                group = placement_group([bundle] * ranks, strategy="PACK")
                self._wait_ready(group, stop)
                on = [PlacementGroupSchedulingStrategy(group, placement_group_bundle_index=i) for i in range(ranks)]
                probe = ray.remote(_rendezvous).options(num_cpus=0, scheduling_strategy=on[0])
                master = ray.get(probe.remote())
                refs = [task.options(**resources, scheduling_strategy=on[i]).remote(str(job), i, ranks, master,
                                                                                    cpus, attempt)
                        for i in range(ranks)]  # fmt: skip
            return self._wait(refs, stop, job.parent)
        finally:
            if group is not None:
                remove_placement_group(group)

    def _wait_ready(self, group, stop: StopFlag) -> None:
        while not self._ray.wait([group.ready()], timeout=_POLL_S)[0]:
            if stop.is_set():
                raise StageStopped("stopped while waiting for Ray to place the stage")

    def _wait(self, refs: list, stop: StopFlag, sd: Path) -> str | None:
        ray = self._ray
        from ray import exceptions as rx

        lost_types = (rx.WorkerCrashedError, rx.NodeDiedError, rx.LocalRayletDiedError, rx.ObjectLostError)
        pending, failures = list(refs), []
        deadline = None
        while pending:
            ready, pending = ray.wait(pending, num_returns=1, timeout=_POLL_S)
            for ref in ready:
                try:
                    ray.get(ref)
                except rx.RayError as exc:
                    failures.append(exc)
                    deadline = deadline or time.monotonic() + _GRACE_S
            if stop.is_set() and not (sd / STOP).exists():
                (sd / STOP).touch()
            if deadline is not None and (time.monotonic() > deadline or not pending):
                for ref in pending:  # ranks stuck on a dead peer's collective
                    ray.cancel(ref, force=True)
                break
        if not failures:
            return None
        lost = [f for f in failures if isinstance(f, lost_types)]
        if lost:
            return f"{type(lost[0]).__name__}: {str(lost[0]).splitlines()[0]}"
        first = failures[0]
        cause = getattr(first, "cause", None)
        if isinstance(cause, StageStopped):
            return None
        raise cause if isinstance(cause, Exception) else first
