"""The DispNetC-style encoder-decoder shared by FADNetS, ESNet and ESNet-M (DESIGN section 3).

Encoder (weights shared by both views) down to 1/64; a 40-displacement correlation at 1/8; a decoder that predicts
disparity at seven scales pr6 (1/64) ... pr0 (full), every map in full-resolution pixels. ESNet and ESNet-M add a
matching module at decoder scales 2, 1, 0 whose channels join that scale's concat.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from esnet.ops import correlation

from .blocks import Deconv, IConv, ResBlock, cat_channels, conv, init_weights, predict, upflow
from .matching import FMM, MaskFMM

ARCHITECTURES = ("fadnets", "esnet", "esnet_m")
MAX_CORR_DISP = 40


@dataclass
class StereoOutput:
    """disparities: pr0..pr6, each (B, 1, H/2^s, W/2^s) in full-resolution pixels.
    mask_logits: ESNet-M only, occlusion-mask logits at scales 0, 1, 2 ((B, 1, H/2^s, W/2^s)); None otherwise.
    """

    disparities: list[torch.Tensor]
    mask_logits: list[torch.Tensor] | None = None

    @property
    def disparity(self) -> torch.Tensor:
        return self.disparities[0]


class Encoder(nn.Module):
    def __init__(self, ch) -> None:
        super().__init__()
        self.conv1 = conv(3, ch(64), 7, 2)
        self.conv2 = ResBlock(ch(64), ch(128), 2)
        self.conv3 = ResBlock(ch(128), ch(256), 2)
        self.conv_redir = ResBlock(ch(256), ch(32))
        self.conv3_1 = ResBlock(MAX_CORR_DISP + ch(32), ch(256))
        self.conv4 = nn.Sequential(ResBlock(ch(256), ch(512), 2), ResBlock(ch(512), ch(512)))
        self.conv5 = nn.Sequential(ResBlock(ch(512), ch(512), 2), ResBlock(ch(512), ch(512)))
        self.conv6 = nn.Sequential(ResBlock(ch(512), ch(1024), 2), ResBlock(ch(1024), ch(1024)))

    def _stem(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        c1 = self.conv1(x)
        c2 = self.conv2(c1)
        return c1, c2, self.conv3(c2)

    def forward(self, left: torch.Tensor, right: torch.Tensor, per_view: bool = False) -> dict[str, torch.Tensor]:
        b = left.shape[0]
        if per_view:  # the authors' training: one pass per view, so BatchNorm normalises each view on its own
            c1, c2, c3 = (torch.cat(pair) for pair in zip(self._stem(left), self._stem(right), strict=True))
        else:  # one pass over a batch of 2B (the same result in eval mode, and faster)
            c1, c2, c3 = self._stem(torch.cat([left, right]))
        c3_l, c3_r = c3[:b], c3[b:]
        corr = F.leaky_relu(correlation(c3_l, c3_r, MAX_CORR_DISP), 0.1)
        c3_1 = self.conv3_1(cat_channels([corr, self.conv_redir(c3_l)]))
        c4 = self.conv4(c3_1)
        c5 = self.conv5(c4)
        c6 = self.conv6(c5)
        return {
            "conv1_l": c1[:b], "conv1_r": c1[b:], "conv2_l": c2[:b], "conv2_r": c2[b:],
            "conv3_1": c3_1, "conv4_1": c4, "conv5_1": c5, "conv6_1": c6,
        }  # fmt: skip


class StereoNet(nn.Module):
    """FADNetS (`fadnets`), ESNet (`esnet`) or ESNet-M (`esnet_m`).

    forward(left, right): ImageNet-normalised (B, 3, H, W) views, H and W multiples of 64 -> StereoOutput.
    """

    def __init__(self, arch: str = "esnet", width: float = 1.0, max_disp: int = 192) -> None:
        super().__init__()
        if arch not in ARCHITECTURES:
            raise ValueError(f"unknown model {arch!r}: expected one of {', '.join(ARCHITECTURES)}")
        if not width > 0:
            raise ValueError(f"width must be > 0, got {width}")
        self.arch, self.width, self.max_disp = arch, float(width), int(max_disp)
        # Training only: BatchNorm statistics per view in the encoder's stem (the authors'), set by the trainer.
        self.per_view_norm = False
        # px: 95 % of the training disparities lie below it (set by the trainer, kept in checkpoints); see predict.
        self.reference_disparity: float | None = None

        def ch(n: int) -> int:
            return max(1, round(n * width))

        self.encoder = Encoder(ch)
        # Decoder scales 5..0: (input width of upconv, its output, skip width, iconv output).
        up_in = [ch(1024), ch(512), ch(256), ch(128), ch(64), ch(32)]
        up_out = [ch(512), ch(256), ch(128), ch(64), ch(32), ch(16)]
        skips = [ch(512), ch(512), ch(256), ch(128), ch(64), 3]
        masked = arch == "esnet_m"
        self.pred6 = predict(ch(1024))
        self.upconv, self.upflow, self.iconv, self.pred = (nn.ModuleList() for _ in range(4))
        self.matchers = nn.ModuleDict()
        for i, s in enumerate(range(5, -1, -1)):
            extra = 0
            if arch == "esnet" and s <= 2:
                self.matchers[str(s)] = FMM(s)
                extra = FMM.out_channels
            elif masked and s <= 2:
                channels = {2: ch(128), 1: ch(64), 0: 3}[s]
                self.matchers[str(s)] = MaskFMM(s, up_out[i - 1], channels, ch(128), ch(16))
                extra = MaskFMM.out_channels
            self.upconv.append(Deconv(up_in[i], up_out[i]))
            self.upflow.append(upflow())
            self.iconv.append(IConv(up_out[i] + 1 + skips[i] + extra, up_out[i]))
            # ESNet-M's heads at s = 3, 2, 1 also emit the occlusion-mask logits used one scale finer.
            self.pred.append(predict(up_out[i], 2 if masked and 1 <= s <= 3 else 1))
        init_weights(self)
        # oneDNN runs convolutions (transposed ones included) much faster on NHWC: weights and activations stay in
        # channels_last throughout; shapes, values and state dicts are unchanged.
        self.to(memory_format=torch.channels_last)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> StereoOutput:
        check_inputs(left, right, multiple=64)
        views = (x.contiguous(memory_format=torch.channels_last) for x in (left, right))
        f = self.encoder(*views, per_view=self.per_view_norm and self.training)
        skips = [f["conv5_1"], f["conv4_1"], f["conv3_1"], f["conv2_l"], f["conv1_l"], left]
        # Features matched by ESNet's FMM at scales 2, 1, 0. The images go in the layout given: 3-channel maps are
        # warped and correlated as planes (NCHW), so NHWC copies of them would only be copied back.
        fmm_pairs = {2: (f["conv2_l"], f["conv2_r"]), 1: (f["conv1_l"], f["conv1_r"]), 0: (left, right)}
        x = f["conv6_1"]
        disps = [self.pred6(x)]
        masks: list[torch.Tensor] = []
        mask = None
        for i, s in enumerate(range(5, -1, -1)):
            coarse = disps[-1]
            parts = [self.upconv[i](x), self.upflow[i](coarse), skips[i]]
            matcher = self.matchers[str(s)] if str(s) in self.matchers else None
            if isinstance(matcher, FMM):
                parts.append(matcher(*fmm_pairs[s], coarse))
            elif isinstance(matcher, MaskFMM):
                corr, mask_s = matcher(f["conv2_l"], f["conv2_r"], x, coarse, mask)
                parts.append(corr)
                masks.append(mask_s)
            x = self.iconv[i](cat_channels(parts))
            out = self.pred[i](x)
            if out.shape[1] == 2:
                out, mask = out[:, :1], out[:, 1:]
            disps.append(out)
        disps[-1] = F.relu(disps[-1])
        return StereoOutput(disparities=disps[::-1], mask_logits=masks[::-1] if masks else None)


def check_inputs(left: torch.Tensor, right: torch.Tensor, multiple: int = 1) -> None:
    """Raise ValueError unless left and right are matching (B, 3, H, W) tensors with H, W multiples of `multiple`."""
    if left.dim() != 4 or left.shape[1] != 3:
        raise ValueError(f"left must be a (B, 3, H, W) tensor, got shape {tuple(left.shape)}")
    if right.shape != left.shape:
        raise ValueError(f"right must have the shape of left {tuple(left.shape)}, got {tuple(right.shape)}")
    h, w = left.shape[-2:]
    if h % multiple or w % multiple:
        raise ValueError(f"H and W must be multiples of {multiple}, got {h}x{w}; use esnet.models.predict, which pads")
