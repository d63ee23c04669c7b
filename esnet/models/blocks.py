"""Building blocks shared by FADNetS, ESNet and ESNet-M (DESIGN section 3)."""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import nn

from esnet.ops import exporting


def conv(cin: int, cout: int, kernel: int, stride: int = 1) -> nn.Sequential:
    """Conv2d with bias + LeakyReLU(0.1), no BatchNorm (used only for conv1)."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, stride, (kernel - 1) // 2, bias=True), nn.LeakyReLU(0.1, inplace=True)
    )


class ResBlock(nn.Module):
    """conv3x3(stride)-BN-ReLU-conv3x3-BN plus a (1x1 conv + BN) shortcut when the shape changes, then ReLU.

    The convolutions keep their biases despite the BN that follows: the authors' parameter counts include them.
    """

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=True)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=True)
        self.bn2 = nn.BatchNorm2d(cout)
        self.shortcut = None
        if stride != 1 or cin != cout:
            self.shortcut = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=True), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)), inplace=True)
        out = self.bn2(self.conv2(out))
        if self.shortcut is None:
            skip = x
        else:
            # A strided 1x1 conv only reads every stride-th pixel: subsample first (the same result, half the time).
            conv, bn = self.shortcut
            stride = conv.stride[0]
            sub = x[:, :, ::stride, ::stride] if stride > 1 else x
            skip = bn(F.conv2d(sub, conv.weight, conv.bias))
        return F.relu(out + skip, inplace=True)


class Deconv(nn.Module):
    """ConvTranspose2d(4, stride 2, pad 1, no bias) + LeakyReLU(0.1): doubles H and W."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.up = nn.ConvTranspose2d(cin, cout, 4, 2, 1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(self.up(x), 0.1, inplace=True)


class IConv(nn.Conv2d):
    """The authors' stride-1 3x3 ConvTranspose2d ("iconv"), held and run as the equivalent ordinary convolution.

    A stride-1 transposed convolution equals a convolution with the kernel flipped in space and its in/out axes
    swapped. PyTorch's CPU path does not hand ConvTranspose2d to oneDNN, so this runs as conv2d; the weight is
    stored in conv layout so no copy is made per forward pass, and state-dict hooks translate from and to the
    ConvTranspose2d layout (cin, cout, 3, 3), the tensor shape of the authors' checkpoints (their layer names and
    conv3_1's input order differ from ours: esnet.models.authors maps them).
    """

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__(cin, cout, 3, 1, 1, bias=True)
        self._register_state_dict_hook(IConv._to_transposed_layout)
        self._register_load_state_dict_pre_hook(IConv._from_transposed_layout)

    @staticmethod
    def _swap(w: torch.Tensor) -> torch.Tensor:  # its own inverse
        return w.transpose(0, 1).flip(2, 3).contiguous()

    @staticmethod
    def _to_transposed_layout(module, state_dict, prefix, local_metadata):
        state_dict[prefix + "weight"] = IConv._swap(state_dict[prefix + "weight"])

    @staticmethod
    def _from_transposed_layout(state_dict, prefix, *args):
        key = prefix + "weight"
        if key in state_dict:
            state_dict[key] = IConv._swap(state_dict[key])


def predict(cin: int, cout: int = 1) -> nn.Conv2d:
    """Disparity head: Conv2d 3x3, no bias, no activation."""
    return nn.Conv2d(cin, cout, 3, 1, 1, bias=False)


def upflow() -> nn.ConvTranspose2d:
    """Learned 2x upsampling of a 1-channel disparity map (values stay full-resolution pixels)."""
    return nn.ConvTranspose2d(1, 1, 4, 2, 1, bias=False)


def cat_channels(tensors: list[torch.Tensor]) -> torch.Tensor:
    """``torch.cat(tensors, dim=1)`` of ``(B, C_i, H, W)`` maps, as one channels_last map (any input layouts).

    The decoder's concats join channels_last maps of 1 to 128 channels; torch.cat takes a slow path there (a
    1-channel map is both layouts at once), 4-8x slower than copying each map into its channel slice of one NHWC
    buffer: 49 vs 10 ms for ESNet's 103-channel concat at 288x480 on this machine. The backward hands each input
    its slice of the gradient (autograd through the slice copies would clone the whole buffer per input).
    """
    if exporting():  # a traceable concat for ONNX export (esnet.ops.export_mode)
        dtype = functools.reduce(torch.promote_types, (t.dtype for t in tensors))
        return torch.cat([t.to(dtype) for t in tensors], 1)
    return _CatChannels.apply(*tensors)


class _CatChannels(torch.autograd.Function):
    @staticmethod
    def forward(ctx, *tensors: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        B, _, H, W = tensors[0].shape
        dtype = functools.reduce(torch.promote_types, (t.dtype for t in tensors))
        out = tensors[0].new_empty(B, H, W, sum(t.shape[1] for t in tensors), dtype=dtype)
        c = 0
        for t in tensors:
            out[..., c : c + t.shape[1]].copy_(t.permute(0, 2, 3, 1))
            c += t.shape[1]
        ctx.splits = [(t.shape[1], t.dtype) for t in tensors]
        return out.permute(0, 3, 1, 2)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        grads, c = [], 0
        for n, dtype in ctx.splits:
            grads.append(grad[:, c : c + n].to(dtype))
            c += n
        return tuple(grads)


def upsample_to(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Bilinear resize (align_corners=True) of x to like's H and W; values are not rescaled."""
    return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=True)


def init_weights(module: nn.Module) -> None:
    """Kaiming-normal conv weights and zero biases, as the authors initialise (not the deformable convolutions)."""
    for m in module.modules():
        if isinstance(m, IConv):
            # Held in conv layout: fan_out here is the transposed conv's fan_in (cout * 9), as the authors init.
            nn.init.kaiming_normal_(m.weight, mode="fan_out")
            nn.init.zeros_(m.bias)
        elif isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):  # DeformConv2d keeps its own init, as theirs does
            nn.init.kaiming_normal_(m.weight)
            if getattr(m, "bias", None) is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
