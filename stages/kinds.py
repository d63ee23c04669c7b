"""The five stage kinds. Each is a config (stages.kinds_config) plus a `run(context)`; stages.registry lists them."""

from __future__ import annotations

import time
from contextlib import nullcontext
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from esnet.losses import UnsupervisedLossConfig, mask_loss, occlusion_from_disparity, supervised_loss, unsupervised_loss
from esnet.models import build_model, load_model
from esnet.progress import Progress

from .base import StageContext, StageResult, StageStopped
from .batches import WithProxies
from .evaluation import predictions, refined, score, sgbm_predictions, visualize_pair
from .kinds_config import (
    BenchmarkConfig,
    EvaluateConfig,
    FinetuneConfig,
    PretrainConfig,
    TrainConfig,
)
from .runtime import set_up
from .schedule import ROUND_WEIGHTS
from .training import run_training
from .traits import NEEDS_GROUND_TRUTH, TRAINS


class _Kind:
    """What every kind reads from stages.traits by its name."""

    name: str

    @property
    def trains(self) -> bool:
        return self.name in TRAINS

    @property
    def needs_ground_truth(self) -> bool:
        return self.name in NEEDS_GROUND_TRUTH


class Train(_Kind):
    """Supervised multi-round training (multi-scale smooth L1, per-round weights)."""

    name = "train"
    Config = TrainConfig

    def run(self, ctx: StageContext) -> StageResult:
        cfg = ctx.config
        max_disp = ctx.model.max_disp

        def loss_fn(out, batch, weights):
            preds = [d if w > 0 else None for d, w in zip(out.disparities, weights, strict=True)]
            res = supervised_loss(
                preds, batch["disparity"], batch["valid"], weights=weights, max_disp=max_disp, return_terms=True
            )
            if cfg.mask_loss == 0 or out.mask_logits is None:
                return res.total, res.terms
            occluded, known = _occlusion(batch)
            if occluded is None:
                return res.total, res.terms
            m = mask_loss(out.mask_logits, occluded, known, balance=cfg.mask_balance)
            return res.total + cfg.mask_loss * m, {**res.terms, "mask_bce": m.detach()}

        return run_training(
            ctx, cfg.resolved_rounds(), cfg.resolved_lr(), loss_fn, needs_ground_truth=self.needs_ground_truth
        )


def _occlusion(batch: dict) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """The batch's true occlusion and where it is known: the data's own maps, else derived from dense ground
    truth; (None, None) for sparse ground truth without maps (LiDAR gaps would read as occlusions)."""
    if "occlusion" in batch:
        return batch["occlusion"], None
    valid = batch["valid"]
    if valid.float().mean() < 0.99:
        return None, None
    return occlusion_from_disparity(torch.where(valid, batch["disparity"], 0)), valid


class Finetune(Train):
    """`train` with the KITTI preset's defaults."""

    name = "finetune"
    Config = FinetuneConfig


class Pretrain(_Kind):
    """Unsupervised photometric pre-training: SSIM + L1 reconstruction of the left view, edge-aware smoothness;
    with `proxy_loss`, also a smooth L1 towards StereoSGBM's confident matches on the same images."""

    name = "pretrain"
    Config = PretrainConfig

    def run(self, ctx: StageContext) -> StageResult:
        cfg = ctx.config
        loss_cfg = UnsupervisedLossConfig(**cfg.loss.model_dump())
        max_disp = ctx.model.max_disp

        def loss_fn(out, batch, weights):  # the photometric loss weighs its scales itself
            res = unsupervised_loss(out.disparities, batch["left_img"], batch["right_img"], loss_cfg)
            if cfg.proxy_loss == 0:
                return res.total, res.terms
            proxy = supervised_loss(
                list(out.disparities), batch["proxy"], batch["proxy_valid"], weights=PROXY_WEIGHTS, max_disp=max_disp
            )
            return res.total + cfg.proxy_loss * proxy, {**res.terms, "proxy_sl1": proxy.detach()}

        labels = (lambda raw: WithProxies(raw, cfg.proxy_sgbm.params())) if cfg.proxy_loss else None
        return run_training(
            ctx, [cfg.as_round()], cfg.lr, loss_fn, needs_ground_truth=self.needs_ground_truth, labels=labels
        )


# Every scale, as the paper's first round: as good as pr0 alone when adapting trained weights (2.27 against
# 2.23 px, two seeds, docs/benchmarks.md), and a network from scratch learns too (pr0 alone starts behind a ReLU
# that is dead at initialisation).
PROXY_WEIGHTS = ROUND_WEIGHTS[0]


