"""Feature matching modules of ESNet (FMM) and ESNet-M (Mask-FMM), applied at decoder scales s = 2, 1, 0.

Both take the coarse disparity pr_{s+1} (full-resolution pixels), upsample it to scale s, convert it to pixels of
scale s (divide by 2^s) and match left features against right features warped by it in a +-2 px window.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from esnet.ops import DeformConv2d, disparity_deform_conv2d, is_nhwc, local_correlation, warp

from .blocks import cat_channels, upsample_to

RADIUS = 2
CORR_CHANNELS = 2 * RADIUS + 1


class FMM(nn.Module):
    """ESNet's FMM: bilinear warp (border clamp), 5-channel local correlation and one L2-distance channel."""

    out_channels = CORR_CHANNELS + 1

    def __init__(self, scale: int) -> None:
        super().__init__()
        self.scale = scale

    def forward(self, fl: torch.Tensor, fr: torch.Tensor, coarse: torch.Tensor) -> torch.Tensor:
        """fl, fr: (B, C, H, W) at scale s; coarse: pr_{s+1} (B, 1, H/2, W/2). Returns (B, 6, H, W)."""
        disp = upsample_to(coarse, fl) / 2**self.scale
        fl, warped = _one_dtype(fl, warp(fr, disp, padding="border"))
        corr = F.leaky_relu(local_correlation(fl, warped, RADIUS), 0.1)
        return cat_channels([corr, channel_norm(fl - warped)])


def _one_dtype(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Under bf16 autocast the convolutions answer in bf16 while the warps and resizes stay fp32: match them."""
    dtype = torch.promote_types(a.dtype, b.dtype)
    return a.to(dtype), b.to(dtype)


def channel_norm(x: torch.Tensor) -> torch.Tensor:
    """L2 norm over channels, (B, 1, H, W); its gradient where x is all zero is 0, not NaN (as vector_norm's)."""
    if is_nhwc(x):
        return torch.linalg.vector_norm(x, dim=1, keepdim=True)
    # vector_norm over dim 1 of an NCHW map takes a slow path here: 100 ms against 1 ms for 3x576x960.
    sq = x.square().sum(1, keepdim=True)
    some = sq > 0
    return torch.where(some, torch.where(some, sq, 1.0).sqrt(), 0.0)


class MaskFMM(nn.Module):
    """ESNet-M's Mask-FMM: deformable warp gated by a learned occlusion mask, filled in by a trade-off term mu.

    `coarse_channels` is the width of iconv_{s+1}; `channels` the width of the features matched at scale s
    (conv2 features at s=2; at s=1 and s=0, conv2 features upsampled and projected by a 1x1 conv + ReLU).
    """

    out_channels = CORR_CHANNELS

    def __init__(self, scale: int, coarse_channels: int, channels: int, conv2_channels: int, feat: int) -> None:
        super().__init__()
        self.scale = scale
        # At s=2 the conv2 features are used as they are; finer scales project them (shared by both views).
        self.adapt = None if scale == 2 else nn.Conv2d(conv2_channels, channels, 1, bias=True)
        self.feat = nn.ConvTranspose2d(coarse_channels, feat, 4, 2, 1, bias=True)
        self.mu = nn.Conv2d(feat, channels, 3, 1, 1, bias=True)
        self.deform = DeformConv2d(channels, channels, 3, padding=1, bias=False)

    def features(self, conv2: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """conv2 features (B, C2, H/4, W/4) brought to scale s (like's size)."""
        if self.adapt is None:
            return conv2
        # Project, then upsample: the same function as the other order (a 1x1 conv and a bilinear resize are both
        # linear, and each resized pixel's weights sum to 1, so the bias passes through), with the resize on the
        # projected channels: 3 instead of 128 at full resolution for s=0.
        return F.relu(upsample_to(self.adapt(conv2), like), inplace=True)

    def forward(
        self,
        conv2_l: torch.Tensor,
        conv2_r: torch.Tensor,
        iconv_coarse: torch.Tensor,
        coarse: torch.Tensor,
        mask_coarse: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (5-channel correlation, mask logits upsampled to scale s), both at scale s."""
        feat = F.leaky_relu(self.feat(iconv_coarse), 0.1, inplace=True)
        fl, fr = self.features(conv2_l, feat), self.features(conv2_r, feat)
        disp = upsample_to(coarse, feat) / 2**self.scale
        mask = upsample_to(mask_coarse, feat)
        # = self.deform(fr, disparity_offsets(disp, 3)), exactly, as a plain conv plus a 1-D warp (see the op).
        warped = disparity_deform_conv2d(fr, disp, self.deform.weight)
        warped = F.leaky_relu(warped * torch.sigmoid(mask) + self.mu(feat), 0.1)
        corr = F.leaky_relu(local_correlation(*_one_dtype(fl, warped), RADIUS), 0.1)
        return corr, mask
