"""The paper's networks: FADNetS (baseline), ESNet and ESNet-M.

from esnet.models import build_model, predict
model = build_model("esnet", width=0.25)
disparity = predict(model, left, right).disparity    # (B, 1, H, W), full-resolution pixels
model = load_authors_checkpoint("esnet_sceneflow.pth", "esnet")  # the authors' code's checkpoint files
"""

from __future__ import annotations

from .authors import AuthorsCheckpointError, load_authors_checkpoint, to_authors_state_dict
from .checkpoint import CheckpointLoadError, load_model, read_checkpoint, save_model
from .inference import Prediction, auto_scale, predict
from .network import ARCHITECTURES, StereoNet, StereoOutput, check_inputs


def build_model(name: str, width: float = 1.0, max_disp: int = 192) -> StereoNet:
    """Build `fadnets`, `esnet` or `esnet_m`; `width` scales channel counts (1.0 = the paper's model)."""
    return StereoNet(name, width=width, max_disp=max_disp)


__all__ = [
    "ARCHITECTURES",
    "AuthorsCheckpointError",
    "CheckpointLoadError",
    "Prediction",
    "StereoNet",
    "StereoOutput",
    "auto_scale",
    "build_model",
    "check_inputs",
    "load_authors_checkpoint",
    "load_model",
    "predict",
    "read_checkpoint",
    "save_model",
    "to_authors_state_dict",
]
