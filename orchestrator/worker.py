"""A stage run away from the runner's process: one process of a DDP training stage, started through torchrun

    python -m torch.distributed.run --standalone --nproc_per_node N -m orchestrator.worker STAGE_DIR/job.json

or a Ray task (orchestrator.ray_executor), which calls `run_job` itself.

The runner writes the job (`write_job`: job.json, and the resolved pipeline as job.resolved.yaml beside it);
every rank builds the same context from it with `build_context`, as the runner does in one process (the
checkpoint the stage starts from checked the same way); rank 0 logs to MLflow and writes checkpoints and
result.json, which the runner reads back (`read_result`) and turns into the stage record.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import yaml

from stages import StageStopped, get_kind
from stages.base import StageResult

from .context import OrchestratorContext, StopFlag, build_context
from .data import Datasets
from .spec import PipelineSpec, load_pipeline
from .store import StageDir, Workspace

JOB, RESOLVED, RESULT = "job.json", "job.resolved.yaml", "result.json"  # in the stage's folder
STOP = "stop"  # a file in the stage's folder: the runner asks a Ray task to checkpoint and stop


def write_job(
    workspace: Workspace,
    spec: PipelineSpec,
    stage: str,
    keys: Mapping[str, str | None],
    run_id: str,
    tracking_uri: str | None = None,
) -> Path:
    """The job file of `stage` for the workers (and the resolved pipeline they load), in the stage's folder.
    tracking_uri: the MLflow store rank 0 logs to (None: the worker resolves it as the runner does, from
    MLFLOW_TRACKING_URI or the workspace), given where the worker may run on another machine."""
    sd = workspace.stage(keys[stage])
    (sd.root / RESOLVED).write_text(yaml.safe_dump(spec.resolved, sort_keys=False))
    job = sd.root / JOB
    job.write_text(json.dumps({
        "workspace": str(workspace.root), "pipeline": str(spec.path), "stage": stage, "key": keys[stage],
        "keys": dict(keys), "run_id": run_id, "seed": spec.seed,
        "checkpoint_sha256": spec.stages[stage].checkpoint_sha256, "tracking_uri": tracking_uri,
    }))  # fmt: skip
    return job


def job_context(
    job: Mapping, *, tracker: object | None, stop: StopFlag, rank: int = 0, world_size: int = 1
) -> OrchestratorContext:
    """The context a worker runs its stage in; raises, as the runner's does, when the checkpoint the stage
    starts from is not the one the runner keyed it by (an upstream stage's whose sha256 is not its record's, a
    `from_checkpoint:` file changed since)."""
    ws = Workspace(Path(job["workspace"]))
    spec = load_pipeline(ws.stage(job["key"]).root / RESOLVED, env={}).with_seed(job["seed"])
    return build_context(
        spec, job["stage"], ws, Datasets(ws), job["keys"], tracker=tracker, run_id=job["run_id"], stop=stop,
        rank=rank, world_size=world_size, checkpoint_sha256=job.get("checkpoint_sha256"),
    )  # fmt: skip


@dataclass
class JobResult(StageResult):
    """A stage's result as its worker reported it. wall_s: the seconds the worker spent on the job (its data,
    set-up, training and evaluation), the stage's compute: the runner's own clock would add the time the job
    waited for a Ray worker or a free CPU."""

    wall_s: float | None = None


def read_result(sd: StageDir) -> JobResult | None:
    """The result rank 0 wrote (and removes its file), or None when it wrote none."""
    path = sd.root / RESULT
    if not path.exists():
        return None
    res = json.loads(path.read_text())
    path.unlink()
    checkpoint = Path(res["checkpoint"]) if res["checkpoint"] else None
    return JobResult(checkpoint, res["metrics"], res["seconds"], wall_s=res.get("wall_s"))


class FileStop(StopFlag):
    """A StopFlag also set by a file appearing: how a driver on another node asks a Ray task to checkpoint and stop
    (a signal cannot cross nodes). Costs one stat per training iteration."""

    def __init__(self, path: Path) -> None:
        super().__init__()
        self.path = path

    def is_set(self) -> bool:
        return super().is_set() or self.path.exists()


def run_job(job: Mapping, *, rank: int, world: int, stop: StopFlag, sample_system: bool = False) -> int:
    """Run the job's stage as this rank (the process group, when world > 1, is already initialised): rank 0 logs to
    MLflow and writes result.json. 0 when done, 130 when stopped (the stage checkpointed); a stage's error raises.
    sample_system: rank 0 samples this machine's system/* metrics (when the stage asks for them), as the runner
    does around a stage it runs in its own process."""
    tracker = sampler = None
    started = time.perf_counter()
    try:
        if rank == 0:
            from .tracking import Tracker

            tracker = Tracker(Path(job["workspace"]), uri=job.get("tracking_uri")).open()
        ctx = job_context(job, tracker=tracker, stop=stop, rank=rank, world_size=world)
        if tracker is not None and sample_system and ctx.config.runtime.system_metrics:
            sampler = tracker.system_metrics(job["run_id"])
        result = get_kind(ctx.spec.stages[ctx.name].kind).run(ctx)
        if rank == 0:
            (ctx.work_dir / RESULT).write_text(json.dumps({
                "checkpoint": str(result.checkpoint) if result.checkpoint else None,
                "metrics": result.metrics, "seconds": result.seconds, "wall_s": time.perf_counter() - started,
            }))  # fmt: skip
        return 0
    except StageStopped:
        return 130
    finally:
        if sampler is not None:
            sampler.stop()
        if tracker is not None:
            tracker.close()


def main(job_path: str) -> int:
    import torch
    import torch.distributed as dist

    job = json.loads(Path(job_path).read_text())
    rank, world = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    dist.init_process_group(backend)
    stop = StopFlag()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda s, f: stop.set(s))
    try:
        return run_job(job, rank=rank, world=world, stop=stop)
    finally:
        dist.destroy_process_group()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
