"""Inference at any image size: pad to a multiple of 64, predict, crop back."""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from .blocks import ResBlock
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
    statistics closer to the image than zeros) and crops the result back to H x W. Restores the train/eval mode.
    """
    check_inputs(left, right)
    h, w = left.shape[-2:]
    pad = (0, -w % MULTIPLE, 0, -h % MULTIPLE)
    if any(pad):
        left, right = F.pad(left, pad, mode="replicate"), F.pad(right, pad, mode="replicate")
    was_training = model.training
    model.eval()
    try:
        out = model(left, right)
    finally:
        model.train(was_training)
    disparity = out.disparity[..., :h, :w]
    mask = None if out.mask_logits is None else torch.sigmoid(out.mask_logits[0][..., :h, :w])
    return Prediction(disparity=disparity, visibility=mask)


def fold_batchnorm(model: StereoNet) -> StereoNet:
    """An eval-mode copy of `model` with every BatchNorm folded into the convolution before it.

    Equal to `model` in eval mode up to float rounding, with one pass over each ResBlock activation fewer. For
    inference only: the copy's BatchNorms are gone, so train, save and load the original.
    """
    fused = copy.deepcopy(model).eval()
    for block in fused.modules():
        if isinstance(block, ResBlock):
            block.conv1, block.bn1 = fuse_conv_bn_eval(block.conv1, block.bn1), nn.Identity()
            block.conv2, block.bn2 = fuse_conv_bn_eval(block.conv2, block.bn2), nn.Identity()
            if block.shortcut is not None:
                block.shortcut = nn.Sequential(fuse_conv_bn_eval(*block.shortcut), nn.Identity())
    return fused.to(memory_format=torch.channels_last)
