"""Stage kinds (pretrain, train, finetune, evaluate, benchmark) behind one small contract (stages.base).

The kinds (and torch with them) are imported on first use of `get_kind`, so tools that only read configs or
plan a pipeline start fast.
"""

from .base import REGISTRY, StageContext, StageKind, StageResult, StageStopped, get_kind, register

__all__ = ["REGISTRY", "StageContext", "StageKind", "StageResult", "StageStopped", "get_kind", "register"]
