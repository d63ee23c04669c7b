"""Does training learn? Validation EPE of an untrained ESNet, after `train`, and after `pretrain` alone, on a
synthetic Scene Flow world; and the photometric loss of `pretrain` falling.

    python benchmarks/learning.py --iterations 300 --width 0.25 --json learning.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine  # noqa: E402

from esnet.data import SceneFlow  # noqa: E402
from esnet.data.synthetic import generate  # noqa: E402
from esnet.models import build_model  # noqa: E402
from stages import get_kind  # noqa: E402
from stages.config import ModelConfig  # noqa: E402
from stages.evaluation import validate  # noqa: E402
from stages.local import LocalContext  # noqa: E402


def run_kind(kind, config, root, work, width, seed):
    cfg = get_kind(kind).Config.model_validate(config)
    ctx = LocalContext(
        kind, cfg, ModelConfig(arch="esnet", width=width), work / kind,
        {"sf": lambda split: SceneFlow(root, split=split or "train")}, seed=seed,
    )  # fmt: skip
    t0 = time.perf_counter()
    result = get_kind(kind).run(ctx)
    return result, ctx, time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--iterations", type=int, default=300)
    p.add_argument("--width", type=float, default=0.25)
    p.add_argument("--pairs", type=int, default=48)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        root = tmp / "sf"
        generate("sceneflow", root, pairs=args.pairs, seed=5, size=(384, 192), test_pairs=8)
        torch.manual_seed(args.seed)
        untrained = validate(build_model("esnet", args.width), SceneFlow(root, split="test"), torch.device("cpu"))
        common = {"data": "sf:train", "val": "sf:test", "batch_size": 4, "crop": [128, 256],
                  "runtime": {"num_workers": 1, "log_every": 10, "checkpoint_every": 10_000}}  # fmt: skip
        n = args.iterations
        train_cfg = {**common, "rounds": [{"weights": [0.6, 0.32, 0.08, 0.04, 0.02, 0.01, 0.005], "iterations": n}]}
        train, _, train_s = run_kind("train", train_cfg, root, tmp, args.width, args.seed)
        pre, pre_ctx, pre_s = run_kind("pretrain", {**common, "iterations": n}, root, tmp, args.width, args.seed)
    pe = [v for _, k, v in pre_ctx.metrics if k == "train/pe_s0"]
    tenth = max(1, len(pe) // 10)
    out = {
        "machine": machine(),
        "iterations": n,
        "width": args.width,
        "untrained": {"epe": untrained["epe"], "d1_all": untrained["d1_all"]},
        "train": {"epe": train.metrics["val_epe"], "d1_all": train.metrics["val_d1_all"], "seconds": train_s},
        "pretrain": {
            "epe": pre.metrics["val_epe"],
            "d1_all": pre.metrics["val_d1_all"],
            "seconds": pre_s,
            "photometric_first_10pct": sum(pe[:tenth]) / tenth,
            "photometric_last_10pct": sum(pe[-tenth:]) / tenth,
        },  # fmt: skip
    }
    print(json.dumps(out, indent=2))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
