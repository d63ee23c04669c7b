"""Deterministic, resumable batches: the data order and every augmentation are functions of (seed, round, epoch,
position), never of a live RNG, so a stage resumed at iteration i sees exactly the batches an uninterrupted run
sees, whatever the worker count. Under DDP each rank takes its share of every global batch.
"""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler, default_collate

from esnet.classical import SGBMParams, sgbm_matches
from esnet.data import GROUND_TRUTH_KEYS, DataError


def derive_seed(*parts: int) -> int:
    """A 63-bit seed from integers (numpy's SeedSequence mixes them well)."""
    lo, hi = (int(x) for x in np.random.SeedSequence([int(p) for p in parts]).generate_state(2, np.uint32))
    return (lo | hi << 32) >> 1


class FirstKept(dict):
    """index -> value (a dict or tuple of numpy arrays), first come first kept, until the arrays fill `mb` MiB."""

    def __init__(self, mb: float) -> None:
        super().__init__()
        self.room = int(mb * 2**20)

    def get_or_make(self, index: int, make: Callable[[], dict | tuple]):
        value = self.get(index)
        if value is None:
            value = make()
            arrays = value.values() if isinstance(value, dict) else value
            size = sum(v.nbytes for v in arrays if isinstance(v, np.ndarray))
            if size <= self.room:
                self[index], self.room = value, self.room - size
        return value


class Augmented(Dataset):
    """Raw dataset + transform, indexed by (sample index, augmentation seed).

    on_bad_sample="skip" turns a DataError into a marker that the collate function drops (and counts).
    cache_mb: decoded raw samples are kept, first come first kept, until they fill this many MiB (the transform
    copies what it returns, so a kept sample is never changed).
    """

    def __init__(self, raw: Dataset, transform, on_bad_sample: str = "error", cache_mb: float = 0) -> None:
        self.raw, self.transform, self.on_bad_sample = raw, transform, on_bad_sample
        self._kept = FirstKept(cache_mb)

    def __len__(self) -> int:
        return len(self.raw)

    def _sample(self, index: int) -> dict:
        return self._kept.get_or_make(index, lambda: self.raw[index])

    def __getitem__(self, key: tuple[int, int]) -> dict:
        index, seed = key
        try:
            return self.transform(self._sample(index), np.random.default_rng(seed))
        except DataError as exc:
            if self.on_bad_sample == "skip":
                return {"_bad": str(exc)}
            raise


class WithProxies(Dataset):
    """`raw`'s pairs with StereoSGBM's confident matches on their images as sparse labels (`proxy`, float32 px,
    `proxy_valid`, bool; both (H, W)), for `pretrain`'s `proxy_loss`. Any ground truth is dropped first, so a
    stage fed through this cannot read it.

    SGBM runs once per pair: its labels are kept, first come first kept, up to `keep_mb` MiB (each process keeps
    its own, so a loader worker reuses them for the rest of its round, where Augmented's sample cache is off).
    """

    def __init__(self, raw: Dataset, params: SGBMParams, keep_mb: float = 256) -> None:
        self.raw, self.params = raw, params
        self._labels = FirstKept(keep_mb)

    def __len__(self) -> int:
        return len(self.raw)

    def __getitem__(self, index: int) -> dict:
        sample = {k: v for k, v in self.raw[index].items() if k not in GROUND_TRUTH_KEYS}
        sample["proxy"], sample["proxy_valid"] = self._labels.get_or_make(
            index, lambda: sgbm_matches(sample["left"], sample["right"], self.params)
        )
        return sample


def collate(items: list[dict]) -> dict:
    good = [it for it in items if "_bad" not in it]
    batch = default_collate(good) if good else {}
    batch["_skipped"] = [it["_bad"] for it in items if "_bad" in it]
    return batch


def epoch_batches(n: int, batch_size: int, drop_last: bool = True) -> int:
    """Batches in one epoch of `n` samples."""
    return max(1, n // batch_size if drop_last else -(-n // batch_size))


@dataclass(frozen=True)
class Plan:
    """Batches of one round: `n` samples, `batch_size` per global batch, `total` iterations."""

    seed: int
    round: int
    n: int
    batch_size: int
    total: int
    rank: int = 0
    world_size: int = 1
    drop_last: bool = True  # False: an epoch ends with the partial batch (the authors' KITTI fine-tuning)

    @property
    def per_epoch(self) -> int:
        return epoch_batches(self.n, self.batch_size, self.drop_last)

    def epoch_of(self, iteration: int) -> int:
        return iteration // self.per_epoch

    def batch(self, iteration: int, order: torch.Tensor) -> list[tuple[int, int]]:
        b = iteration % self.per_epoch
        epoch = self.epoch_of(iteration)
        start = b * self.batch_size
        keys = []
        for j in range(start, min(start + self.batch_size, self.n))[self.rank :: self.world_size]:
            keys.append((int(order[j % self.n]), derive_seed(self.seed, self.round, epoch, j)))
        return keys

    def order(self, epoch: int) -> torch.Tensor:
        g = torch.Generator().manual_seed(derive_seed(self.seed, self.round, epoch, 2**31 - 1))
        return torch.randperm(self.n, generator=g)


class PlanSampler(Sampler):
    """Yields the batch keys of iterations [start, plan.total)."""

    def __init__(self, plan: Plan, start: int) -> None:
        self.plan, self.start = plan, start

    def __len__(self) -> int:
        return self.plan.total - self.start

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        epoch, order = None, None
        for it in range(self.start, self.plan.total):
            if self.plan.epoch_of(it) != epoch:
                epoch = self.plan.epoch_of(it)
                order = self.plan.order(epoch)
            yield self.plan.batch(it, order)


def _ignore_stop_signals(worker_id: int) -> None:
    # A SIGTERM sent to the whole process group (systemd, Kubernetes, pkill) must reach only the main process,
    # which checkpoints and then shuts its workers down; a worker dying first would turn a clean stop into a crash.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def loader(dataset: Augmented, plan: Plan, start: int, num_workers: int) -> DataLoader:
    return DataLoader(
        dataset,
        batch_sampler=PlanSampler(plan, start),
        num_workers=num_workers,
        collate_fn=collate,
        persistent_workers=False,
        prefetch_factor=2 if num_workers else None,
        worker_init_fn=_ignore_stop_signals if num_workers else None,
    )
