"""What holds learning back? Train the same network under several recipes, one after another in one process, on
one synthetic Scene Flow world, and score each on the world's test split at fixed points (EPE, D1-all, bad-2).

A lean loop over the library (no orchestrator, no tracking), so a lever is measured by itself:

    python benchmarks/levers.py --pairs 64 --iterations 800 --eval-every 200 \
        --variant base --variant "lr=2e-3,sched=onecycle" --json /tmp/levers.json

A variant is `name` or `k=v,k=v` over the fields of `Recipe` (its name is the string itself). Iteration counts
are compared at equal iterations; `seconds` is training time only (the test passes are not counted).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine  # noqa: E402

from esnet.allocator import retain_freed_memory  # noqa: E402
from esnet.data import SceneFlow, TrainTransform, build_dataset  # noqa: E402
from esnet.data.synthetic import generate  # noqa: E402
from esnet.losses import mask_loss, supervised_loss  # noqa: E402
from esnet.models import build_model, save_model  # noqa: E402
from esnet.models.blocks import ResBlock  # noqa: E402
from orchestrator.evaluate import parse_data  # noqa: E402
from stages.batches import collate  # noqa: E402
from stages.config import Round  # noqa: E402
from stages.evaluation import predictions, validate  # noqa: E402
from stages.schedule import ROUND_WEIGHTS  # noqa: E402
from stages.training import precise_batchnorm  # noqa: E402

PAPER_R1 = tuple(ROUND_WEIGHTS[0])


@dataclass
class Recipe:
    arch: str = "esnet"
    width: float = 0.25
    lr: float = 5e-4
    sched: str = "constant"  # constant | onecycle | cosine
    warmup: float = 0.05  # fraction of the iterations (onecycle / cosine)
    opt: str = "adam"  # adam (amsgrad) | adamw
    wd: float = 0.0
    batch: int = 4
    crop_h: int = 128
    crop_w: int = 256
    weights: str = "paper"  # paper (round-1 weights) | flat | pr0heavy | r2 | rounds (the paper's 4 in turn)
    jitter: float = 0.4
    amp: str = "off"
    clip: float = 0.0
    mask: float = 0.0  # ESNet-M: weight of the visibility-mask BCE (0 = the paper's implicit mask)
    mask_end: float = -1.0  # >= 0: the mask weight moves linearly from `mask` at the start to this at the end
    threads: int = 2
    precise_bn: int = 0  # batches of BatchNorm recalibration before each test pass (the stage's bn_recalibrate)
    ema: float = 0.0  # also score an exponential moving average of the weights, this decay per step (0 = none)
    scale_lo: float = 1.0  # zoom each training pair by a log-uniform factor in [scale_lo, scale_hi] (TrainTransform)
    scale_hi: float = 1.0
    # authors (Kaiming everywhere), or any of: bilinear (the disparity upsamplings start bilinear), zerogamma (each
    # ResBlock's last BatchNorm starts at 0, so the block starts as its shortcut), joined by +
    init: str = "authors"
    beta: float = 1.0  # the supervised smooth L1's quadratic zone, px (0 = L1)


WEIGHTS = {
    "paper": PAPER_R1,
    "flat": (1.0, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5),
    "pr0heavy": (1.0, 0.5, 0.25, 0.125, 0.0625, 0.03, 0.015),
    "r2": (0.6, 0.32, 0.08, 0.04, 0.02, 0.01, 0.005),
}


def bilinear_upflow_(model: torch.nn.Module) -> None:
    """Start every `upflow` (the learned 2x upsampling of a disparity map) as bilinear upsampling; the authors'
    Kaiming init leaves these 16-weight kernels random, and after the time-to-accuracy run they still look it."""
    taps = torch.tensor([0.25, 0.75, 0.75, 0.25])
    for up in model.upflow:
        with torch.no_grad():
            up.weight.copy_(torch.outer(taps, taps)[None, None])


def parse_variant(text: str) -> Recipe:
    if text == "base":
        return Recipe()
    fields = {f.name: f.type for f in dataclasses.fields(Recipe)}
    kw = {}
    for part in text.split(","):
        k, _, v = part.partition("=")
        if k not in fields:
            raise SystemExit(f"unknown recipe field {k!r}; fields: {', '.join(fields)}")
        typ = {"float": float, "int": int, "str": str}[fields[k] if isinstance(fields[k], str) else fields[k].__name__]
        kw[k] = typ(v)
    return Recipe(**kw)


def lr_factor(r: Recipe, it: int, total: int) -> float:
    if r.sched == "constant":
        return 1.0
    warm = max(1, int(r.warmup * total))
    if it < warm:
        return (it + 1) / warm
    p = (it - warm) / max(1, total - warm)
    if r.sched == "cosine":
        return 0.5 * (1 + math.cos(math.pi * p))
    if r.sched == "onecycle":  # linear decay to 2 % after the warm-up
        return max(0.02, 1 - p)
    raise SystemExit(f"unknown sched {r.sched}")


def train(r: Recipe, train_set, test_set, iterations: int, eval_every: int, seed: int, extra=None) -> list[dict]:
    torch.manual_seed(seed)
    torch.set_num_threads(r.threads)
    rng = np.random.default_rng(seed)
    model = build_model(r.arch, r.width)
    for part in r.init.split("+"):
        if part == "bilinear":
            bilinear_upflow_(model)
        elif part == "zerogamma":
            for m in model.modules():
                if isinstance(m, ResBlock):
                    torch.nn.init.zeros_(m.bn2.weight)
        elif part != "authors":
            raise SystemExit(f"unknown init {part}")
    params = model.parameters()
    if r.opt == "adam":
        opt = torch.optim.Adam(params, lr=r.lr, amsgrad=True, weight_decay=r.wd)
    else:
        opt = torch.optim.AdamW(params, lr=r.lr, weight_decay=r.wd)
    tf = TrainTransform((r.crop_h, r.crop_w), r.jitter, scale=(r.scale_lo, r.scale_hi))
    # `rounds`: the paper's four in turn, a quarter of the run each, under one LR schedule (as `preset: quick`)
    phases = ROUND_WEIGHTS if r.weights == "rounds" else list(WEIGHTS[r.weights])
    schedule = Round(weights=phases, iterations=iterations)
    averaged = None
    if r.ema:
        if not r.precise_bn:
            raise SystemExit("ema needs precise_bn: the averaged copy's BatchNorm statistics are recomputed")
        from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

        averaged = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(r.ema))
    curve, seconds, losses = [], 0.0, []
    model.train()
    for it in range(iterations):
        t0 = time.perf_counter()
        idx = rng.integers(0, len(train_set), r.batch)
        batch = collate([tf(train_set[int(i)], rng) for i in idx])
        for g in opt.param_groups:
            g["lr"] = r.lr * lr_factor(r, it, iterations)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=r.amp == "bf16"):
            out = model(batch["left"], batch["right"])
            weights = schedule.weights_at(it, iterations)
            loss = supervised_loss(
                list(out.disparities), batch["disparity"], batch["valid"], weights=weights, beta=r.beta
            )
            if r.mask and out.mask_logits is not None:
                w = r.mask if r.mask_end < 0 else r.mask + (r.mask_end - r.mask) * it / max(1, iterations - 1)
                loss = loss + w * mask_loss(out.mask_logits, batch["occlusion"])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if r.clip:
            torch.nn.utils.clip_grad_norm_(model.parameters(), r.clip)
        opt.step()
        if averaged is not None:
            averaged.update_parameters(model)
        seconds += time.perf_counter() - t0
        losses.append(float(loss.detach()))
        if (it + 1) % eval_every == 0 or it + 1 == iterations:
            point = {"iteration": it + 1, "seconds": round(seconds, 1), "train_loss": float(np.mean(losses[-50:]))}
            point.update(score(model, r, train_set, test_set, tf, rng, extra))
            if averaged is not None:  # the same run's averaged weights, scored beside (training never sees them)
                point["ema"] = score(averaged.module, r, train_set, test_set, tf, rng, extra)
            model.train()
            print(json.dumps(point), flush=True)
            curve.append(point)
    return curve, model


def score(model, r: Recipe, train_set, test_set, tf, rng, extra) -> dict:
    if r.precise_bn:
        recalibrate(model, train_set, tf, r, rng)
    m = validate(model, test_set, torch.device("cpu"))
    out = {k: round(m[k], 3) for k in ("epe", "d1_all", "bad2", "mask_auc") if k in m}
    for name, ds in (extra or {}).items():
        m = validate(model, ds, torch.device("cpu"))
        out[name] = {k: round(m[k], 3) for k in ("epe", "d1_all", "bad2")}
    return out


def recalibrate(model, train_set, tf, r: Recipe, rng) -> None:
    """Precise BatchNorm as the stage does it, over r.precise_bn training batches (training resumes with batch
    statistics, so this changes only what the test pass sees)."""

    def views():
        for _ in range(r.precise_bn):
            batch = collate([tf(train_set[int(i)], rng) for i in rng.integers(0, len(train_set), r.batch)])
            yield batch["left"], batch["right"]

    precise_batchnorm(model, views())


@torch.no_grad()
def breakdown(model, test_set) -> dict:
    """Where the final error sits: EPE and D1-style rate (> 3 px) of every scale's prediction brought to full size
    (does a finer scale add anything?), and of pr0 near disparity edges (7x7 around a jump > 1 px) against interiors
    and on occluded against visible pixels."""
    import cv2
    import torch.nn.functional as F

    from esnet.data import EvalTransform

    model.eval()
    tf, parts = EvalTransform(), {}
    for i in range(len(test_set)):
        s = test_set[i]
        t = tf(s)
        out = model(t["left"][None], t["right"][None])
        gt, valid = s["disparity"], s["valid"]
        for k, d in enumerate(out.disparities):
            up = F.interpolate(d.float(), size=gt.shape, mode="bilinear", align_corners=False)[0, 0].numpy()
            parts.setdefault(f"pr{k}", []).append(np.abs(up - gt)[valid])
        err = np.abs(out.disparity[0, 0].float().numpy() - gt)
        jump = (np.abs(np.diff(gt, axis=1, prepend=gt[:, :1])) > 1) | (np.abs(np.diff(gt, axis=0, prepend=gt[:1])) > 1)
        edge = cv2.dilate(jump.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
        regions = {"edges": edge, "interiors": ~edge}
        if "occlusion" in s:
            regions.update(occluded=s["occlusion"] > 0, visible=s["occlusion"] == 0)
        for name, where in regions.items():
            parts.setdefault(name, []).append(err[valid & where])
    model.train()
    out = {}
    for name, errs in parts.items():
        e = np.concatenate(errs)
        out[name] = {"epe": round(float(e.mean()), 3), "over3": round(float((e > 3).mean() * 100), 1),
                     "share": round(e.size / sum(x.size for x in parts["pr0"]), 3)}  # fmt: skip
    return out


def picture(model, test_set, path: Path, n: int = 3) -> None:
    """Left image, truth and prediction of the first n test pairs, one row each (the same colour scale)."""
    import cv2

    from esnet.visualize import colorize_disparity

    rows = []
    for r in predictions(model, test_set, torch.device("cpu"), n):
        gt = r.sample["disparity"]
        top = float(np.nanmax(np.where(r.sample["valid"], gt, 0)))
        rows.append(np.hstack([r.sample["left"], colorize_disparity(gt, top), colorize_disparity(r.disparity, top)]))
    cv2.imwrite(str(path), cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR))


class InMemory:
    """Every raw sample read once (the loop then measures the network, not PNG decoding)."""

    def __init__(self, ds) -> None:
        self.items = [ds[i] for i in range(len(ds))]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        return self.items[i]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pairs", type=int, default=64)
    p.add_argument("--test-pairs", type=int, default=16)
    p.add_argument("--size", type=int, nargs=2, default=(384, 192), metavar=("W", "H"))
    p.add_argument("--world-seed", type=int, default=21)
    p.add_argument("--world", type=Path, default=Path("/tmp/levers_worlds"))
    p.add_argument("--iterations", type=int, default=800)
    p.add_argument("--eval-every", type=int, default=200)
    p.add_argument("--seed", type=int, action="append")
    p.add_argument("--variant", action="append", default=None)
    p.add_argument("--train-root", type=Path, help="train on this Scene Flow layout instead of a generated world")
    p.add_argument("--test-root", type=Path, action="append", help="score on these too (repeatable)")
    p.add_argument("--test", action="append", metavar="KIND=ROOT:SPLIT", help="and on these datasets of any kind")
    p.add_argument("--json", type=Path)
    p.add_argument("--save", type=Path, help="a folder for each variant's final weights (load_model files)")
    p.add_argument("--pictures", type=Path, help="a folder for prediction pictures of each variant")
    p.add_argument("--breakdown", action="store_true", help="also the final error by scale and by region")
    args = p.parse_args()
    retain_freed_memory()
    root = args.world / f"sf-{args.pairs}-{args.test_pairs}-{args.size[0]}x{args.size[1]}-{args.world_seed}"
    if args.train_root:
        root = args.train_root
    elif not (root / "synthetic.json").exists():
        info = generate("sceneflow", root, args.pairs, args.world_seed, tuple(args.size), args.test_pairs)
        print(f"world: {info['seconds']:.1f} s for {args.pairs + args.test_pairs} pairs", flush=True)
    train_set = InMemory(SceneFlow(root, split="train"))
    test_set = InMemory(SceneFlow(root, split="test"))
    extra = {str(t): InMemory(SceneFlow(t, split="test")) for t in args.test_root or []}
    for text in args.test or []:
        extra[text] = InMemory(build_dataset(*parse_data(text)))
    results = []
    for text in args.variant or ["base"]:
        for seed in args.seed or [0]:
            print(f"== {text} seed {seed}", flush=True)
            curve, model = train(
                parse_variant(text), train_set, test_set, args.iterations, args.eval_every, seed, extra
            )
            if args.save:
                args.save.mkdir(parents=True, exist_ok=True)
                save_model(model, args.save / f"{len(results):02d}-s{seed}.pt", stage=text, seed=seed)
            if args.pictures:
                args.pictures.mkdir(parents=True, exist_ok=True)
                picture(model, test_set, args.pictures / f"{len(results):02d}-{text.replace(',', '_')}-s{seed}.png")
            result = {"variant": text, "seed": seed, "curve": curve}
            if args.breakdown:
                result["breakdown"] = breakdown(model, test_set)
                print(json.dumps(result["breakdown"]), flush=True)
            results.append(result)
    out = {"machine": machine(), "args": {k: str(v) for k, v in vars(args).items()}, "results": results}
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    for r in results:
        last = r["curve"][-1]
        print(f"{r['variant']:40s} seed {r['seed']}: EPE {last['epe']:.2f}  D1 {last['d1_all']:.1f}  "
              f"{last['seconds']:.0f} s")  # fmt: skip


if __name__ == "__main__":
    main()
