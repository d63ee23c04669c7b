"""One process of a DDP training stage, started by the runner through torchrun:

    python -m torch.distributed.run --standalone --nproc_per_node N -m orchestrator.worker STAGE_DIR/job.json

Every rank builds the same context from the job file; rank 0 logs to MLflow and writes checkpoints and
result.json, which the runner turns into the stage record.
"""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

import torch
import torch.distributed as dist
import yaml

from stages import StageStopped, get_kind

from .context import OrchestratorContext, StopFlag
from .data import Datasets
from .spec import load_pipeline
from .store import Workspace


def main(job_path: str) -> int:
    job = json.loads(Path(job_path).read_text())
    rank, world = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    dist.init_process_group(backend)
    stop = StopFlag()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda s, f: stop.set(s))

    ws = Workspace(Path(job["workspace"]))
    sd = ws.stage(job["key"])
    resolved = sd.root / "job.resolved.yaml"
    if rank == 0:
        resolved.write_text(yaml.safe_dump(job["resolved"], sort_keys=False))
    dist.barrier()
    spec = load_pipeline(resolved, env={}).with_seed(job["seed"])
    st = spec.stages[job["stage"]]
    tracker = None
    if rank == 0:
        from .tracking import Tracker

        tracker = Tracker(ws.root).open()
    upstream = None
    if st.upstream is not None:
        record = ws.pipeline_record(spec.name, spec.seed) or {}
        upstream = ws.stage(record["keys"][st.upstream]).final
    elif st.from_checkpoint is not None:
        if st.checkpoint_sha256 != job.get("checkpoint_sha256"):  # changed after the runner checked it
            raise ValueError(f"from_checkpoint file {st.from_checkpoint} changed while the stage was starting")
        upstream = st.from_checkpoint
    ctx = OrchestratorContext(
        name=st.name, config=st.config, model=spec.model, seed=spec.seed, work_dir=sd.root, upstream=upstream,
        spec=spec, datasets=Datasets(ws), tracker=tracker, run_id=job["run_id"], stop=stop, rank=rank,
        world_size=world,
    )  # fmt: skip
    code = 0
    try:
        result = get_kind(st.kind).run(ctx)
        if rank == 0:
            (sd.root / "result.json").write_text(json.dumps({
                "checkpoint": str(result.checkpoint) if result.checkpoint else None,
                "metrics": result.metrics, "seconds": result.seconds,
            }))  # fmt: skip
    except StageStopped:
        code = 130
    finally:
        if tracker is not None:
            tracker.close()
        dist.destroy_process_group()
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
