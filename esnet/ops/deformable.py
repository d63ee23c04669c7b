"""Deformable convolution (ESNet-M's Mask-FMM): the general ``deform_conv2d`` / ``DeformConv2d``, the offsets
``disparity_offsets`` of a pure disparity shift, and ``disparity_deform_conv2d``, that case at a plain conv's cost.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from esnet.ops._common import check_count
from esnet.ops.warping import _pixel_grid, _sample, _sample_along_rows


def deform_conv2d(
    x: Tensor, offset: Tensor, weight: Tensor, padding: int = 1, dilation: int = 1, bias: Tensor | None = None
) -> Tensor:
    """Deformable 2-D convolution (v1, stride 1, bilinear sampling, zeros outside the image), in plain torch.

    Args:
        x: ``(B, Cin, H, W)``.
        offset: ``(B, 2 K K, Ho, Wo)`` in pixels, torchvision layout: for tap ``k = ky * K + kx`` channel ``2k`` is
            ``dy`` and channel ``2k + 1`` is ``dx``. ``Ho = H + 2 padding - dilation (K - 1)``, likewise ``Wo``.
        weight: ``(Cout, Cin, K, K)``.
        padding, dilation: as in ``Conv2d``.
        bias: optional ``(Cout,)``.

    Returns:
        ``(B, Cout, Ho, Wo)``: ``out[:, o, y, x] = sum_{c, k} weight[o, c, ky, kx] * x[:, c, py, px]`` with
        ``py = y - padding + ky dilation + dy_k(y, x)`` and ``px = x - padding + kx dilation + dx_k(y, x)``.
    """
    if x.dim() != 4 or weight.dim() != 4 or offset.dim() != 4:
        raise ValueError(
            "deform_conv2d: expected x (B, Cin, H, W), offset (B, 2*K*K, Ho, Wo), weight (Cout, Cin, K, K); got "
            f"{tuple(x.shape)}, {tuple(offset.shape)}, {tuple(weight.shape)}"
        )
    check_count(padding, "padding", minimum=0)
    check_count(dilation, "dilation", minimum=1)
    B, Cin, H, W = x.shape
    Cout, Cw, K, K2 = weight.shape
    if K != K2 or Cw != Cin:
        raise ValueError(f"deform_conv2d: weight must be (Cout, {Cin}, K, K), got {tuple(weight.shape)}")
    Ho = H + 2 * padding - dilation * (K - 1)
    Wo = W + 2 * padding - dilation * (K - 1)
    if Ho < 1 or Wo < 1:
        raise ValueError(
            f"deform_conv2d: empty output for input {H}x{W}, K={K}, padding={padding}, dilation={dilation}"
        )
    if tuple(offset.shape) != (B, 2 * K * K, Ho, Wo):
        raise ValueError(f"deform_conv2d: expected offset of shape {(B, 2 * K * K, Ho, Wo)}, got {tuple(offset.shape)}")
    if bias is not None and tuple(bias.shape) != (Cout,):
        raise ValueError(f"deform_conv2d: expected bias of shape ({Cout},), got {tuple(bias.shape)}")

    KK = K * K
    off = offset.view(B, KK, 2, Ho, Wo)
    taps = torch.arange(K, device=x.device, dtype=offset.dtype) * dilation - padding
    ys = torch.arange(Ho, device=x.device, dtype=offset.dtype)
    xs = torch.arange(Wo, device=x.device, dtype=offset.dtype)
    # (KK, Ho, Wo) base sampling positions of the regular grid, tap-major like the offsets.
    base_y = (ys.view(1, 1, Ho, 1) + taps.view(K, 1, 1, 1)).expand(K, K, Ho, Wo).reshape(KK, Ho, Wo)
    base_x = (xs.view(1, 1, 1, Wo) + taps.view(1, K, 1, 1)).expand(K, K, Ho, Wo).reshape(KK, Ho, Wo)
    py = (base_y + off[:, :, 0]).reshape(B, KK * Ho, Wo)
    px = (base_x + off[:, :, 1]).reshape(B, KK * Ho, Wo)
    # All taps in one grid_sample call: the taps are stacked along the sampled height.
    cols = _sample(x, px, py, "zeros").reshape(B, Cin * KK, Ho * Wo)
    out = torch.matmul(weight.reshape(Cout, Cin * KK), cols).view(B, Cout, Ho, Wo)
    if bias is not None:
        out = out + bias.view(1, Cout, 1, 1)
    return out


def disparity_deform_conv2d(x: Tensor, disparity: Tensor, weight: Tensor) -> Tensor:
    """``deform_conv2d(x, disparity_offsets(disparity, K), weight, padding=K // 2)``, exactly, at a plain conv's cost.

    Every tap moves by ``(0, -d(y, x))``, so the taps of one output pixel share one fractional column weight, and
    bilinear sampling (linear) commutes with the sum over taps: the result is the ordinary convolution of ``x``,
    evaluated at the non-integer column ``x - d`` by 1-D linear interpolation. The convolution is taken over
    ``W + K - 1`` columns (``K // 2`` beyond each edge, where taps still reach into the image), and zeros beyond.

    Args:
        x: ``(B, Cin, H, W)``.
        disparity: ``(B, 1, H, W)`` in pixels of ``x``.
        weight: ``(Cout, Cin, K, K)``, ``K`` odd.

    Returns:
        ``(B, Cout, H, W)``.
    """
    if x.dim() != 4 or disparity.dim() != 4 or weight.dim() != 4:
        raise ValueError("disparity_deform_conv2d: expected x (B, C, H, W), disparity (B, 1, H, W), weight 4-D")
    B, _, H, W = x.shape
    K = weight.shape[-1]
    if K % 2 == 0 or weight.shape[-2] != K or weight.shape[1] != x.shape[1]:
        raise ValueError(f"disparity_deform_conv2d: weight must be (Cout, {x.shape[1]}, K, K) with K odd")
    if tuple(disparity.shape) != (B, 1, H, W):
        raise ValueError(f"disparity_deform_conv2d: expected disparity {(B, 1, H, W)}, got {tuple(disparity.shape)}")
    r = K // 2
    q = F.conv2d(x, weight, padding=(r, 2 * r))  # columns -r .. W - 1 + r of the zero-padded convolution
    xs, ys = _pixel_grid(B, H, W, disparity)
    return _sample_along_rows(q, xs - disparity[:, 0] + r, ys, "zeros", like=x)


class DeformConv2d(nn.Module):
    """Deformable 2-D convolution layer (stride 1) over ``deform_conv2d``; ``forward(x, offset)``.

    Args:
        in_channels, out_channels: ``Cin``, ``Cout``.
        kernel_size: ``K`` (square).
        padding, dilation: as in ``Conv2d``.
        bias: add a learned ``(Cout,)`` bias (default off: ESNet-M's deformable warp has none).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        padding: int = 1,
        dilation: int = 1,
        bias: bool = False,
    ) -> None:
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.padding, self.dilation = kernel_size, padding, dilation
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # U(-1/sqrt(fan_in), 1/sqrt(fan_in)) (kaiming_uniform with a = sqrt(5) is exactly that): the init of the
        # deformable convolution ESNet-M's authors use, which their kaiming loop leaves alone.
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        if self.bias is not None:
            bound = 1.0 / math.sqrt(self.in_channels * self.kernel_size**2)
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: Tensor, offset: Tensor) -> Tensor:
        return deform_conv2d(x, offset, self.weight, self.padding, self.dilation, bias=self.bias)

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, padding={self.padding}, "
            f"dilation={self.dilation}, bias={self.bias is not None}"
        )


def disparity_offsets(disparity: Tensor, kernel_size: int = 3) -> Tensor:
    """Deformable-conv offsets that move every tap by ``(dy, dx) = (0, -d)``: sampling at ``x - d`` like ``warp``.

    Args:
        disparity: ``(B, 1, H, W)`` in pixels.
        kernel_size: ``K``.

    Returns:
        ``(B, 2 K K, H, W)`` in the torchvision layout (``dy, dx`` per tap).
    """
    if disparity.dim() != 4 or disparity.shape[1] != 1:
        raise ValueError(f"disparity_offsets: expected disparity (B, 1, H, W), got {tuple(disparity.shape)}")
    check_count(kernel_size, "kernel_size", minimum=1)
    pair = torch.cat((torch.zeros_like(disparity), -disparity), dim=1)
    return pair.repeat(1, kernel_size * kernel_size, 1, 1)
