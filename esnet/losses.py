"""Training losses (DESIGN section 4; paper sections III-A-3 and III-C).

Every disparity is in full-resolution pixels at every scale: ``pr_s`` of shape ``(B,1,H/2^s,W/2^s)`` predicts the
full-resolution disparity of its cell, so ground truth is average-pooled but never divided by ``2^s``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import kornia
import torch
import torch.nn.functional as F
from torch import Tensor

from esnet import ops

__all__ = [
    "LossOutput",
    "UnsupervisedLossConfig",
    "downsample_ground_truth",
    "edge_aware_smoothness",
    "mask_loss",
    "multiscale_smooth_l1",
    "occlusion_from_disparity",
    "photometric_loss",
    "supervised_loss",
    "unsupervised_loss",
]

# Added to a disparity's mean before dividing by it (MonoDepth2 uses the same constant).
_NORM_EPS = 1e-7


@dataclass(frozen=True)
class LossOutput:
    """``total``: the scalar to back-propagate. ``terms``: detached scalars for logging, unweighted per scale
    (e.g. ``sl1_s0``, ``pe_s2``, ``sm_s3``); skipped scales are absent."""

    total: Tensor
    terms: dict[str, Tensor] = field(default_factory=dict)


def _as_b1hw(x: Tensor, name: str) -> Tensor:
    if x.dim() == 3:
        x = x.unsqueeze(1)
    if x.dim() != 4 or x.shape[1] != 1:
        raise ValueError(f"{name} must be (B,1,H,W) or (B,H,W), got {tuple(x.shape)}")
    return x


def _check_scale_size(pred: Tensor, full_hw: tuple[int, int], s: int) -> None:
    f = 2**s
    for n, size in zip(pred.shape[-2:], full_hw, strict=True):
        if n not in (size // f, -(-size // f)):
            raise ValueError(
                f"pr{s} has spatial size {tuple(pred.shape[-2:])}, expected about {full_hw} / {f} "
                "(preds must be ordered pr0 (full resolution) .. pr6)"
            )


def downsample_ground_truth(gt: Tensor, size: tuple[int, int], valid: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Average-pool full-res ground truth (B,1,H,W) to ``size``; returns ``(gt_s, has_gt)``, both (B,1,h,w).

    Dense gt: ``gt_s = avgpool(gt)``. Sparse gt (``valid`` given): ``gt_s = avgpool(gt*valid) / avgpool(valid)``,
    and ``has_gt`` is False for cells without any valid pixel. Values stay in full-resolution pixels. With ``size``
    = (H/2^s, W/2^s) adaptive pooling is exactly a 2^s x 2^s average pool.
    """
    if valid is None:
        return F.adaptive_avg_pool2d(gt, size), torch.ones((gt.shape[0], 1, *size), dtype=torch.bool, device=gt.device)
    v = valid.to(gt.dtype)
    # where(), not gt * valid: invalid pixels may hold NaN/inf, and NaN * 0 is NaN.
    num = F.adaptive_avg_pool2d(torch.where(valid, gt, torch.zeros_like(gt)), size)
    den = F.adaptive_avg_pool2d(v, size)
    has = den > 0
    return num / den.clamp_min(torch.finfo(den.dtype).tiny), has


