"""Run one stage kind in its own process with a LocalContext (used by the kill -9 and DDP tests).

    python tests/helpers/stage_worker.py WORK_DIR DATA_ROOT KIND CONFIG_JSON [--upstream PATH]
Under torchrun (WORLD_SIZE > 1) it joins a gloo process group. Prints the final metrics as JSON.
"""

import argparse
import json
import os
import sys
from pathlib import Path

import torch.distributed as dist

from esnet.data import SceneFlow
from stages import get_kind
from stages.config import ModelConfig
from stages.local import LocalContext


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("work_dir", type=Path)
    p.add_argument("data_root", type=Path)
    p.add_argument("kind")
    p.add_argument("config")
    p.add_argument("--upstream", type=Path)
    p.add_argument("--width", type=float, default=0.0625)
    args = p.parse_args()
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1:
        dist.init_process_group("gloo")
    kind = get_kind(args.kind)
    ctx = LocalContext(
        name="stage",
        config=kind.Config.model_validate(json.loads(args.config)),
        model=ModelConfig(arch="esnet", width=args.width),
        work_dir=args.work_dir,
        datasets={"sf": lambda split: SceneFlow(args.data_root, split=split or "train")},
        seed=7,
        upstream=args.upstream,
        rank=rank,
        world_size=world,
    )
    result = kind.run(ctx)
    if rank == 0:
        losses = [v for _, k, v in ctx.metrics if k == "train/loss"]
        print(json.dumps({"metrics": result.metrics, "losses": losses, "warnings": ctx.warnings}))
    if world > 1:
        dist.destroy_process_group()
    sys.stdout.flush()


if __name__ == "__main__":
    main()
