"""The training loop shared by `pretrain`, `train` and `finetune`: rounds, LR restarts, exact resume, DDP.

Resume contract: a checkpoint after global step S holds the model, the optimiser, the position (round, iteration
within the round, global step), the RNG states and the compute seconds so far. Batches are a pure function of the
position (stages.batches), so a stage restarted from S replays S+1.. exactly as an uninterrupted run would.

`stop_at` (a budget) ends the stage after that global step with the LR schedule of the full length: its training
state there (taken before the stage's end work: precise BN, the last validation) is kept as STOP_STATE, so the
same stage with a later `stop_at`, started from that state, computes bitwise what one uninterrupted run computes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset

from esnet.data import DataError, TrainTransform
from esnet.models import build_model, read_checkpoint, save_model
from esnet.progress import Progress

from .base import BEST_CHECKPOINT, STOP_STATE, StageContext, StageResult, StageStopped
from .batches import Augmented, Plan, epoch_batches, loader
from .checkpoint import keep_copy
from .config import Round
from .evaluation import validate
from .runtime import autocast, resolve_amp, rng_state, set_rng_state, set_up

# loss_fn(model output, batch on device, the round's loss weights now) -> (scalar loss, {name: detached scalar})
LossFn = Callable[[object, dict, list[float]], tuple[torch.Tensor, dict[str, torch.Tensor]]]


@dataclass
class Position:
    round: int = 0
    iteration: int = 0  # completed iterations of `round`
    step: int = 0  # completed iterations of the stage (the metrics' global step)


@dataclass
class _Meter:
    """Running sums between two log points; each term averaged over the iterations that had it (a scale drops out
    of the loss when a phase weighs it 0, and a batch of skipped samples has no terms at all)."""

    sums: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    count: int = 0
    since: float = field(default_factory=time.perf_counter)

    def add(self, terms: dict[str, float]) -> None:
        for k, v in terms.items():
            self.sums[k] = self.sums.get(k, 0.0) + v
            self.counts[k] = self.counts.get(k, 0) + 1
        self.count += 1

    def flush(self) -> dict[str, float]:
        out = {k: v / self.counts[k] for k, v in self.sums.items()}
        if self.count:
            out["it_per_s"] = self.count / max(time.perf_counter() - self.since, 1e-9)
        self.sums, self.counts, self.count, self.since = {}, {}, 0, time.perf_counter()
        return out


def _kitti_rule(cfg, raw) -> bool:
    return cfg.kitti_crop_rule if cfg.kitti_crop_rule is not None else getattr(raw, "name", "") == "kitti2015"


def _load_upstream(model: nn.Module, ctx: StageContext, ckpt: dict) -> None:
    if ckpt["arch"] != ctx.model.arch or ckpt["width"] != ctx.model.width:
        raise ValueError(
            f"upstream checkpoint {ctx.upstream} holds {ckpt['arch']} width {ckpt['width']}, but this stage trains "
            f"{ctx.model.arch} width {ctx.model.width}: start both stages from the same model config"
        )
    model.load_state_dict(ckpt["state_dict"])


def _reference_disparity(cfg, raw, pairs: int = 64, labels: tuple[str, str] = ("disparity", "valid")) -> float | None:
    """The 95th percentile of the disparities this stage trains on (of up to `pairs` pairs spread over the data,
    times the zoom's geometric mean), which the checkpoint keeps for `predict(scale="auto")`; `labels`: the
    samples' disparity and mask keys (a pretrain stage's are StereoSGBM's matches, `proxy` and `proxy_valid`)."""
    picks = np.unique(np.linspace(0, len(raw) - 1, min(pairs, len(raw))).round().astype(int))
    values = []
    for i in picks:
        try:
            sample = raw[int(i)]
        except DataError:  # a bad pair is the training loop's to report or skip (`on_bad_sample`), not this one's
            continue
        d = sample[labels[0]][sample[labels[1]]]
        values.append(d[np.isfinite(d)])
    values = np.concatenate(values) if values else np.zeros(0, np.float32)
    if not values.size:
        return None
    zoom = 1.0 if cfg.scale is None else math.sqrt(cfg.scale[0] * cfg.scale[1])
    return round(float(np.percentile(values, 95)) * zoom, 3)


def run_training(
    ctx: StageContext,
    rounds: list[Round],
    lr: float,
    loss_fn: LossFn,
    needs_ground_truth: bool,
    labels: Callable[[Dataset], Dataset] | None = None,
) -> StageResult:
    """Train ctx's model through `rounds` on `ctx.config.data`, validating on `ctx.config.val` after each round.
    `labels` wraps the raw training data (e.g. stages.batches.WithProxies) before the transform."""
    cfg, rt = ctx.config, ctx.config.runtime
    raw = ctx.dataset(cfg.data)
    if needs_ground_truth and not raw.has_ground_truth:
        raise ValueError(f"data: {cfg.data} has no ground truth; a {ctx.name} stage of this kind needs it")
    if len(raw) < cfg.batch_size:
        raise ValueError(f"data: {cfg.data} has {len(raw)} pairs, fewer than batch_size {cfg.batch_size}")
    if cfg.batch_size % ctx.world_size:
        raise ValueError(f"batch_size {cfg.batch_size} must be divisible by the {ctx.world_size} DDP processes")
    device = set_up(rt, ctx.seed)
    amp = resolve_amp(device, cfg.amp)
    model = build_model(ctx.model.arch, ctx.model.width, ctx.model.max_disp)
    state = ctx.load_checkpoint()
    # The upstream file is read once: for its weights on a fresh start, and for its training range in a stage that
    # never reads ground truth (pretrain hands it on; a supervised stage measures its own data's).
    upstream = None
    if ctx.upstream is not None and (state is None or not needs_ground_truth):
        upstream = read_checkpoint(ctx.upstream)
    if state is None and upstream is not None:
        _load_upstream(model, ctx, upstream)
    labeled = raw if labels is None else labels(raw)
    if needs_ground_truth:
        model.reference_disparity = _reference_disparity(cfg, raw)
    elif upstream is not None:
        model.reference_disparity = upstream.get("reference_disparity")
    if labels is not None:
        # Adapted at this size to a camera whose matches reach further, the network's range grows with them: `auto`
        # then runs it near the size it adapted at (session 19: the 768x384 stand-in adapted, 3.34 px at 0.7 of
        # its size, 4.08 at 1 and 3.84 at 0.5).
        seen = _reference_disparity(cfg, labeled, labels=("proxy", "proxy_valid"))
        model.reference_disparity = max((r for r in (model.reference_disparity, seen) if r is not None), default=None)
    model.to(device)
    net = model
    if ctx.world_size > 1:
        net = nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    if rt.compile:
        net = torch.compile(net)

    transform = TrainTransform(cfg.crop, cfg.jitter, _kitti_rule(cfg, raw), style=cfg.jitter_style,
                               lighting=cfg.lighting, crop_top=cfg.crop_top, scale=cfg.scale)  # fmt: skip
    kept = rt.cache_mb if rt.num_workers == 0 else 0
    data = Augmented(labeled, transform, cfg.on_bad_sample, cache_mb=kept)
    val = ctx.dataset(cfg.val) if cfg.val is not None else None
    model.per_view_norm = cfg.view_batchnorm == "per_view"
    select = _Selection(cfg, val, ctx.work_dir / BEST_CHECKPOINT) if cfg.select == "best_val" else None

    pos, seconds, skipped = Position(), 0.0, 0
    if state is not None:
        model.load_state_dict(state["model"])
        pos = Position(**state["position"])
        seconds, skipped = state["seconds"], state.get("skipped", 0)
        set_rng_state(state["rng"])
        if select is not None:
            select.best = state.get("best")
    final_metrics: dict[str, float] = {}
    lead = ctx.rank == 0
    lengths = [_round_length(r, data, cfg.batch_size, cfg.drop_last) for r in rounds]
    total = sum(lengths)
    if cfg.stop_at is not None and cfg.stop_at > total:
        raise ValueError(f"stop_at {cfg.stop_at} is beyond the stage's {total} iterations (use 1..{total})")
    end = cfg.stop_at if cfg.stop_at is not None else total
    truncated = end < total

    def checkpoint() -> Path | None:
        if lead:
            return ctx.save_checkpoint(
                {
                    "model": model.state_dict(),
                    "optimizer": optimiser.state_dict(),
                    "position": pos.__dict__.copy(),
                    "seconds": seconds + (time.perf_counter() - started),
                    "skipped": skipped,
                    "rng": rng_state(),
                    # The running sums of the next log point, so a resumed run logs the values an uninterrupted
                    # one logs even when checkpoints and log points do not line up.
                    "meter": {"sums": dict(meter.sums), "counts": dict(meter.counts), "count": meter.count},
                    "best": select.best if select is not None else None,
                },
                pos.step,
            )
        return None

    def log_validation(step: int) -> dict[str, float]:
        metrics = validate(model, val, device, cfg.val_pairs)
        elapsed = seconds + (time.perf_counter() - started)
        ctx.log_metrics({**{f"val/{k}": v for k, v in metrics.items()}, "val/seconds": elapsed}, step)
        return metrics

    started = time.perf_counter()
    bar = Progress(
        end,
        ctx.name,
        initial=pos.step,
        enabled=lead and rt.progress,
        every=rt.progress_every,
    )
    # One optimiser for all rounds (`carry`, the authors'), or a fresh one per round (`restart`); the LR restarts
    # with each round's rule either way.
    optimiser = _optimiser(net, cfg, lr)
    if state is not None and (cfg.optimizer_state == "carry" or pos.iteration > 0):
        optimiser.load_state_dict(state["optimizer"])
    first_round = pos.round
    with bar:
        for r in range(pos.round, len(rounds)):
            rnd = rounds[r]
            plan = Plan(ctx.seed, r, len(data), cfg.batch_size, lengths[r], ctx.rank, ctx.world_size,
                        cfg.drop_last)  # fmt: skip
            if cfg.optimizer_state == "restart" and r > first_round:
                optimiser = _optimiser(net, cfg, lr)
            meter = _Meter()
            if state is not None and pos.round == r and pos.iteration > 0:
                saved = state.get("meter") or {}  # absent in checkpoints of earlier versions
                meter.sums, meter.count = dict(saved.get("sums", {})), int(saved.get("count", 0))
                meter.counts = dict(saved.get("counts", dict.fromkeys(meter.sums, meter.count)))
            state = None
            if pos.iteration < plan.total and pos.step < end:
                _train_mode(net, cfg.batchnorm)
                for batch in loader(data, plan, pos.iteration, rt.num_workers):
                    epoch = plan.epoch_of(pos.iteration)
                    for group in optimiser.param_groups:
                        group["lr"] = lr * rnd.lr_rule.factor_at(epoch, pos.iteration, plan.total)
                    skipped += len(batch.pop("_skipped"))
                    if "left" not in batch:  # every sample of the batch was bad and skipped
                        terms = {}
                    else:
                        batch = _to_device(batch, device)
                        with autocast(device, amp):
                            out = net(batch["left"], batch["right"])
                            loss, terms = loss_fn(out, batch, rnd.weights_at(pos.iteration, plan.total))
                        optimiser.zero_grad(set_to_none=True)
                        loss.backward()
                        if cfg.clip_grad_norm is not None:
                            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.clip_grad_norm)
                        optimiser.step()
                        terms = {"loss": loss.detach(), **terms}
                    pos.iteration += 1
                    pos.step += 1
                    bar.update(1)
                    meter.add({k: float(v) for k, v in terms.items()})
                    if lead and pos.step % rt.log_every == 0:
                        logged = meter.flush()
                        logged.update(lr=optimiser.param_groups[0]["lr"], round=r + 1, epoch=epoch + 1)
                        if skipped:
                            logged["skipped_samples"] = skipped
                        ctx.log_metrics({f"train/{k}": v for k, v in logged.items()}, pos.step)
                        bar.set_postfix(round=r + 1, epoch=epoch + 1, loss=f"{logged.get('loss', float('nan')):.3f}")
                    # Selection looks at epoch ends only (the authors' cadence), so the model handed on does not
                    # depend on `val_every`, which only draws the curve.
                    due_curve = bool(rt.val_every) and pos.step % rt.val_every == 0
                    due_select = select is not None and pos.iteration % plan.per_epoch == 0
                    if val is not None and lead and (due_curve or due_select) and pos.iteration < plan.total:
                        metrics = log_validation(pos.step)  # the round's end validates below
                        if due_select:
                            select.consider(metrics, model, ctx, pos.step)
                    # Epoch ends are not save points: on small worlds they cost more than the training they
                    # protect. The round's end is, so validation and the next round start from a saved state.
                    if pos.step % rt.checkpoint_every == 0 or pos.iteration == plan.total:
                        checkpoint()
                    if _stop_requested(ctx, device):
                        checkpoint()
                        raise StageStopped(f"stage {ctx.name} stopped at step {pos.step}; its checkpoint is saved")
                    if pos.step >= end:
                        break
            stopping = truncated and pos.step >= end
            if stopping and lead:  # the state a longer budget continues from, before the end work changes BN
                keep_copy(checkpoint(), ctx.work_dir / STOP_STATE)
            if (r == len(rounds) - 1 or stopping) and cfg.bn_recalibrate:
                calib = Plan(ctx.seed, len(rounds), len(data), cfg.batch_size, cfg.bn_recalibrate, ctx.rank,
                             ctx.world_size)  # fmt: skip
                _recalibrate_batchnorm(model, data, calib, rt.num_workers, device, amp)
            if val is not None and lead:
                final_metrics = log_validation(pos.step)
                if select is not None:  # at a stop, best.pt stays the one the kept state knows
                    select.consider(final_metrics, model, ctx, pos.step, save=not stopping)
            if stopping:
                break
            pos.round, pos.iteration = r + 1, 0

    seconds += time.perf_counter() - started
    path = None
    if lead:
        if select is not None:
            # The best validation's weights are handed on; the last ones stay beside them as last.pt.
            save_model(model, ctx.work_dir / "last.pt", stage=ctx.name, seed=ctx.seed, steps=pos.step)
            if not select.best.get("current"):  # the weights in memory are the best ones (a stop's last validation)
                model.load_state_dict(read_checkpoint(select.path)["state_dict"])
            final_metrics = select.best["metrics"]
        path = save_model(model, ctx.final, stage=ctx.name, seed=ctx.seed, steps=pos.step)
    metrics = {f"val_{k}": v for k, v in final_metrics.items()}
    if select is not None and lead:
        metrics["selected_step"] = float(select.best["step"])
    metrics["steps"] = float(pos.step)
    if skipped:
        metrics["skipped_samples"] = float(skipped)
    if cfg.amp == "auto":
        metrics["amp_bf16"] = float(amp == "bf16")  # what `auto` chose on this machine
    return StageResult(checkpoint=path, metrics=metrics, seconds=seconds)