def multiscale_smooth_l1(
    preds: Sequence[Tensor | None],
    gt: Tensor,
    valid: Tensor | None = None,
    *,
    weights: Sequence[float],
    max_disp: float | None = 192.0,
    beta: float = 1.0,
    return_terms: bool = False,
) -> Tensor | LossOutput:
    """Supervised loss ``L = sum_s w_s * mean_{kept pixels} smooth_l1(pr_s - gt_s)`` (torch smooth_l1; `beta` px,
    the authors' 1; 0 is L1).

    preds: pr0..pr6, each (B,1,H/2^s,W/2^s) in full-res px (an entry may be None where its weight is 0).
    gt: (B,1,H,W) or (B,H,W) disparity in px. valid: optional bool mask of gt's shape (sparse gt, e.g. KITTI).
    A pixel of scale s is kept when its cell has a valid pixel and ``0 < gt_s < max_disp`` (no upper bound if
    ``max_disp`` is None). The mean is over all kept pixels of the batch. A weight of 0 skips the scale entirely; a
    scale with no kept pixel contributes 0 (still connected to the graph, so backward() works).
    Returns the scalar total, or a ``LossOutput`` with terms ``sl1_s{s}`` when ``return_terms``.
    """
    if len(weights) != len(preds):
        raise ValueError(f"len(weights) = {len(weights)} does not match len(preds) = {len(preds)}")
    if any(w < 0 for w in weights):
        raise ValueError(f"weights must be >= 0, got {list(weights)}")
    if not any(w > 0 for w in weights):
        raise ValueError(f"all weights are zero: {list(weights)}")
    gt = _as_b1hw(gt, "gt")
    if valid is not None:
        valid = _as_b1hw(valid, "valid").bool()
        if valid.shape != gt.shape:
            raise ValueError(f"valid shape {tuple(valid.shape)} does not match gt shape {tuple(gt.shape)}")
    full_hw = (gt.shape[-2], gt.shape[-1])

    total: Tensor | None = None
    terms: dict[str, Tensor] = {}
    for s, (w, pr) in enumerate(zip(weights, preds, strict=True)):
        if w == 0:
            continue
        if pr is None:
            raise ValueError(f"pr{s} is None but its weight is {w}")
        pr = _as_b1hw(pr, f"pr{s}")
        if pr.shape[0] != gt.shape[0]:
            raise ValueError(f"pr{s} batch {pr.shape[0]} does not match gt batch {gt.shape[0]}")
        _check_scale_size(pr, full_hw, s)
        gt_s, keep = downsample_ground_truth(gt, (pr.shape[-2], pr.shape[-1]), valid)
        keep = keep & (gt_s > 0)
        if max_disp is not None:
            keep = keep & (gt_s < max_disp)
        # Masked sum / count instead of boolean indexing: no host sync, and a scale without kept pixels gives an
        # exact 0 that is still connected to pr (backward() works). where() keeps NaN/inf of dropped cells out of
        # both the value and the gradient.
        diff = torch.where(keep, pr - gt_s.to(pr.dtype), torch.zeros_like(pr))
        per_px = F.smooth_l1_loss(diff, torch.zeros_like(diff), beta=beta, reduction="none")
        term = per_px.sum() / keep.sum().clamp_min(1)
        terms[f"sl1_s{s}"] = term.detach()
        total = w * term if total is None else total + w * term
    assert total is not None  # at least one weight > 0
    return LossOutput(total, terms) if return_terms else total


# The one supervised loss: an alias, so call sites can say what they mean.
supervised_loss = multiscale_smooth_l1


def occlusion_from_disparity(disp: Tensor, tol: float = 0.5) -> Tensor:
    """Left pixels not visible in the right view, from a dense left disparity (B,1,H,W) in px -> bool (B,1,H,W).

    Pixel x lands at x - d(x) in the right view. Every pixel splats its disparity into the two right-view columns
    around where it lands (a z-buffer by forward warping, max per column); a pixel is hidden when it leaves the
    image (x - d < 0) or when the column it lands in holds a disparity more than ``tol`` px above its own (a
    nearer surface covers it). ``tol`` absorbs the disparity change between neighbours of one slanted surface.
    """
    disp = _as_b1hw(disp, "disp")
    B, _, H, W = disp.shape
    xr = torch.arange(W, device=disp.device, dtype=disp.dtype) - disp
    # Columns -1..W as bins 0..W+1; pixels landing outside the image are clamped there and never queried.
    lo = (torch.floor(xr).clamp(-1, W) + 1).long()
    zbuf = torch.full((B, 1, H, W + 2), float("-inf"), device=disp.device, dtype=disp.dtype)
    zbuf.scatter_reduce_(-1, lo, disp, "amax")
    zbuf.scatter_reduce_(-1, (lo + 1).clamp_max(W + 1), disp, "amax")
    seen = torch.gather(zbuf, -1, (torch.round(xr).clamp(-1, W) + 1).long())
    return (xr < 0) | (seen > disp + tol)


