"""Inference at any image size: pad to a multiple of 64, predict, crop back; optionally at another scale, chosen
so that a new camera's disparities fall in the range the network was trained on."""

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


# `scale="auto"`: the factor stops moving when a pass changes it by less than this fraction; it never goes below
# AUTO_FLOOR, and a factor of AUTO_NATIVE or more runs at the native size (a camera like the training one).
AUTO_PASSES, AUTO_TOLERANCE, AUTO_FLOOR, AUTO_NATIVE = 4, 0.05, 0.125, 0.8
AUTO_QUANTILE = 0.95
# The pair's 95th percentile is brought to this fraction of the training one's, not to all of it: a network is at
# its best well inside its range (on synthetic cameras 2x and 3x wider than the training one's, 0.65 beat 1.0 by
# 1.6-1.7 px EPE and 0.55 and 0.75 both; on cameras like the training one's it changed nothing; docs/benchmarks.md
# "Session 19").
AUTO_TARGET = 0.65


@torch.no_grad()
def predict(model: StereoNet, left: torch.Tensor, right: torch.Tensor, scale: float | str = 1.0) -> Prediction:
    """Run `model` in eval mode on ImageNet-normalised (B, 3, H, W) views of any H and W.

    `scale` (a factor in (0, 4], or "auto"): the views are resized by it (bilinear, anti-aliased when shrinking),
    and the prediction is resized back to H x W and multiplied by the width ratio, so it is in pixels of the
    input either way. "auto" picks the factor from the network's own first passes (:func:`auto_scale`).

    Pads bottom and right with edge replication to the next multiple of 64 (edge values keep the border
    statistics closer to the image than zeros) and crops the result back to H x W. Restores every module's
    train/eval mode (a training loop may hold some modules, e.g. frozen BatchNorm, in eval mode).
    """
    check_inputs(left, right)
    if scale == "auto":
        scale = auto_scale(model, left, right)
    if isinstance(scale, bool) or not isinstance(scale, int | float) or not 0 < scale <= 4:
        raise ValueError(f"scale must be a factor in (0, 4] or 'auto', got {scale!r}")
    h, w = left.shape[-2:]
    size = (max(1, round(h * scale)), max(1, round(w * scale)))
    if size == (h, w):
        return _predict_native(model, left, right)
    small = (F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=scale < 1)
             for x in (left, right))  # fmt: skip
    out = _predict_native(model, *small)
    disparity = F.interpolate(out.disparity.float(), size=(h, w), mode="bilinear", align_corners=False) * (w / size[1])
    mask = out.visibility
    if mask is not None:
        mask = F.interpolate(mask.float(), size=(h, w), mode="bilinear", align_corners=False)
    return Prediction(disparity=disparity, visibility=mask)


def auto_scale(model: StereoNet, left: torch.Tensor, right: torch.Tensor) -> float:
    """The factor that brings the pair's disparities well inside the network's training range: ``t r / d``, where
    ``r`` is ``model.reference_disparity`` (95 % of the training disparities lie below it), ``t`` AUTO_TARGET
    (0.65) and ``d`` the 95th percentile of the network's own prediction at the current factor, in pixels of the
    resized views. A network
    underestimates disparities beyond its range, so the factor is refined by a few passes, each at the last
    factor, until it moves by less than 5 %; it stays within [0.125, 1], and 0.8 or more means the native size
    (only cameras with clearly larger disparities are resized: shrinking costs detail). ValueError when the
    model records no reference (weights from before it existed, or converted ones): give a number instead."""
    ref = getattr(model, "reference_disparity", None)
    if ref is None:
        raise ValueError(
            "scale 'auto' needs the training disparity range, which this checkpoint does not record "
            "(trained before it existed, or converted): give a factor instead, e.g. 0.5"
        )
    factor = 1.0
    for _ in range(AUTO_PASSES):
        d = predict(model, left, right, factor).disparity * factor  # px of the views the network saw
        sample = d.flatten()[:: max(1, d.numel() // 1_000_000)]  # torch.quantile's input has a size limit
        seen = float(torch.quantile(sample.float(), AUTO_QUANTILE))
        new = min(1.0, max(AUTO_FLOOR, factor * AUTO_TARGET * ref / max(seen, 1e-3)))
        done = abs(new - factor) < AUTO_TOLERANCE * factor
        factor = new
        if done:
            break
    return 1.0 if factor >= AUTO_NATIVE else factor


def _predict_native(model: StereoNet, left: torch.Tensor, right: torch.Tensor) -> Prediction:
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