def _train_mode(net: nn.Module, batchnorm: str) -> None:
    net.train()
    if batchnorm == "frozen":
        for m in net.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.eval()


@torch.no_grad()
def precise_batchnorm(model: nn.Module, views: Iterable[tuple[torch.Tensor, torch.Tensor]]) -> None:
    """Replace every BatchNorm's running statistics by their plain average over the (left, right) batches of
    `views` ("precise BN"); the momenta are restored afterwards, and the model is left in train mode."""
    norms = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    saved = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average
    model.train()
    for left, right in views:
        model(left, right)
    for m, momentum in zip(norms, saved, strict=True):
        m.momentum = momentum


def _recalibrate_batchnorm(model: nn.Module, data, plan: Plan, num_workers: int, device, amp: str) -> None:
    """Precise BN over the plan's batches.

    With batch 4 the running averages (momentum 0.1) follow the last ~10 batches, so a network evaluated at the end
    of training wears the statistics of a handful of crops. Deterministic: the batches are a function of the plan,
    and a stage resumed before the final save recalibrates again from the same saved weights.
    """

    def views():
        for batch in loader(data, plan, 0, num_workers):
            if "left" in batch:  # a batch whose samples were all skipped has no views
                batch = _to_device(batch, device)
                yield batch["left"], batch["right"]

    with autocast(device, amp):  # around the loop: autocast changes the forwards, not the loading
        precise_batchnorm(model, views())