def mask_loss(
    mask_logits: Sequence[Tensor], occluded: Tensor, valid: Tensor | None = None, balance: bool = False
) -> Tensor:
    """Binary cross-entropy of ESNet-M's visibility masks (logits at scales 0, 1, 2: (B,1,H/2^s,W/2^s)) against
    the true visibility, average-pooled to each scale (a soft target), mean over scales.

    Ours, not the paper's (which gives the mask no loss of its own): an option of the training stages, for small
    budgets where the mask would otherwise not learn occlusion. ``occluded``: bool (B,1,H,W); ``valid``: pixels
    whose occlusion is known (default all). ``balance``: weigh the occluded and the visible share of each scale's
    pixels equally (each half of the loss), so the few occluded pixels (a few % of a frame) are not drowned out.
    """
    visible = (~_as_b1hw(occluded, "occluded").bool()).to(mask_logits[0].dtype)
    known = torch.ones_like(visible) if valid is None else _as_b1hw(valid, "valid").to(visible.dtype)
    terms = []
    for logits in mask_logits:
        size = logits.shape[-2:]
        w = F.adaptive_avg_pool2d(known, size)
        target = (F.adaptive_avg_pool2d(visible * known, size) / w.clamp_min(1e-6)).float()
        bce = F.binary_cross_entropy_with_logits(logits.float(), target, reduction="none")
        keep = (w > 0.5).float()
        if balance:
            # A soft target is part visible, part occluded: each part takes its class's weight.
            vis, occ = (target * keep).sum(), ((1 - target) * keep).sum()
            weight = keep * (target / (2 * vis.clamp_min(1)) + (1 - target) / (2 * occ.clamp_min(1)))
            terms.append((bce * weight).sum())
        else:
            terms.append((bce * keep).sum() / keep.sum().clamp_min(1))
    return torch.stack(terms).mean()


@dataclass(frozen=True)
class UnsupervisedLossConfig:
    """Options of the unsupervised pre-training loss; defaults follow the paper, then MonoDepth2 where it is silent.

    alpha: SSIM weight in the photometric error (paper: 0.85).
    lambda_pe, lambda_sm: weights of the photometric and smoothness terms (paper: 5, 0.1).
    scales: number of scales used, pr0..pr{scales-1} (paper: 4).
    ssim_window: Gaussian SSIM window, sigma 1.5 (kornia); 3 like MonoDepth2's 3x3 window.
    upsample_to_full: True (MonoDepth2) = upsample pr_s bilinearly to full resolution and warp the full-res right
        image; False = area-downsample both images to pr_s's size and warp there with pr_s * (w_s / W).
    normalize_disparity: divide each image's disparity by its mean before the smoothness term (MonoDepth2).
    smooth_scale_weighting: True = divide the smoothness term of scale s by 2^s (MonoDepth2); the paper does not.
    padding: padding mode of ``esnet.ops.warp`` for samples outside the right image.
    """

    alpha: float = 0.85
    lambda_pe: float = 5.0
    lambda_sm: float = 0.1
    scales: int = 4
    ssim_window: int = 3
    upsample_to_full: bool = True
    normalize_disparity: bool = True
    smooth_scale_weighting: bool = False
    padding: str = "border"


def photometric_loss(
    warped: Tensor, target: Tensor, alpha: float = 0.85, ssim_window: int = 3, reduction: str = "mean"
) -> Tensor:
    """``alpha * (1 - SSIM)/2 + (1 - alpha) * |warped - target|``, both terms averaged over colour channels.

    warped, target: (B,C,H,W) images in [0, 1]. SSIM: kornia, Gaussian window (sigma 1.5), reflect padding,
    clamped to [0, 1]. reduction: "mean" -> scalar over all pixels; "none" -> (B,1,H,W) map.
    """
    if warped.shape != target.shape:
        raise ValueError(f"warped shape {tuple(warped.shape)} does not match target shape {tuple(target.shape)}")
    dssim = kornia.losses.ssim_loss(warped, target, window_size=ssim_window, reduction="none").mean(1, keepdim=True)
    l1 = (warped - target).abs().mean(1, keepdim=True)
    err = alpha * dssim + (1.0 - alpha) * l1
    if reduction == "none":
        return err
    if reduction == "mean":
        return err.mean()
    raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")


