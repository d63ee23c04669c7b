"""Timing and memory helpers shared by the benchmark scripts."""

from __future__ import annotations

import platform
import statistics
import time
from collections.abc import Callable

import torch


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def median_ms(fn: Callable[[], object], device: torch.device, repeats: int = 5, warmup: int = 2) -> float:
    """Median wall time of fn() in milliseconds after warm-up; CUDA is timed with events."""
    for _ in range(warmup):
        fn()
    sync(device)
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            torch.cuda.synchronize(device)
            times.append(start.elapsed_time(end))
        else:
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def _proc_status_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def peak_memory_mib(fn: Callable[[], object], device: torch.device) -> float:
    """Peak memory while fn() runs: CUDA max allocated, or on CPU the process's peak RSS (VmHWM, reset first,
    so it includes the weights and the interpreter, an upper bound on what the forward pass itself needs)."""
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        fn()
        torch.cuda.synchronize(device)
        return torch.cuda.max_memory_allocated(device) / 2**20
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # resets VmHWM to the current RSS
    except OSError:
        pass
    fn()
    return _proc_status_kib("VmHWM") / 1024


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    return (
        f"{cpu}, {torch.get_num_threads()} torch threads, torch {torch.__version__}, Python {platform.python_version()}"
    )


def dense_conv_gflops(device: torch.device, dtype: torch.dtype = torch.float32, repeats: int = 7) -> float:
    """Best throughput (GFLOP/s) of a few large 3x3 convolutions in both memory layouts: the machine's practical
    FLOP ceiling. Noisy machines under-report it, so callers measure it more than once and keep the best."""
    best = 0.0
    for c, h, w in [(256, 72, 120), (128, 144, 240), (512, 36, 60)]:
        for layout in (torch.contiguous_format, torch.channels_last):
            conv = torch.nn.Conv2d(c, c, 3, padding=1, bias=False).to(device, dtype, memory_format=layout)
            x = torch.randn(1, c, h, w, device=device, dtype=dtype).contiguous(memory_format=layout)
            with torch.no_grad():
                ms = median_ms(lambda conv=conv, x=x: conv(x), device, repeats)
            best = max(best, 2 * c * c * 9 * h * w / (ms * 1e6))
    return best
