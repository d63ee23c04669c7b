"""Differentiable matching and warping ops of the ES-Net family, in plain torch.

Conventions used throughout: feature maps are ``(B, C, H, W)``; a disparity ``d`` at left pixel ``(x, y)`` means the
matching right pixel is ``(x - d, y)``; disparities are in pixels of the tensor they are applied to.

- ``correlation``: one-sided 1-D cost volume (DispNetC), ``d = 0 .. max_disp - 1``.
- ``correlation_loop``: its plain per-displacement reference (tests and benchmarks compare against it).
- ``local_correlation``: two-sided cost volume, ``d = -radius .. radius`` (ESNet's FMM).
- ``warp``: bilinear backward warping by a disparity (FMM, photometric loss).
- ``deform_conv2d`` / ``DeformConv2d`` / ``disparity_offsets``: deformable convolution (ESNet-M's Mask-FMM).
- ``export_mode``: a context in which every op above that runs a custom autograd function or a data-dependent
  gather takes a traceable pure-torch path instead (ONNX export, ``esnet.export``); equal to the fast path up to
  float rounding (tests/test_export.py checks each pair).

One module per job: ``cost_volume`` (both correlations), ``warping`` (``warp`` and the row samplers),
``deformable`` (the deformable convolutions), ``_mode`` (the export switch), ``_common`` (layout and argument
checks). The measurements behind their fast paths are in docs/benchmarks.md, section "Ops".
"""

# Public names outside __all__, as before the split: is_nhwc (esnet.models) and PADDING_MODES.
from esnet.ops._common import is_nhwc as is_nhwc
from esnet.ops._mode import export_mode, exporting
from esnet.ops.cost_volume import correlation, correlation_loop, local_correlation
from esnet.ops.deformable import DeformConv2d, deform_conv2d, disparity_deform_conv2d, disparity_offsets
from esnet.ops.warping import PADDING_MODES as PADDING_MODES
from esnet.ops.warping import warp

__all__ = [
    "correlation",
    "correlation_loop",
    "local_correlation",
    "warp",
    "deform_conv2d",
    "DeformConv2d",
    "disparity_offsets",
    "disparity_deform_conv2d",
    "export_mode",
    "exporting",
]
