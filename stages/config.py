"""Typed stage configuration, validated once at the boundary (pydantic), then trusted inside the stages.

Every field of a stage config except its `runtime` block changes the stage's result and so enters its key; the
`runtime` block (device, workers, log and checkpoint cadence, progress) never does.
"""

from __future__ import annotations

import math
import re
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
N_SCALES = 7


def check_name(name: str, what: str = "name") -> str:
    """Names become folder and run names: letters, digits, `_`, `.`, `-`; no separators, `..` or control chars."""
    if not isinstance(name, str) or not NAME_RE.match(name) or ".." in name:
        raise ValueError(
            f"invalid {what} {name!r}: use 1-64 letters, digits, '_', '.' or '-', starting with a letter or digit"
        )
    return name


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ModelConfig(Strict):
    """The network trained by every stage of a pipeline."""

    arch: Literal["fadnets", "esnet", "esnet_m"] = "esnet"
    width: Annotated[float, Field(gt=0, le=4)] = 1.0
    max_disp: Annotated[int, Field(gt=0, le=1024)] = 192


class Runtime(Strict):
    """How a stage runs, not what it computes: never part of the stage key."""

    device: Literal["auto", "cpu", "cuda"] = "auto"
    compile: bool = False
    num_workers: Annotated[int, Field(ge=0, le=64)] = 1
    # With num_workers 0, decoded training samples stay in memory up to this many MiB (decoding PNGs is 13 % of a
    # quick-recipe step on 2 cores, docs/benchmarks.md "Session 8"); worker processes decode in parallel instead.
    cache_mb: Annotated[int, Field(ge=0)] = 2048
    log_every: Annotated[int, Field(ge=1)] = 10
    # Also validate every N steps (not only at round ends): a learning curve. Validation changes no weights.
    val_every: Annotated[int, Field(ge=1)] | None = None
    checkpoint_every: Annotated[int, Field(ge=1)] = 100
    progress: bool = True
    # Off a terminal (nohup, Slurm, CI logs) the bar becomes one plain line every this many seconds.
    progress_every: Annotated[float, Field(gt=0)] = 30.0
    threads: Annotated[int, Field(ge=0, le=512)] = 0  # 0 = torch's default
    # Sample CPU, memory, disk and network (psutil) into the stage's MLflow run as system/* metrics.
    system_metrics: bool = False


class DataRef(Strict):
    """A dataset of the pipeline and a split of it, written `name` or `name:split` in YAML."""

    dataset: str
    split: str | None = None

    @classmethod
    def parse(cls, value: object) -> DataRef:
        if isinstance(value, DataRef):
            return value
        if isinstance(value, dict):
            return cls(**value)
        if not isinstance(value, str) or not value:
            raise ValueError("expected a dataset name, optionally with a split: `name` or `name:split`")
        name, _, split = value.partition(":")
        return cls(dataset=check_name(name, "dataset name"), split=split or None)

    def __str__(self) -> str:
        return self.dataset if self.split is None else f"{self.dataset}:{self.split}"


def _data_ref(value: object) -> DataRef:
    return DataRef.parse(value)


class LRRule(Strict):
    """How the LR moves within a round (it restarts at every round).

    Epoch rules (the paper's): `constant`; `halve_every` N epochs; `step`: multiply by `factor` once `at_epoch` is
    reached. Iteration rules (small budgets): `cosine` and `onecycle` warm up linearly over the round's first
    `warmup` fraction of iterations, then fall to `final` x the LR, along a half cosine or a straight line.
    """

    rule: Literal["constant", "halve_every", "step", "cosine", "onecycle"] = "constant"
    every: Annotated[int, Field(gt=0)] | None = None
    at_epoch: Annotated[int, Field(gt=0)] | None = None
    factor: Annotated[float, Field(gt=0, le=1)] = 0.1
    warmup: Annotated[float, Field(ge=0, lt=1)] = 0.05
    final: Annotated[float, Field(ge=0, le=1)] = 0.02

    @model_validator(mode="after")
    def _fields_for_rule(self) -> LRRule:
        if self.rule == "halve_every" and self.every is None:
            raise ValueError("lr rule 'halve_every' needs `every: N` (epochs)")
        if self.rule == "step" and self.at_epoch is None:
            raise ValueError("lr rule 'step' needs `at_epoch: E`")
        return self

    def factor_at(self, epoch: int, iteration: int = 0, total: int = 1) -> float:
        """LR multiplier in (0-based) epoch `epoch`, at (0-based) `iteration` of a round of `total` iterations."""
        if self.rule == "halve_every":
            return 0.5 ** (epoch // self.every)
        if self.rule == "step":
            return self.factor if epoch >= self.at_epoch else 1.0
        if self.rule in ("cosine", "onecycle"):
            warm = int(self.warmup * total)
            if iteration < warm:
                return (iteration + 1) / warm
            p = min(1.0, (iteration - warm) / max(1, total - warm))
            fall = 0.5 * (1 + math.cos(math.pi * p)) if self.rule == "cosine" else 1.0 - p
            return self.final + (1.0 - self.final) * fall
        return 1.0


class Round(Strict):
    """One round of multi-round training: loss weights for pr0..pr6, a length, an LR rule (restarting each round).

    `weights` is one list of seven, or several (phases): the round's iterations split evenly between them in turn,
    under the round's one LR rule (the paper's rounds of weights in one small-budget run).
    """

    weights: list  # checked by hand below: a pydantic union would name its branches in every error's path
    epochs: Annotated[int, Field(gt=0, le=100_000)] | None = None
    iterations: Annotated[int, Field(gt=0, le=100_000_000)] | None = None
    lr_rule: LRRule = LRRule()

    @field_validator("weights")
    @classmethod
    def _seven_weights(cls, w: list) -> list:
        phased = bool(w) and all(isinstance(p, list) for p in w)
        if not phased and any(isinstance(p, list) for p in w):
            raise ValueError("give one list of 7 weights, or a list of such lists (phases), not a mix")
        for i, phase in enumerate(w if phased else [w]):
            where = f"phase {i}: " if phased else ""
            if len(phase) != N_SCALES:
                raise ValueError(f"{where}expected {N_SCALES} weights (pr0..pr6), got {len(phase)}")
            for j, x in enumerate(phase):
                if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x) or x < 0:
                    raise ValueError(f"{where}weight {j} (pr{j}) must be a number >= 0, got {x!r}")
            if not any(x > 0 for x in phase):
                raise ValueError(f"{where}at least one weight must be > 0")
        return [[float(x) for x in p] for p in w] if phased else [float(x) for x in w]

    @model_validator(mode="after")
    def _one_length(self) -> Round:
        if (self.epochs is None) == (self.iterations is None):
            raise ValueError("a round needs exactly one of `epochs` or `iterations`")
        return self

    def weights_at(self, iteration: int, total: int) -> list[float]:
        """The weights at (0-based) `iteration` of a round of `total` iterations."""
        if not isinstance(self.weights[0], list):
            return self.weights
        return self.weights[min(len(self.weights) - 1, iteration * len(self.weights) // max(1, total))]


Crop = tuple[Annotated[int, Field(gt=0, le=8192)], Annotated[int, Field(gt=0, le=8192)]]


class StageConfig(Strict):
    """Fields shared by every stage kind."""

    runtime: Runtime = Runtime()

    def key_fields(self) -> dict:
        """The canonical, result-changing part of the config (JSON-ready)."""
        return self.model_dump(mode="json", exclude={"runtime"})
