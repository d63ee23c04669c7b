"""Stage kinds (pretrain, train, finetune, evaluate, benchmark) behind one small contract (stages.base).

Importing this package registers the kinds in `stages.base.REGISTRY`.
"""

from . import kinds  # noqa: F401  (registers the kinds)
from .base import REGISTRY, StageContext, StageKind, StageResult, StageStopped, get_kind, register

__all__ = ["REGISTRY", "StageContext", "StageKind", "StageResult", "StageStopped", "get_kind", "register"]
