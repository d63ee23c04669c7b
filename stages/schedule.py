"""Round presets: the paper's multi-round training (DESIGN section 5) and `quick`, the product's recipe for small
budgets (docs/benchmarks.md, "Time to accuracy", measures each of its choices)."""

from __future__ import annotations

from .config import LRRule, Round

ROUND_WEIGHTS = [
    [0.32, 0.16, 0.08, 0.04, 0.02, 0.01, 0.005],
    [0.6, 0.32, 0.08, 0.04, 0.02, 0.01, 0.005],
    [0.8, 0.16, 0.04, 0.02, 0.01, 0.005, 0.0025],
    [1.0, 0, 0, 0, 0, 0, 0],
]

# quick: one round of QUICK_ITERATIONS (or `iterations_per_round`) under a warm-up + cosine LR.
QUICK_ITERATIONS = 4000
# The paper's four rounds of loss weights in turn, a quarter of the run each, under the one cosine (coarse scales
# first, then pr0 alone): ESNet -0.20 px, two seeds, against the first round's alone (docs/benchmarks.md, "Session 10").
QUICK_WEIGHTS = ROUND_WEIGHTS
QUICK_RULE = LRRule(rule="cosine", warmup=0.05, final=0.02)

# preset -> (epochs per round, LR rule, default lr); quick's single round is by iterations.
PRESETS: dict[str, tuple[list[int], LRRule, float]] = {
    "sceneflow": ([20, 20, 20, 30], LRRule(rule="halve_every", every=10), 1e-4),
    "drivingstereo": ([7, 7, 7, 10], LRRule(rule="constant"), 1e-4),
    "kitti": ([1200, 1200, 1200], LRRule(rule="step", at_epoch=600, factor=0.1), 1e-5),
    "quick": ([], QUICK_RULE, 1e-3),
}

# Stage-field defaults a preset brings (a stage's own values win). The paper presets bring where the authors' code
# departs from the fields' own defaults (which are the authors' Scene Flow training): their DrivingStereo loader's
# crop rule, and kitti_finetune.py's batch 8, Adam without amsgrad and no colour augmentation (docs/fidelity.md).
PRESET_FIELDS: dict[str, dict] = {
    "drivingstereo": {"crop_top": 120},
    "kitti": {"batch_size": 8, "amsgrad": False, "jitter": 0.0},
    "quick": {
        "optimizer": "adamw",
        "amsgrad": False,
        "weight_decay": 1e-4,
        "amp": "auto",  # bf16 on AMX (1.54x faster, same curve), fp32 where bf16 is emulated (6-8x slower)
        "jitter": 0.0,
        # Twice the crops at half the height, the same pixels per step: -1 px EPE all along a 2000-iteration run
        # (docs/benchmarks.md, "The levers"); 256 wide keeps the matches of large disparities inside the crop.
        "batch_size": 8,
        "crop": [64, 256],
        # ESNet-M: 0.5 left its mask at AUC 0.86 and 0.83 (two seeds) after the 2500 iterations of the time-to-
        # accuracy run, 1.5 reached 0.91 and 0.88; its EPE moved -0.19 and +0.39 px (docs/benchmarks.md,
        # "Session 11"). ESNet has no mask.
        "mask_loss": 1.5,
        # ESNet-M: occluded and visible pixels weigh half of the mask's BCE each; occlusions are a few % of a frame.
        # The study's SF+DS+K, three seeds on one host: mask AUC 0.835 -> 0.922 (clear), D1-all +0.5 +- 1.3 points
        # (within the spread; docs/benchmarks.md, "Session 20").
        "mask_balance": True,
        "bn_recalibrate": 100,
        "view_batchnorm": "joint",  # what the time-to-accuracy runs measured; one pass is faster on a CPU
    },
}

# What a `finetune` stage's preset brings on top of PRESET_FIELDS (a stage's own values still win). A fine-tune meets
# a trained network with a new camera's few pairs: half the crops at twice the height (the same pixels a step, each
# crop seeing the road's rise to the horizon) took the study's KITTI fine-tune of ESNet-M SF+DS+K from 20.5 to
# 17.0 % D1-all (-3.5 +- 1.1 points, every seed lower, three seeds; ESNet -0.4 +- 0.6 over six pairs) at about the
# same cost (a step at one thread: ESNet +10 %, ESNet-M -4 %). A network trained from nothing keeps 64-high crops
# (docs/benchmarks.md, "Session 25" and "The levers").
FINETUNE_PRESET_FIELDS: dict[str, dict] = {"quick": {"batch_size": 4, "crop": [128, 256]}}

# A `pretrain` stage that starts from trained weights adapts them to new (unlabeled) images; these defaults replace
# the paper's pre-training ones there (docs/benchmarks.md, "Unsupervised adaptation"). BatchNorm frozen: batch-1
# statistics of a few target crops otherwise overwrite what supervision taught (EPE 2.69 -> 2.09 +- 0.44 px frozen
# against 2.51 +- 0.03 px training BatchNorm, four seeds). StereoSGBM's confident matches as labels beside the
# photometric loss: -0.14 px on synthetic KITTI and -1.6 px on synthetic DrivingStereo, two seeds each.
ADAPTATION_FIELDS: dict[str, object] = {"batchnorm": "frozen", "proxy_loss": 1.0}


def preset_rounds(preset: str, iterations: int | None = None) -> list[Round]:
    """The preset's rounds; with `iterations`, each round is bounded by that many iterations instead of epochs
    (for small runs), keeping its weights and LR rule."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}: expected one of {', '.join(PRESETS)}")
    if preset == "quick":
        return [Round(weights=QUICK_WEIGHTS, iterations=iterations or QUICK_ITERATIONS, lr_rule=QUICK_RULE)]
    epochs, rule, _ = PRESETS[preset]
    return [
        Round(weights=w, epochs=None if iterations else e, iterations=iterations, lr_rule=rule)
        for w, e in zip(ROUND_WEIGHTS, epochs, strict=False)
    ]


def preset_lr(preset: str) -> float:
    return PRESETS[preset][2]
