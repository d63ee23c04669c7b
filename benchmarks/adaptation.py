"""Unsupervised adaptation to a target domain: a trained checkpoint, `pretrain` on the target's unlabeled pairs
(photometric loss; the ground truth is never read by the stage), then the target EPE before and after, per LR
and seed, beside StereoSGBM's on the same pairs (the product's defaults, holes filled). The target's ground truth
only scores.

    python benchmarks/adaptation.py --checkpoint sf.pt --target kitti2015=/tmp/k:all \
        --iterations 200 --crop 256 512 --batch 1 --lr 1e-4 --lr 2e-5 --seed 0 --seed 1 \
        --variant '' --variant batchnorm=frozen

Each `--variant` is a comma-separated list of KEY=VALUE stage fields (YAML values, e.g. `scale=[0.7,0.7]`) tried
with every LR and seed. `--scale FACTOR|auto` also scores every network with its views resized by that factor.
"""

from __future__ import annotations

import argparse
import itertools
import json
import re
import sys
import tempfile
import time
from pathlib import Path

import torch
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine  # noqa: E402

from esnet.allocator import retain_freed_memory  # noqa: E402
from esnet.data import build_dataset  # noqa: E402
from esnet.models import load_model, read_checkpoint  # noqa: E402
from orchestrator.evaluate import parse_data  # noqa: E402
from stages import get_kind  # noqa: E402
from stages.config import ModelConfig  # noqa: E402
from stages.evaluation import predictions, sgbm_predictions  # noqa: E402
from stages.evaluation import score as score_results  # noqa: E402
from stages.local import LocalContext  # noqa: E402

KEYS = ("epe", "d1_all", "bad2")


def score(checkpoint: Path, target, scale: float | str = 1.0) -> dict[str, float]:
    model = load_model(checkpoint)
    m = score_results(predictions(model, target, torch.device("cpu"), scale=scale))
    return {k: round(m[k], 3) for k in KEYS}


def scores(checkpoint: Path, target, scale: float | str) -> dict:
    """Native-size scores, and with `--scale` those at that factor (`at_scale`)."""
    out = score(checkpoint, target)
    return out if scale == 1.0 else {**out, "at_scale": score(checkpoint, target, scale)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--target", required=True, help="KIND=ROOT[:SPLIT]")
    p.add_argument("--iterations", type=int, default=200)
    p.add_argument("--crop", type=int, nargs=2, default=(256, 512), metavar=("H", "W"))
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--lr", type=float, action="append")
    p.add_argument("--seed", type=int, action="append")
    p.add_argument("--variant", action="append", help="KEY=VALUE[,KEY=VALUE...] stage fields ('' = defaults)")
    p.add_argument("--scale", default="1", help="also score at this inference factor, or auto (esnet.models.predict)")
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    retain_freed_memory()
    target = build_dataset(*parse_data(args.target))
    ckpt = read_checkpoint(args.checkpoint)
    model_cfg = ModelConfig(arch=ckpt["arch"], width=ckpt["width"], max_disp=ckpt["max_disp"])
    scale = args.scale if args.scale == "auto" else float(args.scale)
    before = scores(args.checkpoint, target, scale)
    sgbm = {k: round(v, 3) for k, v in score_results(sgbm_predictions(target)).items() if k in KEYS}
    print(json.dumps({"before": before, "sgbm": sgbm}), flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for variant, lr, seed in itertools.product(args.variant or [""], args.lr or [None], args.seed or [0]):
            fields = dict(kv.split("=", 1) for kv in re.split(r",(?![^\[]*\])", variant) if kv)  # scale=[a,b]
            config = {"data": "t", "iterations": args.iterations, "crop": list(args.crop),
                      "batch_size": args.batch, "runtime": {"num_workers": 1, "progress": False},
                      **{k: yaml.safe_load(v) for k, v in fields.items()}}  # fmt: skip
            if lr is not None:
                config["lr"] = lr
            cfg = get_kind("pretrain").Config.model_validate(config)
            work = Path(tmp) / f"{len(rows)}"
            ctx = LocalContext("adapt", cfg, model_cfg, work, {"t": target}, seed=seed, upstream=args.checkpoint)
            t0 = time.perf_counter()
            result = get_kind("pretrain").run(ctx)
            after = scores(result.checkpoint, target, scale)
            row = {
                "variant": variant,
                "lr": cfg.lr,
                "seed": seed,
                "after": after,
                "seconds": round(time.perf_counter() - t0, 1),
            }
            print(json.dumps(row), flush=True)
            rows.append(row)
    if args.json:
        args.json.write_text(json.dumps({"machine": machine(), "before": before, "sgbm": sgbm, "runs": rows}, indent=2))


if __name__ == "__main__":
    main()
