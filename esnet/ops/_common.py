"""Helpers shared by the ops modules: memory layout and argument checks."""

from __future__ import annotations

import torch
from torch import Tensor


def is_nhwc(x: Tensor) -> bool:
    """True for a channels_last map that is not also plain contiguous (1-channel and 1x1 maps are both)."""
    return x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous()


def check_count(value: int, name: str, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
