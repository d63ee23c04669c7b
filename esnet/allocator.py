"""Process memory allocator set-up for CPU runs.

PyTorch's CPU tensors come straight from ``malloc``. glibc serves large blocks with fresh ``mmap`` pages and trims
freed memory back to the system, so every big activation of the next forward pass faults its pages in again, one
fault per 4 KiB: about 140,000 per ESNet forward at 576x960 (560 MB), 6-10 % of its time on this machine. Keeping
large blocks on the heap and freed memory in the process makes the second and later passes fault-free; the process
then holds its peak footprint until it exits, which a training or evaluation job reaches anyway.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

_M_TRIM_THRESHOLD = -1  # glibc's malloc.h
_M_MMAP_THRESHOLD = -3
_LARGE = 1 << 30  # bytes; blocks up to this size come from the heap, and up to this much freed memory is kept


@functools.cache
def retain_freed_memory() -> bool:
    """Tell glibc's malloc to keep freed memory and to serve blocks up to 1 GiB from the heap.

    Process-wide and idempotent; call it once before the heavy work (the stage runner and the benchmarks do).
    Returns False, changing nothing, where the C library is not glibc (macOS, musl, Windows).
    """
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # noqa: B018 - present in glibc only
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    # Both settings are needed: a fixed trim threshold alone also fixes the mmap threshold at its 128 KiB default
    # (glibc stops adapting it), which sends every large tensor to mmap and doubles the faults.
    return bool(mallopt(_M_MMAP_THRESHOLD, _LARGE)) and bool(mallopt(_M_TRIM_THRESHOLD, _LARGE))