def _model_for(ctx: StageContext, device: torch.device):
    if ctx.upstream is not None:
        return load_model(ctx.upstream, map_location=device)
    return build_model(ctx.model.arch, ctx.model.width, ctx.model.max_disp).to(device)


class Evaluate(_Kind):
    """KITTI-devkit metrics over a dataset split, a few visualisations, and ESNet-M's mask quality; of the
    stage's network, or (`method: sgbm`) of OpenCV's StereoSGBM, scored the same way."""

    name = "evaluate"
    Config = EvaluateConfig

    def run(self, ctx: StageContext) -> StageResult:
        cfg: EvaluateConfig = ctx.config
        started = time.perf_counter()
        dataset = ctx.dataset(cfg.data)
        if cfg.method == "sgbm":  # the classical baseline: no weights, no device
            results = sgbm_predictions(dataset, cfg.sgbm.params(), cfg.max_pairs)
        else:
            device = set_up(cfg.runtime, ctx.seed)
            model = _model_for(ctx, device)
            if cfg.scale == "auto" and model.reference_disparity is None:
                raise ValueError(
                    f"`scale: auto` needs the training disparity range, which {ctx.upstream or 'an untrained network'}"
                    " does not record (written before checkpoints kept it): train it again (delete its stage folder),"
                    " or give a factor, e.g. `scale: 0.5`"
                )
            results = predictions(model, dataset, device, cfg.max_pairs, cfg.protocol, cfg.scale)
        if cfg.refine or cfg.match or cfg.sgm:
            results = refined(results, cfg.refine, cfg.match, cfg.passes, cfg.sgm)
        folder = ctx.work_dir / "visualizations"
        factors: list[float] = []
        artifacts: list[Path] = []

        def with_pictures(results):
            total = len(dataset) if cfg.max_pairs is None else min(cfg.max_pairs, len(dataset))
            rt = cfg.runtime
            with Progress(total, ctx.name, enabled=rt.progress and ctx.rank == 0, every=rt.progress_every,
                          unit="pair") as bar:  # fmt: skip
                for i, r in enumerate(results):
                    if ctx.should_stop():  # nothing to checkpoint: a continued run evaluates again from pair one
                        raise StageStopped(f"stage {ctx.name} stopped after {i} pairs")
                    if i < cfg.visualize and ctx.rank == 0:
                        artifacts.append(visualize_pair(r, folder, i))
                    bar.update()
                    factors.append(r.scale)
                    yield r

        metrics = score(with_pictures(results), protocol=cfg.protocol, kind=dataset.name)
        if cfg.scale == "auto":  # the factors it chose, per pair on average
            metrics["auto_scale_mean"] = sum(factors) / max(1, len(factors))
        ctx.log_metrics({f"eval/{k}": v for k, v in metrics.items()}, 0)
        return StageResult(None, metrics, time.perf_counter() - started, artifacts)


class Benchmark(_Kind):
    """Inference time (median after warm-up), FLOPs and peak memory of the stage's model at a given size."""

    name = "benchmark"
    Config = BenchmarkConfig

    def run(self, ctx: StageContext) -> StageResult:
        cfg: BenchmarkConfig = ctx.config
        started = time.perf_counter()
        device = set_up(cfg.runtime, ctx.seed)
        model = _model_for(ctx, device).eval()
        left = torch.randn(*cfg.size, device=device)
        right = torch.randn(*cfg.size, device=device)
        amp = torch.autocast(device.type, dtype=torch.bfloat16) if cfg.dtype == "bf16" else nullcontext()

        def forward():
            with torch.no_grad(), amp:
                return model(left, right)

        with FlopCounterMode(display=False) as counter:
            forward()
        for _ in range(cfg.warmup):
            forward()
        times = []
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        for _ in range(cfg.repeats):
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            t0 = time.perf_counter()
            forward()
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            times.append((time.perf_counter() - t0) * 1e3)
        times.sort()
        metrics = {
            "bench_ms": times[len(times) // 2],
            "bench_gflops": counter.get_total_flops() / 1e9,
            "bench_params": float(sum(p.numel() for p in model.parameters())),
            "bench_peak_mib": _peak_mib(device),
        }
        ctx.log_metrics({f"bench/{k[6:]}": v for k, v in metrics.items()}, 0)
        return StageResult(None, metrics, time.perf_counter() - started)


def _peak_mib(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    with open("/proc/self/status") as f:  # peak RSS of the process (an upper bound on the forward pass)
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return float("nan")