def edge_aware_smoothness(disp: Tensor, img: Tensor, normalize: bool = True) -> Tensor:
    """``mean|dx d| e^{-|dx I|} + mean|dy d| e^{-|dy I|}`` (scalar).

    disp: (B,1,h,w); img: (B,C,H,W), area-downsampled here to (h,w) if needed. Image gradient magnitudes are
    averaged over channels (MonoDepth2). The x and y terms have different shapes, so each is averaged on its own and
    the two means are added. normalize: divide each image's disparity by its spatial mean first, so the term does
    not reward shrinking the disparity.
    """
    if img.shape[-2:] != disp.shape[-2:]:
        img = F.interpolate(img, size=disp.shape[-2:], mode="area")
    if normalize:
        disp = disp / (disp.mean(dim=(2, 3), keepdim=True) + _NORM_EPS)
    dx_d = (disp[..., :, 1:] - disp[..., :, :-1]).abs()
    dy_d = (disp[..., 1:, :] - disp[..., :-1, :]).abs()
    dx_i = (img[..., :, 1:] - img[..., :, :-1]).abs().mean(1, keepdim=True)
    dy_i = (img[..., 1:, :] - img[..., :-1, :]).abs().mean(1, keepdim=True)
    return (dx_d * torch.exp(-dx_i)).mean() + (dy_d * torch.exp(-dy_i)).mean()


def unsupervised_loss(
    preds: Sequence[Tensor],
    left_img: Tensor,
    right_img: Tensor,
    config: UnsupervisedLossConfig = UnsupervisedLossConfig(),  # noqa: B008 (frozen, so a shared default is safe)
) -> LossOutput:
    """Photometric pre-training loss ``L = sum_{s<scales} lambda_pe * L_pe^s + lambda_sm * L_sm^s``.

    preds: pr0..pr6 (at least ``config.scales`` of them), each (B,1,H/2^s,W/2^s) in full-res px; left_img,
    right_img: (B,3,H,W) in [0, 1], not normalised. The right image is sampled at (x - d, y) to reconstruct the
    left one. Terms: ``pe_s{s}``, ``sm_s{s}`` (unweighted, the smoothness one after the 2^s division if enabled).
    """
    c = config
    if len(preds) < c.scales:
        raise ValueError(f"need at least config.scales = {c.scales} predictions, got len(preds) = {len(preds)}")
    if left_img.dim() != 4 or left_img.shape != right_img.shape:
        raise ValueError(
            f"left_img {tuple(left_img.shape)} and right_img {tuple(right_img.shape)} must be equal (B,C,H,W)"
        )
    full_hw = (left_img.shape[-2], left_img.shape[-1])
    width = full_hw[1]

    total: Tensor | None = None
    terms: dict[str, Tensor] = {}
    for s in range(c.scales):
        d = _as_b1hw(preds[s], f"pr{s}")
        if d.shape[0] != left_img.shape[0]:
            raise ValueError(f"pr{s} batch {d.shape[0]} does not match image batch {left_img.shape[0]}")
        _check_scale_size(d, full_hw, s)
        if c.upsample_to_full:
            # Values are full-res pixels already: resize only, no multiplication.
            d_full = F.interpolate(d, size=full_hw, mode="bilinear", align_corners=False)
            warped = ops.warp(right_img, d_full, padding=c.padding)
            target = left_img
        else:
            size = (d.shape[-2], d.shape[-1])
            target = F.interpolate(left_img, size=size, mode="area")
            right_s = F.interpolate(right_img, size=size, mode="area")
            # Convert full-res pixels to this scale's pixels for sampling at scale s.
            warped = ops.warp(right_s, d * (size[1] / width), padding=c.padding)
        pe = photometric_loss(warped, target, alpha=c.alpha, ssim_window=c.ssim_window)
        sm = edge_aware_smoothness(d, left_img, normalize=c.normalize_disparity)
        if c.smooth_scale_weighting:
            sm = sm / (2**s)
        terms[f"pe_s{s}"] = pe.detach()
        terms[f"sm_s{s}"] = sm.detach()
        ls = c.lambda_pe * pe + c.lambda_sm * sm
        total = ls if total is None else total + ls
    if total is None:
        raise ValueError(f"config.scales must be >= 1, got {c.scales}")
    return LossOutput(total, terms)
