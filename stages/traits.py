"""The stage kinds and their traits: one torch-free home read by stages (configs, registry, kinds) and the
orchestrator (spec checks, data checks, the graph)."""

from __future__ import annotations

# Every stage kind, in the order `orchestrate` lists them.
STAGE_KINDS: tuple[str, ...] = ("pretrain", "train", "finetune", "evaluate", "benchmark")
# Kinds that produce weights a downstream stage can start from (and a checkpoint to resume).
TRAINS: frozenset[str] = frozenset({"pretrain", "train", "finetune"})
# Kinds whose `data` must carry ground truth (pretrain needs none; its `val` is optional).
NEEDS_GROUND_TRUTH: frozenset[str] = frozenset({"train", "finetune", "evaluate"})

assert TRAINS <= set(STAGE_KINDS) and NEEDS_GROUND_TRUTH <= set(STAGE_KINDS)

__all__ = ["NEEDS_GROUND_TRUTH", "STAGE_KINDS", "TRAINS"]