def _optimiser(net: nn.Module, cfg, lr: float) -> torch.optim.Optimizer:
    kind = torch.optim.AdamW if cfg.optimizer == "adamw" else torch.optim.Adam
    # The fused kernel: one pass over each parameter instead of a dozen foreach ops (the optimiser step 19 -> 10
    # ms, a quarter-width training step 8 % faster on a 2-core CPU; docs/benchmarks.md, session 7's levers).
    fused = next(net.parameters()).device.type in ("cpu", "cuda")
    return kind(
        net.parameters(), lr=lr, betas=(0.9, 0.999), amsgrad=cfg.amsgrad, weight_decay=cfg.weight_decay, fused=fused
    )


def _round_length(rnd: Round, data, batch_size: int, drop_last: bool) -> int:
    if rnd.iterations is not None:
        return rnd.iterations
    return rnd.epochs * epoch_batches(len(data), batch_size, drop_last)


class _Selection:
    """`select: best_val`: the weights of the lowest validation `metric` so far, kept in `path`.

    `best` ({value, step, metrics}) travels in the training checkpoint. A kill between writing `path` and the next
    checkpoint is harmless: the replay reaches the same validation with the same weights and writes it again.
    """

    def __init__(self, cfg, val, path) -> None:
        self.metric = cfg.select_metric or ("d1_all" if getattr(val, "name", "") == "kitti2015" else "epe")
        self.path = path
        self.best: dict | None = None

    def consider(
        self, metrics: dict[str, float], model: nn.Module, ctx: StageContext, step: int, save: bool = True
    ) -> None:
        """`save=False` (the last validation of a stage ended by `stop_at`): the weights stay in memory, marked
        `current`, and `path` keeps the best that the kept training state names."""
        value = metrics[self.metric]
        if self.best is None or value < self.best["value"]:
            if save:
                save_model(model, self.path, stage=ctx.name, seed=ctx.seed, steps=step)
            self.best = {"value": value, "step": step, "metrics": dict(metrics), **({} if save else {"current": True})}


def _to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def _stop_requested(ctx: StageContext, device: torch.device) -> bool:
    stop = ctx.should_stop()
    if ctx.world_size > 1:
        # Every rank must stop at the same step, or the others would hang in the next all-reduce.
        flag = torch.tensor([1.0 if stop else 0.0], device=device)
        torch.distributed.all_reduce(flag)
        stop = bool(flag.item() > 0)
    return stop
