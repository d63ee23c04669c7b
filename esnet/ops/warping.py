"""Bilinear sampling and backward warping by a disparity: ``warp``, and the row samplers it shares with
``disparity_deform_conv2d`` (a disparity only moves samples along their own row).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from esnet.ops._common import is_nhwc
from esnet.ops._mode import exporting

PADDING_MODES = ("border", "zeros")


def _sample(x: Tensor, px: Tensor, py: Tensor, padding: str) -> Tensor:
    """Bilinearly sample ``x`` ``(B, C, H, W)`` at absolute pixel coordinates ``px``, ``py`` ``(B, Hg, Wg)``.

    Pixel centres are integers (``align_corners=True``). Returns ``(B, C, Hg, Wg)``; ``padding`` is grid_sample's
    ``border`` (clamp to the edge) or ``zeros`` (bilinear weights onto out-of-image pixels count as 0).
    """
    H, W = x.shape[-2:]
    # A side of 1 pixel has no normalised span under align_corners=True (division by W - 1 = 0). One pixel of the
    # padding's own kind on both sides gives the exact same bilinear values, with a span of 2.
    if W == 1 or H == 1:
        ph, pw = int(H == 1), int(W == 1)
        x = F.pad(x, (pw, pw, ph, ph), mode="replicate" if padding == "border" else "constant")
        px, py = px + pw, py + ph
        H, W = H + 2 * ph, W + 2 * pw
    grid = torch.stack((px * (2.0 / (W - 1)) - 1.0, py * (2.0 / (H - 1)) - 1.0), dim=-1)
    return F.grid_sample(x, grid.to(x.dtype), mode="bilinear", padding_mode=padding, align_corners=True)


# From this many channels on, channels_last maps are sampled by whole-pixel gathers (``_sample_rows``) on the CPU,
# not grid_sample plus a copy back to NHWC; below it (images) grid_sample wins: docs/benchmarks.md, ops.
_ROW_GATHER_MIN_CHANNELS = 16


def _rows_path(x: Tensor) -> bool:
    return x.device.type == "cpu" and x.shape[1] >= _ROW_GATHER_MIN_CHANNELS and is_nhwc(x)


def _sample_rows(x: Tensor, px: Tensor, padding: str) -> Tensor:
    """Linearly sample channels_last ``x`` ``(B, C, H, Wx)`` at columns ``px`` ``(B, H, Wo)`` of the same rows.

    What ``_sample`` computes when every sample sits on its own row (``py = y``, integer), for channels_last maps:
    two whole-pixel gathers of ``C`` contiguous values and one lerp, where ``grid_sample`` answers in NCHW (a copy
    back to NHWC) and interpolates in both axes. Returns ``(B, C, H, Wo)`` channels_last.
    """
    B, C, H, Wx = x.shape
    Wo = px.shape[-1]
    if padding == "border":
        px = px.clamp(0, Wx - 1)
    x0 = px.floor()
    a = (px - x0).reshape(-1, 1).to(x.dtype)  # the weights in the precision of the samples, as grid_sample
    i0 = x0.long()
    base = (torch.arange(B * H, device=x.device) * Wx).view(B, H, 1)
    flat = x.permute(0, 2, 3, 1).reshape(B * H * Wx, C)
    i1 = i0 + 1
    v0 = flat.index_select(0, (base + i0.clamp(0, Wx - 1)).view(-1))
    v1 = flat.index_select(0, (base + i1.clamp(0, Wx - 1)).view(-1))
    if padding == "zeros":  # taps outside the row read zeros: blank the few gathered rows that are off it
        for v, i in ((v0, i0), (v1, i1)):
            off = ((i < 0) | (i >= Wx)).view(-1).nonzero().view(-1)
            if off.numel():
                v.index_fill_(0, off, 0.0)
    out = torch.lerp(v0, v1, a)
    return out.view(B, H, Wo, C).permute(0, 3, 1, 2)


def _gather_rows(x: Tensor, px: Tensor, padding: str) -> Tensor:
    """Export path of the row samplers: ``x`` ``(B, C, H, Wx)`` linearly sampled at columns ``px`` ``(B, H, Wo)`` of
    the same rows, by two ``gather``s along the row and a blend (ONNX GatherElements); any layout in, NCHW out."""
    B, C, H, Wx = x.shape
    Wo = px.shape[-1]
    if padding == "border":
        px = px.clamp(0, Wx - 1)
    x0 = px.floor()
    a = (px - x0).to(x.dtype).unsqueeze(1)
    i0 = x0.long()

    def tap(i: Tensor) -> Tensor:
        v = x.gather(3, i.clamp(0, Wx - 1).unsqueeze(1).expand(B, C, H, Wo))
        if padding == "zeros":  # taps off the row read zero
            v = v * ((i >= 0) & (i < Wx)).unsqueeze(1).to(x.dtype)
        return v

    v0, v1 = tap(i0), tap(i0 + 1)
    return v0 + a * (v1 - v0)


def _pixel_grid(B: int, H: int, W: int, like: Tensor) -> tuple[Tensor, Tensor]:
    ys = torch.arange(H, device=like.device, dtype=like.dtype).view(1, H, 1).expand(B, H, W)
    xs = torch.arange(W, device=like.device, dtype=like.dtype).view(1, 1, W).expand(B, H, W)
    return xs, ys


def _layout_of(x: Tensor, out: Tensor) -> Tensor:
    """`out` (grid_sample's NCHW answer) in x's layout when x is channels_last: the FMMs multiply it with
    channels_last features several times, and a mixed-layout product reads one side across strides. One copy
    back is cheaper than those strided reads."""
    return out.contiguous(memory_format=torch.channels_last) if is_nhwc(x) else out


def _sample_along_rows(src: Tensor, px: Tensor, ys: Tensor, padding: str, like: Tensor) -> Tensor:
    """``src`` ``(B, C, H, Wx)`` linearly sampled at columns ``px`` ``(B, H, Wo)`` of its own rows ``ys``: the
    export path, the row gathers of wide channels_last maps, or grid_sample with its answer in ``like``'s layout."""
    if exporting():
        return _gather_rows(src, px, padding)
    return _sample_rows(src, px, padding) if _rows_path(src) else _layout_of(like, _sample(src, px, ys, padding))


def warp(x: Tensor, disparity: Tensor, padding: str = "border") -> Tensor:
    """Backward-warp ``x`` by a disparity: ``out[:, :, y, x] = x[:, :, y, x - d(y, x)]``, bilinearly.

    Args:
        x: ``(B, C, H, W)``, usually the right image or right features.
        disparity: ``(B, 1, H, W)``, in pixels of ``x`` (>= 0 for a left disparity; any sign is accepted).
        padding: ``"border"`` clamps samples to the edge; ``"zeros"`` treats pixels outside the image as 0.

    Returns:
        ``(B, C, H, W)``: the right image warped by the left disparity reconstructs the left image.
    """
    if padding not in PADDING_MODES:
        raise ValueError(f"warp: padding must be one of {PADDING_MODES}, got {padding!r}")
    if x.dim() != 4:
        raise ValueError(f"warp: expected x of shape (B, C, H, W), got {tuple(x.shape)}")
    B, _, H, W = x.shape
    if disparity.dim() != 4 or tuple(disparity.shape) != (B, 1, H, W):
        raise ValueError(
            f"warp: expected disparity of shape {(B, 1, H, W)} for x {tuple(x.shape)}, got {tuple(disparity.shape)}"
        )
    xs, ys = _pixel_grid(B, H, W, disparity)
    return _sample_along_rows(x, xs - disparity[:, 0], ys, padding, like=x)
