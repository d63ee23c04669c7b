"""Inference at any image size: pad to a multiple of 64, predict, crop back."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .network import StereoNet, check_inputs

MULTIPLE = 64


@dataclass
class Prediction:
    """disparity: (B, 1, H, W) full-resolution pixels. visibility: ESNet-M's learned soft mask at full resolution,
    (B, 1, H, W) in [0, 1], the sigmoid of the finest mask logits: it gates the warped right features, so ~1 means
    "visible in the right view" and occluded pixels are driven towards 0. None for the other models."""

    disparity: torch.Tensor
    visibility: torch.Tensor | None = None


@torch.no_grad()
def predict(model: StereoNet, left: torch.Tensor, right: torch.Tensor) -> Prediction:
    """Run `model` in eval mode on ImageNet-normalised (B, 3, H, W) views of any H and W.

    Pads bottom and right with edge replication to the next multiple of 64 (edge values keep the border
    statistics closer to the image than zeros) and crops the result back to H x W. Restores every module's
    train/eval mode (a training loop may hold some modules, e.g. frozen BatchNorm, in eval mode).
    """
    check_inputs(left, right)
    h, w = left.shape[-2:]
    pad = (0, -w % MULTIPLE, 0, -h % MULTIPLE)
    if any(pad):
        left, right = F.pad(left, pad, mode="replicate"), F.pad(right, pad, mode="replicate")
    modes = [(m, m.training) for m in model.modules()]
    model.eval()
    try:
        out = model(left, right)
    finally:
        for m, training in modes:
            m.training = training
    disparity = out.disparity[..., :h, :w]
    mask = None if out.mask_logits is None else torch.sigmoid(out.mask_logits[0][..., :h, :w])
    return Prediction(disparity=disparity, visibility=mask)
