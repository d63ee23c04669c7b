"""ONNX export of a trained network, checked against onnxruntime.

export_onnx(model, "esnet.onnx", size=(384, 1280))   # inputs left, right (1, 3, H, W); output disparity (1, 1, H, W)

The graph takes ImageNet-normalised views of one fixed size (H and W multiples of 64, as the network needs; pad
and crop around it as ``esnet.models.predict`` does) and returns the full-resolution disparity pr0. The network is
traced under ``esnet.ops.export_mode``: the custom autograd ops (correlation, local correlation, warps, the
deformable warp of ESNet-M, the channel concat) take their pure-torch paths there. Before the file appears,
onnxruntime runs it on random and on rendered stereo inputs and its answer is compared with PyTorch's; past the
tolerance nothing is written. Needs the ``export`` extra (``onnx``, ``onnxruntime``).
"""

from __future__ import annotations

import copy
import io
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from esnet.fileio import atomic_write_bytes
from esnet.ops import export_mode

from .models.inference import MULTIPLE
from .models.network import StereoNet

OPSET = 17
DEFAULT_SIZE = (384, 1280)  # KITTI's 375x1242 padded to multiples of 64
DEFAULT_TOLERANCE = 0.01  # px
INSTALL_HINT = "`make setup` (or `pip install -e '.[export]'`) installs them"


class ExportError(ValueError):
    """Export refused: a missing dependency, a bad size, or onnxruntime disagreeing with PyTorch (one line)."""


def missing_dependencies() -> str | None:
    """None when onnx and onnxruntime import, else a one-line message naming what is missing and how to install."""
    missing = []
    for name in ("onnx", "onnxruntime"):
        try:
            __import__(name)
        except ImportError:
            missing.append(name)
    if not missing:
        return None
    return f"ONNX export needs {' and '.join(missing)}, not installed: {INSTALL_HINT}"


def parse_size(text: str) -> tuple[int, int]:
    """``HxW`` -> (H, W), both positive multiples of 64; ExportError otherwise."""
    h, sep, w = text.lower().partition("x")
    if not sep or not h.strip().isdigit() or not w.strip().isdigit():
        raise ExportError(f"--size {text!r}: expected HxW, e.g. 384x1280")
    size = int(h), int(w)
    check_size(size)
    return size


def check_size(size: tuple[int, int]) -> None:
    h, w = size
    if h <= 0 or w <= 0 or h % MULTIPLE or w % MULTIPLE:
        raise ExportError(
            f"size {h}x{w}: H and W must be positive multiples of {MULTIPLE} "
            f"(e.g. {max(1, -(-h // MULTIPLE)) * MULTIPLE}x{max(1, -(-w // MULTIPLE)) * MULTIPLE})"
        )


class DisparityGraph(nn.Module):
    """What the ONNX graph computes: (left, right) -> pr0, the full-resolution disparity (B, 1, H, W)."""

    def __init__(self, model: StereoNet) -> None:
        super().__init__()
        self.model = model

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        return self.model(left, right).disparity


@dataclass
class Parity:
    """Max |onnxruntime - PyTorch| in pixels per input kind, and the largest of them."""

    random: float
    rendered: float

    @property
    def max_abs_diff(self) -> float:
        return max(self.random, self.rendered)


def export_onnx(
    model: StereoNet,
    out: str | os.PathLike,
    size: tuple[int, int] = DEFAULT_SIZE,
    tolerance: float = DEFAULT_TOLERANCE,
    seed: int = 0,
) -> Parity:
    """Export `model` (eval mode, CPU, fp32) to `out` for (1, 3, H, W) views, check it with onnxruntime, and
    write the file atomically (temp file beside it, then rename). ExportError, and no file, when onnx or
    onnxruntime are missing, the size is not a multiple of 64, or the largest difference exceeds `tolerance`
    pixels. Returns the measured differences."""
    message = missing_dependencies()
    if message:
        raise ExportError(message)
    check_size(size)
    out = Path(out)
    if not out.parent.is_dir():
        raise ExportError(f"--out {out}: folder {out.parent} does not exist (create it first)")
    # A frozen copy: IConv's state-dict hook hands the tracer its weight in ConvTranspose layout (a new tensor), so
    # the weights the forward uses must enter the graph as constants, which the tracer takes only without grad.
    model = copy.deepcopy(getattr(model, "module", model)).float().cpu().eval().requires_grad_(False)
    graph = DisparityGraph(model).eval()
    inputs = parity_inputs(size, seed)
    data = _trace(graph, inputs["random"])
    parity = compare_onnxruntime(graph, data, inputs)
    if not parity.max_abs_diff <= tolerance:
        raise ExportError(
            f"onnxruntime differs from PyTorch by {parity.max_abs_diff:.6f} px (random inputs {parity.random:.6f}, "
            f"rendered {parity.rendered:.6f}) > tolerance {tolerance:g} px: {out} not written"
        )
    atomic_write_bytes(out, data)  # a temp file beside it, then a rename
    return parity


def _trace(graph: DisparityGraph, views: tuple[torch.Tensor, torch.Tensor]) -> bytes:
    """The serialised ONNX model, checked by onnx.checker."""
    import onnx

    buf = io.BytesIO()
    with torch.no_grad(), export_mode(), warnings.catch_warnings():
        # The TorchScript exporter: it records the pure-torch paths as they run (fixed shapes, no onnxscript).
        warnings.simplefilter("ignore")
        torch.onnx.export(
            graph,
            views,
            buf,
            dynamo=False,
            opset_version=OPSET,
            input_names=["left", "right"],
            output_names=["disparity"],
            do_constant_folding=True,
        )
    data = buf.getvalue()
    onnx.checker.check_model(onnx.load_from_string(data))
    return data


def parity_inputs(size: tuple[int, int], seed: int = 0) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Two input pairs of (1, 3, H, W): standard normal noise, and a rendered synthetic stereo scene
    (``esnet.data.synthetic``), ImageNet-normalised."""
    from esnet.data import normalize
    from esnet.data.synthetic import make_pair

    h, w = size
    g = torch.Generator().manual_seed(seed)
    noise = tuple(torch.randn(1, 3, h, w, generator=g) for _ in range(2))
    pair = make_pair("sceneflow", seed=seed, size=(w, h))
    scene = tuple(torch.from_numpy(normalize(pair[k])).permute(2, 0, 1)[None].contiguous() for k in ("left", "right"))
    return {"random": noise, "rendered": scene}


def compare_onnxruntime(
    graph: nn.Module, model: bytes | str | os.PathLike, inputs: dict[str, tuple[torch.Tensor, torch.Tensor]]
) -> Parity:
    """Max |onnxruntime(model) - graph| per input kind; `model` is a file or its bytes (onnxruntime's CPU provider,
    default optimisations)."""
    import onnxruntime as ort

    source = model if isinstance(model, bytes) else str(model)
    session = ort.InferenceSession(source, providers=["CPUExecutionProvider"])
    diffs = {}
    for name, (left, right) in inputs.items():
        with torch.no_grad():
            want = graph(left, right).float().numpy()
        got = session.run(["disparity"], {"left": left.numpy(), "right": right.numpy()})[0]
        if got.shape != want.shape:
            raise ExportError(f"onnxruntime answered shape {got.shape}, PyTorch {want.shape}")
        diffs[name] = float(np.max(np.abs(got - want)))
    return Parity(random=diffs["random"], rendered=diffs["rendered"])
