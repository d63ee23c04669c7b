"""Device, precision and determinism set-up shared by the stage kinds."""

from __future__ import annotations

import contextlib
import random

import numpy as np
import torch

from esnet.allocator import retain_freed_memory

from .config import Runtime


def resolve_device(runtime: Runtime) -> torch.device:
    if runtime.device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("runtime.device is 'cuda' but no CUDA device is available; use 'auto' or 'cpu'")
    if runtime.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(runtime.device)


def set_up(runtime: Runtime, seed: int) -> torch.device:
    """Seed every RNG and, on CPU, make torch deterministic so a resumed run is bitwise equal."""
    device = resolve_device(runtime)
    if runtime.threads:
        torch.set_num_threads(runtime.threads)
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    if device.type == "cpu":
        torch.use_deterministic_algorithms(True, warn_only=True)
        retain_freed_memory()
    return device


def fast_bf16(device: torch.device) -> bool:
    """Whether bf16 autocast speeds training up on `device`: a CUDA GPU with bf16, or a CPU with native bf16
    instructions (AMX or AVX512-BF16; oneDNN's check). Elsewhere bf16 is emulated: 6-8x slower than fp32 on an
    AVX2-only CPU (docs/benchmarks.md)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def resolve_amp(device: torch.device, amp: str) -> str:
    """`auto`: bf16 where it is fast (fast_bf16), else off; `off` and `bf16` as they are."""
    if amp == "auto":
        return "bf16" if fast_bf16(device) else "off"
    return amp


def autocast(device: torch.device, amp: str):
    if resolve_amp(device, amp) == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def rng_state() -> dict:
    """Python, NumPy and torch RNG states as plain types and tensors (loadable with weights_only=True)."""
    version, internal, gauss = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "python": [version, list(internal), gauss],
        "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, cached],
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
