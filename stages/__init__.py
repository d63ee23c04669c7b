"""Stage kinds (pretrain, train, finetune, evaluate, benchmark) behind one small contract (stages.base).

The kinds (and torch with them) are imported on first use of `get_kind`, so tools that only read configs or
plan a pipeline start fast.
"""

from .base import StageContext, StageKind, StageResult, StageStopped
from .registry import get_kind

__all__ = ["StageContext", "StageKind", "StageResult", "StageStopped", "get_kind"]
