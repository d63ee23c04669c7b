"""The runnable stage kinds by name: an explicit table, built on first use (the kinds import torch).

stages.kinds defines the kinds, stages.base the contract they follow; neither imports the other's registry.
"""

from __future__ import annotations

from .base import StageKind
from .traits import STAGE_KINDS

_TABLE: dict[str, StageKind] = {}


def _table() -> dict[str, StageKind]:
    if not _TABLE:
        from .kinds import Benchmark, Evaluate, Finetune, Pretrain, Train

        table = {cls.name: cls() for cls in (Pretrain, Train, Finetune, Evaluate, Benchmark)}
        if tuple(table) != STAGE_KINDS:
            raise RuntimeError(f"stages.kinds defines {tuple(table)}, stages.traits lists {STAGE_KINDS}")
        _TABLE.update(table)
    return _TABLE


def get_kind(name: str) -> StageKind:
    if name not in STAGE_KINDS:
        raise ValueError(f"unknown stage kind {name!r}: expected one of {', '.join(sorted(STAGE_KINDS))}")
    return _table()[name]
