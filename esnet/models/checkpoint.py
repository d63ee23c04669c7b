"""Self-describing model checkpoints: architecture, width, max_disp and weights in one `torch.load`-able file.

save_model(model, "final.pt")
model = load_model("final.pt")          # torch.load(..., weights_only=True): no pickled code is ever run
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import torch

from esnet.errors import CheckpointLoadError
from esnet.fileio import atomic_write_bytes

from .network import StereoNet

FORMAT = "esnet-model"
FORMAT_VERSION = 1


def model_state(model: StereoNet, **meta: Any) -> dict:
    """The checkpoint dict: plain types and tensors only, so it loads with weights_only=True."""
    model = getattr(model, "module", model)  # unwrap DistributedDataParallel
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "arch": model.arch,
        "width": model.width,
        "max_disp": model.max_disp,
        # The disparity (px) below which 95 % of the training ground truth lies: what `predict(scale="auto")`
        # brings a new camera's disparities to. None where unknown (e.g. weights converted from the authors').
        "reference_disparity": model.reference_disparity,
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "meta": meta,
    }


def save_model(model: StereoNet, path: str | os.PathLike, **meta: Any) -> Path:
    """Atomically write a self-describing checkpoint of `model` (extra `meta` must be plain types)."""
    buf = io.BytesIO()
    torch.save(model_state(model, **meta), buf)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def read_checkpoint(path: str | os.PathLike) -> dict:
    """Load and check a model checkpoint dict without building the model."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointLoadError(f"{path}: no such checkpoint") from None
    except Exception as exc:  # the weights_only unpickler refuses anything that would run code
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointLoadError(f"{path}: refused to load as a safe checkpoint ({first})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointLoadError(f"{path}: not an esnet model checkpoint (no format={FORMAT!r} entry)")
    return ckpt


def load_model(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> StereoNet:
    """Build the checkpoint's architecture and load its weights (strictly: every tensor must match)."""
    ckpt = read_checkpoint(path)
    model = StereoNet(ckpt["arch"], width=ckpt["width"], max_disp=ckpt["max_disp"])
    try:
        model.load_state_dict(ckpt["state_dict"])
    except RuntimeError as exc:
        raise CheckpointLoadError(f"{path}: weights do not match {ckpt['arch']} width {ckpt['width']}: {exc}") from None
    ref = ckpt.get("reference_disparity")  # absent in checkpoints written before it existed
    model.reference_disparity = None if ref is None else float(ref)
    return model.to(map_location)
